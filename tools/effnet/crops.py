"""Crops of matched proposals from cached dev renders -> npz (images 128 uint8, labels str, extents)."""
import workdirs  # noqa: F401 (puts the repository on sys.path)

import pickle, sys
import numpy as np
import ceval
from geomdet.recognition.preprocess import cut, resize

def build(pkls, size=128, include_unknown=False, unmatched=False):
    imgs, labs, exts, srcs = [], [], [], []
    for p in pkls:
        for fr in pickle.load(open(p, "rb")):
            color = ceval._color(fr["color_path"])
            inv = {k: g for g, k in fr["pairs"].items()}
            for k, d in enumerate(fr["dets"]):
                if k in inv:
                    lab = fr["objs"][inv[k]]["class"]
                    if lab == "unknown" and not include_unknown:
                        continue
                elif unmatched:
                    lab = "_junk"
                else:
                    continue
                c = cut(color, d["crop"])
                if c is None:
                    continue
                imgs.append(resize(c, size)); labs.append(lab); exts.append(d["extent"]); srcs.append(f"{p}:{fr['scene']}:{fr['frame']}:{k}")
    return np.stack(imgs), np.array(labs), np.array(exts, np.float32), np.array(srcs)
