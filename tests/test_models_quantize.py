"""tools/quantize_model.py: the int8 graph of the shipped effnet against its float original (the oracle), the
folded input normalisation, and the tool's reproducibility by seed."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest

from geomdet.recognition import Classifier
from geomdet.recognition.classifier import resolve_model_dir

REPO = Path(__file__).resolve().parent.parent
TOOL = REPO / "tools" / "quantize_model.py"
MOSD = REPO / "geomdet" / "data" / "mosd"
sys.path.insert(0, str(REPO / "tools"))
import quantize_model  # noqa: E402


def mosd_proposal_crops(size: int, frames: slice) -> np.ndarray:
    """float32 crops (0-255) of the proposals of the bundled mOSD frames (real Kinect photographs), each box grown
    by the paper's 40 % border, as the pipeline hands them to the classifier."""
    from geomdet.camera import CameraModel
    from geomdet.frame import find_frames, load_png_pair
    from geomdet.pipeline import Pipeline
    from geomdet.proposals.objects import grow_boxes
    from geomdet.recognition.preprocess import batch

    camera = CameraModel.load(MOSD / "camera.json")
    pipe = Pipeline()
    out = []
    for _, cp, dp in find_frames(MOSD)[frames]:
        frame = load_png_pair(cp, dp, camera)
        boxes = np.array([o.box for o in pipe.detect(frame).objects], np.int64).reshape(-1, 4)
        images, valid = batch(frame.color, grow_boxes(boxes, 0.4, camera.color.width, camera.color.height).tolist(),
                              size)
        out.append(images[valid])
    return np.concatenate(out)


def test_input_normalisation_is_found_only_where_pixels_are_its_uint8_codes():
    """effnet normalises (x - 127) / 128: its uint8 code with scale 1/128 and zero point 127 is the pixel; the
    small CNN's (x - 127.5) / 127.5 has no integer zero point, so nothing is folded there."""
    eff = onnx.load(str(resolve_model_dir("effnet") / "model.onnx"))
    sub, mul, mean, inv = quantize_model.input_normalisation(eff)
    assert (sub.op_type, mul.op_type, mean, inv) == ("Sub", "Mul", 127, 1 / 128)
    x = np.arange(256, dtype=np.float32)
    assert np.array_equal(np.round((x - mean) * inv / inv + mean), x)  # the code of each pixel is the pixel
    small = onnx.load(str(resolve_model_dir("small") / "model.onnx"))
    assert quantize_model.input_normalisation(small) is None


@pytest.fixture(scope="module")
def quantized(tmp_path_factory):
    """The tool run twice with the same seed, calibrated on the proposals of the first four mOSD frames."""
    tmp = tmp_path_factory.mktemp("q")
    clf = Classifier.load("effnet", threads=1)
    crops = mosd_proposal_crops(clf.input_size, slice(0, 4)).astype(np.uint8)
    for i, img in enumerate(crops):
        d = tmp / "calib" / clf.classes[i % len(clf.classes)]
        d.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / f"{i:03d}.png"), img[..., ::-1])
    outs = []
    for run in ("a", "b"):
        p = subprocess.run([sys.executable, str(TOOL), str(resolve_model_dir("effnet")), "--out", str(tmp / run),
                            "--calib", str(tmp / "calib"), "--count", str(len(crops)), "--seed", "3"],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
        outs.append(tmp / run)
    return clf, outs


@pytest.mark.slow
def test_quantized_effnet_is_int8_reproducible_and_keeps_the_float_answers(quantized):
    import onnxruntime as ort

    float_clf, (a, b) = quantized
    assert (a / "model.onnx").read_bytes() == (b / "model.onnx").read_bytes()  # same seed, same graph
    assert (a / "model.onnx").stat().st_size < 0.4 * (resolve_model_dir("effnet") / "model.onnx").stat().st_size
    g = onnx.load(str(a / "model.onnx")).graph
    assert not any(n.op_type in ("Sub", "Mul") for n in g.node)  # the normalisation is folded into the input code
    q = next(n for n in g.node if n.op_type == "QuantizeLinear")
    assert q.input[0] != "image"  # after the layout transpose; raw pixels with scale 1, zero point 0
    opts = ort.SessionOptions()
    opts.optimized_model_filepath = str(a / "optimized.onnx")
    ort.InferenceSession(str(a / "model.onnx"), opts, providers=["CPUExecutionProvider"])
    ops = [n.op_type for n in onnx.load(str(a / "optimized.onnx")).graph.node]
    assert ops.count("QLinearConv") == 49 and "Conv" not in ops  # every convolution runs in int8

    quant = Classifier.load(a, threads=1)
    assert quant.classes == float_clf.classes and quant.input_size == float_clf.input_size
    assert quant.prototypes is not None and quant.info.training["quantization"]["seed"] == 3
    x = mosd_proposal_crops(float_clf.input_size, slice(4, None))  # other frames than the calibration's
    rf, rq = float_clf.scores(x), quant.scores(x)
    assert set(rq) == set(rf)
    fu = rf["features"] / np.linalg.norm(rf["features"], axis=1, keepdims=True)
    qu = rq["features"] / np.linalg.norm(rq["features"], axis=1, keepdims=True)
    cos = np.sum(fu * qu, axis=1)
    assert np.median(cos) > 0.98 and cos.min() > 0.9
    # mOSD's objects belong to no class; where the float graph's top probability reaches the rule's min_prob
    # (the crops the open-set rule could name), the int8 graph names the same class
    sure = rf["probs"].max(1) >= float_clf.info.open_set.min_prob
    assert sure.sum() >= 5
    assert np.array_equal(rf["probs"].argmax(1)[sure], rq["probs"].argmax(1)[sure])


@pytest.mark.slow
def test_device_path_reads_the_int8_graph_as_dequantized_float_weights(quantized):
    """The GPU path rebuilds a graph's layers from its weights: for the int8 graph they are its int8 codes times
    their per-channel scale, which lie within half a quantization step of the float graph's weights."""
    from geomdet.device_recognition import onnx_params
    from geomdet.recognition.models import arch_layers

    float_clf, (a, _) = quantized
    layers = arch_layers("effnet", len(float_clf.classes))
    pf, protos_f = onnx_params(resolve_model_dir("effnet") / "model.onnx", layers)
    pq, protos_q = onnx_params(a / "model.onnx", layers)
    assert set(pq) == set(pf) and np.array_equal(protos_f, protos_q)
    for name, p in pf.items():
        w, wq = p["w"], pq[name]["w"]
        assert wq.shape == w.shape and wq.dtype == np.float32
        step = np.max(np.abs(w).reshape(-1, w.shape[-1]), axis=0) / 127  # symmetric int8 per output channel
        assert np.all(np.abs(wq - w) <= step / 2 + 1e-6 * (1 + np.abs(w))), name


@pytest.mark.slow
def test_device_path_on_the_int8_default_makes_the_host_decisions():
    """The GPU path runs the int8 default as float layers (dequantized weights, float activations): on the mOSD
    frames' proposals (JAX's default device) it names every crop as onnxruntime's int8 graph does, prototype
    cosines within 0.05 (the activations' quantization is the only difference)."""
    from geomdet import CameraModel, load_png_pair
    from geomdet.device_recognition import DeviceClassifier
    from geomdet.frame import find_frames
    from geomdet.pipeline import Pipeline
    from geomdet.recognition.preprocess import batch

    host = Classifier.load("default", threads=1)
    dev = DeviceClassifier(host)
    cam, pipe, n = CameraModel.load(MOSD / "camera.json"), Pipeline(), 0
    for _, color_path, depth_path in find_frames(MOSD):
        frame = load_png_pair(color_path, depth_path, cam)
        objs = pipe.detect(frame).objects
        crops, ext = [o.crop for o in objs], [o.extent for o in objs]
        images, valid = batch(frame.color, crops, host.input_size)
        ours, _ = dev.scores(frame.color, crops)
        np.testing.assert_allclose(ours["cosine"], host.scores(images[valid])["cosine"], atol=0.05)
        named = [[x[0] for x in c.classify(frame.color, crops, ext)] for c in (dev, host)]
        assert named[0] == named[1]
        n += len(crops)
    assert n >= 10
