from workdirs import CROPS, WORK  # also puts the repository on sys.path
import sys, time, json, pickle
import numpy as np
import bb, crops, ceval
from dataclasses import replace
from geomdet.recognition.dataset import scan, load_images, split
from geomdet.recognition.augment import augment, AugmentConfig
from geomdet.recognition.train import TrainConfig, fit, prototypes, cosines, softmax, calibrate, extent_ranges, _extent_of
from geomdet.recognition import models
from geomdet.recognition.modelfile import OpenSetRule
from geomdet.recognition.classifier import gate, decide
from geomdet.recognition.preprocess import batch
from tqdm import tqdm
import jax

VIEWS = int(sys.argv[1]) if len(sys.argv) > 1 else 8
CLUTTER = sys.argv[2] if len(sys.argv) > 2 else "dev7,tr8,tr9,tr10"
TAG = sys.argv[3] if len(sys.argv) > 3 else "x"
S = 128
rng = np.random.default_rng(0)
sess = bb.session(S)
samples = [s for s in scan(CROPS) if s.label != "unknown"]
classes = sorted({s.label for s in samples})
lab = np.array([classes.index(s.label) for s in samples])
imgs = load_images(samples, S)
tr, va = split(lab, 0.2, 0)
ext_ds = [_extent_of(s) for s in samples]
# clutter crops
if CLUTTER:
    ci, cl, ce, _ = crops.build([f"{WORK}/{n}.pkl" for n in CLUTTER.split(",")], S)
    keep = np.isin(cl, classes)
    ci, cl, ce = ci[keep], np.array([classes.index(c) for c in cl[keep]]), ce[keep]
else:
    ci, cl, ce = imgs[:0], lab[:0], np.zeros((0, 3), np.float32)
print("clutter crops", len(ci))
tr_imgs = np.concatenate([imgs[tr], ci]); tr_lab = np.concatenate([lab[tr], cl])
aug = AugmentConfig()
F, Y = [bb.feats(sess, tr_imgs.astype(np.float32))], [tr_lab]
for v in tqdm(range(VIEWS), desc="views"):
    F.append(bb.feats(sess, augment(tr_imgs, rng, aug))); Y.append(tr_lab)
F = np.concatenate(F); Y = np.concatenate(Y)
f_val = bb.feats(sess, imgs[va].astype(np.float32))
cfg = TrainConfig(arch="effnet")
hl = models.effnet_head_layers(len(classes))
hp = models.effnet_head_init(jax.random.PRNGKey(0), len(classes))
hp, hist, be = fit(hl, hp, F, Y, f_val, lab[va], cfg, desc="head")
print("best epoch", be, hist[-1])
hp = jax.tree_util.tree_map(np.asarray, hp)
def head(f):
    h = np.maximum(f @ hp["fc1"]["w"] + hp["fc1"]["b"], 0)
    return h @ hp["fc2"]["w"] + hp["fc2"]["b"], h
_, emb_tr = head(F[: len(tr_imgs)])
protos = prototypes(emb_tr, tr_lab, len(classes))
# extents: ds train + clutter
from geomdet.recognition.classifier import table_extent
rule_ext = {}
allext = [table_extent(e) for e in [ext_ds[i] for i in tr]] + [table_extent(e) for e in ce]
allext = np.array(allext); alllab = np.concatenate([lab[tr], cl])
for c, n in enumerate(classes):
    e = allext[alllab == c]
    lo, hi = np.percentile(e, [1, 99], axis=0); rule_ext[n] = (tuple(lo), tuple(hi))
rule = OpenSetRule(extent_margin=0.01, extents=rule_ext)
# calibrate on ds val clean + 3 aug views
P, Cc, E = [], [], []
for v in range(4):
    x = imgs[va].astype(np.float32) if v == 0 else augment(imgs[va], rng, aug)
    lg, em = head(bb.feats(sess, x)); P.append(softmax(lg)); Cc.append(cosines(em, protos)); E += [ext_ds[i] for i in va]
min_cos = calibrate(gate(classes, rule, np.concatenate(P), E), np.concatenate(Cc), 0.01)
rule = replace(rule, min_cosine=min_cos)
print("min_cos", min_cos)
pickle.dump({"hp": hp, "protos": protos, "rule": rule, "classes": classes}, open(f"{WORK}/head_{TAG}.pkl", "wb"))
def classify(color, boxes, exts):
    if not boxes: return []
    x, valid = batch(color, boxes, S)
    lg, em = head(bb.feats(sess, x))
    return decide(classes, rule, softmax(lg), cosines(em, protos), exts)
for name in ["ho11"]:
    o, ev = ceval.run(ceval.load(f"{WORK}/{name}.pkl"), classify)
    print(name, {k: v for k, v in o.items()})
    for e in ev:
        if e[0] != "miss": print("   ", e)
