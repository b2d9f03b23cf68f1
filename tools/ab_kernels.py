"""In-process A/B of Warp kernels: a base checkout's versions of kernel modules against the working tree's.

The pipeline runs over the bundled frames once while every launch of a kernel from the named modules is
recorded with copies of its inputs; each launch is then replayed with the base module's kernel of the same
name and the new one, alternately (the order flips every run), into fresh zeroed outputs. The outputs of the
two must be identical; the per-launch medians of the wall time (ms) are summed per kernel and divided by the
frames. Example (against a base tree from ``git archive 2eda54e | tar -x -C /tmp/base``)::

    OPENBLAS_NUM_THREADS=1 python tools/ab_kernels.py /tmp/base --modules geomdet.kernels.split,geomdet.kernels.ransac
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import geomdet
import geomdet.pipeline as P
from geomdet.camera import CameraModel
from geomdet.cli.bench import load_frames


def load_base(root: Path, module: str):
    """The base tree's file of geomdet.kernels.NAME (kernels/NAME.py) under an alias."""
    package, name = module.rsplit(".", 1)
    spec = importlib.util.spec_from_file_location(f"{package}._base_{name}", root / "kernels" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def record_launches(kernels: dict, frames) -> list:
    """(kernel name, module, dim, inputs, outputs, device) of each launch of `kernels` over the frames' detects."""
    launches = []
    launch = wp.launch

    def copy(a):
        return wp.clone(a) if isinstance(a, wp.array) else a

    def recording(kernel, dim=None, inputs=(), outputs=(), **kwargs):
        if kernel in kernels:  # the copies first: a kernel may write its inputs
            launches.append((*kernels[kernel], dim, [copy(a) for a in inputs], [copy(a) for a in outputs],
                             kwargs.get("device")))
        return launch(kernel, dim=dim, inputs=inputs, outputs=outputs, **kwargs)

    wp.launch = recording
    try:
        pipe = P.Pipeline()
        for frame in frames:
            pipe.detect(frame)
    finally:
        wp.launch = launch
    return launches


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("base", type=Path, help="root of the base checkout")
    ap.add_argument("--modules", default="geomdet.kernels.split,geomdet.kernels.ransac",
                    help="comma-separated geomdet.kernels modules to compare")
    ap.add_argument("--repeat", type=int, default=40, help="runs of each version a launch (default 40)")
    args = ap.parse_args()
    wp.init()
    new = {m: importlib.import_module(m) for m in args.modules.split(",")}
    base = {m: load_base(args.base, m) for m in new}
    kernels = {k: (k.key, m) for m, mod in new.items() for k in vars(mod).values() if isinstance(k, wp.Kernel)}
    folder = Path(geomdet.__file__).parent / "data" / "mosd"
    frames = load_frames(folder, CameraModel.load(folder / "camera.json"))
    launches = record_launches(kernels, frames)
    totals: dict[str, list[float]] = {}
    for name, module, dim, inputs, outputs, device in launches:
        sides = (getattr(base[module], name), getattr(new[module], name))
        times = ([], [])
        results = [None, None]
        for r in range(args.repeat):
            for side in ((0, 1) if r % 2 else (1, 0)):
                out = [wp.zeros_like(a) if isinstance(a, wp.array) else a for a in outputs]
                t0 = time.perf_counter()
                wp.launch(sides[side], dim=dim, inputs=inputs, outputs=out, device=device)
                wp.synchronize()
                times[side].append(time.perf_counter() - t0)
                results[side] = [a.numpy() for a in out if isinstance(a, wp.array)]
        if not all(np.array_equal(a, b) for a, b in zip(*results)):
            raise SystemExit(f"{name}: base and new outputs differ")
        total = totals.setdefault(name, [0.0, 0.0])
        total[0] += float(np.median(times[0])) * 1e3
        total[1] += float(np.median(times[1])) * 1e3
    print(f"{len(launches)} launches over {len(frames)} frames, identical outputs; ms a frame (sums of per-launch "
          f"medians of {args.repeat}) base / new / ratio; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for name, (b, n) in totals.items():
        print(f"  {name:24s} {b / len(frames):7.3f} {n / len(frames):7.3f} {n / b:6.3f}")
    b, n = (sum(t[i] for t in totals.values()) for i in (0, 1))
    print(f"  {'all':24s} {b / len(frames):7.3f} {n / len(frames):7.3f} {n / b:6.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
