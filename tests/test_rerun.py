"""Rerun recordings of detect runs, read back with rerun's own RRD reader: the expected entities, one row per
frame, boxes and points that match the detect JSON."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from bags import write_rgbd_bag
from geomdet.cli import main
from geomdet.frame import read_color, read_depth
from geomdet.io.rerun_view import MAX_POINTS
from loopback import MOSD, free_endpoint


def read_rrd(path: Path) -> dict[str, list]:
    """entity path -> list of record batches, from rerun.chunk.RrdReader."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def column(batches: list, name: str) -> list:
    return [row for b in batches if name in b.schema.names for row in b.column(name).to_pylist()]


def test_detect_rerun_save_holds_colour_depth_points_boxes_labels_timings(tmp_path):
    rrd, js = tmp_path / "one.rrd", tmp_path / "one.json"
    assert main(["detect", "--color", str(MOSD / "learn0-color.png"), "--depth", str(MOSD / "learn0-depth.png"),
                 "--camera", str(MOSD / "camera.json"), "--model", "none", "--json", str(js),
                 "--rerun-save", str(rrd)]) == 0
    objects = json.loads(js.read_text())["objects"]
    ents = read_rrd(rrd)
    for e in ("/world", "/world/depth_camera", "/world/depth_camera/depth", "/world/color_camera",
              "/world/color_camera/image", "/world/color_camera/image/boxes", "/world/objects/points",
              "/world/objects/boxes", "/timing/total"):
        assert e in ents, sorted(ents)
    (centers,) = column(ents["/world/objects/boxes"], "Boxes3D:centers")
    (halves,) = column(ents["/world/objects/boxes"], "Boxes3D:half_sizes")
    (labels,) = column(ents["/world/objects/boxes"], "Boxes3D:labels")
    lo = np.array([o["box3d"]["min"] for o in objects])
    hi = np.array([o["box3d"]["max"] for o in objects])
    assert np.allclose(centers, (lo + hi) / 2, atol=1e-4) and np.allclose(halves, (hi - lo) / 2, atol=1e-4)
    assert labels == [f"{k + 1} object" for k in range(len(objects))]
    (points,) = column(ents["/world/objects/points"], "Points3D:positions")
    assert len(points) == min(MAX_POINTS, sum(o["n_points"] for o in objects))
    pts = np.array(points)
    assert np.all(pts.min(0) >= lo.min(0) - 1e-3) and np.all(pts.max(0) <= hi.max(0) + 1e-3)
    (halves2d,) = column(ents["/world/color_camera/image/boxes"], "Boxes2D:half_sizes")
    assert np.allclose(np.array(halves2d) * 2, [[o["box"][2] - o["box"][0], o["box"][3] - o["box"][1]]
                                                for o in objects])
    (total,) = column(ents["/timing/total"], "Scalars:scalars")
    assert total[0] > 0


def test_detect_bag_rerun_save_logs_every_frame_on_both_timelines(tmp_path):
    cam = json.loads((MOSD / "camera.json").read_text())
    frames = [(read_color(MOSD / f"{n}-color.png"), read_depth(MOSD / f"{n}-depth.png")) for n in ("learn0", "learn5")]
    bag = write_rgbd_bag(tmp_path / "b", frames, cam, "mcap")
    rrd = tmp_path / "bag.rrd"
    assert main(["detect", "--bag", str(bag), "--out", str(tmp_path / "out"), "--model", "none",
                 "--rerun-save", str(rrd)]) == 0
    ents = read_rrd(rrd)
    boxes = ents["/world/objects/boxes"]
    assert column(boxes, "frame") == [0, 1]
    stamps = [b.column("stamp").cast("int64").to_pylist() for b in boxes if "stamp" in b.schema.names]
    assert [s for b in stamps for s in b] == [1_700_000_000_000_000_000, 1_700_000_000_100_000_000]
    assert len(column(ents["/world/color_camera/image"], "frame")) == 2


def test_rerun_save_to_an_unwritable_place_is_a_clear_error(tmp_path, capsys):
    code = main(["detect", "--color", str(MOSD / "learn0-color.png"), "--depth", str(MOSD / "learn0-depth.png"),
                 "--camera", str(MOSD / "camera.json"), "--model", "none",
                 "--rerun-save", str(tmp_path / "no" / "such" / "dir" / "x.rrd")])
    assert code == 2
    assert "cannot open the Rerun file" in capsys.readouterr().err


def test_serve_rerun_logs_each_answered_query(tmp_path, pipeline):
    from geomdet.clients import DetectClient, open_session
    from geomdet.io.rerun_view import RerunViewer
    from geomdet.service.server import DetectService, ViewedPipeline

    rrd = tmp_path / "serve.rrd"
    color, depth = read_color(MOSD / "learn0-color.png"), read_depth(MOSD / "learn0-depth.png")
    cam = json.loads((MOSD / "camera.json").read_text())
    viewer = RerunViewer("geomdet serve", save=str(rrd))
    endpoint = free_endpoint()
    session = open_session(listen=[endpoint])
    service = DetectService(session, [ViewedPipeline(pipeline, viewer)]).start()
    try:
        with DetectClient("cam0", connect=[endpoint]) as client:
            client.wait_for_service(timeout=30)
            results = [client.detect(color, depth, cam, timeout=30) for _ in range(2)]
    finally:
        service.close()
        session.close()
        viewer.close()
    ents = read_rrd(rrd)
    boxes = ents["/world/objects/boxes"]
    assert column(boxes, "frame") == [0, 1]
    assert [len(c) for c in column(boxes, "Boxes3D:centers")] == [len(r.objects) for r in results]


@pytest.mark.slow
def test_rerun_without_a_reachable_viewer_exits_on_its_own(tmp_path):
    """Headless: --rerun spawns rerun-sdk's viewer, which cannot open a window; detect still writes its result
    and exits within a deadline, reporting the frames it could not deliver."""
    import subprocess
    import sys

    js = tmp_path / "r.json"
    p = subprocess.run([sys.executable, "-m", "geomdet.cli", "detect", "--color", str(MOSD / "learn0-color.png"),
                        "--depth", str(MOSD / "learn0-depth.png"), "--camera", str(MOSD / "camera.json"),
                        "--model", "none", "--json", str(js), "--rerun"],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "PATH": "/usr/bin:/bin", "DISPLAY": "",
                                                                     "WAYLAND_DISPLAY": ""})
    assert p.returncode == 0, p.stderr
    assert json.loads(js.read_text())["objects"]
