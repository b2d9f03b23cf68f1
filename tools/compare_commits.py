"""Do two checkouts of geomdet detect the same objects? The identity check for behaviour-preserving changes.

Each side is a Python interpreter with geomdet installed (e.g. a checkout's ``.venv/bin/python``). Both run
``geomdet detect --frames`` over the same check sets and every frame's JSON (without ``timing_ms``) and
instance-label PNG must match exactly. The check sets:

- ``bundled``: the mOSD frames shipped in geomdet/data/mosd;
- ``mosd-learn``: the full mOSD learn split (``--mosd``, skipped when absent);
- ``synth-*``: frames rendered by ``geomdet synth scenes`` at fixed seeds (plain, touching objects for the
  split, occluders for the merge). Both sides render them and the files must be identical too; detection then
  runs on the base side's frames.

A baseline checkout of another commit, e.g.::

    git worktree add /tmp/base c017f08
    python3 -m venv /tmp/base/.venv && /tmp/base/.venv/bin/pip install -q -e /tmp/base
    python tools/compare_commits.py --base /tmp/base/.venv/bin/python --new .venv/bin/python --work /tmp/idcheck

Exit status 0 when every frame matches, 1 otherwise. ``--reuse`` keeps outputs already in ``--work``
(a side's results are reused only when that side's set completed).
"""
from __future__ import annotations

import argparse
import filecmp
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SYNTH_SETS = {  # name -> extra `geomdet synth scenes` arguments
    "synth-plain": ["--seed", "3", "--count", "8", "--objects", "2-6"],
    "synth-touching": ["--seed", "5", "--count", "6", "--objects", "3-6", "--touching"],
    "synth-occluders": ["--seed", "7", "--count", "6", "--objects", "2-5", "--occluders", "1.0"],
    "synth-motion": ["--seed", "9", "--count", "4", "--objects", "3-5", "--motion", "high-low",
                     "--frames-per-scene", "2"],
}


def geomdet(python: str, args: list[str], timeout: float) -> None:
    """Run `python -m geomdet.cli ARGS` (outside any checkout, so that the interpreter's own install is used)."""
    cmd = [str(Path(python).absolute()), "-m", "geomdet.cli", *args]
    done = subprocess.run(cmd, cwd="/", capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")


def camera_of(frames: Path) -> Path:
    """camera.json next to the frames or in their parent folder (the mOSD layout)."""
    for path in (frames / "camera.json", frames.parent / "camera.json"):
        if path.exists():
            return path
    raise FileNotFoundError(f"no camera.json in {frames} or its parent")


def detect(python: str, frames: Path, out: Path, model: str, config: str | None, reuse: bool,
           timeout: float) -> None:
    """NAME.json and NAME-labels.png for every frame of `frames` into `out` (kept when complete and reuse)."""
    marker = out / ".complete"
    if reuse and marker.exists():
        return
    out.mkdir(parents=True, exist_ok=True)
    extra = ["--config", str(Path(config).absolute())] if config else []
    geomdet(python, ["detect", "--frames", str(frames), "--out", str(out), "--camera", str(camera_of(frames)),
                     "--model", model, *extra], timeout)
    marker.touch()


def render(python: str, args: list[str], meshes: str, out: Path, reuse: bool, timeout: float) -> None:
    """A synthetic check set rendered into `out` (kept when complete and reuse)."""
    marker = out / ".complete"
    if reuse and marker.exists():
        return
    geomdet(python, ["synth", "scenes", "--out", str(out), "--meshes", meshes, "--no-progress", *args], timeout)
    marker.touch()


def same_files(a: Path, b: Path) -> list[str]:
    """Names of the files that differ between two rendered folders (or exist in one only)."""
    names = sorted({p.name for p in a.iterdir()} | {p.name for p in b.iterdir()} - {".complete"})
    return [n for n in names if n != ".complete" and not ((a / n).exists() and (b / n).exists()
                                                          and filecmp.cmp(a / n, b / n, shallow=False))]


def without_timing(path: Path) -> dict:
    d = json.loads(path.read_text())
    d.pop("timing_ms", None)
    return d


def compare(base: Path, new: Path) -> tuple[int, int, list[str]]:
    """(frames, objects, differences) between two detect output folders."""
    names = sorted(p.stem for p in base.glob("*.json"))
    if sorted(p.stem for p in new.glob("*.json")) != names:
        return len(names), 0, [f"frame lists differ: {len(names)} vs {len(list(new.glob('*.json')))}"]
    diffs, objects = [], 0
    for name in names:
        a, b = without_timing(base / f"{name}.json"), without_timing(new / f"{name}.json")
        objects += len(a["objects"])
        if a != b:
            diffs.append(f"{name}: JSON differs ({len(a['objects'])} vs {len(b['objects'])} objects)")
        la = cv2.imread(str(base / f"{name}-labels.png"), cv2.IMREAD_UNCHANGED)
        lb = cv2.imread(str(new / f"{name}-labels.png"), cv2.IMREAD_UNCHANGED)
        if la is None or lb is None or la.shape != lb.shape or not np.array_equal(la, lb):
            diffs.append(f"{name}: label image differs")
    return len(names), objects, diffs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True, help="Python interpreter with the baseline geomdet installed")
    p.add_argument("--new", required=True, help="Python interpreter with the changed geomdet installed")
    p.add_argument("--work", required=True, help="folder for rendered frames and detect outputs")
    p.add_argument("--mosd", default=str(ROOT.parent / "shared" / "data" / "mosd" / "learn"),
                   help="mOSD learn frames (default: ../shared/data/mosd/learn beside the checkout)")
    p.add_argument("--meshes", default=str(ROOT.parent / "shared" / "data" / "ycb"),
                   help="YCB mesh folder for the synthetic sets (default: ../shared/data/ycb beside the checkout)")
    p.add_argument("--model", default="default", help="--model for geomdet detect (default: the shipped CNN)")
    p.add_argument("--config", help="--config file for geomdet detect on both sides (flat keys: both versions read them)")
    p.add_argument("--sets", default="bundled,mosd-learn," + ",".join(SYNTH_SETS),
                   help="comma-separated check sets (default all)")
    p.add_argument("--reuse", action="store_true", help="keep complete outputs already in --work")
    p.add_argument("--timeout", type=float, default=3600, help="seconds per geomdet command (default 3600)")
    args = p.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    failed = False
    for name in args.sets.split(","):
        if name == "bundled":
            frames = ROOT / "geomdet" / "data" / "mosd"
        elif name == "mosd-learn":
            frames = Path(args.mosd)
            if not frames.is_dir():
                print(f"{name:16s} skipped: {frames} not found")
                continue
        elif name in SYNTH_SETS:
            frames = work / "frames" / name / "base"
            render(args.base, SYNTH_SETS[name], args.meshes, frames, args.reuse, args.timeout)
            render(args.new, SYNTH_SETS[name], args.meshes, work / "frames" / name / "new", args.reuse, args.timeout)
            differ = same_files(frames, work / "frames" / name / "new")
            if differ:
                failed = True
                print(f"{name:16s} rendered files differ: {', '.join(differ[:8])}")
        else:
            raise SystemExit(f"unknown check set {name!r}")
        for side, python in (("base", args.base), ("new", args.new)):
            detect(python, frames, work / "detect" / name / side, args.model, args.config, args.reuse, args.timeout)
        n, objects, diffs = compare(work / "detect" / name / "base", work / "detect" / name / "new")
        failed |= bool(diffs)
        print(f"{name:16s} {n:4d} frames {objects:5d} objects  {'identical' if not diffs else 'DIFFERENT'}")
        for d in diffs[:20]:
            print(f"    {d}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
