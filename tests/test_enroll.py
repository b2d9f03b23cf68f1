"""`geomdet enroll`: a class added from real views of an object is recognised in a different real frame (real-dev
`single/` and `posecnn-nv` share the mustard bottle), and nothing else takes its name."""
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from geomdet import CameraModel, load_png_pair
from geomdet.evaluation.real import box_iou, load_labels
from geomdet.recognition import Classifier, ModelDirError
from geomdet.recognition.classifier import resolve_model_dir
from geomdet.recognition.enroll import ENROLLED_FILE, read_enrolled, write_enrolled

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-dev"


@pytest.fixture(scope="module")
def real() -> Path:
    if not (REAL / "single" / "mustard-depth.png").exists():
        pytest.skip(f"real-dev frames not found at {REAL}")
    return REAL


@pytest.mark.slow
def test_enrol_the_mustard_from_single_and_find_it_in_posecnn(real, tmp_path):
    model = tmp_path / "effnet"
    shutil.copytree(resolve_model_dir("effnet"), model)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "geomdet.cli", "enroll", "--label", "french_mustard", "--source",
                        str(real / "single"), "--match", "mustard", "--model", str(model)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert time.perf_counter() - t0 < 60
    enrolled = read_enrolled(model)
    assert list(enrolled) == ["french_mustard"] and enrolled["french_mustard"]["views"] == 1

    from geomdet.pipeline import Pipeline

    clf = Classifier.load(model)
    pipe = Pipeline(classifier=clf)
    labels = load_labels([real / "posecnn-nv" / "gt.json"])["posecnn-nv"]
    cam = CameraModel.load(real / "posecnn-nv" / "camera.json")
    named = {}
    for frame in ("000000", "000001", "000003"):
        det = pipe.detect(load_png_pair(real / "posecnn-nv" / f"{frame}-color.png",
                                        real / "posecnn-nv" / f"{frame}-depth.png", cam))
        for o in det.objects:
            iou = box_iou([o.box], [lab.box for lab in labels[frame]])[0]
            truth = labels[frame][int(np.argmax(iou))].ycb if iou.max() >= 0.5 else None
            named.setdefault(o.label, []).append(truth)
    assert named.get("french_mustard") == ["006_mustard_bottle"]  # the one mustard, and nothing else


def test_enrolled_file_round_trip_and_corrupt_files(tmp_path):
    model = tmp_path / "small"
    shutil.copytree(resolve_model_dir("default"), model)
    clf = Classifier.load(model)
    d = clf.scores(np.zeros((1, clf.input_size, clf.input_size, 3), np.float32))["features"].shape[1]
    proto = np.random.default_rng(0).normal(size=d)
    write_enrolled(model, "thing", {"prototype": proto.tolist(), "min_cosine": 0.9, "dims": [[0.1, 0.05, 0.02]],
                                    "views": 3})
    got = read_enrolled(model)["thing"]
    np.testing.assert_allclose(got["prototype"], proto / np.linalg.norm(proto), rtol=1e-6)
    assert Classifier.load(model).enrolled["thing"]["min_cosine"] == 0.9
    (model / ENROLLED_FILE).write_text(json.dumps({"format": "geomdet-enrolled/1", "classes": {"x": {}}}))
    with pytest.raises(ModelDirError, match="enrolment file"):
        Classifier.load(model)


def test_an_enrolled_prototype_renames_only_crops_that_match_it(tmp_path):
    """A prototype made from one crop's own embedding takes that crop (cosine 1) and leaves a crop of another
    image alone when the threshold sits between their cosines."""
    model = tmp_path / "small"
    shutil.copytree(resolve_model_dir("default"), model)
    clf = Classifier.load(model)
    rng = np.random.default_rng(3)
    img = rng.integers(0, 255, (120, 240, 3), dtype=np.uint8)
    img[:, 120:] = np.linspace(0, 255, 120, dtype=np.uint8)[None, :, None]
    boxes = [[0, 0, 120, 120], [120, 0, 240, 120]]
    from geomdet.recognition.preprocess import batch

    feats = clf.scores(batch(img, boxes, clf.input_size)[0])["features"]
    unit = feats / np.linalg.norm(feats, axis=1, keepdims=True)
    between = float(unit[0] @ unit[1])
    write_enrolled(model, "noise_patch", {"prototype": unit[0].tolist(), "min_cosine": (1 + between) / 2,
                                          "dims": [], "views": 1})
    out = Classifier.load(model).classify(img, boxes)
    assert out[0][0] == "noise_patch" and out[0][1] == pytest.approx(1.0, abs=1e-5)
    assert out[1][0] != "noise_patch"
