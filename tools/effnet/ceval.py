"""Evaluate a classify(color, crops, extents) function on the cached suite proposals, mirroring geomdet eval."""
from workdirs import WORK  # also puts the repository on sys.path

import pickle, sys, time
from functools import lru_cache
import numpy as np, cv2
UNKNOWN = "unknown"

@lru_cache(maxsize=None)
def _color(path):
    return cv2.cvtColor(cv2.imread(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

def load(path=WORK + "/suite_props.pkl"):
    return pickle.load(open(path, "rb"))

def run(frames, classify, verbose=False):
    seen, ok, events, found_all = {}, {}, [], {}
    fp = 0; times = []
    ofr = {"right": 0, "missed": 0, "rejected": 0, "confused": 0}
    for fr in frames:
        color = _color(fr["color_path"])
        crops = [d["crop"] for d in fr["dets"]]; ext = [d["extent"] for d in fr["dets"]]
        t0 = time.perf_counter()
        res = classify(color, crops, ext)
        times.append((time.perf_counter() - t0) * 1e3)
        matched = set(fr["pairs"].values())
        for k, (lab, sc, known) in enumerate(res):
            if k not in matched and known:
                fp += 1; events.append(("FP", fr["scene"], fr["frame"], k, lab, sc))
        for g in fr["vis"]:
            key = (fr["scene"], g)
            want = fr["objs"][g]["class"]
            seen.setdefault(key, want)
            inp = g in fr["pairs"]
            found_all[key] = found_all.get(key, True) and inp
            if inp:
                lab, sc, known = res[fr["pairs"][g]]
                right = (lab == want) if want != UNKNOWN else not known
            else:
                right = False
            ok[key] = ok.get(key, True) and right
            if want != UNKNOWN:
                kind = "right" if right else "missed" if not inp else "rejected" if not known else "confused"
                ofr[kind] += 1
            if not right:
                events.append(("miss" if not inp else ("unk_passed" if want == UNKNOWN else kind), fr["scene"], fr["frame"], g, want,
                               None if not inp else res[fr["pairs"][g]]))
    k140 = [k for k in seen if k[0] <= 40 and seen[k] != UNKNOWN]
    kall = [k for k in seen if seen[k] != UNKNOWN]
    unk = [k for k in seen if seen[k] == UNKNOWN]
    allowed = [k for k in k140 if found_all[k]]
    out = {"allowed": f"{sum(ok[k] for k in allowed)}/{len(allowed)}", "cls_miss": [k for k in allowed if not ok[k]],
           "acc_1_40": sum(ok[k] for k in k140) / len(k140), "n_1_40": len(k140), "miss_1_40": [k for k in k140 if not ok[k]],
           "known_all": sum(ok[k] for k in kall) / len(kall), "unk_flagged": f"{sum(ok[k] for k in unk)}/{len(unk)}",
           "fp": fp, "object_frames": ofr, "ms_median": float(np.median(times))}
    return out, events

def clf_fn(clf):
    return lambda color, crops, ext: clf.classify(color, crops, ext)
