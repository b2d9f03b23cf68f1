"""Fine-tuned params (npz from ft.py) -> model dir: ONNX, prototypes, open-set calibration; then dev evals."""
from workdirs import CROPS, PACK, WORK  # also puts the repository on sys.path

import sys, json
import numpy as np, cv2
from dataclasses import replace
import onnxruntime as ort
from geomdet.recognition import models
from geomdet.recognition.onnx_export import build_model
from geomdet.recognition.train import prototypes, cosines, softmax, calibrate, calibrate_per_class, extent_ranges, _extent_of
import os
from geomdet.recognition.modelfile import OpenSetRule, ModelInfo, write
from geomdet.recognition.classifier import gate, decide, Classifier
from geomdet.recognition.dataset import scan, split
from geomdet.recognition.augment import augment, AugmentConfig
import ceval

src, tag, out = sys.argv[1], sys.argv[2], sys.argv[3]
Q = float(sys.argv[4]) if len(sys.argv) > 4 else 0.01
flat = {}
for part in "ab":
    z = np.load(f"{src}/{tag}_{part}.npz"); flat.update({k: z[k] for k in z.files})
params = {}
for k, v in flat.items():
    n, kk = k.split("/"); params.setdefault(n, {})[kk] = v
d = np.load(f"{PACK}/data.npz")
jpg, off = d["jpg"], d["off"]
imgs = np.stack([cv2.cvtColor(cv2.imdecode(jpg[off[i]:off[i + 1]], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for i in range(len(off) - 1)])
lab, grp, classes, ext = d["label"], d["group"], list(d["classes"]), d["ext"]
C = len(classes)
layers = models.lite0_backbone_layers() + models.effnet_head_layers(C)
S = 128
tmp = build_model(layers, params, S, np.zeros((C, 256), np.float32))
o = ort.SessionOptions(); o.intra_op_num_threads = 2; o.log_severity_level = 3
sess = ort.InferenceSession(tmp.SerializeToString(), o, providers=["CPUExecutionProvider"])
def run(x):
    P, F = [], []
    for i in range(0, len(x), 64):
        p, f = sess.run(["probs", "features"], {"image": np.ascontiguousarray(x[i:i + 64], np.float32)}); P.append(p); F.append(f)
    return np.concatenate(P), np.concatenate(F)
tr = np.flatnonzero((grp == 0) | (grp == 2)); va = np.flatnonzero(grp == 1); ho = np.flatnonzero(grp == 3)
_, f_tr = run(imgs[tr])
protos = prototypes(f_tr, lab[tr], C)
# size ranges from the single-object training crops (as geomdet train does)
samples = [s for s in scan(CROPS) if s.label != "unknown"]
slab = np.array([classes.index(s.label) for s in samples]); s_tr, s_va = split(slab, 0.2, 0)
rule = OpenSetRule(extent_margin=0.01, extents=extent_ranges([samples[i] for i in s_tr], slab[s_tr], classes, 1.0))
rng = np.random.default_rng(1); aug = AugmentConfig()
Pc, Cc, Ec = [], [], []
for v in range(4):
    x = imgs[va].astype(np.float32) if v == 0 else augment(imgs[va], rng, aug)
    p, f = run(x); Pc.append(p); Cc.append(cosines(f, protos)); Ec += [list(e) for e in ext[va]]
p, f = run(imgs[ho].astype(np.float32)); Pc.append(p); Cc.append(cosines(f, protos)); Ec += [list(e) for e in ext[ho]]
P = np.concatenate(Pc); Cs = np.concatenate(Cc)
min_cos = calibrate(gate(classes, rule, P, Ec), Cs, Q)
G = gate(classes, rule, P, Ec)
cc = calibrate_per_class(G, Cs, classes, Q) if os.environ.get('PER') else {}
print('class_cos', {k: round(v, 3) for k, v in cc.items()})
rule = replace(rule, min_prob=0.5, min_cosine=min_cos, class_cosine=cc)
pv, fv = run(imgs[va].astype(np.float32))
ph, fh = run(imgs[ho].astype(np.float32))
rep = {"arch": "effnet", "min_cosine": min_cos, "val_acc": float((pv.argmax(1) == lab[va]).mean()),
       "ho_acc": float((ph.argmax(1) == lab[ho]).mean())}
print(rep)
model = build_model(layers, params, S, protos, doc=f"geomdet effnet classifier (fine-tuned); classes: {', '.join(classes)}")
info = ModelInfo("effnet", tuple(classes), S, 0.4, tuple(float(x) for x in models.LITE0_MEAN), tuple(float(x) for x in models.LITE0_STD),
                 rule, training=rep)
write(out, info, model.SerializeToString())
clf = Classifier.load(out, threads=2)
for name in sys.argv[5:] if len(sys.argv) > 5 else ["ho11"]:
    o_, ev = ceval.run(ceval.load(f"{WORK}/{name}.pkl"), ceval.clf_fn(clf))
    print(name, o_)
    for e in ev:
        if e[0] != "miss": print("   ", e)
