"""The lean install: `geomdet detect` and `geomdet serve` run with JAX, Open3D, onnx and every optional extra made
unimportable (a sys.meta_path blocker in a real subprocess), and the extras' features say which extra to install."""
from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest

from geomdet import CameraModel, load_png_pair
from loopback import MOSD, serve_process

BLOCKED = ("jax", "jaxlib", "open3d", "onnx", "rosbags", "rerun", "pyrealsense2", "matplotlib", "torch")
LEAN = f"""
import sys

class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {BLOCKED!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked: lean install)", name=name)

sys.meta_path.insert(0, Block())
from geomdet.cli import main
code = main(sys.argv[1:])
loaded = sorted({{m.split(".")[0] for m in sys.modules}} & set({BLOCKED!r}))
print("blocked modules loaded:", loaded, file=sys.stderr)
sys.exit(code)
"""


def lean(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", LEAN, *map(str, args)], capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_detect_runs_without_jax_open3d_and_the_extras(tmp_path, pipeline):
    out = tmp_path / "r.json"
    p = lean("detect", "--color", MOSD / "learn0-color.png", "--depth", MOSD / "learn0-depth.png",
             "--camera", MOSD / "camera.json", "--json", out)  # the shipped classifier, through onnxruntime
    assert p.returncode == 0, p.stderr
    assert "blocked modules loaded: []" in p.stderr
    got = json.loads(out.read_text())["objects"]
    want = pipeline.detect(load_png_pair(MOSD / "learn0-color.png", MOSD / "learn0-depth.png",
                                         CameraModel.load(MOSD / "camera.json"))).objects
    assert [o["box3d"] for o in got] == [o.to_dict()["box3d"] for o in want] and want
    assert all(o["label"] != "object" for o in got)  # the classifier ran


@pytest.mark.slow
def test_extras_name_themselves_when_missing(tmp_path):
    p = lean("detect", "--bag", tmp_path / "x.bag", "--out", tmp_path / "o")
    assert p.returncode == 2 and "pip install 'geomdet[ros]'" in p.stderr, p.stderr
    p = lean("detect", "--color", MOSD / "learn0-color.png", "--depth", MOSD / "learn0-depth.png",
             "--camera", MOSD / "camera.json", "--model", "none", "--rerun-save", tmp_path / "x.rrd")
    assert p.returncode == 2 and "pip install 'geomdet[viz]'" in p.stderr, p.stderr
    p = lean("train", "--help")
    assert p.returncode == 2 and "needs jax" in p.stderr and "pip install 'geomdet[train]'" in p.stderr, p.stderr
    p = lean("camera", "realsense", "--camera-id", "cam0")
    assert p.returncode == 2 and "pip install 'geomdet[realsense]'" in p.stderr, p.stderr


@pytest.mark.slow
def test_serve_runs_without_jax_open3d_and_the_extras():
    from geomdet.clients import DetectClient
    from geomdet.frame import read_color, read_depth

    # worker threads: the pipeline then runs in the process whose imports are checked
    with serve_process("--workers", "1", "--worker-threads", "--model", MOSD.parent.parent / "models" / "default",
                       "--camera", MOSD / "camera.json", argv=[sys.executable, "-c", LEAN, "serve"]) as served:
        with DetectClient("cam0", connect=[served.endpoint]) as client:
            client.wait_for_service(timeout=120)
            r = client.detect(read_color(MOSD / "learn0-color.png"), read_depth(MOSD / "learn0-depth.png"),
                              timeout=30)
            assert r.objects
        served.proc.send_signal(signal.SIGTERM)
        assert served.proc.wait(timeout=60) == 0
    assert "blocked modules loaded: []" in served.output, served.output
