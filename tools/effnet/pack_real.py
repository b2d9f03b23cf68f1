"""Pack a crop dataset (128 px, JPEG q95; 80/20 stratified split) + the converted ImageNet backbone for
ft_gpu.py:  python tools/effnet/pack_real.py CROPS OUT [LITE0.pth]"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
import cv2
import numpy as np

from geomdet.recognition import models
from geomdet.recognition.dataset import load_images, scan, split
from geomdet.recognition.train import _extent_of

crops, out = sys.argv[1], sys.argv[2]
os.makedirs(out, exist_ok=True)
S = 128
samples = [s for s in scan(crops) if s.label != "unknown"]
classes = sorted({s.label for s in samples})
lab = np.array([classes.index(s.label) for s in samples])
imgs = load_images(samples, S)
tr, va = split(lab, 0.2, 0)
grp = np.zeros(len(samples), np.int8)
grp[va] = 1
ext = np.array([_extent_of(s) or [0, 0, 0] for s in samples], np.float32)
bufs = [cv2.imencode(".jpg", cv2.cvtColor(im, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        for im in imgs]
off = np.cumsum([0] + [len(b) for b in bufs])
np.savez(f"{out}/data.npz", jpg=np.frombuffer(b"".join(bufs), np.uint8), off=off, label=lab, ext=ext, group=grp,
         classes=np.array(classes), files=np.array([str(s.path) for s in samples]))
p, _ = models.load_lite0(sys.argv[3] if len(sys.argv) > 3 else None)
np.savez(f"{out}/backbone.npz", **{f"{k}/{kk}": np.asarray(v, np.float32) for k, d in p.items() for kk, v in d.items()})
print({g: int((grp == g).sum()) for g in range(2)}, round(off[-1] / 1e6, 1), "MB of JPEG")
