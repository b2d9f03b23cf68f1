"""Write a layer tuple + params (see ``layers``) as one ONNX graph, built node by node with ``onnx.helper``.

Graph contract (read by ``classifier``):

- input ``image``: float32 (N, S, S, 3), raw RGB 0..255, already cropped and resized to the model's input size;
  normalisation happens inside the graph;
- output ``probs``: float32 (N, C) softmax; ``features``: float32 (N, D) the embedding fed to the last layer;
  ``cosine``: float32 (N, C) cosine similarity of ``features`` to each class prototype (only when prototypes are
  given; used for open-set rejection).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from .layers import Conv, Dense, Dropout, Flatten, GlobalAvgPool, MaxPool, Normalize, Residual

OPSET = 17
IR_VERSION = 8


class _Builder:
    def __init__(self, params: dict):
        self.params = params
        self.nodes: list = []
        self.inits: list = []
        self.n = 0

    def name(self, base: str) -> str:
        self.n += 1
        return f"{base}_{self.n}"

    def const(self, base: str, value: np.ndarray) -> str:
        name = self.name(base)
        self.inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def node(self, op: str, inputs: list[str], base: str | None = None, **attrs) -> str:
        out = self.name(base or op.lower())
        self.nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        return out

    def act(self, x: str, act: str | None) -> str:
        if act is None:
            return x
        if act == "relu":
            return self.node("Relu", [x])
        if act == "relu6":
            return self.node("Clip", [x, self.const("zero", np.float32(0)), self.const("six", np.float32(6))])
        raise ValueError(f"unknown activation {act!r}")

    def layers(self, layers, x: str, layout: str) -> tuple[str, str]:
        """Emit layers; ``layout`` tracks whether tensor x is NCHW (image) or NC (vector)."""
        for layer in layers:
            if isinstance(layer, Normalize):
                mean = self.const("mean", np.asarray(layer.mean, np.float32).reshape(1, 3, 1, 1))
                inv = self.const("inv_std", (1.0 / np.asarray(layer.std, np.float32)).reshape(1, 3, 1, 1))
                x = self.node("Mul", [self.node("Sub", [x, mean]), inv])
            elif isinstance(layer, Conv):
                p = self.params[layer.name]
                w = np.ascontiguousarray(np.asarray(p["w"], np.float32).transpose(3, 2, 0, 1))  # HWIO -> OIHW
                k = w.shape[2:]
                x = self.node("Conv", [x, self.const(layer.name + ".w", w), self.const(layer.name + ".b",
                              np.asarray(p["b"], np.float32))], base=layer.name.replace(".", "_"),
                              kernel_shape=list(k), strides=[layer.stride] * 2, group=layer.groups,
                              auto_pad="SAME_UPPER")
                x = self.act(x, layer.act)
            elif isinstance(layer, MaxPool):
                x = self.node("MaxPool", [x], kernel_shape=[layer.size] * 2, strides=[layer.size] * 2)
            elif isinstance(layer, GlobalAvgPool):
                x = self.node("Flatten", [self.node("GlobalAveragePool", [x])], axis=1)
                layout = "NC"
            elif isinstance(layer, Flatten):
                x = self.node("Flatten", [self.node("Transpose", [x], perm=[0, 2, 3, 1])], axis=1)
                layout = "NC"
            elif isinstance(layer, Dense):
                p = self.params[layer.name]
                x = self.node("Gemm", [x, self.const(layer.name + ".w", np.asarray(p["w"], np.float32)),
                                       self.const(layer.name + ".b", np.asarray(p["b"], np.float32))],
                              base=layer.name.replace(".", "_"))
                x = self.act(x, layer.act)
            elif isinstance(layer, Dropout):
                continue
            elif isinstance(layer, Residual):
                y, _ = self.layers(layer.body, x, layout)
                x = self.node("Add", [x, y])
            else:
                raise TypeError(f"cannot export layer {layer!r}")
        return x, layout


def build_model(layers: tuple, params: dict, input_size: int, prototypes: np.ndarray | None = None,
                doc: str = "") -> onnx.ModelProto:
    """ONNX model of ``layers`` (must end in a Dense layer) for (N, input_size, input_size, 3) raw RGB input.

    prototypes: optional (C, D) unit class prototypes in feature space; adds the ``cosine`` output.
    """
    if not layers or not isinstance(layers[-1], Dense):
        raise ValueError("the model's last layer must be Dense (the classifier)")
    b = _Builder(params)
    x = b.node("Transpose", ["image"], perm=[0, 3, 1, 2])
    feats, _ = b.layers(layers[:-1], x, "NCHW")
    logits, _ = b.layers(layers[-1:], feats, "NC")
    b.nodes.append(helper.make_node("Softmax", [logits], ["probs"], name="probs", axis=1))
    b.nodes.append(helper.make_node("Identity", [feats], ["features"], name="features"))
    n_classes = int(np.asarray(params[layers[-1].name]["b"]).shape[0])
    dim = int(np.asarray(params[layers[-1].name]["w"]).shape[0])
    outputs = [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["N", n_classes]),
               helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", dim])]
    if prototypes is not None:
        protos = np.asarray(prototypes, np.float32)
        if protos.shape != (n_classes, dim):
            raise ValueError(f"prototypes must be ({n_classes}, {dim}), got {protos.shape}")
        sq = b.node("ReduceSumSquare", [feats], keepdims=1, axes=[1])  # axes is an attribute up to opset 17
        norm = b.node("Sqrt", [b.node("Max", [sq, b.const("eps", np.float32(1e-12))])])
        unit = b.node("Div", [feats, norm])
        b.nodes.append(helper.make_node("MatMul", [unit, b.const("prototypes_t", protos.T.copy())], ["cosine"],
                                        name="cosine"))
        outputs.append(helper.make_tensor_value_info("cosine", TensorProto.FLOAT, ["N", n_classes]))
    graph = helper.make_graph(
        b.nodes, "geomdet_classifier",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", input_size, input_size, 3])],
        outputs, initializer=b.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="geomdet",
                              doc_string=doc)
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    return model


def save_model(model: onnx.ModelProto, path: str | Path) -> None:
    """Write the model to one file (weights embedded)."""
    onnx.save_model(model, str(path))
