"""Same results, less time: the split stage (`split_objects`) of this tree against the one at BASE (a git
revision, default 2134c80: the split before the speed work), on the same inputs, in one process. Run from the
repository root. The inputs are captured from the default pipeline on each frame set (`NAME=folder[:camera.json]`
arguments; default: the 7 bundled mOSD frames, mOSD learn and the synthetic touching set at $TOUCHING). Checks
that both return the same kept objects, extents and piece labels on every frame (exit 1 if not), then times
them interleaved (REPS passes, alternating which goes first) and prints medians, the median per-frame ratio and
the load average."""
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import warp as wp

from geomdet import CameraModel, load_png_pair
from geomdet import pipeline as gp
from geomdet.frame import find_frames
from geomdet.pipeline import Pipeline

BASE = os.environ.get("BASE", "2134c80")
BASE_FILES = {"geomdet.kernels._base_components": "kernels/components.py",
              "geomdet.kernels._base_split": "kernels/split.py",
              "geomdet.proposals._base_cluster": "geomdet/proposals/cluster.py",
              "geomdet.proposals._base_split": "geomdet/proposals/split.py"}


def load_base() -> object:
    """The split module (and the kernels and labelling it uses) as of BASE, loaded from files in a temp folder
    (Warp reads kernel source from files)."""
    folder = Path(tempfile.mkdtemp(prefix="split_base_"))
    modules = {}
    for name, path in BASE_FILES.items():
        text = subprocess.run(["git", "show", f"{BASE}:{path}"], capture_output=True, text=True, check=True).stdout
        text = text.replace("from .components import", "from ._base_components import")
        text = text.replace("from ..kernels import components as kc", "from ..kernels import _base_components as kc")
        text = text.replace("from ..kernels import split as ks", "from ..kernels import _base_split as ks")
        text = text.replace("from .cluster import", "from ._base_cluster import")
        file = folder / (name.rsplit(".", 1)[1] + ".py")
        file.write_text(text)
        spec = importlib.util.spec_from_file_location(name, file)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        modules[name] = module
    return modules["geomdet.proposals._base_split"]


def frozen(voxels):
    """A copy of a VoxelCloud that the hasher's next frame cannot overwrite."""
    copies = {f: getattr(voxels, f).copy() for f in ("centroids", "counts", "grid", "slot_voxel", "pixel_slot")}
    return replace(voxels, **copies, **{f: wp.clone(getattr(voxels, f)) for f in
                                        ("wp_centroids", "wp_grid", "wp_keys", "wp_slot_voxel", "wp_pixel_slot")})


def capture(sets: dict) -> dict:
    """split_objects' arguments on every frame of each set, from the default pipeline."""
    calls, original = [], gp.split_objects

    def record(voxels, objects, extents, root, grid, tolerance, cfg, max_cells, device, depth=None, stride=1,
               *intrinsics):
        g = None if grid is None else (grid[0], wp.clone(grid[1]))
        calls.append(((frozen(voxels), [o.copy() for o in objects], [e.copy() for e in extents], root.copy(), g,
                       tolerance, cfg, max_cells, device), dict(depth=None if depth is None else depth.copy(),
                                                                stride=stride), intrinsics))
        return original(voxels, objects, extents, root, grid, tolerance, cfg, max_cells, device, depth, stride,
                        *intrinsics)

    gp.split_objects = record
    pipe = Pipeline()
    pipe.warmup()
    out = {}
    try:
        for name, (folder, camera) in sets.items():
            cam = CameraModel.load(camera)
            calls.clear()
            for _, c, d in find_frames(folder):
                pipe.detect(load_png_pair(c, d, cam))
            out[name] = list(calls)
    finally:
        gp.split_objects = original
    return out


def new_only(extra: tuple) -> dict:
    """The arguments the pipeline passes beyond BASE's signature (the depth intrinsics), for this tree's call."""
    return {"intrinsics": extra[0]} if extra else {}


def same(a, b) -> bool:
    (ka, ea, ca), (kb, eb, cb) = a, b
    return (len(ka) == len(kb) and all(np.array_equal(x, y) for x, y in zip(ka, kb))
            and all(np.array_equal(x, y) for x, y in zip(ea, eb)) and np.array_equal(ca, cb))


def main() -> int:
    sets = {"bundled": (Path("geomdet/data/mosd"), Path("geomdet/data/mosd/camera.json")),
            "mosd learn": (Path("../shared/data/mosd/learn"), Path("../shared/data/mosd/camera.json")),
            "touching": (Path(os.environ.get("TOUCHING", "/tmp/i15/synth/touching")), None)}
    for arg in sys.argv[1:]:
        name, _, spec = arg.partition("=")
        folder, _, camera = spec.partition(":")
        sets[name] = (Path(folder), Path(camera) if camera else None)
    sets = {k: (f, c or f / "camera.json") for k, (f, c) in sets.items() if f.is_dir()}
    base = load_base()
    inputs = capture(sets)
    ok = True
    for name, calls in inputs.items():
        bad = [i for i, (a, k, extra) in enumerate(calls)
               if not same(gp.split_objects(*a, **k, **new_only(extra)), base.split_objects(*a, **k))]
        print(f"{name}: {len(calls)} frames, {len(calls) - len(bad)} identical" + (f", differ: {bad}" if bad else ""))
        ok &= not bad
    load_before = os.getloadavg()
    for name, calls in inputs.items():
        new_t, old_t = [], []
        for rep in range(int(os.environ.get("REPS", 5))):
            for a, k, extra in calls:
                for which in ((gp.split_objects, base.split_objects) if rep % 2 else
                              (base.split_objects, gp.split_objects)):
                    t0 = time.perf_counter()
                    which(*a, **k, **(new_only(extra) if which is gp.split_objects else {}))
                    (new_t if which is gp.split_objects else old_t).append(1e3 * (time.perf_counter() - t0))
        ratio = np.median(np.array(new_t) / np.array(old_t))
        print(f"{name:12s} split now {np.median(new_t):6.2f} ms, at {BASE} {np.median(old_t):6.2f} ms, "
              f"median per-frame ratio {ratio:.3f} (n={len(new_t)})")
    print("load average before", load_before, "after", os.getloadavg())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
