"""The support rule (geomdet.proposals.plane.choose_support) on steep views whose objects show few or no bases:
analytic ray casting of balls on a table that fills the view (no floor to compare with), through geomdet's
Kinect model (projector shadows and ragged edges eat the bases), against the balls' known geometry."""
from __future__ import annotations

import numpy as np
import pytest

from geomdet import CameraModel, Frame
from geomdet.pipeline import Pipeline, ProposalConfig
from geomdet.synth.sensor import SensorConfig, depth_sensor
from scenes import KINECT, Scene, look_at, render

EYE, TARGET = (0.0, -0.4, 0.85), (0.0, 0.0, 0.0)  # 0.85 m above the table, looking down ~65 degrees


def _sphere(o, d, centre, radius):
    """Ray entry distance into a sphere (inf when missed), vectorised over rays d (N, 3) from origin o."""
    oc = o - centre
    a, b, c = (d * d).sum(1), d @ oc, oc @ oc - radius * radius
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def balls_frame(balls, seed: int = 0) -> Frame:
    """Balls ((x, y) metres, radius) resting on a 4 x 4 m table, seen from EYE through the Kinect model."""
    z = render(Scene(table=(4.0, 4.0)), EYE, TARGET, KINECT).astype(np.float64).ravel()
    R, c = look_at(EYE, TARGET)
    v, u = np.mgrid[0:KINECT.height, 0:KINECT.width]
    d = np.stack([(u - KINECT.cx) / KINECT.fx, (v - KINECT.cy) / KINECT.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    d = d @ R.T  # world directions; the ray parameter is the depth
    for (x, y), r in balls:
        t = _sphere(c, d, np.array([x, y, r]), r)
        z = np.where(np.isfinite(t) & ((z == 0) | (t < z)), t, z)
    mm = depth_sensor(z.reshape(KINECT.height, KINECT.width).astype(np.float32), None, KINECT, SensorConfig(),
                      np.random.default_rng(seed))
    return Frame.from_arrays(mm.astype(np.float32) / 1000, np.zeros((KINECT.height, KINECT.width, 3), np.uint8),
                             CameraModel(KINECT))


@pytest.mark.parametrize("balls, bases_hidden", [
    ([((0.1, 0.2), 0.037)], True),  # a lone baseball ~0.95 m away
    ([((0.0, 0.1), 0.05)], True),  # a lone softball
    ([((-0.15, 0.15), 0.037), ((0.15, 0.3), 0.05)], False),  # two balls show enough bases: unchanged
])
def test_balls_without_bases_on_a_table_filling_the_view_are_found(balls, bases_hidden):
    """Each ball is found once, where it is and as high as it is. Without the dominant-plane fallback a lone
    ball's frame gives "nothing stands on the plane" (these views hide the bases the rule asks for), while
    two balls qualify the table by their bases alone."""
    frame = balls_frame(balls)
    det = Pipeline().detect(frame)
    assert det.warnings == []
    R, c = look_at(EYE, TARGET)
    assert abs(np.asarray(det.plane.normal) @ R.T @ [0, 0, 1]) > 0.999
    assert len(det.objects) == len(balls)
    for (x, y), r in balls:
        near = [o for o in det.objects if np.linalg.norm((np.asarray(o.position) @ R.T + c)[:2] - [x, y]) < r]
        assert len(near) == 1, f"ball at ({x}, {y}): {len(near)} detections within its radius"
        assert near[0].extent[2] == pytest.approx(2 * r, abs=0.012)
    strict = Pipeline(ProposalConfig.from_dict({"support": {"dominant_without_bases": False}})).detect(frame)
    if bases_hidden:
        assert strict.objects == [] and strict.warnings == ["nothing stands on the plane"]
    else:
        assert [o.position for o in strict.objects] == [o.position for o in det.objects]


def test_an_empty_table_in_the_same_view_stays_empty():
    """The fallback needs a load: the bare table of the same steep view yields nothing."""
    det = Pipeline().detect(balls_frame([]))
    assert det.objects == []
    assert det.plane is not None


OVER_EYE = (0.0, -0.6, 0.9)
BOX = ((-0.04, -0.04, 0.0), (0.04, 0.04, 0.1))  # 8 x 8 x 10 cm standing at the table's centre


def _column_frame(x: float, bottom: float = 0.16) -> Frame:
    """The box and, over the table at (x, 0.05), a column hanging from `bottom` metres to 0.8 m above it (beyond
    the height band's top, as a robot arm is), seen by an exact Kinect-sized camera."""
    scene = Scene(boxes=[BOX, ((x - 0.05, 0.0, bottom), (x + 0.05, 0.1, 0.8))])
    depth = render(scene, OVER_EYE, TARGET, KINECT)
    return Frame.from_arrays(depth, np.zeros((KINECT.height, KINECT.width, 3), np.uint8), CameraModel(KINECT))


def test_what_stands_right_over_a_box_makes_it_no_object():
    """A box with a column standing right over it (6 cm above its top; unseen-into mass: the band cuts the
    column, so no object claims it) is the foot of something taller and dropped; the same box beside the
    column, under a column hovering 20 cm higher (beyond overhang_reach: a gripper on its way), or with the
    rule off, is found, 10 cm high where it stands."""
    R, c = look_at(OVER_EYE, TARGET)
    under = _column_frame(0.0)
    assert Pipeline().detect(under).objects == []
    off = Pipeline(ProposalConfig.from_dict({"filters": {"max_overhang": 0}})).detect(under).objects
    beside = Pipeline().detect(_column_frame(0.3)).objects
    hovering = Pipeline().detect(_column_frame(0.0, bottom=0.3)).objects
    for objects in (off, beside, hovering):
        assert len(objects) == 1
        assert np.linalg.norm((np.asarray(objects[0].position) @ R.T + c)[:2]) < 0.02
        assert objects[0].extent[2] == pytest.approx(0.1, abs=0.012)


def _two_planes(rng):
    """2000 points on z = -0.6 (a table) and 1900 on a plane tilted 40 degrees about y through it (metres)."""
    table = np.c_[rng.uniform(-0.5, 0.5, (2000, 2)), np.full(2000, -0.6)]
    u = rng.uniform(-0.5, 0.5, (1900, 2))
    tilt = np.c_[u[:, 0] * np.cos(0.7), u[:, 1], -0.6 + 0.3 + u[:, 0] * np.sin(0.7)]
    return np.r_[table, tilt].astype(np.float32)


def test_dominant_plane_does_not_depend_on_the_seed():
    """Two planes of 2000 and 1900 points: a 512-point sample ranks them by chance, so the sample's best alone
    (num_refined=1) returns the smaller for some seeds; counting the 4 best distinct hypotheses on every point
    and refining the winner returns the larger (all its points, and those of the other within about 1 cm of it)
    for every seed."""
    from geomdet.proposals.plane import segment_plane

    pts = _two_planes(np.random.default_rng(3))
    truth = np.abs(pts[:, 2] + 0.6) <= 0.01  # the table's points, and the tilted plane's within 1 cm of it
    wins = [segment_plane(pts, 0.01, seed=s, num_refined=1).inliers[:2000].all() for s in range(30)]
    assert not all(wins)  # the old choice is seed luck
    for s in range(30):
        fit = segment_plane(pts, 0.01, seed=s, num_refined=4)
        assert fit.inliers[:2000].all(), f"seed {s}"
        assert (fit.inliers != truth).sum() <= 20, f"seed {s}"  # only near where the planes cross
        assert abs(fit.normal @ [0, 0, 1]) > 0.9999 and fit.d == pytest.approx(0.6, abs=1e-3)


def test_a_tilted_patch_past_the_table_edge_below_it_is_not_nearer():
    """A small patch 3 cm below the table and past its edge fits a plane tilted 15 degrees whose offset d is
    smaller than the table's, and the table's points lie beyond that plane as the patch's lie beyond the
    table's: the larger plane (the table) judges, so the table is the nearer surface, as the points' heights
    (every patch point below every table point) say."""
    from geomdet.proposals.plane import PlaneFit, SupportCandidate, nearest

    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-0.5, 0.5, (5000, 2)), np.full(5000, -0.6)]
    patch = np.c_[rng.uniform(0.6, 0.8, 300), rng.uniform(-0.2, 0.2, 300), np.zeros(300)]
    th = np.radians(15)
    n = np.array([np.sin(th), 0, np.cos(th)])
    d = 0.63 * np.cos(th) - 0.7 * np.sin(th)  # through (0.7, y, -0.63)
    patch[:, 2] = -(d + n[0] * patch[:, 0]) / n[2]
    points = np.r_[table, patch].astype(np.float32)
    assert patch[:, 2].max() < -0.6  # the oracle: the patch lies beyond the table, seen from the camera above
    on_table = np.r_[np.ones(5000, bool), np.zeros(300, bool)]

    def cand(normal, off, inl):
        return SupportCandidate(PlaneFit(np.asarray(normal, float), float(off), inl), None, int(inl.sum()), 1.0,
                                np.zeros(len(points), bool), 1.0, np.zeros(len(points), bool))

    t, p = cand([0, 0, 1], 0.6, on_table), cand(n, d, ~on_table)
    assert p.fit.d < t.fit.d
    assert nearest([p, t], points, 0.02) is t
    assert nearest([t, p], points, 0.02) is t


def _box_shell(x0, y0, z0, size, step=0.01):
    """Voxel centres (metres) of the four sides and the top of a size-metre cube standing at (x0, y0, z0)."""
    g = np.arange(0, size + 1e-9, step)
    a, h = np.meshgrid(g, g[1:], indexing="ij")
    a, h = a.ravel(), h.ravel()
    sides = [np.c_[x0 + a, np.full_like(a, y0), z0 + h], np.c_[x0 + a, np.full_like(a, y0 + size), z0 + h],
             np.c_[np.full_like(a, x0), y0 + a, z0 + h], np.c_[np.full_like(a, x0 + size), y0 + a, z0 + h]]
    u, v = (m.ravel() for m in np.meshgrid(g, g, indexing="ij"))
    return np.concatenate(sides + [np.c_[x0 + u, y0 + v, np.full_like(u, z0 + size)]])


def test_a_raised_plate_beside_the_table_is_not_the_support():
    """A table (0.8 x 0.8 m, 0.8 m below the camera) with two boxes, and beside it a robot's base plate 6 cm
    higher (0.28 x 0.8 m) with a box on it: both carry loads with bases, and the plate is nearer the camera,
    so nearest-wins took the plate and the boxes on the table were lost. The two are parallel and less than the
    height band apart: a surface and a raised part beside it, and the larger (the table) is the support."""
    from geomdet.config import SupportConfig
    from geomdet.proposals.plane import PlaneFit, candidate, choose_support

    g = np.arange(-0.4, 0.4 + 1e-9, 0.01)
    tx, ty = (m.ravel() for m in np.meshgrid(np.arange(-0.5, 0.3 + 1e-9, 0.01), g, indexing="ij"))
    px, py = (m.ravel() for m in np.meshgrid(np.arange(0.32, 0.6 + 1e-9, 0.01), g, indexing="ij"))
    table, plate = np.c_[tx, ty, np.full_like(tx, -0.8)], np.c_[px, py, np.full_like(px, -0.74)]
    boxes = np.concatenate([_box_shell(-0.3, -0.2, -0.8, 0.1), _box_shell(0.0, 0.1, -0.8, 0.12),
                            _box_shell(0.4, -0.1, -0.74, 0.1)])
    points = np.concatenate([table, plate, boxes]).astype(np.float32)
    kind = np.r_[np.zeros(len(table)), np.ones(len(plate)), np.full(len(boxes), 2)]
    pixels = np.ones(len(points), np.int64)
    up = np.array([0.0, 0.0, 1.0])

    def cand(d, mask):
        return candidate(points, pixels, PlaneFit(up, d, mask), 0.015, 0.5, 0.02, 0.01, 0.02)

    t, p = cand(0.8, kind == 0), cand(0.74, kind == 1)
    assert t.support > 0 and p.support > 0 and t.base.sum() >= 10 and p.base.sum() >= 10  # both loaded, with bases
    chosen, qualified = choose_support([t, p], points, SupportConfig(), 0.5)
    assert qualified and chosen is t
    chosen, qualified = choose_support([p, t], points, SupportConfig(), 0.5)
    assert qualified and chosen is t


def test_a_surface_seen_from_below_is_not_the_support():
    """A loaded table 0.8 m below the camera and, over its far edge, a downward-facing slab (the underside of an
    arm reaching over it: normal 127 degrees from the table's, 13-33 cm above it, a third of it over the table)
    with points on its camera side: both qualify and the slab is nearer, so nearest-wins took it. Under one
    gravity one of two surfaces facing away from each other is seen from below; the larger (the table) stays."""
    from geomdet.config import SupportConfig
    from geomdet.proposals.plane import PlaneFit, candidate, choose_support

    tx, ty = (m.ravel() for m in np.meshgrid(np.arange(-0.5, 0.65 + 1e-9, 0.01), np.arange(-0.4, 0.4 + 1e-9, 0.01),
                                             indexing="ij"))
    table = np.c_[tx, ty, np.full_like(tx, -0.8)]
    n = np.array([-0.8, 0.0, -0.6])  # toward the camera: the camera lies on its positive side (d > 0)
    d = 0.2
    sx, sy = (m.ravel() for m in np.meshgrid(np.arange(0.6, 0.75 + 1e-9, 0.005), np.arange(-0.3, 0.3 + 1e-9, 0.01),
                                             indexing="ij"))
    slab = np.c_[sx, sy, (d + n[0] * sx) / -n[2]]
    assert (slab[:, 2] > -0.8 + 0.12).all() and (slab @ n + d == pytest.approx(0, abs=1e-9))
    hx, hy, hh = (m.ravel() for m in np.meshgrid(np.arange(0.62, 0.7, 0.01), np.arange(-0.05, 0.05, 0.01),
                                                 np.arange(0.02, 0.1, 0.01), indexing="ij"))
    hanging = np.c_[hx, hy, (d + n[0] * hx) / -n[2]] + hh[:, None] * n  # on the slab's camera side
    boxes = np.concatenate([_box_shell(-0.3, -0.2, -0.8, 0.1), _box_shell(0.0, 0.1, -0.8, 0.12)])
    points = np.concatenate([table, slab, hanging, boxes]).astype(np.float32)
    kind = np.r_[np.zeros(len(table)), np.ones(len(slab)), np.full(len(hanging) + len(boxes), 2)]
    pixels = np.ones(len(points), np.int64)
    t = candidate(points, pixels, PlaneFit(np.array([0.0, 0.0, 1.0]), 0.8, kind == 0), 0.015, 0.5, 0.02, 0.01, 0.02)
    s = candidate(points, pixels, PlaneFit(n, d, kind == 1), 0.015, 0.5, 0.02, 0.01, 0.02)
    assert t.base.sum() >= 10 and s.base.sum() >= 10 and t.fit.normal @ s.fit.normal < 0
    assert np.compress(s.fit.inliers, t.on_top).mean() < 0.8  # not dropped as the face of an object on the table
    for order in ([t, s], [s, t]):
        chosen, qualified = choose_support(order, points, SupportConfig(), 0.5)
        assert qualified and chosen is t


def test_a_wall_behind_the_table_does_not_face_away_from_it():
    """A loaded table and, behind it, a larger wall down to the floor with boxes against it: 90 degrees apart, not
    facing away from each other (rule 4 is for surfaces seen from below, over 120 degrees apart), so the wall's
    extra points must not drop the table. With rule 4 at 90 degrees the wall was taken on rendered suite scenes."""
    from geomdet.config import SupportConfig
    from geomdet.proposals.plane import PlaneFit, candidate, choose_support

    tx, ty = (m.ravel() for m in np.meshgrid(np.arange(-0.5, 0.65 + 1e-9, 0.01), np.arange(-0.4, 0.45 + 1e-9, 0.01),
                                             indexing="ij"))
    table = np.c_[tx, ty, np.full_like(tx, -0.8)]
    wx, wz = (m.ravel() for m in np.meshgrid(np.arange(-0.5, 0.65 + 1e-9, 0.01), np.arange(-1.6, -0.25 + 1e-9, 0.01),
                                             indexing="ij"))
    wall = np.c_[wx, np.full_like(wx, 0.46), wz]
    boxes = np.concatenate([_box_shell(-0.3, 0.33, -0.8, 0.12), _box_shell(0.2, 0.33, -0.8, 0.12),
                            _box_shell(0.0, -0.2, -0.8, 0.1)])
    points = np.concatenate([table, wall, boxes]).astype(np.float32)
    kind = np.r_[np.zeros(len(table)), np.ones(len(wall)), np.full(len(boxes), 2)]
    pixels = np.ones(len(points), np.int64)
    t = candidate(points, pixels, PlaneFit(np.array([0.0, 0.0, 1.0]), 0.8, kind == 0), 0.015, 0.5, 0.02, 0.01, 0.02)
    w = candidate(points, pixels, PlaneFit(np.array([0.0, -1.0, 0.0]), 0.46, kind == 1), 0.015, 0.5, 0.02, 0.01,
                  0.02)
    assert w.fit.inliers.sum() > t.fit.inliers.sum() and abs(t.fit.normal @ w.fit.normal) < 1e-9
    for order in ([t, w], [w, t]):
        chosen, qualified = choose_support(order, points, SupportConfig(), 0.5)
        assert qualified and chosen is t
        # rule 4 at 90 degrees (a rendered wall's normal came out a hair over 90 from the table's) took the wall
        chosen, _ = choose_support(order, points, SupportConfig(opposed_cosine=1e-6), 0.5)
        assert chosen is w
