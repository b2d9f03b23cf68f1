"""Run the proposals once over the suite; cache per frame what geomdet eval needs + split diagnosis."""
import workdirs  # noqa: F401 (puts the repository on sys.path)

import json, pickle, sys
from pathlib import Path
import numpy as np, cv2
from tqdm import tqdm
from geomdet.camera import CameraModel
from geomdet.frame import load_png_pair
from geomdet.pipeline import Pipeline
from geomdet.recognition.evaluate import match, EvalConfig

suite = Path(sys.argv[1]); out = sys.argv[2]
spec = json.loads((suite / "suite.json").read_text())["scenes"]
pipe = Pipeline(device="cpu")
cfg = EvalConfig()
frames = []
paths = [(sc, p) for sc in spec for p in sorted((suite / f"scene{sc['scene']:02d}").glob("*-gt.json"))]
for sc, gt_path in tqdm(paths):
    folder = gt_path.parent
    cam = CameraModel.load(folder / "camera.json")
    name = gt_path.name[:-len("-gt.json")]
    gt = json.loads(gt_path.read_text())
    frame = load_png_pair(folder / f"{name}-color.png", folder / f"{name}-depth.png", cam)
    mask = cv2.imread(str(folder / f"{name}-mask.png"), cv2.IMREAD_UNCHANGED)
    det = pipe.detect(frame)
    objs = {o["id"]: o for o in gt["objects"] if o["class"] != "occluder"}
    vis = [i for i, o in objs.items() if o["n_pixels"] >= cfg.min_pixels and o["visible_fraction"] >= cfg.min_visible]
    pairs = match(det.labels, len(det.objects), mask, list(objs), cfg.min_iou)
    # diagnosis per gt: best IoU, detections covering >= 10% of its pixels
    diag = {}
    dl = det.labels.astype(np.int64)
    for g in objs:
        gsel = mask == g
        ng = int(gsel.sum())
        hits = np.bincount(dl[gsel], minlength=len(det.objects) + 1)
        ious, covers = [], []
        for k in np.flatnonzero(hits[1:]) + 1:
            inter = int(hits[k]); union = ng + int((dl == k).sum()) - inter
            ious.append((inter / union, int(k) - 1)); covers.append((inter / max(ng, 1), int(k) - 1))
        diag[g] = {"n_pixels": ng, "ious": sorted(ious, reverse=True), "covers": sorted(covers, reverse=True),
                   "unlabelled": float(hits[0] / max(ng, 1))}
    frames.append({"scene": sc["scene"], "frame": name, "color_path": str(folder / f"{name}-color.png"),
                   "objs": {g: {"class": o["class"], "n_pixels": o["n_pixels"], "visible_fraction": o["visible_fraction"],
                                "mesh": o.get("mesh")} for g, o in objs.items()},
                   "vis": vis, "pairs": pairs, "diag": diag,
                   "dets": [{"crop": list(o.crop), "box": list(o.box), "extent": list(o.extent),
                             "position": list(o.position)} for o in det.objects]})
pickle.dump(frames, open(out, "wb"))
