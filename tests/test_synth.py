"""Synthetic RGB-D scenes (geomdet.synth): ground truth agrees with the rendered images, the files follow the
contract, runs are reproducible, and the proposal pipeline finds the rendered objects."""
import json
import math

import cv2
import numpy as np
import pytest

from geomdet import CameraModel, Frame
from geomdet.cli import main
from geomdet.pipeline import Pipeline, ProposalConfig
from geomdet.synth import (MeshLibrary, SceneConfig, SensorConfig, SynthError, Synthesizer, ViewConfig, camera_path,
                           default_camera, default_meshes_dir, rig_camera)
from geomdet.synth.meshes import box_model
from geomdet.synth.placement import _polygon, _separation
from geomdet.synth.sensor import projector_shadow

YCB = default_meshes_dir()
# upright, single-part objects of the paper's classes that stand well clear of the table's noise band
SOLID = ("mustard", "soup", "apple", "bleach", "mug", "ground_coffee", "pear", "softball", "cup", "spam",
         "rubiks_cube", "soccer_ball", "banana")


@pytest.fixture(scope="module")
def library():
    if not YCB.is_dir():
        pytest.skip(f"YCB meshes not found at {YCB} (set GEOMDET_YCB)")
    return MeshLibrary(YCB, texture_size=256)


@pytest.fixture(scope="module")
def ideal(library):
    """A perfect-sensor synthesizer with well separated objects, and three of its frames."""
    synth = Synthesizer(library, scene=SceneConfig(objects=(3, 4), labels=SOLID, min_gap=0.1),
                        view=ViewConfig(distance=(0.6, 1.0)), sensor=SensorConfig.ideal())
    frames = []
    for i in range(3):
        scene = synth.scene(11, i)
        frames.append(synth.render(scene, synth.poses(scene, 1)[0], np.random.default_rng(i)))
    return synth, frames


def _deproject_mask(camera, depth_mm, mask, oid):
    v, u = np.nonzero((mask == oid) & (depth_mm > 0))
    return camera.depth.deproject(np.stack([u, v], 1), depth_mm[v, u] * camera.depth_scale)


def test_visible_centroid_is_the_mean_of_the_masked_depth(ideal, library):
    synth, frames = ideal
    for f in frames:
        assert f.gt["objects"]
        for o in f.gt["objects"]:
            assert o["n_pixels"] == int((f.mask == o["id"]).sum()) > 100
            p = _deproject_mask(synth.camera, f.depth, f.mask, o["id"])
            assert np.abs(p.mean(0) - o["centroid_visible"]).max() < 1e-3  # mm quantisation only
    noisy = Synthesizer(library, scene=synth.scene_cfg, view=synth.view_cfg)
    scene = noisy.scene(11, 0)
    f = noisy.render(scene, noisy.poses(scene, 1)[0], np.random.default_rng(0))
    for o in f.gt["objects"]:
        p = _deproject_mask(noisy.camera, f.depth, f.mask, o["id"])
        assert len(p) > 0.5 * o["n_pixels"]
        assert np.linalg.norm(p.mean(0) - o["centroid_visible"]) < 0.006  # noise and dropouts only


def test_masks_match_the_colour_boxes(ideal):
    synth, frames = ideal
    cam = synth.camera
    for f in frames:
        ids = {o["id"] for o in f.gt["objects"]}
        assert set(np.unique(f.mask)) - {0} <= ids
        for o in f.gt["objects"]:
            p = _deproject_mask(cam, f.depth, f.mask, o["id"])
            uv = cam.project_to_color(p)
            proj = np.r_[np.floor(uv.min(0) + 0.5), np.floor(uv.max(0) + 0.5) + 1]
            box = np.array(o["box"], float)
            assert np.abs(proj - box).max() <= 3, (o, proj)
            ix = np.maximum(0, np.minimum(proj[2:], box[2:]) - np.maximum(proj[:2], box[:2])).prod()
            union = (proj[2:] - proj[:2]).prod() + (box[2:] - box[:2]).prod() - ix
            assert ix / union > 0.85


def test_table_plane_is_planar_within_the_noise_model(library):
    cfg = SensorConfig()
    synth = Synthesizer(library, scene=SceneConfig(objects=(0, 0)), view=ViewConfig(distance=(0.7, 1.1)),
                        sensor=cfg)
    scene = synth.scene(3, 0)
    f = synth.render(scene, synth.poses(scene, 1)[0], np.random.default_rng(0))
    cam = synth.camera
    n, d = np.array(f.gt["table_plane"]["normal"]), f.gt["table_plane"]["d"]
    v, u = np.mgrid[0:cam.depth.height, 0:cam.depth.width]
    ideal_pts = cam.depth.deproject(np.stack([u.ravel(), v.ravel()], 1), f.depth_ideal.ravel())
    on_table = (np.abs(ideal_pts @ n + d) < 1e-4) & (f.depth_ideal.ravel() > 0) & (f.depth.ravel() > 0)
    assert on_table.sum() > 20000
    z_ideal = f.depth_ideal.ravel()[on_table]
    z = f.depth.ravel()[on_table] * cam.depth_scale
    pts = cam.depth.deproject(np.stack([u.ravel(), v.ravel()], 1)[on_table], z)
    # the noisy points, normalised by the model's sigma(z) (plus mm quantisation), are standard normal along z
    r = (pts @ n + d) / ((ideal_pts[on_table] / z_ideal[:, None]) @ n)  # = z - z_ideal along each pixel's ray
    sigma = np.sqrt(cfg.sigma(z_ideal) ** 2 + 1e-6 / 12)
    assert 0.85 < np.std(r / sigma) < 1.15
    assert abs(np.mean(r / sigma)) < 0.05
    # and a least-squares plane through them is the table plane
    c = pts.mean(0)
    normal = np.linalg.svd(pts - c, full_matrices=False)[2][2]
    assert math.degrees(math.acos(min(1.0, abs(normal @ n)))) < 0.5
    assert abs(-(normal @ c) * np.sign(normal @ n) - d) < 0.002


def test_projector_shadow_falls_beside_objects_away_from_the_projector():
    intr = default_camera().depth
    z = np.full(intr.shape, 1.2, np.float32)
    z[200:260, 300:340] = 0.8  # a box 0.4 m in front of a wall
    width = intr.fx * 0.075 * (1 / 0.8 - 1 / 1.2)  # disparity difference, pixels
    hidden = projector_shadow(z, intr, 0.075)
    cols = np.flatnonzero(hidden[230])
    assert cols.max() == 299 and abs(len(cols) - width) <= 2  # left of the box: the projector is at +x
    assert not hidden[:200].any() and not hidden[:, 300:].any()
    mirrored = projector_shadow(z, intr, -0.075)
    assert np.flatnonzero(mirrored[230]).min() == 340


def test_colour_projection_of_a_point_lands_where_the_colour_ray_hits_it(ideal, tmp_path):
    synth, frames = ideal
    (tmp_path / "camera.json").write_text(json.dumps(synth.camera.to_dict()))
    cam = CameraModel.load(tmp_path / "camera.json")
    assert np.allclose(cam.depth_to_color[:3, 3], [-0.025, 0, 0]) and not cam.registered
    for f in frames:
        v, u = np.nonzero(f.mask > 0)
        p = cam.depth.deproject(np.stack([u, v], 1), f.depth_ideal[v, u])
        uv = np.rint(cam.project_to_color(p)).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.color.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.color.height)
        uc, vc = uv[inside, 0], uv[inside, 1]
        same = f.color_mask[vc, uc] == f.mask[v, u][inside]
        assert same.mean() > 0.97
        z_color = cam.depth_to_color_points(p[inside])[:, 2]
        assert np.median(np.abs(f.color_z[vc, uc][same] - z_color[same])) < 1e-3


def test_pipeline_finds_every_object_on_noise_free_renders(ideal):
    synth, frames = ideal
    pipeline = Pipeline(ProposalConfig(), device="cpu")
    for f in frames:
        det = pipeline.detect(Frame.from_arrays(f.depth, f.color, synth.camera))
        found = np.array([o.position for o in det.objects]).reshape(-1, 3)
        for o in f.gt["objects"]:
            if o["visible_fraction"] < 0.9:
                continue
            assert len(found), f"nothing detected; ground truth {f.gt['objects']}"
            gap = np.linalg.norm(found - o["centroid_visible"], axis=1).min()
            assert gap < 0.03, f"{o['mesh']} not found (nearest detection {gap:.3f} m away)"


def test_placements_do_not_intersect_and_touching_packs(library):
    for touching, gap in ((False, 0.03), (True, 0.0)):
        synth = Synthesizer(library, scene=SceneConfig(objects=(5, 6), labels=SOLID, min_gap=gap, touching=touching))
        for i in range(4):
            scene = synth.scene(i, 0)
            polys = []
            for o in scene.objects:
                yaw = math.atan2(o.pose[1, 0], o.pose[0, 0])
                polys.append(_polygon(o.model, o.pose[0, 3], o.pose[1, 3], yaw))
                assert abs(o.pose[2, 3] - scene.table_height) < 1e-9 and abs(o.pose[2, 2] - 1) < 1e-9
            seps = [[_separation(p, q) for q in polys if q is not p] for p in polys]
            assert all(s >= gap - 1e-9 for row in seps for s in row)
            if touching and len(polys) > 1:
                assert sum(min(row) < 0.005 for row in seps) >= len(polys) // 2


def test_models_are_upright_with_solid_centroids(library):
    box = box_model("b", (0.1, 0.06, 0.2), (200, 0, 0))
    assert np.allclose(box.centroid, [0, 0, 0.1]) and np.allclose(box.bounds, [[-0.05, -0.03, 0], [0.05, 0.03, 0.2]])
    hull = box.footprint
    area = 0.5 * np.sum(hull[:, 0] * np.roll(hull[:, 1], -1) - np.roll(hull[:, 0], -1) * hull[:, 1])
    assert area == pytest.approx(0.006)  # counter-clockwise, the box's base
    can = library.get("005_tomato_soup_can")
    lo, hi = can.bounds
    assert lo[2] == 0 and np.allclose((lo[:2] + hi[:2]) / 2, 0, atol=1e-6)
    assert abs(can.centroid[2] - hi[2] / 2) < 0.01 and np.linalg.norm(can.centroid[:2]) < 0.01


def test_camera_paths_keep_the_target_in_view(library):
    view = ViewConfig(motion="left-right")
    synth = Synthesizer(library, scene=SceneConfig(objects=(1, 1)), view=view)
    scene = synth.scene(0, 0)
    for motion in ("left-right", "high-low"):
        poses = camera_path(scene, ViewConfig(motion=motion), 5)
        eyes = np.array([p[:3, 3] for p in poses])
        dist = np.linalg.norm(eyes - scene.target, axis=1)
        assert np.allclose(dist, dist[0])
        for p in poses:
            ahead = p[:3, :3].T @ (scene.target - p[:3, 3])
            assert ahead[2] > 0 and np.hypot(ahead[0], ahead[1]) < 1e-6 * ahead[2] + 1e-9
        look_down = np.degrees(np.arcsin((eyes[:, 2] - scene.target[2]) / dist))
        if motion == "high-low":
            assert np.all(np.diff(eyes[:, 2]) < 0)
            assert look_down[0] == pytest.approx(70) and look_down[-1] == pytest.approx(30)
        else:
            assert np.ptp(eyes[:, 2]) < 1e-9 and np.ptp(eyes[:, 0]) > 0.1


@pytest.mark.slow
def test_cli_writes_the_contract_and_is_reproducible(library, tmp_path):
    args = ["synth", "scenes", "--meshes", str(YCB), "--count", "2", "--seed", "5", "--objects", "2-3",
            "--texture-size", "256", "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    cam = CameraModel.load(tmp_path / "a" / "camera.json")
    assert not cam.registered and cam.depth_scale == 0.001
    names = sorted(p.name[:-len("-gt.json")] for p in (tmp_path / "a").glob("*-gt.json"))
    assert names == ["scene00000", "scene00001"]
    for name in names:
        for suffix in ("color.png", "depth.png", "mask.png", "gt.json"):
            a, b = (tmp_path / run / f"{name}-{suffix}" for run in "ab")
            assert a.read_bytes() == b.read_bytes()
        depth = cv2.imread(str(tmp_path / "a" / f"{name}-depth.png"), cv2.IMREAD_ANYDEPTH)
        mask = cv2.imread(str(tmp_path / "a" / f"{name}-mask.png"), cv2.IMREAD_ANYDEPTH)
        color = cv2.imread(str(tmp_path / "a" / f"{name}-color.png"))
        assert depth.dtype == np.uint16 and depth.shape == cam.depth.shape == mask.shape
        assert color.shape == (*cam.color.shape, 3)
        gt = json.loads((tmp_path / "a" / f"{name}-gt.json").read_text())
        for o in gt["objects"]:
            assert {"id", "class", "mesh", "centroid", "centroid_visible", "box", "visible_fraction"} <= set(o)
    assert main(["synth", "scenes", "--meshes", str(YCB), "--count", "1", "--seed", "6", "--objects", "2-3",
                 "--texture-size", "256", "--no-progress", "--out", str(tmp_path / "c")]) == 0
    other, first = (tmp_path / run / "scene00000-color.png" for run in "ca")
    assert other.read_bytes() != first.read_bytes()


@pytest.mark.slow
def test_objects_command_renders_one_object_of_the_class(library, tmp_path):
    assert main(["synth", "objects", "--label", "jello", "--meshes", str(YCB), "--out", str(tmp_path), "--count",
                 "2", "--motion", "high-low", "--frames-per-scene", "2", "--texture-size", "256", "--ideal",
                 "--no-progress"]) == 0
    gts = [json.loads(p.read_text()) for p in sorted(tmp_path.glob("jello-*-gt.json"))]
    assert len(gts) == 2
    for gt in gts:
        assert len(gt["objects"]) == 1
        o = gt["objects"][0]
        assert o["class"] == "jello" and o["mesh"] in ("008_pudding_box", "009_gelatin_box")
        assert o["visible_fraction"] > 0.9


@pytest.mark.slow
def test_warp_and_open3d_backends_agree(ideal, library):
    synth, _ = ideal
    warp = Synthesizer(library, scene=synth.scene_cfg, view=synth.view_cfg, sensor=SensorConfig.ideal(),
                       backend="warp")
    scene = synth.scene(11, 0)
    pose = synth.poses(scene, 1)[0]
    a = synth.renderer.view(scene, pose, synth.camera.depth, extend=True)
    b = warp.renderer.view(scene, pose, synth.camera.depth, extend=True)
    assert (a.inst == b.inst).mean() > 0.999
    both = (a.inst == b.inst) & (a.inst >= 0)
    assert np.abs(a.z[both] - b.z[both]).max() < 1e-4
    assert a.unoccluded.keys() == b.unoccluded.keys()


def test_clear_errors_for_bad_input(library, tmp_path, capsys):
    with pytest.raises(SynthError, match="GEOMDET_YCB"):
        MeshLibrary(tmp_path / "nowhere")
    with pytest.raises(SynthError, match="mustard"):
        library.names_for("no_such_class")
    with pytest.raises(SynthError, match="light_wood"):
        SceneConfig(table_textures=("marble",))
    assert main(["synth", "objects", "--label", "unicorn", "--meshes", str(YCB), "--out", str(tmp_path)]) == 2
    assert "unicorn" in capsys.readouterr().err
    assert library.label_of("008_pudding_box") == "jello" and library.label_of("003_cracker_box") == "unknown"
    assert rig_camera(default_camera(), 0.03).depth_to_color[0, 3] == pytest.approx(-0.03)


def test_analytic_environment_matches_casting_it(library):
    from geomdet.synth.raycast import RayJob
    from geomdet.synth.sensor import ENV_KEY

    synth = Synthesizer(library, scene=SceneConfig(objects=(0, 0)), view=ViewConfig(distance=(0.6, 1.2)))
    r = synth.renderer
    for seed in range(4):
        scene = synth.scene(seed, 0)
        pose = synth.poses(scene, 1)[0]
        v = r.view(scene, pose, synth.camera.depth)  # table top, floor and wall analytic; only rays near the table cast
        cast = r.caster.cast([RayJob(ENV_KEY, pose[:3, 3].astype(np.float32), v.dirs)])[0]
        assert (v.prim[~cast.hit] == -1).all() and (v.inst[cast.hit] == 0).mean() > 0.9999
        both = cast.hit & (v.prim >= 0)
        surface = scene.env_surface
        assert (surface[v.prim[both]] == surface[cast.prim[both]]).mean() > 0.999
        assert np.abs(v.t[both] - cast.t[both]).max() < 1e-4 * cast.t[both].max()


def test_planar_textures_match_per_point_sampling(library):
    from geomdet.synth.sensor import _plane_texels, _transform

    synth = Synthesizer(library, scene=SceneConfig(objects=(2, 3)))
    r = synth.renderer
    scene = synth.scene(1, 0)
    pose = synth.poses(scene, 1)[0]
    v = r.view(scene, pose, synth.camera.color)
    surface = np.append(scene.env_surface, -1)[np.where(v.inst == 0, v.prim, -1)].reshape(v.shape)
    planes = r._env.planes
    assert {0, 3, 4} <= set(planes)  # table top, floor, wall
    for s in planes:
        mask = surface == s
        if not mask.any():
            continue
        x0, y0, bw, bh = cv2.boundingRect(mask.view(np.uint8))
        roi = np.s_[y0:y0 + bh, x0:x0 + bw]
        sfc = scene.surfaces[s]
        mx, my = _plane_texels(v, *planes[s], sfc.uv, (512, 256), (x0, y0, bw, bh), mask[roi])
        uv = _transform(v.points(np.flatnonzero(mask)), sfc.uv)  # per hit point, as for the other surfaces
        for m, ref, size in ((mx, uv[:, 0] * 512 - 0.5, 512), (my, uv[:, 1] * 256 - 0.5, 256)):
            d = np.abs((m[mask[roi]] - ref + size / 2) % size - size / 2)  # the maps may be shifted by whole tiles
            assert np.percentile(d, 99.9) < 0.01 and d.max() < 0.05


@pytest.mark.slow
def test_workers_write_the_same_files(library, tmp_path):
    args = ["synth", "scenes", "--meshes", str(YCB), "--count", "2", "--seed", "9", "--objects", "2-3",
            "--texture-size", "256", "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "one")]) == 0
    assert main(args + ["--out", str(tmp_path / "two"), "--workers", "2"]) == 0
    files = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "two").iterdir()) and len(files) == 9
    for name in files:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
