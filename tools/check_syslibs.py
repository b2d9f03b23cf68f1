"""Check that the system libraries open3d loads are installed, before anything is built or imported.

    python3 tools/check_syslibs.py [SONAME ...]    (default: the libraries open3d needs on Debian/Ubuntu)

Exits 0 when every library loads, else 1 with the one apt line that installs them. Standard library only, so it
runs before the virtualenv exists; each check is one dlopen (milliseconds).
"""
from __future__ import annotations

import ctypes
import sys

OPEN3D_LIBS = {"libusb-1.0.so.0": "libusb-1.0-0", "libGL.so.1": "libgl1", "libgomp.so.1": "libgomp1"}
"""shared object -> the Debian/Ubuntu package that provides it (.ci/run installs the same packages)."""


def missing(sonames) -> list[str]:
    """The shared objects that the dynamic loader cannot open."""
    out = []
    for name in sonames:
        try:
            ctypes.CDLL(name)
        except OSError:
            out.append(name)
    return out


def main(argv: list[str]) -> int:
    sonames = argv or list(OPEN3D_LIBS)
    absent = missing(sonames)
    if not absent:
        return 0
    packages = " ".join(OPEN3D_LIBS.values())
    print(f"error: open3d needs system libraries that are not installed: {', '.join(absent)}\n"
          f"install them with:\n    sudo apt-get install -y {packages}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
