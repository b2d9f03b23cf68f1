"""The camera-to-base transform (camera.json, `frame=base` replies over zenoh) and the pick simulation
(geomdet.sim): the simulated camera's geometry against PyBullet's own ground truth, and `geomdet sim pick` end to
end with the service in its own process."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geomdet.camera import CameraError, CameraModel
from geomdet.clients import DetectClient, DetectError, open_session
from geomdet.frame import Frame, read_color, read_depth
from geomdet.pipeline import Pipeline
from geomdet.service.handling import RequestError, detect_reply, parse_params
from geomdet.service.server import DetectService, ServiceConfig

ROOT = Path(__file__).resolve().parents[1]
MOSD = ROOT / "geomdet" / "data" / "mosd"
YCB = Path(os.environ.get("GEOMDET_YCB") or ROOT.parent / "shared" / "data" / "ycb")


def _pose(yaw: float, pitch: float, t) -> np.ndarray:
    cz, sz, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    T = np.eye(4)
    T[:3, :3] = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    T[:3, 3] = t
    return T


BASE_POSE = _pose(0.7, -2.1, [0.4, -0.1, 0.9])


@pytest.fixture(scope="module")
def mosd_frame():
    cam = json.loads((MOSD / "camera.json").read_text())
    cam["camera_to_base"] = BASE_POSE.tolist()
    return read_color(MOSD / "learn0-color.png"), read_depth(MOSD / "learn0-depth.png"), cam


@pytest.fixture(scope="module")
def pipeline():
    p = Pipeline()
    p.warmup()
    return p


def test_camera_json_carries_camera_to_base():
    d = json.loads((MOSD / "camera.json").read_text())
    assert CameraModel.from_dict(d).camera_to_base is None
    assert "camera_to_base" not in CameraModel.from_dict(d).to_dict()
    cam = CameraModel.from_dict({**d, "camera_to_base": BASE_POSE.tolist()})
    assert np.allclose(cam.camera_to_base, BASE_POSE)
    assert CameraModel.from_dict(cam.to_dict()) == cam
    p = np.array([[0.1, -0.2, 1.0], [0.0, 0.0, 0.5]])
    assert np.allclose(cam.to_base(p), (BASE_POSE[:3, :3] @ p.T).T + BASE_POSE[:3, 3])
    skew = BASE_POSE.copy()
    skew[0, 0] *= 1.5
    with pytest.raises(CameraError, match="camera_to_base"):
        CameraModel.from_dict({**d, "camera_to_base": skew.tolist()})
    with pytest.raises(CameraError, match="camera_to_base"):
        CameraModel.from_dict({**d, "camera_to_base": [[1, 0, 0], [0, 1, 0]]})
    with pytest.raises(CameraError, match="camera_to_base"):
        CameraModel.from_dict(d).to_base(p)


def test_reply_in_base_frame_matches_the_transformed_camera_reply(mosd_frame, pipeline):
    color, depth, cam_json = mosd_frame
    cam = CameraModel.from_dict(cam_json)
    det = pipeline.detect(Frame.from_arrays(depth, color, cam))
    assert det.objects, "the bundled frame has objects"

    class Wire:  # what detect_reply reads of a decoded frame
        frame_id, stamp = "f", None

    cam_reply = detect_reply(det, Wire, parse_params([]), instance="i", age_s=None, service_ms=0.0, camera=cam)
    base = detect_reply(det, Wire, parse_params([("frame", "base")]), instance="i", age_s=None, service_ms=0.0,
                        camera=cam)
    assert cam_reply["coordinates"] == "camera" and base["coordinates"] == "base"
    R, t = BASE_POSE[:3, :3], BASE_POSE[:3, 3]
    n_cam = np.array(cam_reply["plane"]["normal"])
    for oc, ob in zip(cam_reply["objects"], base["objects"]):
        assert np.allclose(ob["position"], R @ np.array(oc["position"]) + t, atol=1e-9)
        corners = np.array(np.meshgrid(*zip(oc["box3d"]["min"], oc["box3d"]["max"]), indexing="ij")).reshape(3, -1)
        moved = (R @ corners).T + t
        assert np.allclose(ob["box3d"]["min"], moved.min(0)) and np.allclose(ob["box3d"]["max"], moved.max(0))
        # heights above the table do not depend on the frame
        h_cam = n_cam @ oc["position"] + cam_reply["plane"]["d"]
        h_base = np.array(base["plane"]["normal"]) @ ob["position"] + base["plane"]["d"]
        assert h_base == pytest.approx(h_cam, abs=1e-9)
        assert ob["extent"] == oc["extent"] and ob["box"] == oc["box"]
    with pytest.raises(RequestError, match="camera_to_base"):
        detect_reply(det, Wire, parse_params([("frame", "base")]), instance="i", age_s=None, service_ms=0.0,
                     camera=CameraModel.from_dict(json.loads((MOSD / "camera.json").read_text())))
    with pytest.raises(RequestError, match="frame"):
        parse_params([("frame", "world")])


def test_frame_base_over_zenoh(mosd_frame, pipeline):
    color, depth, cam_json = mosd_frame
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    session = open_session(listen=[endpoint])
    service = DetectService(session, [pipeline], ServiceConfig(camera_id="simtest")).start()
    try:
        with DetectClient("simtest", connect=[endpoint], timeout=20) as client:
            client.wait_for_service(timeout=20)
            cam = client.detect(color, depth, cam_json)
            base = client.detect(color, depth, cam_json, frame="base")
            assert cam.coordinates == "camera" and base.coordinates == "base"
            expect = CameraModel.from_dict(cam_json).to_base(np.array([o.position for o in cam.objects]))
            assert np.allclose([o.position for o in base.objects], expect, atol=1e-9)
            no_pose = {k: v for k, v in cam_json.items() if k != "camera_to_base"}
            with pytest.raises(DetectError) as e:
                client.detect(color, depth, no_pose, frame="base")
            assert e.value.code == "bad_params" and "camera_to_base" in e.value.message
            with pytest.raises(ValueError, match="frame"):
                client.detect(color, depth, cam_json, frame="world")
    finally:
        service.close()
        session.close()


# -- the simulation ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cell():
    from geomdet.sim.objects import list_meshes
    from geomdet.sim.world import Cell

    if not (YCB / "CLASSES.md").exists():
        pytest.skip(f"YCB meshes not found at {YCB}")
    c = Cell(list_meshes(YCB))
    yield c
    c.close()


def test_sim_camera_sees_the_table_at_base_height_and_objects_where_physics_has_them(cell):
    from geomdet.sim.camera import SimCamera

    rng = np.random.default_rng(3)
    objs = cell.new_scene(rng, ["005_tomato_soup_can", "036_wood_block", "024_bowl"])
    cam = SimCamera(cell.pb)
    color, depth, seg = cam.render(rng, noisy=False)
    assert color.shape == (480, 640, 3) and depth.dtype == np.uint16
    model = CameraModel.from_dict(cam.camera_json())
    v, u = np.nonzero(depth > 0)
    pts = model.to_base(model.depth.deproject(np.stack([u, v], 1), depth[v, u] * 1e-3))
    table = seg[v, u] == cell.table
    assert table.sum() > 50000
    assert np.abs(pts[table, 2]).max() < 0.004  # the table top is z = 0 (mm quantisation, 1 m away)
    assert not np.any(seg == cell.robot) and not np.any(seg == cell.tray), "arm and tray stay out of view"
    for o in objs:
        mine = seg[v, u] == o.body
        assert mine.sum() > 200, o.name
        lo, hi = cell.aabb(o)
        assert np.all(pts[mine] >= lo - 0.006) and np.all(pts[mine] <= hi + 0.006), o.name
    noisy = cam.render(rng)[1].astype(float)
    both = (noisy > 0) & (depth > 0)
    assert 0.0005 < np.std(noisy[both] - depth[both]) * 1e-3 < 0.01, "Kinect-like axial noise of a few mm"
    assert (depth > 0).sum() - both.sum() > 1000, "the sensor model drops pixels (shadows, edges, holes)"


@pytest.mark.slow
def test_geomdet_sim_pick_runs_headless_and_classifies_every_failure(tmp_path):
    if not (YCB / "CLASSES.md").exists():
        pytest.skip(f"YCB meshes not found at {YCB}")
    out = tmp_path / "pick.json"
    proc = subprocess.run([sys.executable, "-m", "geomdet.cli", "sim", "pick", "--scenes", "2", "--objects", "2-4",
                           "--seed", "5", "--configs", "default", "--ycb", str(YCB), "--json", str(out), "--record",
                           str(tmp_path / "rec"), "--record-scenes", "1", "-q"],
                          capture_output=True, text=True, timeout=420)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "placed in the tray" in proc.stdout
    (row,) = json.loads(out.read_text())
    assert row["scenes"] == 2 and 4 <= row["objects"] <= 8
    assert row["placed"] + sum(row["object_failures"].values()) == row["objects"], "every object accounted for"
    assert row["succeeded"] + sum(row["attempt_failures"].values()) == row["attempts"], "every pick classified"
    assert row["placed"] >= row["objects"] // 2
    assert row["queries_per_pick"] >= 1 and row["latency_ms_per_pick"]["p50"] > 0
    assert (tmp_path / "rec" / "default" / "strip.png").is_file()


@pytest.mark.slow
def test_geomdet_sim_pick_refuses_bad_options(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "geomdet.cli", "sim", "pick", "--configs", "nonsense", "-q"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "nonsense" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "geomdet.cli", "sim", "pick", "--ycb", str(tmp_path), "-q"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "textured.obj" in proc.stderr


def test_proposal_config_file_reads_the_paper_nested_and_flat_keys(tmp_path):
    """`--configs paper` writes ProposalConfig.paper() in the nested form that serve --proposal-config reads back
    unchanged; the flat keys of earlier versions still switch only their stages."""
    from dataclasses import replace

    from geomdet.config import ProposalConfig
    from geomdet.service.server import load_proposal_config
    from geomdet.sim.pick import _configs

    [(name, paper)] = _configs("paper")
    (tmp_path / "paper.json").write_text(json.dumps(paper))
    assert name == "paper" and load_proposal_config(str(tmp_path / "paper.json")) == ProposalConfig.paper()
    (tmp_path / "flat.json").write_text('{"split": false, "merge_occluded": false}')
    full = ProposalConfig()
    assert load_proposal_config(str(tmp_path / "flat.json")) == replace(
        full, split=replace(full.split, enabled=False), merge=replace(full.merge, enabled=False))
    assert load_proposal_config(None) == full


@pytest.mark.slow
def test_geomdet_serve_refuses_a_bad_proposal_config(tmp_path):
    bad = tmp_path / "p.json"
    bad.write_text('{"split": false, "no_such_field": 1}')
    for arg, words in ((bad, "no_such_field"), (tmp_path / "missing.json", "cannot read")):
        proc = subprocess.run([sys.executable, "-m", "geomdet.cli", "serve", "--proposal-config", str(arg),
                               "--listen", "tcp/127.0.0.1:0"], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and words in proc.stderr, proc.stderr[-2000:]


@pytest.mark.slow
def test_geomdet_sim_pick_gives_up_on_a_service_that_does_not_come_up():
    if not (YCB / "CLASSES.md").exists():
        pytest.skip(f"YCB meshes not found at {YCB}")
    proc = subprocess.run([sys.executable, "-m", "geomdet.cli", "sim", "pick", "--scenes", "1", "--configs", "paper",
                           "--ycb", str(YCB), "--service-timeout", "0.01", "-q"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 1 and "did not come up" in proc.stderr, proc.stderr[-2000:]


# -- grasp planning from the replies -------------------------------------------------------------------------


def _reply(centre, size, extent=None):
    """A detect reply's object (base frame, metres): a 3D box of ``size`` standing on the table around ``centre``."""
    from geomdet.clients import Detection
    from geomdet.clients.results import Box3D

    (x, y), (sx, sy, sz) = centre, size
    return Detection("object", 0.0, False, (0, 0, 1, 1), (0, 0, 1, 1), (x, y, sz / 2),
                     Box3D((x - sx / 2, y - sy / 2, 0.0), (x + sx / 2, y + sy / 2, sz)), 100,
                     extent if extent is not None else (max(sx, sy), min(sx, sy), sz))


def _table():
    from geomdet.clients import Plane

    return Plane((0.0, 0.0, 1.0), 0.0)


def test_approaches_are_unit_vectors_tilted_from_the_table_normal():
    from geomdet.sim.controller import approaches

    n = np.array([0.1, -0.05, 1.0])
    n /= np.linalg.norm(n)
    a = np.array(approaches(n, tilts=(np.radians(25), np.radians(40)), azimuths=8))
    assert a.shape == (17, 3) and np.allclose(np.linalg.norm(a, axis=1), 1.0)
    tilt = np.degrees(np.arccos(np.clip(a @ -n, -1.0, 1.0)))
    assert tilt[0] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(np.sort(tilt[1:]), [25.0] * 8 + [40.0] * 8, atol=1e-6)
    side = a[1:9] + np.cos(np.radians(25)) * n  # the along-table parts: 8 directions 45 degrees apart
    ang = np.sort(np.degrees(np.arctan2(side @ np.cross(n, side[0]), side @ side[0])) % 360)
    np.testing.assert_allclose(np.diff(ang), 45.0, atol=1e-6)


def test_grasp_geometry_on_a_tilted_table_from_the_reply_alone():
    """Top = the aim's foot on the table plane + the height along the normal: first the 3D box's centre, on a
    retry the centroid; pre-grasp 12 cm back along the approach; the deepest point 1.5 cm above the table."""
    from geomdet.clients import Plane
    from geomdet.sim.controller import approaches, plan_grasp

    n = np.array([0.08, -0.05, 1.0])
    n /= np.linalg.norm(n)
    plane = Plane(tuple(n), -0.02)
    obj = _reply((0.5, 0.1), (0.06, 0.08, 0.12), extent=(0.08, 0.06, 0.12))
    obj = type(obj)(**{**obj.__dict__, "position": (0.49, 0.085, 0.07)})  # the centroid: toward the camera
    for retry, aim in ((False, np.array(obj.box3d.center)), (True, np.array(obj.position))):
        g = plan_grasp(obj, plane, [obj], retry=retry)
        assert plane.height(g.top) == pytest.approx(0.12)
        off = g.top - aim
        assert np.linalg.norm(np.cross(off, n)) < 1e-9, "the top lies on the aim's normal line"
        np.testing.assert_allclose(g.pre_grasp, g.top + 0.12 * n)
        assert g.obstacles == []
        for a in approaches(n)[::5]:
            t = g.tilted(a)
            np.testing.assert_allclose(t.pre_grasp, g.top - 0.12 * a)
            assert plane.height(t.lowest(n)) == pytest.approx(0.015)


def test_crowded_means_a_taller_neighbour_beside_the_object():
    from geomdet.sim.controller import choose, crowded
    from geomdet.clients import DetectResult

    low = _reply((0.50, 0.00), (0.06, 0.06, 0.04))
    tall = _reply((0.50, 0.07), (0.06, 0.06, 0.20))  # its side 4 cm from the centre, 16 cm taller
    far = _reply((0.50, 0.30), (0.06, 0.06, 0.20))
    plane = _table()
    assert crowded(low, [low, tall], plane) and not crowded(tall, [low, tall], plane)
    assert not crowded(low, [low, far], plane)
    # the low object is nearer the robot base but waits for its taller neighbour
    result = DetectResult((low, tall), plane, {})
    assert choose(result, []) is tall
    assert choose(DetectResult((low, far), plane, {}), []) is low


def test_tilted_hand_points_the_cup_along_the_approach(cell):
    """PyBullet's forward kinematics of the solved joints puts the cup at the target with the hand's axis along
    each approach direction."""
    from geomdet.sim.arm import TCP, PandaArm
    from geomdet.sim.controller import approaches

    arm = PandaArm(cell)
    try:
        target = np.array([0.55, 0.05, 0.08])
        for a in approaches(np.array([0.0, 0.0, 1.0]), azimuths=4):
            arm.solve(target, approach=a, yaw=0.3)
            pos, orn = arm.ik.getLinkState(arm.ik_robot, TCP, computeForwardKinematics=True)[4:6]
            axis = np.array(arm.ik.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 2]
            assert np.linalg.norm(np.array(pos) - target) < 0.01
            assert axis @ a > np.cos(np.radians(2)), (a, axis)
    finally:
        arm.close()


def test_a_crowded_grasp_tilts_the_hand_off_the_neighbour(cell):
    """A 4 cm object with a 25 cm neighbour 8 cm beside it, both as replies: straight down, every yaw's hand
    touches the neighbour (PyBullet's contact test on a real cylinder there); the tilted pose chosen does not."""
    from geomdet.sim.arm import DOWN, REST, PandaArm
    from geomdet.sim.controller import approaches, obstacle, plan_grasp

    pb = cell.pb
    cell.clear()
    target, tall = _reply((0.55, 0.0), (0.05, 0.05, 0.04)), _reply((0.55, 0.08), (0.07, 0.07, 0.25))
    c, r, top = obstacle(tall, _table())
    body = pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_CYLINDER, radius=r, height=top),
                              basePosition=[c[0], c[1], top / 2])
    arm = PandaArm(cell)
    try:
        grasp = plan_grasp(target, _table(), [target, tall])
        [(c2, r2, top2)] = grasp.obstacles
        assert np.allclose(c2, c) and (r2, top2) == (r, top)
        touch = grasp.top + 0.01 * grasp.approach  # where the cup meets the top, as the simulator asks
        np.testing.assert_allclose(touch, [0.55, 0.0, 0.03])

        def touches(yaw, a) -> bool:
            arm.yaw, arm.approach = yaw, a
            arm.set_joints(arm.solve(touch, seed=np.array(REST)))
            pb.performCollisionDetection()
            return bool(pb.getClosestPoints(arm.robot, body, 0.0))

        yaw, gap = arm.clearest_yaw(touch, [(c, r, top)], np.array(REST))
        assert gap < 0 and touches(yaw, np.array(DOWN))
        yaw, a = arm.clearest_pose(touch, [(c, r, top)], np.array(REST), approaches(np.array([0.0, 0.0, 1.0])))
        assert a @ DOWN < 0.99, "the hand tilts"
        assert a[1] > 0, "the cup comes toward the neighbour, so the hand trails away from it"
        assert not touches(yaw, a)
    finally:
        arm.close()
        pb.removeBody(body)


@pytest.mark.slow
def test_geomdet_sim_pick_stops_its_service_on_sigterm():
    """`kill` of a running `geomdet sim pick` ends it and the `geomdet serve` it started, within deadlines."""
    import signal
    import time

    if not (YCB / "CLASSES.md").exists():
        pytest.skip(f"YCB meshes not found at {YCB}")
    proc = subprocess.Popen([sys.executable, "-m", "geomdet.cli", "sim", "pick", "--scenes", "3", "--configs",
                             "default", "--ycb", str(YCB), "-q"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def children() -> list[int]:
        out = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == proc.pid and b"serve" in (stat.parent / "cmdline").read_bytes():
                out.append(int(stat.parent.name))
        return out

    try:
        deadline = time.monotonic() + 120
        while not (served := children()) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert served, "geomdet serve never started"
        time.sleep(3.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 130
        assert b"the service was stopped" in proc.stderr.read()
        deadline = time.monotonic() + 20
        while Path(f"/proc/{served[0]}").exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not Path(f"/proc/{served[0]}").exists(), "geomdet serve outlived its simulator"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
