"""Recompute the open-set rule of a model dir (thresholds, extents) from the pack; write to OUT; eval on sets."""
from workdirs import PACK, WORK  # also puts the repository on sys.path

import sys, os, json, shutil
import numpy as np, cv2
from dataclasses import replace
from geomdet.recognition import Classifier, modelfile
from geomdet.recognition.classifier import gate, table_extent
from geomdet.recognition.train import calibrate, calibrate_per_class
from geomdet.recognition.augment import augment, AugmentConfig
import ceval
src, out = sys.argv[1], sys.argv[2]
EXT = os.environ.get("EXT", "ds")          # ds | all : which crops the size ranges come from
PCT = float(os.environ.get("PCT", "1")); MARGIN = float(os.environ.get("MARGIN", "0.01"))
Q = float(os.environ.get("Q", "0.01")); PER = os.environ.get("PER"); CAL = os.environ.get("CAL", "val,ho")
sets = sys.argv[3].split(",")
d = np.load(f"{PACK}/data.npz"); jpg, off = d["jpg"], d["off"]
imgs = np.stack([cv2.cvtColor(cv2.imdecode(jpg[off[i]:off[i + 1]], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for i in range(len(off) - 1)])
lab, grp, ext = d["label"], d["group"], d["ext"]
clf = Classifier.load(src, threads=2); classes = clf.classes
rule = clf.info.open_set
groups = (0,) if EXT == "ds" else (0, 2)
sel = np.isin(grp, groups) & (ext.sum(1) > 0)
te = np.array([table_extent(e) for e in ext[sel]]); tl = lab[sel]
extents = {}
for c, n in enumerate(classes):
    lo, hi = np.percentile(te[tl == c], [PCT, 100 - PCT], axis=0); extents[n] = (tuple(map(float, lo)), tuple(map(float, hi)))
rule = replace(rule, extents=extents, extent_margin=MARGIN)
rng = np.random.default_rng(1); aug = AugmentConfig()
P, C, E = [], [], []
idx_val = np.flatnonzero(grp == 1); idx_ho = np.flatnonzero(grp == 3)
if "val" in CAL:
    for v in range(4):
        x = imgs[idx_val].astype(np.float32) if v == 0 else augment(imgs[idx_val], rng, aug)
        r = clf.scores(x); P.append(r["probs"]); C.append(r["cosine"]); E += [list(e) for e in ext[idx_val]]
if "ho" in CAL:
    r = clf.scores(imgs[idx_ho].astype(np.float32)); P.append(r["probs"]); C.append(r["cosine"]); E += [list(e) for e in ext[idx_ho]]
G = gate(classes, rule, np.concatenate(P), E); Cs = np.concatenate(C)
mc = calibrate(G, Cs, Q); cc = calibrate_per_class(G, Cs, classes, Q) if PER else {}
rule = replace(rule, min_cosine=mc, class_cosine=cc)
print("min_cos", round(mc, 4), "class_cos", {k: round(v, 3) for k, v in cc.items()})
os.makedirs(out, exist_ok=True); shutil.copy(f"{src}/model.onnx", f"{out}/model.onnx")
info = replace(clf.info, open_set=rule, training={**clf.info.training, "recal": dict(EXT=EXT, PCT=PCT, MARGIN=MARGIN, Q=Q, PER=bool(PER), CAL=CAL)})
(open(f"{out}/labels.json", "w")).write(json.dumps(info.to_dict(), indent=1) + "\n")
clf2 = Classifier.load(out, threads=2)
for s in sets:
    o, ev = ceval.run(ceval.load(f"{WORK}/{s}.pkl"), ceval.clf_fn(clf2))
    print(s, round(o["acc_1_40"], 4), "allowed", o["allowed"], o["cls_miss"], "unk", o["unk_flagged"], "fp", o["fp"], o["object_frames"], "ms", round(o["ms_median"], 1))
    if os.environ.get("V"):
        for e in ev:
            if e[0] != "miss": print("   ", e)
