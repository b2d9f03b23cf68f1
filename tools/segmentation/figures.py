"""Figures of docs/segmentation.md from `geomdet eval-seg --json` files.

usage: python tools/segmentation/figures.py RESULTS_DIR docs/img
RESULTS_DIR holds SET-start.json (the code before issue 15, or the configuration
{"fill_holes": false, "max_crease_width": 0.1}, with its paper-clustering baseline), SET-geometry.json and
SET-after.json (--model default) for SET in mosd, m2t2, plain, touching, packed.
"""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

SETS = [("mosd", "mOSD learn\n(real, 45)"), ("m2t2", "M2T2\n(real, 4)"), ("plain", "synthetic\nplain (40)"),
        ("touching", "synthetic\ntouching (40)"), ("packed", "synthetic\npacked (40)")]
RUNS = [("paper", "paper clustering"), ("start", "before issue 15"), ("geometry", "now, geometry only"),
        ("after", "now, with recognition")]


def load(folder: Path, name: str, run: str) -> dict:
    if run == "paper":
        return json.loads((folder / f"{name}-start.json").read_text())["paper clustering (split and merge off)"]
    d = json.loads((folder / f"{name}-{run}.json").read_text())
    return d.get("geomdet", d)


def bars(ax, groups, values, title, labels):
    x = np.arange(len(groups))
    w = 0.8 / len(labels)
    for i, lab in enumerate(labels):
        ax.bar(x + (i - (len(labels) - 1) / 2) * w, values[i], w, label=lab)
    ax.set_xticks(x, groups, fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)


def main(folder: Path, out: Path) -> None:
    metrics = [("F", "Overlap F"), ("BF", "Boundary F"), ("once", "objects found as exactly one proposal")]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, (key, title) in zip(axes, metrics):
        vals = []
        for run, _ in RUNS:
            row = []
            for name, _ in SETS:
                s = load(folder, name, run)["overall"]
                row.append(s["once"] / s["objects"] if key == "once" else s[key])
            vals.append(row)
        bars(ax, [g for _, g in SETS], vals, title, [lab for _, lab in RUNS])
    axes[0].legend(fontsize=8, loc="lower left")
    fig.suptitle("geomdet eval-seg per set (UOIS metrics); machine: Intel Xeon, 2 vCPUs", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "seg-sets.png", dpi=90)
    cats = ["boxes", "stacked", "occluded", "cylindric"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, (key, title) in zip(axes, metrics[:2]):
        vals = [[load(folder, "mosd", run)[c][key] for c in cats] for run, _ in RUNS[:3]]
        bars(ax, cats, vals, f"mOSD learn per category: {title}", [lab for _, lab in RUNS[:3]])
        ax.axhline(0.92 if key == "F" else 0.78, color="k", lw=0.8, ls="--")
    axes[0].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(out / "seg-mosd.png", dpi=90)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
