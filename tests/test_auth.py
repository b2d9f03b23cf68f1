"""Authentication through the ``--config`` passthrough: zenoh user/password and mutual TLS on the service and the
client. A peer without the credentials gets nothing from the service and gets nothing into the client."""
from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from geomdet.clients import DetectClient, open_session
from geomdet.clients.wire import encode_frame
from geomdet.service.server import DetectService, ServiceConfig
from loopback import SMALL_CAM, SMALL_DEPTH, WAIT, Quick, free_endpoint

ROOT = Path(__file__).resolve().parents[1]


def usrpwd_configs(tmp: Path, endpoint: str) -> dict[str, Path]:
    """zenoh configs: the service (listens, checks a credentials dictionary), a client with the right password, an
    intruder with a wrong one, and one with none."""
    (tmp / "users.txt").write_text("geomdet:s3cret-arm\nrobot:other-pass\n")
    auth = {"user": "geomdet", "password": "s3cret-arm", "dictionary_file": str(tmp / "users.txt")}
    files = {"service": {"listen": {"endpoints": [endpoint]}, "transport": {"auth": {"usrpwd": auth}}},
             "client": {"connect": {"endpoints": [endpoint]},
                        "transport": {"auth": {"usrpwd": {"user": "geomdet", "password": "s3cret-arm"}}}},
             "wrong": {"connect": {"endpoints": [endpoint]},
                       "transport": {"auth": {"usrpwd": {"user": "geomdet", "password": "guess"}}}},
             "none": {"connect": {"endpoints": [endpoint]}}}
    return {k: _write(tmp / f"{k}.json5", v) for k, v in files.items()}


def tls_configs(tmp: Path, port: int) -> dict[str, Path]:
    """Mutual TLS: a CA, a service certificate for localhost, a client certificate; the intruder trusts the CA (its
    certificate is public) but has no client certificate, or a self-signed one."""
    def ssl(*args):
        subprocess.run(["openssl", *args], cwd=tmp, check=True, capture_output=True, timeout=60)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=geomdet test CA",
        "-keyout", "ca.key", "-out", "ca.pem")
    for name in ("service", "client", "rogue"):
        ssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=localhost", "-keyout", f"{name}.key",
            "-out", f"{name}.csr")
        (tmp / f"{name}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
        signer = ["-CA", "ca.pem", "-CAkey", "ca.key"] if name != "rogue" else ["-key", "rogue.key"]
        ssl("x509", "-req", "-in", f"{name}.csr", *signer, "-days", "2", "-out", f"{name}.pem",
            "-extfile", f"{name}.ext", *(["-CAcreateserial"] if name != "rogue" else []))
    endpoint = f"tls/localhost:{port}"
    ca = str(tmp / "ca.pem")
    files = {"service": {"listen": {"endpoints": [endpoint]},
                         "transport": {"link": {"tls": {"root_ca_certificate": ca, "enable_mtls": True,
                                                        "listen_private_key": str(tmp / "service.key"),
                                                        "listen_certificate": str(tmp / "service.pem")}}}},
             "client": {"connect": {"endpoints": [endpoint]},
                        "transport": {"link": {"tls": {"root_ca_certificate": ca, "enable_mtls": True,
                                                       "connect_private_key": str(tmp / "client.key"),
                                                       "connect_certificate": str(tmp / "client.pem")}}}},
             "wrong": {"connect": {"endpoints": [endpoint]},
                       "transport": {"link": {"tls": {"root_ca_certificate": ca, "enable_mtls": True,
                                                      "connect_private_key": str(tmp / "rogue.key"),
                                                      "connect_certificate": str(tmp / "rogue.pem")}}}},
             "none": {"connect": {"endpoints": [endpoint]},
                      "transport": {"link": {"tls": {"root_ca_certificate": ca}}}},
             "plain": {"connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}}
    return {k: _write(tmp / f"{k}.json5", v) for k, v in files.items()}


def _write(path: Path, config: dict) -> Path:
    path.write_text(json.dumps(config, indent=1))
    return path


def intruder_gets_nothing(config: Path, keys, real_instance: str, client: DetectClient, service) -> None:
    """An intruder session with ``config``: its queries get no reply, its frames never arrive, and the detect
    queryable and liveliness token it declares are never seen by the real client."""
    with zenoh.open(zenoh_config_file(config)) as rogue:
        frames0 = service.stats.snapshot()["counters"]["frames"]
        token = rogue.liveliness().declare_token(keys.alive("intruder"))
        fake = {"objects": [], "plane": None, "timing_ms": {}, "instance": "intruder"}
        rogue.declare_queryable(keys.detect_on("intruder"), lambda q: q.reply(q.key_expr, json.dumps(fake)))
        rogue.declare_queryable(keys.detect, lambda q: q.reply(q.key_expr, json.dumps(fake)))
        assert not list(rogue.get(keys.info, timeout=2.0))
        seen = [str(r.ok.key_expr) for r in rogue.liveliness().get(keys.alive_all, timeout=2.0)]
        assert seen == [keys.alive("intruder")]  # its own token only: the service's is not visible
        rogue.put(keys.frames, encode_frame(None, SMALL_DEPTH, SMALL_CAM))
        for _ in range(20):
            assert client.instances == [real_instance]
            assert client.detect(None, SMALL_DEPTH, SMALL_CAM).instance == real_instance
        assert service.stats.snapshot()["counters"]["frames"] == frames0
        token.undeclare()


def zenoh_config_file(path: Path) -> zenoh.Config:
    from geomdet.clients import zenoh_config

    return zenoh_config(config_file=str(path))


def check_authenticated_service(configs: dict[str, Path], refused: tuple[str, ...]) -> None:
    session = open_session(config_file=str(configs["service"]))
    service = DetectService(session, [Quick()], ServiceConfig()).start()
    try:
        with DetectClient(config=str(configs["client"]), timeout=WAIT) as client:
            assert client.wait_for_service(WAIT) == [service.instance]
            assert client.detect(None, SMALL_DEPTH, SMALL_CAM).instance == service.instance
            for name in refused:
                intruder_gets_nothing(configs[name], service.keys, service.instance, client, service)
            with DetectClient(config=str(configs[refused[0]]), timeout=1.0) as outsider:
                assert not outsider.instances
                assert outsider.infos(timeout=1.0) == []
    finally:
        service.close()
        session.close()


def test_user_password(tmp_path):
    check_authenticated_service(usrpwd_configs(tmp_path, free_endpoint()), refused=("wrong", "none"))


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make certificates")
def test_mutual_tls(tmp_path):
    port = int(free_endpoint().rsplit(":", 1)[1])
    check_authenticated_service(tls_configs(tmp_path, port), refused=("wrong", "none", "plain"))


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make certificates")
def test_geomdet_serve_with_a_tls_config(tmp_path):
    port = int(free_endpoint().rsplit(":", 1)[1])
    configs = tls_configs(tmp_path, port)
    proc = subprocess.Popen([sys.executable, "-m", "geomdet.cli", "serve", "--config", str(configs["service"])],
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        line, deadline = "", time.monotonic() + 120
        while "serving" not in line and time.monotonic() < deadline:
            line = proc.stderr.readline()
        assert f"listening on tls/localhost:{port}" in line, line
        with DetectClient(config=str(configs["client"]), timeout=WAIT) as client:
            client.wait_for_service(WAIT)
            depth = np.full((48, 64), 800, np.uint16)
            assert client.detect(None, depth, SMALL_CAM).objects == ()
        with DetectClient(config=str(configs["none"]), timeout=1.0) as outsider:
            assert outsider.infos(timeout=1.0) == []
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(WAIT)
