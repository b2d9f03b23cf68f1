"""`geomdet detect`, `bench` and `eval-seg` as a user runs them: real processes, real files."""
import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from geomdet import CameraModel, load_png_pair
from geomdet.pipeline import Pipeline

pytestmark = pytest.mark.slow  # every test here runs `geomdet` in a subprocess


def geomdet(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "geomdet.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=300)
    if check:
        assert p.returncode == 0, p.stderr
    return p


def test_detect_one_frame_writes_contract(samples, tmp_path):
    out = tmp_path / "r.json"
    geomdet("detect", "--color", samples / "learn0-color.png", "--depth", samples / "learn0-depth.png",
            "--camera", samples / "camera.json", "--json", out, "--labels", tmp_path / "l.png",
            "--overlay", tmp_path / "o.png", "--model", "none")
    r = json.loads(out.read_text())
    assert len(r["objects"]) == 2 and set(r["plane"]) == {"normal", "d"} and r["timing_ms"]["total"] > 0
    for o in r["objects"]:
        assert o["label"] == "object" and o["known"] is False
        assert len(o["box"]) == 4 and len(o["crop"]) == 4 and len(o["position"]) == 3
        assert set(o["box3d"]) == {"min", "max"} and o["n_points"] > 0
    labels = cv2.imread(str(tmp_path / "l.png"), cv2.IMREAD_ANYDEPTH)
    assert labels.dtype == np.uint16 and labels.shape == (480, 640)
    assert [int((labels == k + 1).sum()) for k in range(2)] == [o["n_points"] for o in r["objects"]]
    overlay = cv2.imread(str(tmp_path / "o.png"))
    assert overlay.shape == (480, 640, 3)
    # the same numbers as the library in this process
    cam = CameraModel.load(samples / "camera.json")
    det = Pipeline().detect(load_png_pair(samples / "learn0-color.png", samples / "learn0-depth.png", cam))
    assert [o.to_dict()["position"] for o in det.objects] == [o["position"] for o in r["objects"]]


def test_detect_prints_json_to_stdout_with_the_shipped_model(samples):
    """mOSD's cereal boxes are none of the model's classes: they must come back unknown, not as a class."""
    p = geomdet("detect", "--color", samples / "learn5-color.png", "--depth", samples / "learn5-depth.png",
                "--camera", samples / "camera.json")
    objects = json.loads(p.stdout)["objects"]
    assert len(objects) == 2
    assert all(o["label"] == "unknown" and o["known"] is False for o in objects)


def test_detect_frames_folder(samples, tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for n in ("learn0", "learn36"):
        for kind in ("color", "depth"):
            shutil.copy(samples / f"{n}-{kind}.png", frames / f"{n}-{kind}.png")
    geomdet("detect", "--frames", frames, "--camera", samples / "camera.json", "--out", tmp_path / "out",
            "--overlay", tmp_path / "ov")
    for n in ("learn0", "learn36"):
        r = json.loads((tmp_path / "out" / f"{n}.json").read_text())
        lab = cv2.imread(str(tmp_path / "out" / f"{n}-labels.png"), cv2.IMREAD_ANYDEPTH)
        assert lab.max() == len(r["objects"]) > 0
        assert (tmp_path / "ov" / f"{n}-overlay.png").exists()


@pytest.mark.parametrize("args, message", [
    (["--color", "nope.png", "--depth", "nope.png"], "cannot read"),
    (["--depth", "x.png"], "--color and --depth"),
    (["--frames", "."], "--out"),
])
def test_detect_errors_are_clear(samples, args, message):
    p = geomdet("detect", "--camera", samples / "camera.json", *args, check=False)
    assert p.returncode == 2 and message in p.stderr and "Traceback" not in p.stderr


def test_detect_bad_camera_and_size(samples, tmp_path):
    cam = json.loads((samples / "camera.json").read_text())
    del cam["fx"]
    (tmp_path / "c.json").write_text(json.dumps(cam))
    p = geomdet("detect", "--color", samples / "learn0-color.png", "--depth", samples / "learn0-depth.png",
                "--camera", tmp_path / "c.json", check=False)
    assert p.returncode == 2 and "fx" in p.stderr
    small = cv2.resize(cv2.imread(str(samples / "learn0-depth.png"), cv2.IMREAD_ANYDEPTH), (320, 240))
    cv2.imwrite(str(tmp_path / "d.png"), small)
    p = geomdet("detect", "--color", samples / "learn0-color.png", "--depth", tmp_path / "d.png",
                "--camera", samples / "camera.json", check=False)
    assert p.returncode == 2 and "320x240" in p.stderr


def test_bench_json_reports_both_pipelines():
    r = json.loads(geomdet("bench", "--repeat", "1", "--json").stdout)
    assert set(r["geomdet_ms"]) >= {"voxels", "plane", "cluster", "total"} and r["open3d_ms"]["total"] > 0
    assert r["speedup"]["total"] > 0 and r["objects_per_frame"] >= 1


def test_bench_times_the_batched_path_per_size():
    r = json.loads(geomdet("bench", "--repeat", "1", "--no-open3d", "--batch", "2,3", "--json").stdout)
    assert r["batch"]["size"] == 2 and r["batch"]["fps"] > 0
    assert [b["size"] for b in r["batch_paper"]] == [2, 3]
    assert all(b["fps"] > 0 and b["device_fps"] > 0 for b in r["batch_paper"])
    p = geomdet("bench", "--batch", "0", check=False)
    assert p.returncode == 2 and "--batch" in p.stderr


def test_eval_seg_on_bundled_samples(samples):
    r = json.loads(geomdet("eval-seg", "--frames", samples, "--json").stdout)
    ours, paper = r["geomdet"]["overall"], r["paper clustering (split and merge off)"]["overall"]
    assert ours["frames"] == paper["frames"] == 7 and ours["false_positives"] == 0 and 0.5 < ours["F"] <= 1.0
    assert ours["centroid_median_cm"] < 1.5
    assert r["geomdet"]["stacked"]["F"] > r["paper clustering (split and merge off)"]["stacked"]["F"]  # learn20: a box on a box


@pytest.mark.slow
def test_eval_seg_boundary_measures_and_overlays(samples, tmp_path):
    """eval-seg reports the UOIS boundary measures and the split/merge counts, and draws one picture per frame."""
    r = json.loads(geomdet("eval-seg", "--frames", samples, "--json", "--no-baseline", "--overlay",
                           tmp_path / "ov").stdout)["overall"]
    assert r["frames"] == 7 and 0.5 < r["BF"] <= 1.0 and 0.5 < r["BP"] <= 1.0 and 0.5 < r["BR"] <= 1.0
    assert r["once"] <= r["objects"] and r["split"] >= 0 and r["merging"] >= 0 and r["proposals"] >= r["once"]
    pictures = sorted((tmp_path / "ov").glob("*-seg.png"))
    assert len(pictures) == 7
    assert cv2.imread(str(pictures[0])).shape == (480, 1280, 3)
    p = geomdet("eval-seg", "--frames", samples, "--model", tmp_path / "nothing", check=False)
    assert p.returncode == 2 and "nothing" in p.stderr
