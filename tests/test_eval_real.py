"""`geomdet eval-real`: box matching against brute-force oracles, the project's labels against the instance masks
they were made from, and a real frame set scored end to end (skipped only where ../shared/data/real-dev is absent)."""
import itertools
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from geomdet.evaluation.real import (MISSED, Label, LabelError, Prediction, box_iou, evaluate, load_labels, match,
                                     score_frame, shipped_labels, summarise)

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-dev"


@pytest.fixture(scope="module")
def real() -> Path:
    if not (REAL / "posecnn-nv" / "gt.json").exists():
        pytest.skip(f"real-dev frames not found at {REAL}")
    return REAL


def pixel_iou(a, b) -> float:
    """IoU of integer boxes by counting pixels: an oracle independent of the box arithmetic."""
    ma, mb = np.zeros((60, 60), bool), np.zeros((60, 60), bool)
    ma[a[1]:a[3], a[0]:a[2]] = True
    mb[b[1]:b[3], b[0]:b[2]] = True
    union = (ma | mb).sum()
    return (ma & mb).sum() / union if union else 0.0


def random_boxes(rng, n):
    u0, v0 = rng.integers(0, 40, (2, n))
    return np.stack([u0, v0, u0 + rng.integers(1, 20, n), v0 + rng.integers(1, 20, n)], 1)


def test_box_iou_counts_pixels():
    rng = np.random.default_rng(0)
    a, b = random_boxes(rng, 12), random_boxes(rng, 9)
    iou = box_iou(a, b)
    assert iou.shape == (12, 9)
    for i, j in itertools.product(range(12), range(9)):
        assert iou[i, j] == pytest.approx(pixel_iou(a[i], b[j]), abs=1e-12)


def test_match_maximises_total_iou_over_pairs_above_threshold():
    """Against every assignment, enumerated: the Hungarian pairs reach the best total IoU of valid pairs."""
    rng = np.random.default_rng(1)
    for _ in range(40):
        gt = random_boxes(rng, rng.integers(1, 5))
        pred = np.concatenate([gt + rng.integers(-3, 4, gt.shape), random_boxes(rng, rng.integers(0, 3))])
        pred[:, 2:] = np.maximum(pred[:, 2:], pred[:, :2] + 1)
        iou = box_iou(gt, pred)
        pairs = match(gt, pred, 0.5)
        assert all(v >= 0.5 for _, _, v in pairs)
        assert len({g for g, _, _ in pairs}) == len(pairs) == len({p for _, p, _ in pairs})
        best = 0.0
        for perm in itertools.permutations(range(len(pred)), min(len(gt), len(pred))):
            best = max(best, sum(iou[g, p] for g, p in zip(range(len(gt)), perm) if iou[g, p] >= 0.5))
        assert sum(v for _, _, v in pairs) == pytest.approx(best)


def test_score_frame_outcomes_and_ignored_labels():
    labels = [Label("mustard", (0, 0, 10, 10)), Label("unknown", (20, 0, 30, 10)), Label("bowl", (40, 0, 50, 10)),
              Label("mustard", (0, 20, 10, 30), ignore=True)]
    preds = [Prediction([0, 0, 10, 11], "mustard", 0.9), Prediction([20, 0, 30, 10], "soup", 0.7),
             Prediction([0, 20, 10, 30], "mustard", 0.8), Prediction([40, 40, 50, 50], "unknown", 0.1)]
    fs = score_frame("f", labels, preds)
    assert [o["predicted"] for o in fs.objects] == ["mustard", "soup", MISSED]  # the ignored label is not scored
    assert fs.false_positives == [{"box": [40, 40, 50, 50], "label": "unknown", "score": 0.1}]
    s = summarise([fs])
    assert (s["found"], s["objects"], s["known_right"], s["known"], s["unknown_flagged"], s["false_positives"]) == \
        (2, 3, 1, 2, 0, 1)
    assert s["confusion"] == {"mustard": {"mustard": 1}, "unknown": {"soup": 1}, "bowl": {MISSED: 1}}


def test_bad_labels_are_refused_with_the_reason(tmp_path):
    bad = tmp_path / "gt.json"
    bad.write_text(json.dumps({"s": {"f": [{"class": "mug", "box": [5, 5, 2, 9]}]}}))
    with pytest.raises(LabelError, match="u1 > u0"):
        load_labels([bad])
    bad.write_text(json.dumps({"s": {"f": [{"box": [0, 0, 2, 2]}]}}))
    with pytest.raises(LabelError, match="'class'"):
        load_labels([bad])
    with pytest.raises(LabelError, match="two files"):
        load_labels([shipped_labels(), shipped_labels()])


def test_shipped_labels_name_real_classes(real):
    classes = {line.split("|")[1].strip() for line in (real.parent / "ycb" / "CLASSES.md").read_text().splitlines()
               if line.startswith("| ") and not line.startswith("| class") and "---" not in line}
    labels = load_labels([shipped_labels()])
    for set_name, frames in labels.items():
        for frame, rows in frames.items():
            assert (real / set_name / f"{frame}-color.png").exists()
            for lab in rows:
                assert lab.cls == "unknown" or lab.cls in classes, lab


def test_m2t2_labels_are_the_instance_mask_boxes(real):
    """Every m2t2 label box is the bounding box of the frame's object instances (101+) inside it, and every object
    instance is inside a label box."""
    labels = load_labels([shipped_labels()])["m2t2"]
    for frame, rows in labels.items():
        inst = cv2.imread(str(real / "m2t2" / f"{frame}-instances.png"), cv2.IMREAD_UNCHANGED)
        ids = [i for i in np.unique(inst) if i >= 101]
        boxes = {}
        for i in ids:
            ys, xs = np.nonzero(inst == i)
            boxes[i] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        covered = set()
        for lab in rows:
            inside = [i for i, b in boxes.items() if b[0] >= lab.box[0] and b[1] >= lab.box[1]
                      and b[2] <= lab.box[2] and b[3] <= lab.box[3]]
            union = (min(boxes[i][0] for i in inside), min(boxes[i][1] for i in inside),
                     max(boxes[i][2] for i in inside), max(boxes[i][3] for i in inside))
            assert union == lab.box, (frame, lab)
            covered.update(inside)
        assert covered == set(ids), (frame, sorted(set(ids) - covered))


def test_posecnn_frames_scored_against_their_labels(real):
    """The real posecnn-nv set against the shared gt.json + the project's label of 000004: every reported match
    really overlaps its label at IoU >= 0.5 (pixel count), every prediction is a match or a false positive, and
    the counts add up to what the pipeline detected."""
    from geomdet import CameraModel, load_png_pair
    from geomdet.pipeline import Pipeline

    labels = load_labels([real / "posecnn-nv" / "gt.json", shipped_labels()])
    res = evaluate([real / "posecnn-nv"], labels, ["posecnn-nv"], ["default"], progress=False)
    model = res["models"]["default"]
    assert res["unlabelled"] == []
    assert model["total"]["frames"] == 5 and model["total"]["objects"] == 25
    cam = CameraModel.load(real / "posecnn-nv" / "camera.json")
    pipe = Pipeline()
    for fr in model["frames"]:
        name = fr["frame"].split("/")[1]
        det = pipe.detect(load_png_pair(real / "posecnn-nv" / f"{name}-color.png",
                                        real / "posecnn-nv" / f"{name}-depth.png", cam))
        found = [o for o in fr["objects"] if o["predicted"] != MISSED]
        assert len(found) + len(fr["false_positives"]) == len(det.objects)
        for o in found:
            b = [int(x) for x in o["box"]]
            ma = np.zeros((480, 640), bool)
            mb = np.zeros((480, 640), bool)
            ma[b[1]:b[3], b[0]:b[2]] = True
            p = o["pred_box"]
            mb[p[1]:p[3], p[0]:p[2]] = True
            assert (ma & mb).sum() / (ma | mb).sum() >= 0.5
    assert model["total"]["found"] == sum(len([o for o in f["objects"] if o["predicted"] != MISSED])
                                          for f in model["frames"])


@pytest.mark.slow
def test_cli_scores_a_set_writes_overlays_and_exits(real, tmp_path):
    p = subprocess.run([sys.executable, "-m", "geomdet.cli", "eval-real", "--frames", str(real / "single"),
                        "--gt", str(shipped_labels()), "--json", "--overlays", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    total = json.loads(p.stdout)["models"]["default"]["total"]
    assert total["frames"] == 3 and total["objects"] == 3
    for name in ("cheezit", "mustard", "sugar"):
        img = cv2.imread(str(tmp_path / f"single-{name}-default.png"))
        assert img.shape == (480, 2 * 640 + 6, 3)
    p = subprocess.run([sys.executable, "-m", "geomdet.cli", "eval-real", "--frames", str(real / "single"),
                        "--gt", str(shipped_labels()), "--set", "nope"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "no set 'nope'" in p.stderr
