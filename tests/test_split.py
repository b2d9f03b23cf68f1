"""Splitting touching and stacked objects (geomdet.proposals.split)."""
import numpy as np
import pytest

from geomdet import CameraModel, Frame
from geomdet.pipeline import Pipeline, ProposalConfig
from scenes import KINECT, Scene, look_at, render

EYE, TARGET = (0.05, -0.65, 0.55), (0.0, 0.0, 0.05)


def detect(scene, split=True, noise_m=0.0015):
    depth = render(scene, EYE, TARGET, KINECT, noise_m=noise_m)
    return Pipeline(ProposalConfig.from_dict({"split": split})).detect(Frame.from_arrays(depth, None, CameraModel(KINECT)))


def world(det):
    R, c = look_at(EYE, TARGET)
    return [np.asarray(o.position) @ R.T + c for o in det.objects]


def inside(p, lo, hi, margin=0.01):
    return bool(np.all(p >= np.subtract(lo, margin)) and np.all(p <= np.add(hi, margin)))


CASES = {
    "box on a box": Scene(boxes=[((-0.12, -0.09, 0.0), (0.12, 0.09, 0.1)), ((-0.07, -0.05, 0.1), (0.05, 0.06, 0.17))]),
    "boxes face to face": Scene(boxes=[((-0.16, -0.07, 0.0), (0.0, 0.07, 0.12)), ((0.0, -0.04, 0.0), (0.1, 0.1, 0.2))]),
    "can against a box": Scene(boxes=[((-0.15, -0.06, 0.0), (0.0, 0.08, 0.15))], cylinders=[(0.04, 0.0, 0.04, 0.11)]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_touching_objects_are_split(name):
    scene = CASES[name]
    parts = [(lo, hi) for lo, hi in scene.boxes] + [((x - r, y - r, 0.0), (x + r, y + r, h))
                                                    for x, y, r, h in scene.cylinders]
    assert len(detect(scene, split=False).objects) == 1, "the paper's clustering merges them"
    det = detect(scene)
    assert len(det.objects) == len(parts), f"{name}: {len(det.objects)} objects"
    centres = world(det)
    for lo, hi in parts:
        assert sum(inside(p, lo, hi) for p in centres) == 1, f"{name}: no single detection inside {lo}-{hi}"


@pytest.mark.parametrize("scene", [
    Scene(boxes=[((-0.1, -0.07, 0.0), (0.1, 0.07, 0.15))]),
    Scene(cylinders=[(0.0, 0.0, 0.05, 0.14)]),
    Scene(boxes=[((-0.12, -0.08, 0.0), (0.12, 0.08, 0.08))], cylinders=[(0.3, 0.1, 0.035, 0.1)]),
], ids=["box", "can", "separate box and can"])
def test_convex_objects_are_not_split(scene):
    assert len(detect(scene).objects) == len(scene.boxes) + len(scene.cylinders)


YCB = ["025_mug", "024_bowl", "003_cracker_box", "006_mustard_bottle"]


@pytest.fixture(scope="module")
def synthesizer():
    from geomdet.synth import MeshLibrary, Synthesizer, default_meshes_dir

    meshes = default_meshes_dir()
    if not meshes.is_dir():
        pytest.skip(f"YCB meshes not found at {meshes}")

    return Synthesizer(MeshLibrary(meshes, texture_size=256), light_shadows=False)


@pytest.mark.slow
@pytest.mark.parametrize("mesh", YCB)
def test_single_ycb_objects_are_not_split(synthesizer, mesh):
    """A mug with its handle, a bowl, textured boxes: each one object from three views (texture edges cannot
    split what geometry joins)."""
    pipe = Pipeline()
    for index in range(3):
        scene = synthesizer.scene(seed=5, index=index, names=[mesh])
        frame = synthesizer.render(scene, synthesizer.poses(scene, 1)[0], np.random.default_rng(index))
        det = pipe.detect(Frame.from_arrays(frame.depth, frame.color, synthesizer.camera))
        assert len(det.objects) == 1, f"{mesh} view {index}: {len(det.objects)} objects"


def found_once(labels: np.ndarray, mask: np.ndarray) -> list[int]:
    """Ground-truth ids (mask values) found as exactly one proposal: one proposal holds more than half of the
    object's pixels and more than half of no other object's (geomdet.evaluation.segmentation's count)."""
    ids = [int(g) for g in np.unique(mask[mask > 0])]
    found = []
    for g in ids:
        gm = mask == g
        pieces = [p for p in np.unique(labels[gm]) if p and ((labels == p) & gm).sum() > 0.5 * gm.sum()]
        if len(pieces) == 1:
            pm = labels == pieces[0]
            if not any(h != g and ((mask == h) & pm).sum() > 0.5 * (mask == h).sum() for h in ids):
                found.append(g)
    return found


@pytest.mark.slow
def test_bowl_touching_a_can_stays_whole_and_apart(synthesizer):
    """A bowl's inside is a concave patch, not a junction: it must not cut the bowl, and the crease where a can
    touches the bowl (which runs into that patch) must still cut. Without the patch rule the bowl's inside and
    the junction form one wide crease and the bowl is not found as one object."""
    from geomdet.synth import Synthesizer
    from geomdet.synth.placement import SceneConfig

    touching = Synthesizer(synthesizer.library, scene=SceneConfig(touching=True), light_shadows=False)
    scene = touching.scene(seed=7, index=0, names=["024_bowl", "005_tomato_soup_can"])
    frame = touching.render(scene, touching.poses(scene, 1)[0], np.random.default_rng(0))
    rgbd = Frame.from_arrays(frame.depth, frame.color, touching.camera)
    assert sorted(np.unique(frame.mask[frame.mask > 0]).tolist()) == [1, 2]
    without = Pipeline(ProposalConfig.from_dict({"split": {"patch_reach": 0}})).detect(rgbd)
    assert len(found_once(without.labels, frame.mask)) < 2, "the case the rule is for"
    det = Pipeline().detect(rgbd)
    assert len(det.objects) == 2
    assert found_once(det.labels, frame.mask) == [1, 2]


@pytest.mark.parametrize("field, value", [("patch_reach", -1), ("patch_grow", -2), ("min_patch", 0)])
def test_patch_parameters_are_checked(field, value):
    with pytest.raises(ValueError, match=f"SplitConfig.{field}"):
        ProposalConfig.from_dict({"split": {field: value}})
