"""Zenoh session configuration shared by the client and the service: peer mode, explicit endpoints, multicast
scouting off unless asked for."""
from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_config(*, listen: Sequence[str] = (), connect: Sequence[str] = (), multicast: bool = False,
                 config_file: str | None = None) -> zenoh.Config:
    """A zenoh Config: peer mode (unless the file sets a mode), the given listen/connect endpoints (replacing the
    file's when given), multicast scouting only when ``multicast`` is true or the file enables it."""
    config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if json.loads(config.get_json("mode")) is None:
        config.insert_json5("mode", json.dumps("peer"))
    if multicast or json.loads(config.get_json("scouting/multicast/enabled")) is None:
        config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return config


def open_session(*, listen: Sequence[str] = (), connect: Sequence[str] = (), multicast: bool = False,
                 config_file: str | None = None) -> zenoh.Session:
    """Open a zenoh session with `zenoh_config`; raises zenoh.ZError (e.g. an endpoint already in use)."""
    return zenoh.open(zenoh_config(listen=listen, connect=connect, multicast=multicast, config_file=config_file))
