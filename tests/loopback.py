"""Shared by the zenoh tests: a free loopback endpoint, the bundled frames and the bound on waits."""
import socket
from pathlib import Path

MOSD = Path(__file__).resolve().parent.parent / "geomdet" / "data" / "mosd"
WAIT = 20.0  # generous bound for anything that should happen "soon"; never a measured time


def free_endpoint() -> str:
    """A zenoh TCP endpoint on 127.0.0.1 at a port nothing listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"
