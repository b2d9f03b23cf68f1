"""Pack crops (128 px, JPEG q95) + converted backbone params for the GPU fine-tune run."""
from workdirs import CROPS, WORK  # also puts the repository on sys.path

import sys, os
import numpy as np, cv2
import crops
from geomdet.recognition.dataset import scan, load_images, split
from geomdet.recognition.train import _extent_of
from geomdet.recognition import models
out = sys.argv[1]; os.makedirs(out, exist_ok=True)
S = 128
samples = [s for s in scan(CROPS) if s.label != "unknown"]
classes = sorted({s.label for s in samples})
lab = np.array([classes.index(s.label) for s in samples])
imgs = load_images(samples, S)
tr, va = split(lab, 0.2, 0)
grp = np.zeros(len(samples), np.int8); grp[va] = 1
ext = np.array([_extent_of(s) or [0, 0, 0] for s in samples], np.float32)
ci, cl, ce, _ = crops.build([f"{WORK}/{n}.pkl" for n in "dev7,tr8,tr9,tr10".split(",")], S)
k = np.isin(cl, classes); ci, cl, ce = ci[k], np.array([classes.index(c) for c in cl[k]]), ce[k]
hi, hl, he, _ = crops.build([WORK + "/ho11.pkl"], S)
k = np.isin(hl, classes); hi, hl, he = hi[k], np.array([classes.index(c) for c in hl[k]]), he[k]
allimg = np.concatenate([imgs, ci, hi]); alllab = np.concatenate([lab, cl, hl]); allext = np.concatenate([ext, ce, he])
allgrp = np.concatenate([grp, np.full(len(ci), 2, np.int8), np.full(len(hi), 3, np.int8)])
bufs = [cv2.imencode(".jpg", cv2.cvtColor(im, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes() for im in allimg]
off = np.cumsum([0] + [len(b) for b in bufs])
np.savez(f"{out}/data.npz", jpg=np.frombuffer(b"".join(bufs), np.uint8), off=off, label=alllab, ext=allext, group=allgrp,
         classes=np.array(classes))
p, _ = models.load_lite0()
np.savez(f"{out}/backbone.npz", **{f"{k}/{kk}": np.asarray(v, np.float32) for k, d in p.items() for kk, v in d.items()})
print({g: int((allgrp == g).sum()) for g in range(4)}, off[-1] / 1e6, "MB")
