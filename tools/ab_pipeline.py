"""In-process A/B of the pipeline's CPU time: a base checkout's versions of some modules against the working tree's.

The base tree's files of the named modules are loaded under aliases (``geomdet.proposals._base_plane``, ...) next
to the working tree's, and their references to each other point at the base copies, so a base pipeline and a new
one run side by side in one process. Frames alternate between them (the order flips every pass), so the
machine's load reaches both alike; CPU time is ``time.process_time``. Two modes:

- ``pipeline``: Pipeline.detect over the bundled frames, default model; prints the medians and means of the CPU
  per frame and their ratios (new / base), and the stages' wall medians;
- ``stage NAME``: every call of ``geomdet.pipeline.NAME`` during the new pipeline's detects runs the base and the
  new function REPEAT times each, alternately, on the call's own inputs; asserts their results are identical
  and prints the sums of the per-call medians. (Stages that keep state between calls, like the voxel hasher,
  need the pipeline mode.)

A baseline checkout, e.g.::

    git worktree add /tmp/base 14c1e4e    (or: git archive 14c1e4e | tar -x -C /tmp/base)
    OPENBLAS_NUM_THREADS=1 python tools/ab_pipeline.py /tmp/base pipeline --passes 24 \\
        --modules geomdet.proposals.plane,geomdet.proposals.masks,geomdet.kernels.voxel
    OPENBLAS_NUM_THREADS=1 python tools/ab_pipeline.py /tmp/base stage support_plane --modules geomdet.proposals.plane
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import time
import types
from pathlib import Path

import numpy as np

import geomdet
import geomdet.pipeline as P
from geomdet.camera import CameraModel
from geomdet.cli.bench import load_frames
from geomdet.cli.detect import load_classifier

MAPPED = {"kernels": "kernels", "service": "service", "clients": "clients"}  # pyproject's package directories


def base_file(root: Path, module: str) -> Path:
    """The base checkout's file of a geomdet module (geomdet.kernels.x lives in kernels/x.py)."""
    parts = module.split(".")
    if len(parts) > 2 and parts[1] in MAPPED:
        return root / MAPPED[parts[1]] / Path(*parts[2:]).with_suffix(".py")
    return root.joinpath(*parts).with_suffix(".py")


def load_base(root: Path, modules: list[str]) -> dict[str, types.ModuleType]:
    """The base versions of `modules`, each under an alias, cross-wired: a name bound in one of them to another
    of the modules, or to a function or class defined there, is bound to the base copy's."""
    base = {}
    for m in modules:
        package, name = m.rsplit(".", 1)
        spec = importlib.util.spec_from_file_location(f"{package}._base_{name}", base_file(root, m))
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        base[m] = mod
    for mod in base.values():
        for k, v in list(vars(mod).items()):
            if isinstance(v, types.ModuleType) and v.__name__ in base:
                setattr(mod, k, base[v.__name__])
            elif getattr(v, "__module__", None) in base and hasattr(base[v.__module__], getattr(v, "__name__", "")):
                setattr(mod, k, getattr(base[v.__module__], v.__name__))
    return base


def same(a, b) -> bool:
    """Bit-identical results: arrays by bytes, floats by their bits, dataclasses and containers field by field."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and a.tobytes() == b.tobytes())
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return np.float64(a).tobytes() == np.float64(b).tobytes()
    if hasattr(a, "__dict__"):
        return type(a).__name__ == type(b).__name__ and same(vars(a), vars(b))
    return a == b


def frames_and_model():
    folder = Path(geomdet.__file__).parent / "data" / "mosd"
    return load_frames(folder, CameraModel.load(folder / "camera.json")), load_classifier("default")


def run_pipeline(base: dict, passes: int) -> None:
    if "geomdet.pipeline" not in base:
        raise SystemExit("pipeline mode needs geomdet.pipeline among --modules")
    frames, model = frames_and_model()
    pipes = {"base": base["geomdet.pipeline"].Pipeline(P.ProposalConfig(), classifier=model),
             "new": P.Pipeline(P.ProposalConfig(), classifier=model)}
    for pipe in pipes.values():
        for f in frames:
            pipe.detect(f)
    cpu = {k: [] for k in pipes}
    stages = {k: {} for k in pipes}
    for r in range(passes):
        for f in frames:
            for k in (("base", "new") if r % 2 == 0 else ("new", "base")):
                t = time.process_time()
                out = pipes[k].detect(f)
                cpu[k].append((time.process_time() - t) * 1e3)
                for s, v in out.timing_ms.items():
                    stages[k].setdefault(s, []).append(v)
    b, n = np.array(cpu["base"]), np.array(cpu["new"])
    print(f"{len(b)} frames a side: CPU ms a frame, median base {np.median(b):.2f} new {np.median(n):.2f} "
          f"(ratio {np.median(n) / np.median(b):.3f}); mean base {b.mean():.2f} new {n.mean():.2f} "
          f"(ratio {n.mean() / b.mean():.3f})")
    print("stage wall medians (ms) base / new: " + ", ".join(
        f"{s} {np.median(stages['base'][s]):.2f}/{np.median(stages['new'][s]):.2f}" for s in stages["base"]))


def run_stage(base: dict, name: str, repeat: int) -> None:
    owner = next((m for m in base.values() if hasattr(m, name)), None)
    if owner is None:
        raise SystemExit(f"none of --modules defines {name}")
    new_f, base_f = getattr(P, name), getattr(owner, name)
    frames, model = frames_and_model()
    pipe = P.Pipeline(P.ProposalConfig(), classifier=model)
    pipe.warmup()
    medians = {"base": [], "new": []}

    def both(*args, **kwargs):
        times, outs = {"base": [], "new": []}, {}
        for i in range(repeat):
            for k in (("base", "new") if i % 2 == 0 else ("new", "base")):
                f = base_f if k == "base" else new_f
                t = time.process_time()
                outs[k] = f(*args, **kwargs)
                times[k].append((time.process_time() - t) * 1e3)
        if not same(outs["base"], outs["new"]):
            raise AssertionError(f"{name}: base and new results differ")
        for k in times:
            medians[k].append(float(np.median(times[k])))
        return outs["new"]

    setattr(P, name, both)
    for f in frames:
        pipe.detect(f)
    b, n = sum(medians["base"]) / len(frames), sum(medians["new"]) / len(frames)
    print(f"{name}: base {b:.3f} new {n:.3f} ms a frame (sums of per-call medians of {repeat}), ratio {n / b:.3f}; "
          f"identical on {len(medians['new'])} calls")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("base", type=Path, help="root of the base checkout")
    ap.add_argument("mode", choices=("pipeline", "stage"))
    ap.add_argument("name", nargs="?", help="stage mode: the geomdet.pipeline name to time (e.g. support_plane)")
    ap.add_argument("--modules", required=True, help="comma-separated modules whose base versions to load (stage "
                                                     "mode: the first that defines NAME holds its base version)")
    ap.add_argument("--passes", type=int, default=20, help="pipeline mode: passes over the frames (default 20)")
    ap.add_argument("--repeat", type=int, default=20, help="stage mode: runs of each version a call (default 20)")
    args = ap.parse_args()
    modules = args.modules.split(",")
    if args.mode == "pipeline" and "geomdet.pipeline" not in modules:
        modules.append("geomdet.pipeline")
    base = load_base(args.base, modules)
    if args.mode == "pipeline":
        run_pipeline(base, args.passes)
    else:
        if not args.name:
            ap.error("stage mode needs the stage's name")
        run_stage(base, args.name, args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
