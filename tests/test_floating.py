"""The floating-cluster filter (geomdet.proposals.filters.floats): a cluster hanging above the table with the table
seen under it is not an object on the table; one standing on it, or with its foot hidden behind another object, is.
Constructed scenes, then the real frames where a robot holds objects above its table (skipped only where
../shared/data/real-dev is absent)."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from geomdet.config import FilterConfig, ProposalConfig
from geomdet.proposals.filters import floats, seen_table
from geomdet.proposals.plane import PlaneFit

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-dev"
LEAF = 0.01


def box(lo, hi):
    """Voxel centroids filling an axis-aligned box (metres), table frame z up."""
    axes = [np.arange(a + LEAF / 2, b, LEAF) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def scene(holes):
    """A 1 x 1 m table at z = 0 whose inliers miss the (x0, y0, x1, y1) rectangles `holes` (hidden table)."""
    table = box((-0.5, -0.5, -0.01), (0.5, 0.5, 0.0))
    for x0, y0, x1, y1 in holes:
        table = table[~((table[:, 0] > x0) & (table[:, 0] < x1) & (table[:, 1] > y0) & (table[:, 1] < y1))]
    return table


def fit_for(table, cluster):
    points = np.concatenate([table, cluster]).astype(np.float32)
    inliers = np.zeros(len(points), bool)
    inliers[: len(table)] = True
    return points, PlaneFit(np.array([0.0, 0.0, 1.0], np.float32), 0.0, inliers)


@pytest.mark.parametrize("height, hidden, expected", [
    (0.0, True, False),    # stands on the table: the table under it is hidden by it
    (0.20, False, True),   # held 20 cm up, the table seen under it
    (0.20, True, False),   # 20 cm up but the table under it hidden (its foot behind another object): kept
    (0.03, False, False),  # its bottom within max_float of the table
])
def test_floats_needs_height_and_the_table_seen_under_it(height, hidden, expected):
    cfg = FilterConfig()
    cluster = box((-0.05, -0.04, height), (0.05, 0.04, height + 0.1)).astype(np.float32)
    table = scene([(-0.06, -0.05, 0.06, 0.05)] if hidden else [])
    points, fit = fit_for(table, cluster)
    assert floats(cluster, fit, seen_table(points, fit, cfg.float_cell), cfg) is expected


@pytest.fixture(scope="module")
def real():
    if not (REAL / "m2t2" / "camera.json").exists():
        pytest.skip(f"real-dev frames not found at {REAL}")
    return REAL


def test_held_objects_are_dropped_and_table_objects_kept_on_real_frames(real):
    """m2t2 01 and 03: the granola box and the mustard bottle in the gripper (labelled `ignore`) come out as
    proposals only with the filter off; every labelled object on the table found without it is found with it."""
    from geomdet.camera import CameraModel
    from geomdet.evaluation.real import load_labels, match, shipped_labels
    from geomdet.frame import load_png_pair
    from geomdet.pipeline import Pipeline

    labels = load_labels([shipped_labels()])["m2t2"]
    camera = CameraModel.load(real / "m2t2" / "camera.json")
    base = ProposalConfig()
    on, off = Pipeline(base), Pipeline(replace(base, filters=replace(base.filters, max_float=0.0)))
    for name in ("01", "03"):
        frame = load_png_pair(real / "m2t2" / f"{name}-color.png", real / "m2t2" / f"{name}-depth.png", camera)
        held = [g for g in labels[name] if g.ignore]
        table = [g for g in labels[name] if not g.ignore]
        assert held, name
        found = {}
        for key, pipe in (("on", on), ("off", off)):
            boxes = [o.box for o in pipe.detect(frame).objects]
            found[key] = ({i for i, _, _ in match([g.box for g in held], boxes)},
                          {i for i, _, _ in match([g.box for g in table], boxes)})
        assert found["off"][0] == set(range(len(held))) and found["on"][0] == set(), name
        assert found["off"][1] <= found["on"][1], name
