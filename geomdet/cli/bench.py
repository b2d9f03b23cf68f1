"""`geomdet bench`: the proposal stages against an Open3D pipeline with matched parameters, in one process.

Open3D side: depth -> points (create_from_depth_image), voxel_down_sample, segment_plane, drop inliers and
points below, cluster_dbscan (min_points=1, i.e. Euclidean connected components). Both sides get the same
frames in the same order; medians per stage and the ratio are printed.
"""
from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from ..camera import CameraModel
from ..frame import Frame, find_frames, load_png_pair

STAGES = ("voxels", "plane", "cluster", "split", "merge", "objects", "classify", "total")
MATCHED = ("voxels", "plane", "cluster")  # the stages Open3D's pipeline also runs


def add_arguments(p):
    p.add_argument("--frames", help="folder of NAME-color.png / NAME-depth.png (default: the bundled mOSD samples)")
    p.add_argument("--camera", help="camera.json (default: FRAMES/camera.json)")
    p.add_argument("--repeat", type=int, default=10, help="passes over the frames (default 10)")
    p.add_argument("--device", default="cpu", help="Warp device for geomdet: cpu or cuda:N")
    p.add_argument("--device-path", action="store_true",
                   help="on the CPU, run the device-resident path (geomdet.device_path + device_stages) on Warp's "
                        "CPU device and time the host path beside it (a GPU runs the device path anyway)")
    p.add_argument("--model", help="also classify every object with this model folder ('default': the shipped one)")
    p.add_argument("--config", help="JSON file of ProposalConfig overrides")
    p.add_argument("--batch", type=batch_sizes, default=[],
                   help="also time batches of this many frames (the bundled ones repeated): the Pipeline frame by frame "
                        "for the first size, geomdet.batch for each of a comma-separated list, e.g. 8,64,256")
    p.add_argument("--profile", type=int, default=0, metavar="PASSES",
                   help="also run the pipeline this many passes over the frames under cProfile and report where the "
                        "host time goes (functions by own and cumulative ms per frame)")
    p.add_argument("--no-open3d", action="store_true", help="skip the Open3D baseline")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--plot", help="write a bar chart of the stage medians to this PNG")


def bundled_frames() -> Path:
    return Path(__file__).resolve().parents[1] / "data" / "mosd"


def load_frames(folder: Path, camera: CameraModel) -> list[Frame]:
    return [load_png_pair(c, d, camera) for _, c, d in find_frames(folder)]


def open3d_proposals(frame: Frame, leaf: float, distance: float, iterations: int, tolerance: float,
                     min_size: int, max_height: float) -> tuple[dict, int]:
    """The baseline pipeline in Open3D; returns stage times (ms) and the number of clusters kept."""
    import open3d as o3d

    cam = frame.camera.depth
    t0 = time.perf_counter()
    intr = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    pcd = o3d.geometry.PointCloud.create_from_depth_image(o3d.geometry.Image(frame.depth), intr, depth_scale=1.0,
                                                          depth_trunc=4.0)
    down = pcd.voxel_down_sample(leaf)
    t1 = time.perf_counter()
    model, inliers = down.segment_plane(distance, 3, iterations)
    t2 = time.perf_counter()
    pts = np.asarray(down.points)
    n = np.asarray(model[:3])
    d = model[3]
    if d < 0:
        n, d = -n, -d
    h = pts @ n + d
    keep = np.ones(len(pts), bool)
    keep[inliers] = False
    keep &= (h > distance) & (h <= max_height)
    above = down.select_by_index(np.flatnonzero(keep))
    labels = np.asarray(above.cluster_dbscan(tolerance, 1))
    t3 = time.perf_counter()
    n_clusters = int((np.bincount(labels[labels >= 0]) >= min_size).sum()) if len(labels) else 0
    return {"voxels": (t1 - t0) * 1e3, "plane": (t2 - t1) * 1e3, "cluster": (t3 - t2) * 1e3,
            "total": (t3 - t0) * 1e3}, n_clusters


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return f"{cpu}, {os.cpu_count()} cores"


def run(args) -> int:
    from tqdm import tqdm

    from .detect import load_classifier, load_config
    from ..pipeline import Pipeline

    folder = Path(args.frames) if args.frames else bundled_frames()
    camera = CameraModel.load(args.camera or folder / "camera.json")
    frames = load_frames(folder, camera)
    cfg = load_config(args.config)
    voxels = None
    if args.device_path:
        from ..device_path import FrameVoxels

        voxels = FrameVoxels(args.device)
    pipe = Pipeline(cfg, device=args.device, classifier=load_classifier(args.model), voxels=voxels)
    pipe.warmup()
    for f in frames:
        pipe.detect(f)
    ours = {s: [] for s in STAGES}
    theirs = {s: [] for s in STAGES if s not in ("split", "merge", "objects", "classify")}
    counts_ours, counts_o3d, matched = [], [], []
    host = host_baseline(pipe, cfg, frames, args.device_path)
    host_ms = {s: [] for s in STAGES}
    device_voxels_ms, device_cluster_ms, device_plane_ms, host_refined = [], [], [], 0
    classify_parts = {"prepare": [], "dispatch": [], "wait": []}
    for _ in tqdm(range(args.repeat), desc="bench", unit="pass", file=sys.stderr, disable=args.json):
        for f in frames:
            det = pipe.detect(f)
            for s in STAGES:
                ours[s].append(det.timing_ms.get(s, 0.0))
            dev = pipe.device_ms
            if dev["voxels"] is not None:
                device_voxels_ms.append(dev["voxels"])
            if dev["cluster"] is not None:
                device_cluster_ms.append(dev["cluster"])
            if dev.get("plane") is not None:
                device_plane_ms.append(dev["plane"])
            host_refined += getattr(getattr(pipe, "_planes", None), "frame_host_refined", 0)
            parts = getattr(pipe.classifier, "last_ms", None)
            if parts and det.objects:
                for k in classify_parts:
                    classify_parts[k].append(parts[k])
            if host is not None:
                h = host.detect(f)
                for s in STAGES:
                    host_ms[s].append(h.timing_ms.get(s, 0.0))
            matched.append(sum(det.timing_ms.get(s, 0.0) for s in MATCHED))
            counts_ours.append(len(det.objects))
            if not args.no_open3d:
                t, n = open3d_proposals(f, cfg.voxels.leaf_size, cfg.plane.distance_threshold,
                                        cfg.plane.num_hypotheses, cfg.cluster.tolerance, cfg.cluster.min_voxels,
                                        cfg.band.max_height)
                for s in theirs:
                    theirs[s].append(t[s])
                counts_o3d.append(n)
    med = lambda v: float(np.median(v)) if v else None
    result = {"machine": machine(), "device": pipe.device, "frames": len(frames), "repeat": args.repeat,
              "split": cfg.split.enabled, "model": args.model,
              "resolution": [camera.depth.width, camera.depth.height],
              "geomdet_ms": {s: med(v) for s, v in ours.items()},
              "open3d_ms": {s: med(v) for s, v in theirs.items()} if not args.no_open3d else None,
              "geomdet_matched_ms": med(matched),
              "geomdet_fps": 1e3 / med(ours["total"]), "objects_per_frame": med(counts_ours)}
    if host is not None:
        result["host_cpu_ms"] = {s: med(v) for s, v in host_ms.items()}
        result["host_cpu_ratio"] = {s: (result["host_cpu_ms"][s] / result["geomdet_ms"][s]
                                        if result["geomdet_ms"][s] else None) for s in STAGES}
        result["device_voxels_ms"] = med(device_voxels_ms)
        result["device_cluster_ms"] = med(device_cluster_ms)
        result["device_plane_ms"] = med(device_plane_ms)
        result["planes_host_refined"] = host_refined
        device_of = {"voxels": result["device_voxels_ms"], "plane": result["device_plane_ms"],
                     "cluster": result["device_cluster_ms"]}
        result["stage_host_ms"] = {s: (result["geomdet_ms"][s] - d if d is not None and result["geomdet_ms"][s]
                                       else None) for s, d in device_of.items()}  # wall less device time
        result["classify_parts_ms"] = ({k: med(v) for k, v in classify_parts.items()}
                                       if classify_parts["wait"] else None)
        result["voxel_graph"] = getattr(pipe._hasher, "graphs", None)
        result["voxel_graph_error"] = getattr(pipe._hasher, "graph_error", None)
        result["classifier"] = type(pipe.classifier).__name__ if pipe.classifier is not None else None
    if not args.no_open3d:
        result["speedup"] = {s: theirs[s] and med(theirs[s]) / med(ours[s]) for s in theirs}
        result["speedup"]["matched"] = med(theirs["total"]) / med(matched)
        result["open3d_objects_per_frame"] = med(counts_o3d)
    if args.batch:
        batch = repeat_frames(frames, args.batch[0])
        detect_each(pipe, batch)
        times = []
        for _ in range(max(3, args.repeat // 2)):
            t = time.perf_counter()
            detect_each(pipe, batch)
            times.append(time.perf_counter() - t)
        result["batch"] = {"size": len(batch), "ms": med(times) * 1e3, "fps": len(batch) / med(times)}
        result["batch_paper"] = [bench_batch_proposals(repeat_frames(frames, n), cfg, args.device, max(5, args.repeat))
                                 for n in tqdm(args.batch, desc="batches", unit="size", file=sys.stderr,
                                               disable=args.json)]
    if args.profile > 0:
        result["host_profile"] = host_profile(pipe, frames, args.profile)
    if args.plot:
        plot(result, args.plot)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"geomdet bench: {len(frames)} frames x {args.repeat}, {result['resolution'][0]}x{result['resolution'][1]}, "
          f"{result['machine']}, geomdet on {pipe.device}")
    print(f"{'stage':10s} {'geomdet ms':>11s} {'open3d ms':>10s} {'ratio':>7s}")
    for s in STAGES:
        if not result["geomdet_ms"][s] and s != "total":
            continue
        o = result["open3d_ms"].get(s) if result["open3d_ms"] else None
        r = f"{o / result['geomdet_ms'][s]:6.1f}x" if o else "      -"
        print(f"{s:10s} {result['geomdet_ms'][s]:11.2f} {o if o is not None else float('nan'):10.2f} {r}")
    if not args.no_open3d:
        print(f"{'matched':10s} {result['geomdet_matched_ms']:11.2f} {result['open3d_ms']['total']:10.2f} "
              f"{result['speedup']['matched']:6.1f}x   (voxels+plane+cluster: the stages both run)")
    if host is not None:
        print(f"{'stage':10s} {pipe.device + ' ms':>11s} {'host cpu ms':>12s} {'cpu/dev':>8s}"
              "   (same frames, same run)")
        for s in STAGES:
            d, c = result["geomdet_ms"][s], result["host_cpu_ms"][s]
            if d or s == "total":
                print(f"{s:10s} {d:11.2f} {c:12.2f} {c / d if d else float('nan'):7.2f}x")
        graph = ("replayed from a graph" if result["voxel_graph"]
                 else f"launched one by one ({result['voxel_graph_error']})")
        ms = lambda x: None if x is None else round(x, 3)
        print(f"voxel stage on {pipe.device}: {ms(result['device_voxels_ms'])} ms device time (CUDA events), "
              f"{graph}; planes (RANSAC + refinement): {ms(result['device_plane_ms'])} ms device time "
              f"({result['planes_host_refined']} refined further on the host); "
              f"band + clusters + records: {ms(result['device_cluster_ms'])} ms device time; "
              f"classifier: {result['classifier']}")
        split = ", ".join(f"{s} {v:.2f}" for s, v in result["stage_host_ms"].items() if v is not None)
        if split:
            print(f"host time and waits of the stages with device time (wall less device, ms): {split}")
        if result["classify_parts_ms"]:
            c = result["classify_parts_ms"]
            print(f"device classifier per frame: host preparation {c['prepare']:.3f} ms, dispatch (uploads, "
                  f"launch) {c['dispatch']:.3f} ms, wait for the scores {c['wait']:.3f} ms (medians)")
    if args.profile > 0:
        print(f"host profile on {pipe.device} (cProfile, {args.profile} passes; ms per frame, profiler overhead "
              f"included): own time, cumulative time, calls per frame")
        for r in result["host_profile"]["own"]:
            print(f"  {r['own_ms']:7.3f} {r['cum_ms']:7.3f} {r['calls']:6.1f}  {r['function']}")
        print("  geomdet functions by cumulative time:")
        for r in result["host_profile"]["geomdet"]:
            print(f"  {r['own_ms']:7.3f} {r['cum_ms']:7.3f} {r['calls']:6.1f}  {r['function']}")
    print(f"geomdet {result['geomdet_fps']:.0f} frames/s, {result['objects_per_frame']:.0f} objects/frame median"
          + (f"; open3d {result['open3d_objects_per_frame']:.0f}" if not args.no_open3d else ""))
    if args.batch:
        b = result["batch"]
        print(f"batch of {b['size']} (the full pipeline, frame by frame): {b['ms']:.1f} ms, "
              f"{b['fps']:.0f} frames/s")
        print("geomdet.batch (the paper's stages, one launch per step for the whole batch):")
        print(f"{'batch':>6s} {'ms':>9s} {'frames/s':>9s}   {'ms':>9s} {'frames/s':>9s}"
              f"  (right: depth already on {pipe.device})")
        for b in result["batch_paper"]:
            print(f"{b['size']:6d} {b['ms']:9.2f} {b['fps']:9.0f}   {b['device_ms']:9.2f} {b['device_fps']:9.0f}")
    return 0


def host_profile(pipe, frames: list[Frame], passes: int, top: int = 25) -> dict:
    """Where a frame's host time goes: `pipe.detect` over the frames `passes` times under cProfile; the
    functions with the most own time and the geomdet functions with the most cumulative time, each with its own
    and cumulative ms and calls per frame (the profiler's overhead included: read shares, not totals)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for _ in range(passes):
        for f in frames:
            pipe.detect(f)
    prof.disable()
    n = passes * len(frames)
    rows = [{"function": f"{'/'.join(Path(file).parts[-2:])}:{line}({name})", "calls": nc / n,
             "own_ms": tt * 1e3 / n, "cum_ms": ct * 1e3 / n, "geomdet": "geomdet" in Path(file).parts}
            for (file, line, name), (_, nc, tt, ct, _) in pstats.Stats(prof).stats.items()]
    strip = lambda r: {k: v for k, v in r.items() if k != "geomdet"}
    return {"own": [strip(r) for r in sorted(rows, key=lambda r: -r["own_ms"])[:top]],
            "geomdet": [strip(r) for r in sorted((r for r in rows if r["geomdet"]), key=lambda r: -r["cum_ms"])[:top]]}


def host_baseline(pipe, cfg, frames: list[Frame], device_path: bool = False):
    """For a pipeline on a GPU (or on the device path on the CPU): the host path on the host CPU, warmed up on
    the frames, to time beside it in the same run (None for a CPU pipeline on the host path)."""
    import warp as wp

    from ..pipeline import Pipeline

    if not wp.get_device(pipe.device).is_cuda and not device_path:
        return None
    host = Pipeline(cfg, device="cpu", classifier=getattr(pipe.classifier, "base", pipe.classifier))  # the host one
    host.warmup()
    for f in frames:
        host.detect(f)
    return host


def detect_each(pipe, frames: list[Frame]) -> list:
    """Pipeline.detect on each frame in turn (the full pipeline has no batched path; see geomdet.batch)."""
    return [pipe.detect(f) for f in frames]


def batch_sizes(text: str) -> list[int]:
    """--batch: one size or a comma-separated list of sizes (frames, >= 1)."""
    sizes = [int(x) for x in text.split(",") if x.strip()]
    if not sizes or min(sizes) < 1:
        raise ValueError(f"batch sizes must be positive integers, got {text!r}")
    return sizes


def repeat_frames(frames: list[Frame], n: int) -> list[Frame]:
    """n frames: the given ones repeated in order."""
    return (frames * (n // len(frames) + 1))[:n]


def bench_batch_proposals(frames: list[Frame], cfg, device: str, repeat: int) -> dict:
    """Median time of geomdet.batch.BatchProposals on one batch, from host frames and from a depth stack already
    on the device (after a warm-up call each; the result's arrays come back to the host in both)."""
    import warp as wp

    from ..batch import BatchProposals

    propose = BatchProposals(cfg, device)
    depth = wp.array(np.stack([f.depth for f in frames]), dtype=float, device=device)
    runs = {"host": lambda: propose(frames), "device": lambda: propose.propose_depth(depth, frames[0].camera)}
    times = {}
    for name, run in runs.items():
        run()
        t = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            run()
            t.append(time.perf_counter() - t0)
        times[name] = float(np.median(t))
    n = len(frames)
    return {"size": n, "ms": times["host"] * 1e3, "fps": n / times["host"], "device_ms": times["device"] * 1e3,
            "device_fps": n / times["device"]}


def plot(result: dict, path: str) -> None:
    """Bar chart of per-stage medians, geomdet beside Open3D."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = [s for s in STAGES if result["geomdet_ms"][s]]
    x = np.arange(len(stages))
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.bar(x - 0.2, [result["geomdet_ms"][s] for s in stages], 0.4, label=f"geomdet ({result['device']})")
    if result.get("open3d_ms"):
        ax.bar(x + 0.2, [result["open3d_ms"].get(s) or 0 for s in stages], 0.4, label="Open3D")
    ax.set_xticks(x, stages)
    ax.set_ylabel("median ms / frame")
    ax.set_title(f"{result['resolution'][0]}x{result['resolution'][1]} frames, {result['machine']}", fontsize=8)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
