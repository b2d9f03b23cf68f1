"""A/B of the voxel stage in one process: an older commit's VoxelHasher and FrameVoxels (loaded from a copy of that
commit laid out as the installed package: geomdet/ with kernels/ inside it) against the installed ones,
interleaved, on the 5 bundled mOSD frames on Warp's CPU device; medians and the ratios.

Usage: python tools/voxel_order_ab.py OLD_COPY [REPEATS]   (e.g. git archive OLD | tar -x -C OLD_COPY, then
cp -r OLD_COPY/kernels OLD_COPY/geomdet/kernels)
"""
import os, sys, time, types
import numpy as np, warp as wp
wp.config.quiet = True
from geomdet import CameraModel, load_png_pair
from geomdet.proposals.voxels import VoxelHasher
from geomdet.device_path import FrameVoxels

BEFORE = sys.argv[1]
def load(name, path, subs):
    src = open(path).read()
    for a, b in subs:
        src = src.replace(a, b)
    m = types.ModuleType(name); m.__file__ = path; sys.modules[name] = m
    exec(compile(src, path, "exec"), m.__dict__)
    return m
kv_old = load("k18b_old_voxel", f"{BEFORE}/geomdet/kernels/voxel.py", [])
kf_old = load("k18b_old_frame", f"{BEFORE}/geomdet/kernels/frame.py", [("from .voxel import", "from k18b_old_voxel import")])
vox_old = load("k18b_old_voxels", f"{BEFORE}/geomdet/proposals/voxels.py", [
    ("from ..camera", "from geomdet.camera"), ("from ..config", "from geomdet.config"),
    ("from ..kernels import voxel as kv", "import k18b_old_voxel as kv"), ("from ..warp_arrays", "from geomdet.warp_arrays")])
dp_old = load("k18b_old_device_path", f"{BEFORE}/geomdet/device_path.py", [
    ("from .camera", "from geomdet.camera"), ("from .config", "from geomdet.config"),
    ("from .kernels import frame as kf", "import k18b_old_frame as kf"), ("from .kernels import voxel as kv", "import k18b_old_voxel as kv"),
    ("from .proposals.voxels import", "from k18b_old_voxels import")])
S = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "geomdet" / "data" / "mosd")
cam = CameraModel.load(S + "/camera.json")
frames = [load_png_pair(f"{S}/{n}-color.png", f"{S}/{n}-depth.png", cam) for n in ["learn0", "learn12", "learn20", "learn36", "learn42"]]
stages = {"host old": vox_old.VoxelHasher("cpu"), "host new": VoxelHasher("cpu"),
          "frame old": dp_old.FrameVoxels("cpu"), "frame new": FrameVoxels("cpu")}
for s in stages.values():
    for f in frames:
        s(f.depth, cam.depth, 0.01)
times = {k: [] for k in stages}
reps = int(sys.argv[2]) if len(sys.argv) > 2 else 20
for _ in range(reps):
    for f in frames:
        for k, s in stages.items():
            t = time.perf_counter(); s(f.depth, cam.depth, 0.01); times[k].append(time.perf_counter() - t)
print(f"load average {os.getloadavg()[0]:.2f}; {reps} x 5 frames each, interleaved")
med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
for k in stages:
    print(f"  {k:10s} median {med[k]:.3f} ms")
print(f"  host path new/old {med['host new'] / med['host old']:.3f}; device path (Warp CPU) new/old {med['frame new'] / med['frame old']:.3f}")
