"""Why real crops differ from rendered ones: image statistics of the crops the classifier sees, the crop box, and
the measured extents feeding the size gate, real (real-dev, matched by `geomdet eval-real`) against rendered
(`geomdet collect --source synth:`). Prints markdown tables.

    geomdet eval-real --frames REAL/posecnn-nv ... --gt ... --json > eval.json
    python tools/realgap/measure.py --eval eval.json --real REAL --crops data/crops --ycb ../shared/data/ycb
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from geomdet.proposals.objects import grow_boxes
from geomdet.recognition.preprocess import cut, resize
from geomdet.recognition.sizes import mesh_dims, sorted_dims

SIZE = 64


def image_stats(crop_rgb: np.ndarray) -> dict:
    """Statistics of a crop as the small model sees it (64 x 64): colour, exposure, contrast, sharpness, noise."""
    img = resize(crop_rgb, SIZE).astype(np.float32)
    gray = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    hsv = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
    r, g, b = (img[..., k].mean() for k in range(3))
    native = cv2.cvtColor(crop_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    resid = native - cv2.medianBlur(native.astype(np.uint8), 3).astype(np.float32)
    return {"brightness": float(gray.mean()), "contrast": float(gray.std()), "saturation": float(hsv[..., 1].mean()),
            "R/G": float(r / max(g, 1)), "B/G": float(b / max(g, 1)),
            "clipped %": float(100 * ((img >= 250).any(-1) | (img <= 5).all(-1)).mean()),
            "sharpness (Laplacian var, 64 px)": float(cv2.Laplacian(gray, cv2.CV_32F).var()),
            "noise (median-3 residual MAD, native px)": float(np.median(np.abs(resid)) * 1.4826),
            "crop side px (native)": float(np.sqrt(crop_rgb.shape[0] * crop_rgb.shape[1]))}


def mesh_table(ycb: Path) -> dict:
    out = {}
    for d in sorted(ycb.iterdir()):
        if d.is_dir() and (d / "textured.obj").exists():
            out[d.name.split("_")[0].split("-")[0]] = mesh_dims(d)
    return out


def ycb_key(ycb_id) -> str | None:
    if not ycb_id or ycb_id == "none":
        return None
    return str(ycb_id).split("_")[0].split("-")[0]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--eval", required=True, help="`geomdet eval-real --json` output")
    ap.add_argument("--real", required=True, help="real-dev folder")
    ap.add_argument("--crops", required=True, help="rendered crop dataset (CLASS/NNNN.png + metadata.jsonl)")
    ap.add_argument("--ycb", required=True, help="YCB mesh folder")
    ap.add_argument("--model", default="default")
    ap.add_argument("--json", help="also write the raw numbers here")
    args = ap.parse_args()
    res = json.loads(Path(args.eval).read_text())["models"][args.model]
    real, crops_dir = Path(args.real), Path(args.crops)
    dims = mesh_table(Path(args.ycb))

    real_stats, box_rows, ext_rows = [], [], []
    for fr in res["frames"]:
        set_name, name = fr["frame"].split("/")
        color = cv2.cvtColor(cv2.imread(str(real / set_name / f"{name}-color.png")), cv2.COLOR_BGR2RGB)
        h, w = color.shape[:2]
        for o in fr["objects"]:
            if o["pred_box"] is None:
                continue
            crop = grow_boxes(np.array([o["pred_box"]]), 0.4, w, h)[0]
            c = cut(color, crop)
            if o["class"] != "unknown":
                real_stats.append({"class": o["class"], **image_stats(c)})
            lb, pb = np.array(o["box"], float), np.array(o["pred_box"], float)
            la, pa = np.prod(lb[2:] - lb[:2]), np.prod(pb[2:] - pb[:2])
            side = np.sqrt(la)
            box_rows.append({"set": set_name, "iou": o["iou"], "area ratio": pa / la,
                             "centre offset / side": float(np.linalg.norm((pb[:2] + pb[2:] - lb[:2] - lb[2:]) / 2)
                                                           / side)})
            k = ycb_key(o["ycb"])
            if k in dims and o["extent"] is not None:
                m, t = sorted_dims(o["extent"]), dims[k]
                ext_rows.append({"set": set_name, "frame": fr["frame"], "class": o["class"], "ycb": o["ycb"],
                                 "measured": m, "true": t, "diff": [mj - tj for mj, tj in zip(m, t)]})

    classes = sorted({s["class"] for s in real_stats})
    synth_stats, synth_ext = [], []
    for cls in classes:
        meta = crops_dir / cls / "metadata.jsonl"
        if not meta.exists():
            continue
        for line in meta.read_text().splitlines():
            row = json.loads(line)
            img = cv2.imread(str(crops_dir / cls / row["file"]))
            if img is not None:
                synth_stats.append({"class": cls, **image_stats(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))})
            k = ycb_key(row.get("truth", {}).get("mesh"))
            if k in dims:
                m, t = sorted_dims(row["extent"]), dims[k]
                synth_ext.append([mj - tj for mj, tj in zip(m, t)])

    keys = [k for k in real_stats[0] if k != "class"]
    print(f"Crop statistics, known-class objects: real {len(real_stats)} crops ({', '.join(classes)}), rendered "
          f"{len(synth_stats)} crops of the same classes; median [10th-90th percentile]\n")
    print("| statistic | real | rendered |")
    print("|---|---|---|")
    for k in keys:
        rv = np.array([s[k] for s in real_stats])
        sv = np.array([s[k] for s in synth_stats])
        print(f"| {k} | {np.median(rv):.3g} [{np.percentile(rv, 10):.3g}-{np.percentile(rv, 90):.3g}] | "
              f"{np.median(sv):.3g} [{np.percentile(sv, 10):.3g}-{np.percentile(sv, 90):.3g}] |")
    print("\nThe proposal box against the labelled box (matched real objects):\n")
    print("| set | matched | IoU median [min] | area ratio median [10th-90th] | centre offset / side median |")
    print("|---|---|---|---|---|")
    for s in sorted({r["set"] for r in box_rows}) + ["all"]:
        rows = [r for r in box_rows if s in ("all", r["set"])]
        iou = np.array([r["iou"] for r in rows])
        ar = np.array([r["area ratio"] for r in rows])
        off = np.array([r["centre offset / side"] for r in rows])
        print(f"| {s} | {len(rows)} | {np.median(iou):.2f} [{iou.min():.2f}] | {np.median(ar):.2f} "
              f"[{np.percentile(ar, 10):.2f}-{np.percentile(ar, 90):.2f}] | {np.median(off):.2f} |")
    print("\nMeasured extent (sorted sides) minus the mesh's sides, metres (objects with a mesh):\n")
    print("| frame | object | measured | true | difference |")
    print("|---|---|---|---|---|")
    for r in ext_rows:
        print(f"| {r['frame']} | {r['ycb']} ({r['class']}) | {' x '.join(f'{x:.3f}' for x in r['measured'])} | "
              f"{' x '.join(f'{x:.3f}' for x in r['true'])} | {' '.join(f'{x:+.3f}' for x in r['diff'])} |")
    d = np.array([r["diff"] for r in ext_rows])
    sd = np.array(synth_ext)
    for name, arr in (("real", d), ("rendered", sd)):
        if len(arr):
            print(f"\n{name}: {len(arr)} views; difference per sorted side, median "
                  f"{' '.join(f'{x:+.3f}' for x in np.median(arr, 0))}, 5th pct "
                  f"{' '.join(f'{x:+.3f}' for x in np.percentile(arr, 5, 0))}, 95th pct "
                  f"{' '.join(f'{x:+.3f}' for x in np.percentile(arr, 95, 0))}")
    if args.json:
        Path(args.json).write_text(json.dumps({"real": real_stats, "rendered": synth_stats, "boxes": box_rows,
                                               "extents": ext_rows}, indent=1))


if __name__ == "__main__":
    main()
