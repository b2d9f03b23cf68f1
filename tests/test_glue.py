"""Rejoining the pieces of one recognised object (geomdet.recognition.glue) with the shipped classifier on rendered YCB
scenes, scored against their instance masks."""
import numpy as np
import pytest

from geomdet import Frame
from geomdet.evaluation.segmentation import segmentation_metrics
from geomdet.pipeline import Pipeline


@pytest.fixture(scope="module")
def synthesizer():
    from conftest import ROOT

    meshes = ROOT.parent / "shared" / "data" / "ycb"
    if not meshes.is_dir():
        pytest.skip(f"YCB meshes not found at {meshes}")
    from geomdet.synth import MeshLibrary, Synthesizer

    return Synthesizer(MeshLibrary(meshes, texture_size=256), light_shadows=False)


@pytest.fixture(scope="module")
def pipelines():
    from geomdet.cli.detect import load_classifier

    return Pipeline(), Pipeline(classifier=load_classifier("default"))


def frame(synthesizer, seed, index, names=None):
    scene = synthesizer.scene(seed=seed, index=index, names=names)
    f = synthesizer.render(scene, synthesizer.poses(scene, 1)[0], np.random.default_rng(index))
    return f, Frame.from_arrays(f.depth, f.color, synthesizer.camera)


@pytest.mark.parametrize("seed,index", [(0, 3), (0, 4), (0, 5), (1, 0), (1, 2), (1, 5)])
def test_the_toy_airplane_is_one_object(synthesizer, pipelines, seed, index):
    """Views in which the crease split cuts the airplane at its wing roots: named, its pieces are one again."""
    geometry, recognition = pipelines
    synth, f = frame(synthesizer, seed, index, ["072-a_toy_airplane"])
    assert len(geometry.detect(f).objects) >= 2, "the crease split cuts it (else this view tests nothing)"
    det = recognition.detect(f)
    assert [o.label for o in det.objects] == ["toy"]
    m = segmentation_metrics(det.labels, synth.mask)
    assert m["once"] == 1 and m["split"] == 0
    v, u = np.nonzero(det.labels == 1)
    assert det.objects[0].n_points == len(v)
    pts = synthesizer.camera.depth.deproject(np.stack([u, v], 1), f.depth[v, u].astype(np.float64))
    np.testing.assert_allclose(det.objects[0].position, pts.mean(0), atol=1e-5)
    np.testing.assert_allclose(det.objects[0].box_min, pts.min(0), atol=1e-5)


@pytest.mark.parametrize("index", range(4))
def test_separate_objects_stay_apart(synthesizer, pipelines, index):
    """Scenes of several objects, known and unknown: every object found once by geometry stays found once."""
    geometry, recognition = pipelines
    synth, f = frame(synthesizer, 7, index)
    before = segmentation_metrics(geometry.detect(f).labels, synth.mask)
    after = segmentation_metrics(recognition.detect(f).labels, synth.mask)
    assert after["once"] >= before["once"] and after["merging"] <= before["merging"]
    assert after["n_pred"] >= before["n_pred"] - before["split"]


def test_a_doubtfully_named_fragment_joins(synthesizer, pipelines):
    """A piece of the airplane under a quarter of its pixels, named another class with a doubtful score: the union
    is named toy, so the fragment joins (the rule for fragments); the same piece confidently named another class,
    and a piece of 45 % named another class, stay apart; a confidently misnamed patch from the airplane's middle,
    inside the rest's 3D box, joins."""
    from geomdet.recognition.glue import glue_recognised
    from geomdet.proposals.objects import grow_boxes
    from geomdet.result import DetectedObject, Detection

    _, recognition = pipelines
    synth, f = frame(synthesizer, 1, 3, ["072-a_toy_airplane"])
    det = recognition.detect(f)
    assert [o.label for o in det.objects] == ["toy"]
    v, u = np.nonzero(det.labels == 1)
    cam = synthesizer.camera

    def piece(sel, label, score=1.0):
        p = cam.depth.deproject(np.stack([u[sel], v[sel]], 1), f.depth[v[sel], u[sel]].astype(np.float64))
        uv = cam.project_to_color(p)
        box = [int(np.floor(uv[:, 0].min() + 0.5)), int(np.floor(uv[:, 1].min() + 0.5)),
               int(np.floor(uv[:, 0].max() + 0.5)) + 1, int(np.floor(uv[:, 1].max() + 0.5)) + 1]
        crop = grow_boxes(np.array([box]), 0.4, cam.color.width, cam.color.height)[0].tolist()
        return DetectedObject(box=box, crop=crop, position=p.mean(0).tolist(), box_min=p.min(0).tolist(),
                              box_max=p.max(0).tolist(), extent=list(det.objects[0].extent), n_points=int(sel.sum()),
                              n_voxels=1, label=label, score=score, known=True)

    from geomdet.recognition.glue import box_inside

    centre = np.hypot(u - np.median(u), v - np.median(v))
    for where, share, score, expect in (("right", 0.15, 0.5, 1), ("right", 0.15, 1.0, 2), ("right", 0.45, 0.5, 2),
                                        ("centre", 0.1, 1.0, 1)):
        if where == "right":
            cut = u >= np.quantile(u, 1 - share)  # the right-hand share of the airplane's pixels
        else:
            cut = centre <= np.quantile(centre, share)  # a patch in the middle, inside the rest's 3D box
        assert (box_inside(piece(~cut, "toy"), piece(cut, "marbles")) > 0.5) == (where == "centre")
        labels = det.labels.copy()
        labels[v[cut], u[cut]] = 2
        split = Detection([piece(~cut, "toy"), piece(cut, "marbles", score)], det.plane, {}, labels, [])
        out = glue_recognised(split, f, recognition.classifier, 0.4)
        assert len(out.objects) == expect, f"{where} {share}, score {score}: {[o.label for o in out.objects]}"
        if expect == 1:
            assert out.objects[0].label == "toy" and out.objects[0].n_points == len(v)
            assert (out.labels == (det.labels > 0)).all()


def test_an_apple_touching_the_airplane_stays_an_apple(pipelines):
    """A fragment confidently named another class than its neighbour is an object: an apple resting against the toy
    airplane (touching placement, seed 2, view 5), named apple, is not glued into it although the airplane dominates
    their joint crop (the earlier rule joined every fragment and merged the two)."""
    from conftest import ROOT
    from geomdet.synth import MeshLibrary, Synthesizer
    from geomdet.synth.placement import SceneConfig

    meshes = ROOT.parent / "shared" / "data" / "ycb"
    if not meshes.is_dir():
        pytest.skip(f"YCB meshes not found at {meshes}")
    touching = Synthesizer(MeshLibrary(meshes, texture_size=256), scene=SceneConfig(touching=True), light_shadows=False)
    geometry, recognition = pipelines
    synth, f = frame(touching, 2, 5, ["072-a_toy_airplane", "013_apple"])
    det = recognition.detect(f)
    apple = [o for o in det.objects if o.label == "apple"]
    assert len(apple) == 1 and apple[0].score >= 0.9, [(o.label, o.score) for o in det.objects]
    m = segmentation_metrics(det.labels, synth.mask)
    assert m["merging"] == 0 and m["once"] == 2, m
