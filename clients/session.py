"""Zenoh session configuration shared by the client and the service: peer mode, explicit endpoints, nothing
listened on or discovered unless asked for, no shared memory.

zenoh's own defaults would make every peer listen on ``tcp/[::]:0`` (all interfaces) and map a 16 MiB
shared-memory segment per same-host peer that sends large messages; both are turned off here unless the caller
or the config file asks for them.
"""
from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DATA_QUEUE_BATCHES = 16
"""Batches (64 kB each) a link may hold queued for sending at data priority, where queries and replies go: a raw
640x480 frame is 24 of them. zenoh's 2 make the sender wait until all but the last 128 kB have been read by the
peer, so sending one frame blocks the caller for as long as the peer's process takes to read it (a client's event
loop stands still that long) and both sides wake a dozen more times; 16 (zenoh's largest) cost about 1 ms of CPU
less per frame on each side. Batches are allocated when first used."""
_WILDCARD_HOSTS = ("0.0.0.0", "[::]", "[0:0:0:0:0:0:0:0]")


def zenoh_config(*, listen: Sequence[str] | None = None, connect: Sequence[str] | None = None,
                 multicast: bool = False, config_file: str | None = None, shared_memory: bool = False,
                 stall_close_ms: int | None = None) -> zenoh.Config:
    """A zenoh Config: peer mode (unless the file sets a mode); listen/connect endpoints as given, else the file's,
    else none (a session that listens nowhere can only dial out, so no other host can connect to it); multicast
    scouting only when ``multicast`` is true or the file enables it; shared memory only when ``shared_memory``;
    ``stall_close_ms``: close a link whose peer has not read a blocking message for this long (zenoh: 5000);
    DATA_QUEUE_BATCHES send batches at data priority unless the file sets their number."""
    config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if json.loads(config.get_json("mode")) is None:
        config.insert_json5("mode", json.dumps("peer"))
    if multicast or json.loads(config.get_json("scouting/multicast/enabled")) is None:
        config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif not file_endpoints(config, "listen"):
        config.insert_json5("listen/endpoints", "[]")
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if not shared_memory:
        config.insert_json5("transport/shared_memory/enabled", "false")
    if json.loads(config.get_json("transport/link/tx/queue/size/data")) == _ZENOH_DATA_QUEUE:
        config.insert_json5("transport/link/tx/queue/size/data", str(DATA_QUEUE_BATCHES))
    if stall_close_ms is not None:
        config.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                            str(int(stall_close_ms) * 1000))
    return config


_ZENOH_DATA_QUEUE = json.loads(zenoh.Config().get_json("transport/link/tx/queue/size/data"))


def file_endpoints(config: zenoh.Config, which: str) -> list[str]:
    """The ``listen`` or ``connect`` endpoints a config sets for its mode; [] where it keeps zenoh's default
    (which, for ``listen``, is every interface)."""
    default = json.loads(zenoh.Config().get_json(f"{which}/endpoints"))
    value = json.loads(config.get_json(f"{which}/endpoints"))
    if value == default:
        return []
    if isinstance(value, dict):
        mode = json.loads(config.get_json("mode")) or "peer"
        value = value.get(mode) or []
    return [str(v) for v in value]


def is_wildcard(endpoint: str) -> bool:
    """True for an endpoint that listens on every interface (``tcp/0.0.0.0:7447``, ``tcp/[::]:0``)."""
    host = endpoint.split("/", 1)[-1].split("#", 1)[0].rsplit(":", 1)[0]
    return host in _WILDCARD_HOSTS


def open_session(*, listen: Sequence[str] | None = None, connect: Sequence[str] | None = None,
                 multicast: bool = False, config_file: str | None = None) -> zenoh.Session:
    """Open a zenoh session with `zenoh_config`; raises zenoh.ZError (e.g. an endpoint already in use)."""
    return zenoh.open(zenoh_config(listen=listen, connect=connect, multicast=multicast, config_file=config_file))
