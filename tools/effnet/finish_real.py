"""Fine-tuned params (ft_gpu.py's TAG_a/_b.npz) + the pack -> a model directory: ONNX with class prototypes,
size ranges from the crops' extents, min_cosine = 1 % quantile of the held-out crops (clean + 3 CAMERA-augmented
views). Then `geomdet calibrate` adds the pose-free size gate calibrated on real frames.

    python tools/effnet/finish_real.py PACK PARAMS_DIR TAG OUT_MODEL_DIR
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
import cv2
import numpy as np
import onnxruntime as ort

from geomdet.recognition import models
from geomdet.recognition.augment import CAMERA, augment
from geomdet.recognition.classifier import Classifier, gate
from geomdet.recognition.modelfile import ModelInfo, OpenSetRule, write
from geomdet.recognition.onnx_export import build_model
from geomdet.recognition.train import calibrate, cosines, prototypes

pack, src, tag, out = sys.argv[1:5]
flat = {}
for part in "ab":
    z = np.load(f"{src}/{tag}_{part}.npz")
    flat.update({k: z[k] for k in z.files})
params = {}
for k, v in flat.items():
    n, kk = k.split("/")
    params.setdefault(n, {})[kk] = v
d = np.load(f"{pack}/data.npz")
jpg, off = d["jpg"], d["off"]
imgs = np.stack([cv2.cvtColor(cv2.imdecode(jpg[off[i]:off[i + 1]], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                 for i in range(len(off) - 1)])
lab, grp, classes, ext = d["label"], d["group"], list(d["classes"]), d["ext"]
C, S = len(classes), 128
layers = models.lite0_backbone_layers() + models.effnet_head_layers(C)
tmp = build_model(layers, params, S, np.zeros((C, 256), np.float32))
o = ort.SessionOptions()
o.intra_op_num_threads = 2
o.log_severity_level = 3
sess = ort.InferenceSession(tmp.SerializeToString(), o, providers=["CPUExecutionProvider"])


def run(x):
    P, F = [], []
    for i in range(0, len(x), 64):
        p, f = sess.run(["probs", "features"], {"image": np.ascontiguousarray(x[i:i + 64], np.float32)})
        P.append(p)
        F.append(f)
    return np.concatenate(P), np.concatenate(F)


tr, va = np.flatnonzero(grp == 0), np.flatnonzero(grp == 1)
_, f_tr = run(imgs[tr].astype(np.float32))
protos = prototypes(f_tr, lab[tr], C)
ranges = {}
for c, name in enumerate(classes):
    e = np.array([sorted(x[:2], reverse=True) + [x[2]] for x in ext[tr][lab[tr] == c]])
    ranges[name] = (tuple(np.percentile(e, 1, 0)), tuple(np.percentile(e, 99, 0)))
rule = OpenSetRule(extent_margin=0.01, extents=ranges)
rng = np.random.default_rng(1)
Pc, Cc, Ec = [], [], []
for v in range(4):
    x = imgs[va].astype(np.float32) if v == 0 else augment(imgs[va], rng, CAMERA)
    p, f = run(x)
    Pc.append(p)
    Cc.append(cosines(f, protos))
    Ec += [list(e) for e in ext[va]]
P, Cs = np.concatenate(Pc), np.concatenate(Cc)
min_cos = calibrate(gate(classes, rule, P, Ec), Cs, 0.01)
rule = OpenSetRule(0.5, min_cos, 0.01, ranges)
pv, _ = run(imgs[va].astype(np.float32))
rep = {"arch": "effnet", "recipe": f"tools/effnet: pack_real + ft_gpu AUG=camera ({tag}) + finish_real",
       "min_cosine": float(min_cos), "val_acc": float((pv.argmax(1) == lab[va]).mean())}
print(rep)
model = build_model(layers, params, S, protos, doc=f"geomdet effnet classifier (fine-tuned); classes: {', '.join(classes)}")
info = ModelInfo("effnet", tuple(classes), S, 0.4, tuple(float(x) for x in models.LITE0_MEAN),
                 tuple(float(x) for x in models.LITE0_STD), rule, training=rep)
write(out, info, model.SerializeToString())
Classifier.load(out, threads=2)
