"""CPU fallback: cache activations before block FROM with ORT, fine-tune the tail + head in JAX."""
from workdirs import PACK, WORK  # also puts the repository on sys.path

import sys, pickle, time
import numpy as np, cv2, jax
from dataclasses import replace
import onnx, onnxruntime as ort
from onnx import TensorProto, helper
from geomdet.recognition import models
from geomdet.recognition.layers import Conv
from geomdet.recognition.onnx_export import _Builder, OPSET, IR_VERSION
from geomdet.recognition.train import fit, TrainConfig
from geomdet.recognition.augment import augment, AugmentConfig
from tqdm import tqdm
FROM = sys.argv[1]; VIEWS = int(sys.argv[2]); TAG = sys.argv[3]
d = np.load(f"{PACK}/data.npz"); jpg, off = d["jpg"], d["off"]
imgs = np.stack([cv2.cvtColor(cv2.imdecode(jpg[off[i]:off[i + 1]], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for i in range(len(off) - 1)])
lab, grp, classes = d["label"].astype(np.int32), d["group"], list(d["classes"])
tr = np.flatnonzero((grp == 0) | (grp == 2)); ho = np.flatnonzero(grp == 3)
bbp, _ = models.load_lite0()
L = models.lite0_backbone_layers()
cut = next(i for i, l in enumerate(L) if isinstance(l, Conv) and l.name.startswith(FROM + "."))
pre, tail = L[:cut], L[cut:]
b = _Builder(bbp); x = b.node("Transpose", ["image"], perm=[0, 3, 1, 2]); a, _ = b.layers(pre, x, "NCHW")
b.nodes.append(helper.make_node("Transpose", [a], ["act"], perm=[0, 2, 3, 1]))
g = helper.make_graph(b.nodes, "pre", [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 128, 128, 3])],
                      [helper.make_tensor_value_info("act", TensorProto.FLOAT, None)], initializer=b.inits)
m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)]); m.ir_version = IR_VERSION
o = ort.SessionOptions(); o.intra_op_num_threads = 2; o.log_severity_level = 3
sess = ort.InferenceSession(m.SerializeToString(), o, providers=["CPUExecutionProvider"])
def acts(x):
    return np.concatenate([sess.run(["act"], {"image": np.ascontiguousarray(x[i:i+64], np.float32)})[0] for i in range(0, len(x), 64)])
rng = np.random.default_rng(0); aug = AugmentConfig()
X, Y = [acts(imgs[tr].astype(np.float32)).astype(np.float16)], [lab[tr]]
for v in tqdm(range(VIEWS), desc="activations"):
    X.append(acts(augment(imgs[tr], rng, aug)).astype(np.float16)); Y.append(lab[tr])
X = np.concatenate(X); Y = np.concatenate(Y); Xh = acts(imgs[ho].astype(np.float32))
print("acts", X.shape, flush=True)
C = len(classes)
hl = models.effnet_head_layers(C)
h0 = pickle.load(open(WORK + "/head_c8.pkl", "rb"))["hp"]
names = {l.name for l in tail if isinstance(l, Conv)}
params = {**{k: v for k, v in bbp.items() if k in names}, **h0}
cfg = TrainConfig(arch="effnet", lr=3e-4, epochs=12, patience=4, batch_size=128)
class F16:  # fit indexes x_train[idx]; hand it float32 batches
    def __init__(s, a): s.a = a
    def __len__(s): return len(s.a)
    def __getitem__(s, i): return s.a[i].astype(np.float32)
p, hist, be = fit(tail + hl, params, F16(X), Y, Xh, lab[ho], cfg, desc="fine-tune " + FROM)
print("best", be, hist[-3:], flush=True)
full = {**bbp, **jax.tree_util.tree_map(np.asarray, p)}
flat = {f"{k}/{kk}": np.asarray(v, np.float32) for k, dd in full.items() for kk, v in dd.items()}
ks = list(flat); h = len(ks) // 2
np.savez(f"{WORK}/{TAG}_a.npz", **{k: flat[k] for k in ks[:h]}); np.savez(f"{WORK}/{TAG}_b.npz", **{k: flat[k] for k in ks[h:]})
