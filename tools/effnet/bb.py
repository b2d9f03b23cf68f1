"""ORT backbone (EfficientNet-Lite0 up to pooled 1280-d features) for fast feature extraction on CPU."""
import workdirs  # noqa: F401 (puts the repository on sys.path)

import sys
import numpy as np
import onnx
from onnx import TensorProto, helper
from geomdet.recognition.onnx_export import _Builder, OPSET, IR_VERSION
from geomdet.recognition import models

def backbone_onnx(size, params=None, path=None):
    if params is None:
        params, _ = models.load_lite0()
    layers = models.lite0_backbone_layers()
    b = _Builder(params)
    x = b.node("Transpose", ["image"], perm=[0, 3, 1, 2])
    feats, _ = b.layers(layers, x, "NCHW")
    b.nodes.append(helper.make_node("Identity", [feats], ["features"], name="features"))
    g = helper.make_graph(b.nodes, "bb", [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", size, size, 3])],
                          [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", 1280])], initializer=b.inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)]); m.ir_version = IR_VERSION
    return m

def session(size, params=None, threads=2):
    import onnxruntime as ort
    o = ort.SessionOptions(); o.intra_op_num_threads = threads; o.log_severity_level = 3
    return ort.InferenceSession(backbone_onnx(size, params).SerializeToString(), o, providers=["CPUExecutionProvider"])

def feats(sess, x, bs=64):
    out = []
    for i in range(0, len(x), bs):
        out.append(sess.run(["features"], {"image": np.ascontiguousarray(x[i:i+bs], np.float32)})[0])
    return np.concatenate(out) if out else np.zeros((0, 1280), np.float32)
