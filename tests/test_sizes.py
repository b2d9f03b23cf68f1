"""Pose-free sizes of the open-set gate: box sides against constructed boxes and Open3D, the tolerance test, and
its calibration against the share of views it must accept."""
from pathlib import Path

import numpy as np
import pytest

from geomdet.recognition.classifier import size_fit
from geomdet.recognition.modelfile import OpenSetRule
from geomdet.recognition.sizes import VOXEL, box_dims, calibrate, fits, mesh_dims, sorted_dims

YCB = Path(__file__).resolve().parents[2] / "shared" / "data" / "ycb"


def rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


@pytest.mark.parametrize("seed", range(4))
def test_box_dims_of_a_turned_box_are_its_sides(seed):
    rng = np.random.default_rng(seed)
    sides = np.array([0.21, 0.16, 0.07])
    pts = (rng.uniform(-0.5, 0.5, (4000, 3)) * sides) @ rotation(rng).T + rng.normal(size=3)
    assert box_dims(pts) == pytest.approx(tuple(sides), abs=0.01)


def test_mesh_dims_agree_with_open3d_oriented_box():
    o3d = pytest.importorskip("open3d")
    if not (YCB / "003_cracker_box" / "textured.obj").exists():
        pytest.skip(f"YCB meshes not found at {YCB}")
    for name in ("003_cracker_box", "006_mustard_bottle", "036_wood_block"):
        mesh = o3d.io.read_triangle_mesh(str(YCB / name / "textured.obj"))
        obb = mesh.get_minimal_oriented_bounding_box()
        ours = mesh_dims(YCB / name)
        theirs = sorted_dims(obb.extent)
        assert ours == pytest.approx(theirs, rel=0.08), name


def test_fits_ignores_the_resting_face_and_honours_both_tolerances():
    dims = (0.20, 0.10, 0.05)
    assert fits((0.05, 0.20, 0.10), dims, 0.0, 0.0)  # lying on its side: same sides
    assert fits((0.2 + VOXEL, 0.1, 0.05), dims, 0.0, 0.0)
    assert not fits((0.2 + VOXEL + 1e-4, 0.1, 0.05), dims, 0.0, 0.0)
    assert fits((0.26 + VOXEL, 0.1, 0.05), dims, 0.0, 0.3)
    assert not fits((0.27 + VOXEL, 0.1, 0.05), dims, 0.0, 0.3)
    assert fits((0.2, 0.1, 0.025 - VOXEL), dims, 0.5, 0.0)  # a partial view: half the depth
    assert not fits((0.2, 0.1, 0.024 - VOXEL), dims, 0.5, 0.0)
    assert fits((0.1501, 0.1, 0.05), dims, (0.2, 0.0, 0.0), 0.0)  # per sorted side, largest first
    assert not fits((0.1499, 0.1, 0.05), dims, (0.2, 0.0, 0.0), 0.0)
    assert not fits((0.15, 0.1, 0.05), dims, (0.0, 0.5, 0.5), 0.0)
    assert fits((0.1901, 0.0401, 0.0151), dims, (0.0, 0.5, 0.5), 0.0)


def test_size_fit_uses_dims_where_given_and_ranges_elsewhere():
    rule = OpenSetRule(extent_margin=0.0, extents={"a": ((0.1, 0.1, 0.1), (0.2, 0.2, 0.2)),
                                                   "b": ((0.1, 0.1, 0.1), (0.2, 0.2, 0.2))},
                       dims={"b": ((0.3, 0.1, 0.05),)}, size_tolerance=(0.1, 0.1))
    fit = size_fit(["a", "b", "c"], rule, (0.05, 0.1, 0.3))  # b lying down: only b's pose-free test accepts it
    assert fit.tolist() == [False, True, True]


@pytest.mark.parametrize("accept", [0.8, 0.9, 1.0])
def test_calibrate_accepts_the_share_asked_with_the_least_growth(accept):
    rng = np.random.default_rng(1)
    true = [sorted_dims(rng.uniform(0.05, 0.25, 3)) for _ in range(40)]
    measured = [tuple(t * rng.uniform(0.7, 1.25, 3)) for t in true]
    shrink, grow = calibrate(measured, true, accept, shrink=0.4)
    ok = np.mean([fits(m, t, shrink, grow) for m, t in zip(measured, true)])
    assert ok >= accept
    assert np.mean([fits(m, t, shrink, grow - 1e-6) for m, t in zip(measured, true)]) < accept
    s2, g2 = calibrate(measured, true, accept)  # both fitted: no wider a band
    assert np.mean([fits(m, t, s2, g2) for m, t in zip(measured, true)]) >= accept
    assert s2 + g2 <= shrink + grow + 1e-9


REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-dev"


@pytest.mark.slow
def test_calibrate_cli_writes_a_loadable_rule_that_accepts_the_real_views(tmp_path):
    """`geomdet calibrate` on the real posecnn-nv frames: the written rule holds every class's mesh sizes, and
    its tolerance lets at least the asked share of the real views it was fitted on through the size gate."""
    import json
    import subprocess
    import sys

    from geomdet.evaluation.real import shipped_labels
    from geomdet.recognition import Classifier

    if not (REAL / "posecnn-nv" / "gt.json").exists():
        pytest.skip(f"real-dev frames not found at {REAL}")
    out = tmp_path / "m"
    p = subprocess.run([sys.executable, "-m", "geomdet.cli", "calibrate", "--model", "default", "--out", str(out),
                        "--frames", str(REAL / "posecnn-nv"), "--gt", str(REAL / "posecnn-nv" / "gt.json"),
                        "--gt", str(shipped_labels()), "--accept", "0.9"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout)
    clf = Classifier.load(out)
    rule = clf.info.open_set
    assert set(rule.dims) == set(clf.classes)
    assert rule.size_tolerance[0] == (0.2, 0.5, 0.5) and rule.size_tolerance[1] == pytest.approx(report["grow"], abs=1e-4)
    # the fit uses the known views whose proposal is the object alone (box IoU >= min_iou with its label) and
    # whose mesh is its class's: counted here from the views themselves, by the documented criterion
    from geomdet.evaluation.real import load_labels
    from geomdet.recognition.calibrate import DEFAULT_YCB, class_meshes, real_views, ycb_number

    by_number = {ycb_number(m): c for c, ms in class_meshes(Path(DEFAULT_YCB)).items() for m in ms}
    views = real_views([REAL / "posecnn-nv"], load_labels([REAL / "posecnn-nv" / "gt.json", shipped_labels()]),
                       ["posecnn-nv"], "default")
    known = [v for v in views if v["class"] in clf.classes]
    alone = [v for v in known if v["iou"] >= report["min_iou"] and by_number.get(ycb_number(v["ycb"])) == v["class"]]
    assert report["known_views"] == len(known) and report["fit_views"] == len(alone) >= 10
    assert 1 - report["size_false_reject"] >= 0.9


def test_leave_one_out_fits_on_the_other_sets_and_scores_the_held_out_one():
    """Two sets of views of one class, measured 10 % and 50 % too large: each set is scored with the tolerance
    that sizes.calibrate fits on the other set alone, so the 10 % set passes and the 50 % set is rejected."""
    from geomdet.evaluation.real import Label
    from geomdet.recognition.calibrate import leave_one_out

    true = (0.19, 0.09, 0.06)
    classes = ("mustard", "pear")
    probs = np.array([0.9, 0.1])
    views, labels = [], {}
    for name, scale in (("a", 1.1), ("b", 1.5)):
        for k in range(5):
            ext = [x * scale * (1 + 0.01 * k) + VOXEL for x in true]
            views.append({"frame": f"{name}/{k}", "class": "mustard", "ycb": "006_mustard_bottle", "extent": ext,
                          "iou": 0.9, "probs": probs, "cosine": None})
            labels.setdefault(name, {})[str(k)] = [Label("mustard", (0, 0, 10, 10), "006_mustard_bottle")]
        views.append({"frame": f"{name}/0", "class": "unknown", "ycb": "none", "extent": [0.5, 0.4, 0.3],
                      "iou": 0.9, "probs": probs, "cosine": None})
        labels[name]["0"].append(Label("unknown", (20, 20, 30, 30), "none"))
        labels[name]["0"].append(Label("pear", (40, 40, 50, 50), "011_pear"))  # labelled, never found
    rule = OpenSetRule(0.5, -1.0, 0.01, {}, {}, {"mustard": [true], "pear": [(0.1, 0.07, 0.07)]},
                       ((0.2, 0.5, 0.5), 0.0))
    out = leave_one_out(views, labels, classes, rule, rule.dims, {"006": true}, {"006": "mustard"}, 1.0,
                        (0.2, 0.5, 0.5), 0.8)
    for held, other in (("a", "b"), ("b", "a")):
        fit = [v for v in views if v["frame"].startswith(other) and v["class"] == "mustard"]
        _, grow = calibrate([v["extent"] for v in fit], [true] * len(fit), 1.0, (0.2, 0.5, 0.5))
        assert out[held]["grow"] == pytest.approx(grow, abs=1e-4)
    assert out["a"]["named_right"] == 5 and out["a"]["size_false_reject"] == 0
    assert out["b"]["named_right"] == 0 and out["b"]["size_false_reject"] == 1
    assert out["a"]["nonclass_flagged"] == out["b"]["nonclass_flagged"] == 1  # half a metre: no class that size
    assert out["all"] == {"known_objects": 12, "nonclass_objects": 2, "known_views": 10, "named_right": 5,
                          "nonclass_views": 2, "nonclass_flagged": 2}


@pytest.mark.slow
def test_calibrate_cli_leave_one_out_fits_each_set_on_the_others(tmp_path):
    """`geomdet calibrate --leave-one-out` on posecnn-nv + single: the tolerance it reports for held-out `single`
    is the one a plain calibration on posecnn-nv alone fits, and each set's counts are its labelled objects."""
    import json
    import subprocess
    import sys

    from geomdet.evaluation.real import load_labels, shipped_labels

    if not (REAL / "posecnn-nv" / "gt.json").exists():
        pytest.skip(f"real-dev frames not found at {REAL}")
    gts = ["--gt", str(REAL / "posecnn-nv" / "gt.json"), "--gt", str(shipped_labels())]

    def calibrate_cli(*args):
        p = subprocess.run([sys.executable, "-m", "geomdet.cli", "calibrate", "--model", "effnet", "--out",
                            str(tmp_path / "m"), *gts, *args], capture_output=True, text=True, timeout=400)
        assert p.returncode == 0, p.stderr
        return json.loads(p.stdout)

    alone = calibrate_cli("--frames", str(REAL / "posecnn-nv"))
    both = calibrate_cli("--frames", str(REAL / "posecnn-nv"), "--frames", str(REAL / "single"), "--leave-one-out")
    loo = both["leave_one_out"]
    assert loo["single"]["grow"] == pytest.approx(alone["grow"], abs=1e-4)
    labels = load_labels([REAL / "posecnn-nv" / "gt.json", shipped_labels()])
    for name in ("posecnn-nv", "single"):
        objs = [o for rows in labels[name].values() for o in rows if not o.ignore]
        assert loo[name]["nonclass_objects"] == sum(o.cls == "unknown" for o in objs)
        assert loo[name]["known_objects"] + loo[name]["nonclass_objects"] == len(objs)
        assert loo[name]["named_right"] <= loo[name]["known_views"] <= loo[name]["known_objects"]
