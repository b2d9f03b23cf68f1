"""`geomdet calibrate`: calibrate a model's open-set rule on real labelled frames.

The size gate learnt from renders holds exact, upright extents; real depth measures objects partly, smeared and
lying on any face (docs/recognition.md, "Real crops"). This command runs the proposals on real frames with box
labels (the gt.json format of ``geomdet eval-real``), takes the matched objects of a known class whose YCB mesh
is at hand, and writes into the model's labels.json:

- ``open_set.dims``: each class's physical dimensions, from its meshes (``sizes.mesh_dims``);
- ``open_set.size_tolerance``: (shrink, grow): ``--shrink`` (by default 0.2 of the longest side, half of the
  others: partial views) and the growth
  that lets ``--accept`` of those real views fit their class (``sizes.calibrate``), of the views whose proposal is the object alone (box IoU >= ``--min-iou``);
- with ``--cosine-accept Q``, ``open_set.min_cosine``: the level that Q of the real known-class crops reach
  against their own class's prototype (never raised above the current one).

It prints the false-reject rate of the new rule on every matched known-class view (size gate alone, and the
whole rule), how many of them it names right and how many matched objects of no class it flags.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

DEFAULT_YCB = Path(__file__).resolve().parents[3] / "shared" / "data" / "ycb"
SHRINK = (0.2, 0.5, 0.5)  # per sorted side: the longest side of a partial view is cut little, the others to half


def class_meshes(ycb: Path) -> dict[str, list[str]]:
    """class -> its mesh folders, from the table in ``ycb/CLASSES.md``."""
    text = (ycb / "CLASSES.md").read_text()
    out = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and re.fullmatch(r"[a-z_]+", cells[0]) and cells[0] != "class":
            out[cells[0]] = [m.strip() for m in cells[1].split(",") if m.strip()]
    if not out:
        raise ValueError(f"{ycb / 'CLASSES.md'} holds no class table")
    return out


def ycb_number(name) -> str | None:
    """'006_mustard_bottle' or '065-a_cups' -> '006' / '065'; None for no YCB object."""
    m = re.match(r"(\d{3})", str(name or ""))
    return m.group(1) if m else None


def real_views(frames, labels, set_names, model: str, config=None) -> list[dict]:
    """Matched real objects with their crops' scores: class, ycb, extent (metres), probs and cosine rows."""
    from ..camera import CameraModel
    from ..evaluation.real import Prediction, score_frame
    from ..frame import find_frames, load_png_pair
    from ..proposals.objects import grow_boxes
    from ..pipeline import Pipeline
    from .classifier import Classifier
    from .preprocess import batch

    clf = Classifier.load(model)
    pipe = Pipeline(config)
    views = []
    for fdir, set_name in zip(frames, set_names):
        camera = CameraModel.load(Path(fdir) / "camera.json")
        for name, color, depth in find_frames(fdir):
            if name not in labels.get(set_name, {}):
                continue
            frame = load_png_pair(color, depth, camera)
            det = pipe.detect(frame)
            preds = [Prediction(o.box, "object", 0.0, o.extent) for o in det.objects]
            fs = score_frame(name, labels[set_name][name], preds)
            boxes = np.array([o["pred_box"] for o in fs.objects if o["pred_box"] is not None]).reshape(-1, 4)
            if not len(boxes):
                continue
            crops = grow_boxes(boxes, clf.border, camera.color.width, camera.color.height)
            images, _ = batch(frame.color, crops.tolist(), clf.input_size)
            res = clf.scores(images)
            k = 0
            for o in fs.objects:
                if o["pred_box"] is None:
                    continue
                views.append({"frame": f"{set_name}/{name}", "class": o["class"], "ycb": o["ycb"],
                              "extent": o["extent"], "iou": o["iou"], "probs": res["probs"][k],
                              "cosine": res["cosine"][k] if "cosine" in res else None})
                k += 1
    return views
