"""Static int8 quantization of a model directory's ONNX graph (onnxruntime.quantization), seeded and reproducible.

    python tools/quantize_model.py geomdet/models/effnet --out models/effnet-int8 \
        --calib /tmp/i13/crops /tmp/i13/crops_clutter --count 320 --seed 0

Writes OUT/model.onnx (int8 weights, per output channel; uint8 activations with ranges calibrated on --count
crops drawn evenly over the classes of the --calib crop sets, read and resized exactly as the classifier does at
run time: PNG -> RGB -> `preprocess.resize` to the input size -> float32 0-255), and copies labels.json (with a
``training.quantization`` record of how) and prototypes.npz, which should then be refitted on the int8 graph
(tools/fit_prototypes.py). The graph keeps its inputs and outputs (``probs``, ``features``, ``cosine``); the
open-set head (cosine to the class means) stays float; an input normalisation ``(x - m) * s`` with one integer m
is folded into the input's uint8 code (the code of a pixel is the pixel), otherwise it stays float.
--input-size re-declares the graph's input side in pixels (the convolutions and the global pool take any size).
Crop sets: DATASET/CLASS/*.png (geomdet collect); a folder named `unknown` is skipped.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from geomdet.recognition import modelfile
from geomdet.recognition.preprocess import resize
from geomdet.recognition.prototypes import PROTOTYPES_FILE

FLOAT_OPS = ("Transpose", "Sub", "Mul",  # the input normalisation
             "ReduceSumSquare", "Max", "Sqrt", "Div", "MatMul", "Softmax", "Identity")  # the open-set head


def calibration_files(roots, classes, count: int, seed: int) -> list[Path]:
    """``count`` crop PNGs drawn without replacement, round robin over the classes (seeded), from every root."""
    rng = np.random.default_rng(seed)
    per_class = []
    for name in classes:
        files = sorted(f for root in roots for f in (Path(root) / name).glob("*.png"))
        per_class.append([files[i] for i in rng.permutation(len(files))])
    if not any(per_class):
        raise SystemExit(f"no crops of the model's classes under {', '.join(map(str, roots))}")
    out, i = [], 0
    while len(out) < count and any(i < len(f) for f in per_class):
        out += [f[i] for f in per_class if i < len(f)]
        i += 1
    return out[:count]


def read_crops(files, size: int) -> np.ndarray:
    """float32 (N, size, size, 3) RGB 0-255, prepared as `preprocess.batch` prepares crops at run time."""
    out = np.zeros((len(files), size, size, 3), np.float32)
    for i, f in enumerate(tqdm(files, desc="calibration crops", file=sys.stderr, leave=False)):
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise OSError(f"cannot read {f}")
        out[i] = resize(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), size)
    return out


class CropReader:
    """onnxruntime CalibrationDataReader over prepared crops, ``batch`` at a time."""

    def __init__(self, images: np.ndarray, batch: int = 16):
        self.images, self.batch, self.i = images, batch, 0

    def get_next(self):
        if self.i >= len(self.images):
            return None
        x = self.images[self.i:self.i + self.batch]
        self.i += self.batch
        return {"image": np.ascontiguousarray(x)}

    def rewind(self):
        self.i = 0


def with_input_size(model, size: int):
    """The graph with its input re-declared as (N, size, size, 3) and stale inner shapes dropped."""
    dims = model.graph.input[0].type.tensor_type.shape.dim
    dims[1].dim_value = dims[2].dim_value = size
    del model.graph.value_info[:]
    return model


def input_normalisation(model):
    """(Sub node, Mul node, mean, inv_std) of the graph's input normalisation ``(image - mean) * inv_std`` when
    mean is one integer pixel value and inv_std one positive number for all channels, else None. Then a uint8 code
    of the normalised image with scale inv_std and zero point mean is the raw pixel itself: the quantized graph can
    take the pixels as they are, and the float Sub and Mul (slow broadcasts over a last axis of 3) go."""
    from onnx import numpy_helper

    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    by_input = {}
    for n in model.graph.node:
        for i in n.input:
            by_input.setdefault(i, []).append(n)
    t = next((n for n in by_input.get(model.graph.input[0].name, []) if n.op_type == "Transpose"), None)
    sub = next((n for n in by_input.get(t.output[0], []) if n.op_type == "Sub"), None) if t else None
    mul = next((n for n in by_input.get(sub.output[0], []) if n.op_type == "Mul"), None) if sub else None
    if mul is None or sub.input[1] not in inits or mul.input[1] not in inits:
        return None
    mean, inv = np.unique(inits[sub.input[1]]), np.unique(inits[mul.input[1]])
    if len(mean) != 1 or len(inv) != 1 or mean[0] != round(mean[0]) or not 0 <= mean[0] <= 255 or inv[0] <= 0:
        return None
    return sub, mul, int(mean[0]), float(inv[0])


def fold_normalisation(path: Path, sub_out: str, norm_out: str) -> None:
    """Rewrite the quantized graph at ``path`` so the QuantizeLinear of the normalised image (``norm_out``, whose
    scale and zero point were set to inv_std and mean) quantizes the raw transposed pixels with scale 1 and zero
    point 0, the same uint8 codes; the Sub and Mul are removed."""
    import onnx
    from onnx import TensorProto, helper

    model = onnx.load(str(path))
    g = model.graph
    q = next(n for n in g.node if n.op_type == "QuantizeLinear" and n.input[0] == norm_out)
    sub = next(n for n in g.node if n.output[0] == sub_out)
    mul = next(n for n in g.node if n.output[0] == norm_out)
    g.initializer.extend([helper.make_tensor("pixel_scale", TensorProto.FLOAT, [], [1.0]),
                          helper.make_tensor("pixel_zero_point", TensorProto.UINT8, [], [0])])
    q.input[:] = [sub.input[0], "pixel_scale", "pixel_zero_point"]
    g.node.remove(sub)
    g.node.remove(mul)
    dead = {sub.input[1], mul.input[1]} - {i for n in g.node for i in n.input}
    for t in [t for t in g.initializer if t.name in dead]:
        g.initializer.remove(t)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def excluded_nodes(model, exclude: set[str]) -> list[str]:
    """Names of the nodes kept float: the input normalisation (folded away later where it can be) and the open-set
    head always; 'stem' (the first convolution) and 'head' (the 1x1 head convolution and the dense layers) on
    request."""
    names = [n.name for n in model.graph.node if n.op_type in FLOAT_OPS]
    convs = [n for n in model.graph.node if n.op_type == "Conv"]
    if "stem" in exclude and convs:
        names.append(convs[0].name)
    if "head" in exclude:
        names += [n.name for n in model.graph.node if n.op_type == "Gemm"]
        names += [n.name for n in convs if n.input[1].startswith("head.")]
    return names


def quantize(src: Path, out: Path, images: np.ndarray, fmt: str, method: str, exclude: set[str],
             preprocess: bool, input_size: int | None) -> dict:
    """Write the int8 graph of src/model.onnx to out/model.onnx; return the record kept in labels.json."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    model = onnx.load(str(src / modelfile.MODEL_FILE))
    if input_size:
        model = with_input_size(model, input_size)
    # nodes without names cannot be excluded by name; the float head is found by op type
    for i, n in enumerate(model.graph.node):
        n.name = n.name or f"{n.op_type.lower()}_{i}"
    nodes_to_exclude = excluded_nodes(model, exclude)
    norm = input_normalisation(model) if "stem" not in exclude else None
    overrides = {}
    if norm:
        sub, mul, mean, inv = norm
        overrides[mul.output[0]] = [{"scale": np.array(inv, np.float32), "zero_point": np.array(mean, np.uint8)}]
    with tempfile.TemporaryDirectory() as tmp:
        fp = Path(tmp) / "float.onnx"
        onnx.save(model, str(fp))
        if preprocess:
            pp = Path(tmp) / "pre.onnx"
            quant_pre_process(str(fp), str(pp), skip_symbolic_shape=True)
            fp = pp
        calib = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
                 "entropy": CalibrationMethod.Entropy}[method]
        quantize_static(str(fp), str(out / modelfile.MODEL_FILE), CropReader(images),
                        quant_format=QuantFormat.QDQ if fmt == "qdq" else QuantFormat.QOperator,
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        nodes_to_exclude=nodes_to_exclude, calibrate_method=calib,
                        extra_options={"CalibPercentile": 99.99, "TensorQuantOverrides": overrides})
        if norm:
            fold_normalisation(out / modelfile.MODEL_FILE, sub.output[0], mul.output[0])
    import onnxruntime

    return {"tool": "tools/quantize_model.py", "onnxruntime": onnxruntime.__version__, "format": fmt,
            "calibration": method, "weights": "int8 per channel", "activations": "uint8",
            "calibration_crops": int(len(images)),
            "input": "raw pixels as uint8 codes (normalisation folded)" if norm else "float normalisation",
            "float_nodes": sorted(exclude) + ["open-set head"],
            "pre_process": preprocess, "from": str(src)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="float model directory (read)")
    ap.add_argument("--out", type=Path, required=True, help="int8 model directory (written)")
    ap.add_argument("--calib", nargs="+", required=True, help="crop sets the activation ranges are calibrated on")
    ap.add_argument("--count", type=int, default=320, help="calibration crops (default 320)")
    ap.add_argument("--format", choices=("qdq", "qoperator"), default="qdq")
    ap.add_argument("--method", choices=("minmax", "percentile", "entropy"), default="minmax")
    ap.add_argument("--exclude", nargs="*", default=[], choices=("stem", "head"),
                    help="keep the first convolution / the head (1x1 head conv + dense layers) float")
    ap.add_argument("--no-pre-process", action="store_true", help="skip onnxruntime's shape inference + "
                    "graph optimisation before quantizing")
    ap.add_argument("--input-size", type=int, help="re-declare the input side in pixels (default: the model's)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    info, _ = modelfile.read(a.model)
    size = a.input_size or info.input_size
    images = read_crops(calibration_files(a.calib, info.classes, a.count, a.seed), size)
    a.out.mkdir(parents=True, exist_ok=True)
    record = quantize(a.model, a.out, images, a.format, a.method, set(a.exclude), not a.no_pre_process,
                      a.input_size)
    record["seed"] = a.seed
    raw = json.loads((a.model / modelfile.LABELS_FILE).read_text())
    raw["input_size"] = size
    raw.setdefault("training", {})["quantization"] = record
    (a.out / modelfile.LABELS_FILE).write_text(json.dumps(raw, indent=1) + "\n")
    if (a.model / PROTOTYPES_FILE).is_file():
        shutil.copyfile(a.model / PROTOTYPES_FILE, a.out / PROTOTYPES_FILE)
    mb = (a.out / modelfile.MODEL_FILE).stat().st_size / 1e6
    print(f"{a.out / modelfile.MODEL_FILE}: {mb:.1f} MB, {a.format} {a.method}, {len(images)} calibration crops, "
          f"float: {', '.join(record['float_nodes'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
