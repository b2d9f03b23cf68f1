"""Recognition over a synthetic scene suite, the paper's Table 1 (`geomdet eval --suite DIR --model MODEL_DIR`).

The suite mirrors the structure of the paper's appendix: scenes 1-20 on wooden / plain tables seen from a still
camera, 21-25 on a white tablecloth, 26-30 on a dark table, 31-35 with the camera moving left to right, 36-40
moving high to low; several frames each. Object sets are drawn so that every class appears about equally often
(the paper's exact sets are not reproduced). Scenes 41-48 add one of the four non-class meshes to a few known
objects, for open-set rejection. ``--render`` writes the suite with geomdet.synth (``DIR/sceneNN/`` frames +
``DIR/suite.json``).

Per scene and model: accuracy = share of the scene's objects found and named right in every frame where they
are visible (>= ``min_pixels`` mask pixels); false positives = detections matching no ground-truth object yet labelled as a known class
(proposals matching nothing are counted too, separately);
centroid error = distance between a matched detection's position and the object's visible centroid.
Detections are matched to ground-truth objects by IoU of their pixels on the depth grid (>= ``min_iou``).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..recognition.modelfile import UNKNOWN

# (first scene, last scene, condition, table textures, camera motion, objects per scene)
SUITE_GROUPS = (
    (1, 10, "wood/plain table, still camera", ("light_wood", "plain"), "none", (2, 3)),
    (11, 20, "wood/plain table, still camera, more objects", ("light_wood", "plain"), "none", (4, 6)),
    (21, 25, "white tablecloth", ("white_cloth",), "none", (3, 5)),
    (26, 30, "dark table", ("dark_wood",), "none", (3, 5)),
    (31, 35, "camera moving left to right", ("light_wood", "plain", "white_cloth", "dark_wood"), "left-right", (3, 5)),
    (36, 40, "camera moving high to low", ("light_wood", "plain", "white_cloth", "dark_wood"), "high-low", (3, 5)),
)
OPEN_SET_GROUP = (41, 48, "open set: one non-class object among known ones",
                  ("light_wood", "plain", "white_cloth", "dark_wood"), "none", (2, 3))


@dataclass(frozen=True)
class SuiteConfig:
    """frames: frames per scene; seed: scene stream (distinct from the training renders' seed 0);
    open_set: also render scenes 41-48 with non-class objects; distance (m) / elevation (deg): camera ranges."""

    frames: int = 5
    seed: int = 2024
    open_set: bool = True
    distance: tuple[float, float] = (0.6, 1.1)
    elevation: tuple[float, float] = (35.0, 65.0)


@dataclass(frozen=True)
class EvalConfig:
    """min_iou: detection <-> ground-truth pixel IoU to match; min_pixels: an object counts as visible in a frame
    with at least this many mask pixels and at least ``min_visible`` of its unoccluded pixels."""

    min_iou: float = 0.5
    min_pixels: int = 150
    min_visible: float = 0.5


def suite_spec(classes: list[str], cfg: SuiteConfig = SuiteConfig()) -> list[dict]:
    """The scene list: scene number, condition, tables, motion, class names (``unknown`` marks a non-class mesh)."""
    rng = np.random.default_rng(cfg.seed)
    pool: list[str] = []
    scenes = []
    groups = SUITE_GROUPS + ((OPEN_SET_GROUP,) if cfg.open_set else ())
    for first, last, cond, tables, motion, (lo, hi) in groups:
        for s in range(first, last + 1):
            n = int(rng.integers(lo, hi + 1))
            chosen: list[str] = []
            while len(chosen) < n:
                if not pool:
                    pool = list(rng.permutation(classes))
                c = pool.pop()
                if c not in chosen:
                    chosen.append(c)
            if (first, last) == OPEN_SET_GROUP[:2]:
                chosen.append(UNKNOWN)
            scenes.append({"scene": s, "condition": cond, "tables": list(tables), "motion": motion,
                           "classes": chosen})
    return scenes


def render_suite(out: str | Path, cfg: SuiteConfig = SuiteConfig(), meshes=None, device: str = "cpu",
                 progress: bool = True, scenes=None) -> Path:
    """Render the suite with geomdet.synth into ``out`` (``sceneNN/`` + ``suite.json``); ``scenes``: only these
    scene numbers (the others keep their draws, so a subset matches the full suite)."""
    from tqdm import tqdm

    from ..synth import (MeshLibrary, SceneConfig, Synthesizer, ViewConfig, camera_path, default_camera, rig_camera,
                         sample_scene, write_frame)

    out = Path(out)
    library = MeshLibrary(meshes)
    classes = sorted(set(library.labels) - {UNKNOWN})
    spec = suite_spec(classes, cfg)
    unknown_rank = {sc["scene"]: i for i, sc in enumerate(x for x in spec if UNKNOWN in x["classes"])}
    if scenes is not None:
        spec = [sc for sc in spec if sc["scene"] in set(scenes)]
    synth = Synthesizer(library, rig_camera(default_camera()), device=device)
    out.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=len(spec) * cfg.frames, desc="render suite", unit="frame", disable=not progress)
    for sc in spec:
        rng = np.random.default_rng([cfg.seed, sc["scene"]])
        names = []
        for c in sc["classes"]:
            options = library.names_for(c)
            if c == UNKNOWN:
                names.append(options[unknown_rank[sc["scene"]] % len(options)])
            else:
                names.append(str(rng.choice(options)))
        scene_cfg = SceneConfig(objects=(len(names), len(names)), table_textures=tuple(sc["tables"]))
        view = ViewConfig(distance=cfg.distance, elevation=cfg.elevation, motion=sc["motion"])
        scene = sample_scene(library, rng, scene_cfg, view, synth.camera.depth, names)
        folder = out / f"scene{sc['scene']:02d}"
        folder.mkdir(exist_ok=True)
        (folder / "camera.json").write_text(json.dumps(synth.camera.to_dict(), indent=1))
        for k, pose in enumerate(camera_path(scene, view, cfg.frames)):
            frame = synth.render(scene, pose, np.random.default_rng([cfg.seed, sc["scene"], k]))
            write_frame(folder, f"frame{k:02d}", frame, {"scene": sc["scene"], "frame": k})
            bar.update(1)
        sc["meshes"] = names
        sc["placed"] = len(scene.objects)
    bar.close()
    (out / "suite.json").write_text(json.dumps({"config": asdict(cfg), "scenes": spec}, indent=1))
    return out


def match(det_labels: np.ndarray, n_det: int, gt_mask: np.ndarray, gt_ids: list[int], min_iou: float) -> dict:
    """Greedy one-to-one matching by pixel IoU: {gt id: detection index}."""
    pairs = []
    det = det_labels.astype(np.int64)
    gt = gt_mask.astype(np.int64)
    for g in gt_ids:
        gsel = gt == g
        ng = int(gsel.sum())
        if not ng:
            continue
        hits = np.bincount(det[gsel], minlength=n_det + 1)
        for k in np.flatnonzero(hits[1:]) + 1:
            inter = int(hits[k])
            union = ng + int((det == k).sum()) - inter
            iou = inter / union
            if iou >= min_iou:
                pairs.append((iou, g, int(k) - 1))
    out, used = {}, set()
    for iou, g, k in sorted(pairs, reverse=True):
        if g not in out and k not in used:
            out[g] = k
            used.add(k)
    return out


def glued(det, names: list, frame, classifier, config, gt_mask: np.ndarray, gt_ids: list[int], min_iou: float,
          matching: tuple) -> tuple[list, dict, set]:
    """The names, object matching and matched detections after rejoining the pieces of recognised objects
    (geomdet.recognition.glue, as the Pipeline does with this classifier); `matching`: (pairs, matched) before it."""
    from dataclasses import replace

    from ..recognition.glue import glue_recognised
    from ..result import Detection

    if not config.glue.enabled or frame.color is None:
        return names, *matching
    named = Detection([replace(o, label=n[0], score=n[1], known=n[2]) for o, n in zip(det.objects, names)],
                      det.plane, det.timing_ms, det.labels, det.warnings)
    out = glue_recognised(named, frame, classifier, getattr(classifier, "border", config.crops.border),
                          config.glue.max_gap, config.glue.max_fragment, config.glue.confident,
                          config.glue.inside)
    if out is named:
        return names, *matching
    pairs = match(out.labels, len(out.objects), gt_mask, gt_ids, min_iou)
    return [(o.label, o.score, o.known) for o in out.objects], pairs, set(pairs.values())


def evaluate(suite: str | Path, classifiers: dict, cfg: EvalConfig = EvalConfig(), device: str = "cpu",
             progress: bool = True) -> dict:
    """Run the proposals once per frame and every classifier on the crops; return per-scene and overall metrics
    per model (see the module docstring)."""
    import cv2
    from tqdm import tqdm

    from ..camera import CameraModel
    from ..frame import load_png_pair
    from ..pipeline import Pipeline

    suite = Path(suite)
    spec_path = suite / "suite.json"
    if not spec_path.is_file():
        raise FileNotFoundError(f"{spec_path} not found (render the suite with `geomdet eval --suite DIR --render`)")
    spec = json.loads(spec_path.read_text())["scenes"]
    pipe = Pipeline(device=device)
    borders = {round(c.border, 4) for c in classifiers.values()}
    if len(borders) > 1 or (borders and borders.pop() != round(pipe.config.crops.border, 4)):
        print("geomdet eval: warning: a model was trained with a crop border other than the pipeline's "
              f"{pipe.config.crops.border}", file=sys.stderr)
    n_frames = sum(len(list((suite / f"scene{s['scene']:02d}").glob("*-gt.json"))) for s in spec)
    bar = tqdm(total=n_frames, desc="eval", unit="frame", disable=not progress)
    per_scene = []
    t_detect, t_classify = [], {m: [] for m in classifiers}
    for sc in spec:
        folder = suite / f"scene{sc['scene']:02d}"
        cam = CameraModel.load(folder / "camera.json")
        seen: dict[int, str] = {}
        ok = {m: {} for m in classifiers}
        why = {m: {"missed": 0, "rejected": 0, "confused": 0, "right": 0} for m in classifiers}
        fp = {m: 0 for m in classifiers}
        fp_pieces = {m: 0 for m in classifiers}
        fp_proposals = 0
        cerr: list[float] = []
        found = 0
        visible_total = 0
        for gt_path in sorted(folder.glob("*-gt.json")):
            name = gt_path.name[: -len("-gt.json")]
            gt = json.loads(gt_path.read_text())
            frame = load_png_pair(folder / f"{name}-color.png", folder / f"{name}-depth.png", cam)
            mask = cv2.imread(str(folder / f"{name}-mask.png"), cv2.IMREAD_UNCHANGED)
            t0 = time.perf_counter()
            det = pipe.detect(frame)
            t_detect.append((time.perf_counter() - t0) * 1e3)
            objs = {o["id"]: o for o in gt["objects"] if o["class"] != "occluder"}
            vis = [i for i, o in objs.items()
                   if o["n_pixels"] >= cfg.min_pixels and o["visible_fraction"] >= cfg.min_visible]
            pairs = match(det.labels, len(det.objects), mask, list(objs), cfg.min_iou)
            matched_dets = set(pairs.values())
            fp_proposals += len(det.objects) - len(matched_dets)
            for g in vis:
                seen.setdefault(g, objs[g]["class"])
                visible_total += 1
                if g in pairs:
                    found += 1
                    c = objs[g].get("centroid_visible")
                    if c is not None:
                        cerr.append(float(np.linalg.norm(np.asarray(det.objects[pairs[g]].position) - c)))
            crops = [o.crop for o in det.objects]
            extents = [o.extent for o in det.objects]
            for m, clf in classifiers.items():
                t0 = time.perf_counter()
                res = clf.classify(frame.color, crops, extents)
                t_classify[m].append((time.perf_counter() - t0) * 1e3)
                res, pairs_m, matched_m = glued(det, res, frame, clf, pipe.config, mask, list(objs), cfg.min_iou,
                                                (pairs, matched_dets))
                fp_pieces[m] += len(res) - len(matched_m)
                for k, (label, _, known) in enumerate(res):
                    if k not in matched_m and known:
                        fp[m] += 1
                for g in vis:
                    want = objs[g]["class"]
                    right = g in pairs_m and (res[pairs_m[g]][0] == want if want != UNKNOWN else
                                              not res[pairs_m[g]][2])
                    ok[m][g] = ok[m].get(g, True) and right
                    if want != UNKNOWN:
                        why[m]["right" if right else "missed" if g not in pairs_m else
                               "rejected" if not res[pairs_m[g]][2] else "confused"] += 1
            bar.update(1)
        row = {"scene": sc["scene"], "condition": sc["condition"], "objects": len(seen),
               "classes": [seen[g] for g in sorted(seen)], "found_rate": found / visible_total if visible_total else None,
               "centroid_error_mm": 1e3 * float(np.mean(cerr)) if cerr else None,
               "false_proposals": fp_proposals, "models": {}}
        for m in classifiers:
            known_ids = [g for g in seen if seen[g] != UNKNOWN]
            unk_ids = [g for g in seen if seen[g] == UNKNOWN]
            row["models"][m] = {"correct": sum(ok[m][g] for g in known_ids), "known": len(known_ids),
                                "unknown_flagged": sum(ok[m][g] for g in unk_ids), "unknown": len(unk_ids),
                                "false_positives": fp[m], "false_proposals": fp_pieces[m],
                                "object_frames": why[m],
                                "accuracy": sum(ok[m][g] for g in known_ids) / len(known_ids) if known_ids else None}
        per_scene.append(row)
    bar.close()
    table = [r for r in per_scene if r["scene"] <= 40]
    overall = {}
    for m in classifiers:
        known = sum(r["models"][m]["known"] for r in per_scene)
        correct = sum(r["models"][m]["correct"] for r in per_scene)
        unk = sum(r["models"][m]["unknown"] for r in per_scene)
        overall[m] = {
            "accuracy_scenes_1_40": (sum(r["models"][m]["correct"] for r in table)
                                     / max(1, sum(r["models"][m]["known"] for r in table))),
            "known_accuracy_all": correct / known if known else None,
            "unknown_flagged": (sum(r["models"][m]["unknown_flagged"] for r in per_scene) / unk) if unk else None,
            "false_positives": sum(r["models"][m]["false_positives"] for r in per_scene),
            "false_proposals": sum(r["models"][m]["false_proposals"] for r in per_scene),
            "object_frames": {k: sum(r["models"][m]["object_frames"][k] for r in per_scene)
                              for k in ("right", "missed", "rejected", "confused")},
            "classify_ms_median": float(np.median(t_classify[m])) if t_classify[m] else None}
    cerrs = [r["centroid_error_mm"] for r in per_scene if r["centroid_error_mm"] is not None]
    return {"scenes": per_scene, "overall": overall, "frames": n_frames,
            "false_proposals": sum(r["false_proposals"] for r in per_scene),
            "centroid_error_mm_mean": float(np.mean(cerrs)) if cerrs else None,
            "detect_ms_median": float(np.median(t_detect)) if t_detect else None, "config": asdict(cfg)}


def markdown(result: dict) -> str:
    """The per-scene table and the overall line as Markdown."""
    models = list(result["overall"])
    head = "| scene | condition | objects | " + " | ".join(f"{m} acc | {m} FP" for m in models) + " | centroid err (mm) |"
    lines = [head, "|" + "---|" * (3 + 2 * len(models) + 1)]
    for r in result["scenes"]:
        cells = []
        for m in models:
            s = r["models"][m]
            acc = f"{100 * s['accuracy']:.0f} %" if s["accuracy"] is not None else "-"
            if s["unknown"]:
                acc += f" (unk {s['unknown_flagged']}/{s['unknown']})"
            cells += [acc, str(s["false_positives"])]
        ce = f"{r['centroid_error_mm']:.1f}" if r["centroid_error_mm"] is not None else "-"
        lines.append(f"| {r['scene']} | {r['condition']} | {r['objects']} | " + " | ".join(cells) + f" | {ce} |")
    lines.append("")
    for m, o in result["overall"].items():
        unk = f"{100 * o['unknown_flagged']:.0f} %" if o["unknown_flagged"] is not None else "-"
        lines.append(f"- **{m}**: scenes 1-40 accuracy {100 * o['accuracy_scenes_1_40']:.1f} %, known accuracy "
                     f"(all scenes) {100 * (o['known_accuracy_all'] or 0):.1f} %, unknown flagged {unk}, false "
                     f"positives {o['false_positives']}, proposals matching no object after the glue "
                     f"{o['false_proposals']}, classification {o['classify_ms_median']:.2f} ms/frame "
                     f"(median); known object-frames: " + ", ".join(f"{v} {k}" for k, v in o["object_frames"].items()))
    ce = result["centroid_error_mm_mean"]
    lines.append(f"- proposals matching no object: {result['false_proposals']} (counted as false positives "
                 f"above only when labelled as a known class)")
    lines.append(f"- centroid error {ce:.1f} mm (mean of scene means); detect (proposals) "
                 f"{result['detect_ms_median']:.1f} ms/frame (median); {result['frames']} frames")
    return "\n".join(lines) + "\n"


def classify_speed(clf, n_crops: int = 8, runs: int = 200, crop_side: int = 80, seed: int = 0) -> dict:
    """Median / p90 milliseconds of ``clf.classify`` on ``n_crops`` random crop_side x crop_side boxes of a
    640x480 frame (cut, resize and the one onnxruntime call), after a warm-up."""
    rng = np.random.default_rng(seed)
    color = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    u = rng.integers(0, 640 - crop_side, n_crops)
    v = rng.integers(0, 480 - crop_side, n_crops)
    boxes = [[int(a), int(b), int(a) + crop_side, int(b) + crop_side] for a, b in zip(u, v)]
    for _ in range(10):
        clf.classify(color, boxes)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        clf.classify(color, boxes)
        times.append((time.perf_counter() - t0) * 1e3)
    return {"crops": n_crops, "median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90)),
            "threads": clf.threads}
