"""Stage 3: the supporting plane, by RANSAC (hypotheses scored in parallel by Warp) and least-squares refinement.

The table is not always the largest plane: seen from afar, the floor or a wall can hold more points. So
several planes are extracted in turn (each among the points the earlier ones left) and the support is chosen
by this rule (see `choose_support`):

1. a candidate is the largest connected patch of a plane's inliers, and must be a real surface big enough
   for a table: its inliers cover at least ``min_plane_density`` of its footprint (the convex hull of their
   feet), which spans at least ``min_plane_area``; scattered points that happen to fit a plane, the coplanar
   fronts of boxes in a row, and the faces of most boxes do not qualify;
2. a candidate that stands on another (over half of its inliers in the other's height band and over its
   footprint if the two are parallel, over 80 % if not) is the face of an object on it, like the top of a
   box or of a stack, and is dropped, unless the other also stands on it (a small table against a wall);
3. of the rest, those with objects standing on them qualify: at least ``min_load`` voxels over the
   footprint in the height band (its load), and at the bottom of the band (within ``base_band``: the bases of
   objects resting on it) at least ``min_bases`` and ``min_base_share`` of the load. Bases on other
   candidates that have objects on them and do not stand on this one do not count, so a wall does not qualify
   by the table in front of it. A candidate parallel to a qualifying one and nearer the camera by more than
   the height band (a table above the floor) needs no bases: steep views hide the bases of tall or round
   objects. With none qualifying, a candidate with a load that is parallel to any other candidate farther by
   more than the height band qualifies (a single ball on a table whose legs hide from view: neither shows
   bases). Still with none, the dominant free candidate (most pixels) qualifies by its load alone unless
   another candidate with a load shows bases (``dominant_without_bases``): bases choose between loaded
   surfaces, and their absence is no evidence against the only one (a steep view onto a table filling the
   image hides the bases of a lone ball, or of a few tall or wide objects whose load dwarfs them).
4. Of two qualifying candidates whose sides facing the camera face away from each other (normals over 120
   degrees apart, ``opposed_cosine``; a wall and the table are 90 apart), the smaller is dropped: under one
   gravity, one of them is seen from below and cannot hold the objects in view (the underside of a robot arm
   reaching over the table).
5. Of two qualifying parallel candidates less than the height band apart, the smaller (fewer pixels) is
   dropped: a surface and a raised part beside or on it (a robot's base plate next to the table, a board on
   it), not a table above the floor.
6. The nearest qualifying candidate to the camera wins: the table lies between the camera and the floor.
   Nearest is judged where the surfaces are (`nearer`: the other's points lie beyond this plane), falling back
   to the smaller plane offset d; a small floor patch past a table's edge can fit a tilted plane with a smaller
   d than the table's; where each lies beyond the other's plane (planes tilted apart), the larger plane's
   judgement holds. With none, the largest plane is reported and nothing detected.

The thresholds are the fields of geomdet.config.SupportConfig. Without the rule (``SupportConfig.rule`` off,
the paper), the dominant plane is the table.
"""
from __future__ import annotations

import math
from collections.abc import Callable

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..config import PlaneConfig, SupportConfig
from ..kernels import ransac as kr
from ..rows import columns, select, take
from ..warp_arrays import to_warp


@dataclass(frozen=True)
class PlaneFit:
    """A plane n.p + d = 0 (unit normal toward the camera, metres) and its inlier mask over the input points."""

    normal: np.ndarray
    d: float
    inliers: np.ndarray

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed height (metres) of (N, 3) points above the plane."""
        return points @ self.normal.astype(points.dtype) + np.asarray(self.d, dtype=points.dtype)


def fit_plane_lstsq(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through (N, 3) points: unit normal and offset (metres)."""
    return fit_plane_columns(columns(points).astype(np.float64))


def fit_plane_columns(q: np.ndarray) -> tuple[np.ndarray, float]:
    """`fit_plane_lstsq` of points given as a (3, N) C-contiguous float64 array of their coordinates, which it
    overwrites (centred)."""
    c = q.mean(axis=1)
    q -= c[:, None]
    _, vecs = np.linalg.eigh(q @ q.T)
    n = vecs[:, 0]
    return n, float(-n @ c)


def toward_camera(normal: np.ndarray, d: float) -> tuple[np.ndarray, float]:
    """Flip the plane so that the camera (the origin) lies on its positive side."""
    return (normal, d) if d >= 0 else (-normal, -d)


def segment_plane(points: np.ndarray, distance_threshold: float = PlaneConfig.distance_threshold,
                  num_hypotheses: int = PlaneConfig.num_hypotheses, num_scored: int = PlaneConfig.num_scored,
                  refine_iterations: int = PlaneConfig.refine_iterations, seed: int = PlaneConfig.seed,
                  device: str = "cpu", num_refined: int = PlaneConfig.num_refined) -> PlaneFit | None:
    """Dominant plane of (N, 3) points (metres) by RANSAC.

    num_hypotheses planes through random triplets are scored in parallel against num_scored random points; the
    num_refined best distinct ones (`distinct_best`) are counted again on all points, and the one with most
    inliers (points within distance_threshold metres) is refined by least squares until its inliers stop
    changing (`refine_plane`). A sample of a few hundred points ranks two large planes by chance, and the best
    few hypotheses of a sample are copies of its favourite; counting distinct ones on every point and refining
    to the fixed point make the plane and its inliers hardly depend on the seed. Deterministic for a seed.
    Returns None when no plane can be formed (too few or degenerate points).
    """
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    if len(pts) < 3:
        return None
    rng = np.random.default_rng(seed)
    sample = take(pts, rng.integers(0, len(pts), size=num_scored)) if len(pts) > num_scored else pts
    wp_sample = to_warp(sample, wp.vec3, device)
    blocks = -(-num_hypotheses // kr.PLANES_PER_THREAD)
    planes = wp.zeros(blocks * kr.PLANES_PER_THREAD, dtype=wp.vec4, device=device)  # padding: degenerate
    scores = wp.empty(blocks * kr.PLANES_PER_THREAD, dtype=wp.int32, device=device)
    wp.launch(kr.score_planes, dim=blocks, inputs=[wp_sample, int(seed), int(num_hypotheses),
                                                   float(distance_threshold)], outputs=[planes, scores], device=device)
    s = scores.numpy()[:num_hypotheses]
    q = planes.numpy()[:num_hypotheses].astype(np.float64)
    best = best_hypothesis(pts, sample, q, s, distance_threshold, num_refined)
    if best is None:
        return None
    normal, d = q[best, :3], float(q[best, 3])
    normal, d, inliers = refine_plane(pts, normal, d, distance_threshold, refine_iterations - 1)
    normal, d = toward_camera(normal, d)
    return PlaneFit(normal=normal, d=d, inliers=inliers)


def refine_plane(pts: np.ndarray, normal: np.ndarray, d: float, distance_threshold: float, iterations: int,
                 inliers: np.ndarray | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares refinement of a plane on its inliers (points within distance_threshold metres), repeated
    until the inliers stop changing, at most `iterations` times: the fixed point hardly depends on where the
    hypothesis started, so neither do the plane and its inliers. Returns the normal, offset and inlier mask."""
    if inliers is None:
        inliers = np.abs(pts @ normal.astype(np.float32) + np.float32(d)) <= distance_threshold
    coords = None  # (3, N) float64, made once for every iteration's inliers (the same values as each one's copy)
    for _ in range(iterations):
        if np.count_nonzero(inliers) < 3:
            break
        if coords is None:
            coords = columns(pts).astype(np.float64)
        normal, d = fit_plane_columns(coords.compress(inliers, axis=1))
        new = np.abs(pts @ normal.astype(np.float32) + np.float32(d)) <= distance_threshold
        if np.array_equal(new, inliers):
            break
        inliers = new
    return normal, d, inliers


def best_hypothesis(pts: np.ndarray, sample: np.ndarray, planes: np.ndarray, scores: np.ndarray,
                    distance_threshold: float, count: int) -> int | None:
    """segment_plane's choice of the hypothesis to refine (planes (H, 4), sample scores (H,)): of the `count`
    best distinct ones (`distinct_best`), the one with most inliers among all (N, 3) float32 points `pts`; None
    when there is none."""
    kept = distinct_best(sample, planes, scores, distance_threshold, count)
    if not kept:
        return None
    if len(kept) == 1:  # each distinct hypothesis counted on every point at once; one needs no count
        return kept[0]
    counts = (np.abs(pts @ planes[kept, :3].T.astype(np.float32) + planes[kept, 3].astype(np.float32))
              <= distance_threshold).sum(axis=0)
    return kept[int(np.argmax(counts))]


def distinct_best(sample: np.ndarray, planes: np.ndarray, scores: np.ndarray, distance_threshold: float,
                  count: int) -> list[int]:
    """Indices of up to `count` best-scoring hypotheses (planes (H, 4), sample scores (H,)) that are distinct
    planes: each shares at most half its sample inliers with any better one kept. Without this, the best few
    hypotheses are all the same plane, the one the sample happened to favour."""
    if count == 1:  # the greedy choice below keeps the best (the first of equal scores) and stops there
        best = int(np.argmax(scores)) if len(scores) else 0
        return [best] if len(scores) and scores[best] >= 3 else []
    order = np.argsort(-scores, kind="stable")
    order = order[scores[order] >= 3]
    half = scores[order] / 2
    for head in (order[:16 * count], order):  # the greedy choice in score order: a prefix usually holds them all
        inl = (np.abs(sample.astype(np.float64) @ planes[head, :3].T + planes[head, 3])
               <= distance_threshold).astype(np.float32)  # (S, len(head)) in score order
        shared = inl.T @ inl  # sample inliers each pair of hypotheses shares (exact integers)
        kept: list[int] = []
        for i in range(len(head)):
            if len(kept) >= count:
                break
            if not kept or shared[i, kept].max() <= half[i]:
                kept.append(i)
        if len(kept) >= count or len(head) == len(order):
            break
    return [int(order[i]) for i in kept]


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal in-plane axes for a unit normal."""
    x, y, z = (float(c) for c in normal)
    e1 = np.array([0.0, z, -y]) if abs(x) < 0.9 else np.array([-z, 0.0, x])  # normal x (1,0,0) or x (0,1,0)
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([y * e1[2] - z * e1[1], z * e1[0] - x * e1[2], x * e1[1] - y * e1[0]])
    return np.stack([e1, e2])


@dataclass(frozen=True)
class Footprint:
    """Where a plane's surface lies: the convex hull of its inliers' feet rasterised on a 2-D grid in the plane
    (cell in metres, origin in plane coordinates). The hull also covers the table behind objects, which they
    occlude."""

    basis: np.ndarray
    origin: np.ndarray
    cell: float
    grid: np.ndarray

    def grown(self, margin: float) -> "Footprint":
        """The footprint grown by margin metres on every side (shrunk for a negative margin)."""
        import cv2

        k = int(np.ceil(abs(margin) / self.cell))
        if k == 0:
            return self
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
        grid = np.pad(self.grid.astype(np.uint8), k)
        grid = cv2.dilate(grid, disc) if margin > 0 else cv2.erode(grid, disc)
        return Footprint(self.basis, self.origin - k * self.cell, self.cell, grid.astype(bool))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether each point's foot (its projection onto the plane) falls on the footprint."""
        i, j = np.floor((self.basis @ np.asarray(points).T - self.origin[:, None]) / self.cell).astype(np.int64)
        ok = (i >= 0) & (j >= 0) & (i < self.grid.shape[0]) & (j < self.grid.shape[1])
        return self.grid[np.where(ok, i, 0), np.where(ok, j, 0)] & ok


@dataclass(frozen=True)
class SupportCandidate:
    """A candidate supporting plane: its fit, footprint, pixel weight and the voxels standing on it."""

    fit: PlaneFit
    footprint: Footprint
    pixels: int
    density: float
    on_top: np.ndarray
    area: float
    base: np.ndarray

    @property
    def support(self) -> int:
        """Voxels standing on the plane (in its height band, over its footprint)."""
        return int(self.on_top.sum())


def largest_patch(points: np.ndarray, fit: PlaneFit, cell: float,
                  bridge: np.ndarray | None = None, max_cells: int = 1 << 22) -> tuple[PlaneFit, Footprint]:
    """The plane with only the inliers of its largest 8-connected patch on a grid of `cell` metres, and the
    patch's footprint (the convex hull of its inliers' cells). `bridge` points (on the plane but claimed by
    another) connect patches without becoming inliers or widening the footprint. A plane wider than max_cells
    cells of `cell` metres gets coarser cells, so the grid's memory stays bounded whatever the points."""
    import cv2

    basis = plane_basis(fit.normal)
    idx = np.flatnonzero(fit.inliers | bridge) if bridge is not None else np.flatnonzero(fit.inliers)
    uv = basis @ take(points, idx).T
    span = uv.max(axis=1) - uv.min(axis=1)
    cell = max(cell, cell * math.sqrt(float(np.prod(span / cell + 5)) / max_cells))
    while float(np.prod(span / cell + 5)) > max_cells:  # the 2-cell margins do not shrink with the cells
        cell *= 1.1
    origin = uv.min(axis=1) - 2 * cell
    i, j = ((uv - origin[:, None]) / cell).astype(np.int32)
    grid = np.zeros((i.max() + 3, j.max() + 3), dtype=np.uint8)
    flat = i * grid.shape[1] + j
    grid.ravel()[flat] = 1
    _, labels = cv2.connectedComponents(grid, connectivity=8)
    lab = np.take(labels, flat)
    own = fit.inliers[idx]
    best = int(np.argmax(np.bincount(np.compress(own, lab)))) if own.any() else 1
    mine = own & (lab == best)
    keep = np.zeros(len(points), dtype=bool)
    keep[np.compress(mine, idx)] = True
    patch = np.zeros_like(grid)
    patch.ravel()[np.compress(mine, flat)] = 1
    if mine.any():
        cv2.fillConvexPoly(patch, cv2.convexHull(row_ends(patch)), 1)
    return PlaneFit(fit.normal, fit.d, keep), Footprint(basis, origin, cell, patch.astype(bool))


def row_ends(grid: np.ndarray) -> np.ndarray:
    """(M, 1, 2) int32 (x, y) of the first and last set cell of every row that has one: the same convex hull as
    all set cells, from far fewer points."""
    rows = np.flatnonzero(grid.any(axis=1))
    first = grid[rows].argmax(axis=1)
    last = grid.shape[1] - 1 - grid[rows, ::-1].argmax(axis=1)
    return np.stack([np.r_[first, last], np.r_[rows, rows]], axis=1).astype(np.int32)[:, None, :]


def candidate(points: np.ndarray, pixels: np.ndarray, fit: PlaneFit, min_height: float, max_height: float,
              cell: float, leaf: float, base_band: float, bridge: np.ndarray | None = None,
              max_cells: int = 1 << 22) -> SupportCandidate:
    """Measure a plane as a support candidate: its largest connected patch of inliers (a surface, not the
    coplanar faces of several objects), the patch's footprint, inlier density over it (fraction of footprint
    cells of leaf size that hold an inlier), which points stand on it (heights in (min_height, max_height]
    metres) and which of those are bases (within base_band metres of min_height); the footprint grid holds at
    most max_cells cells (see largest_patch)."""
    fit, footprint = largest_patch(points, fit, cell, bridge, max_cells)
    area = footprint.grid.sum() * footprint.cell ** 2  # the grid's own cells: coarser on a huge plane
    density = float(fit.inliers.sum() * leaf * leaf / max(area, 1e-9))
    h = fit.height(points)
    band = (h > min_height) & (h <= max_height) & ~fit.inliers
    on_top = np.zeros(len(points), dtype=bool)
    in_band = np.flatnonzero(band)
    on_top[in_band] = footprint.contains(take(points, in_band))
    base = on_top & (h <= min_height + base_band)
    return SupportCandidate(fit, footprint, int(np.compress(fit.inliers, pixels).sum()), density, on_top,
                            float(area), base)


def fit_plane(points: np.ndarray, cfg: PlaneConfig, seed: int, device: str) -> PlaneFit | None:
    """`segment_plane` with the parameters of `cfg` and the given seed."""
    return segment_plane(points, cfg.distance_threshold, cfg.num_hypotheses, cfg.num_scored, cfg.refine_iterations,
                         seed, device, cfg.num_refined)


PlaneFitter = Callable[[np.ndarray, int], PlaneFit | None]
"""fit(active, seed): the dominant plane among the `active` rows of one set of points (`fit_plane` on those rows),
its inliers over all the rows; None when no plane can be formed."""


def host_fitter(cfg: PlaneConfig, device: str = "cpu") -> Callable[[np.ndarray], PlaneFitter]:
    """The `PlaneFitter` maker of the host path: for (N, 3) points, `fit_plane` on the active rows."""
    def make(points: np.ndarray) -> PlaneFitter:
        def fit(active: np.ndarray, seed: int) -> PlaneFit | None:
            idx = np.flatnonzero(active)
            if len(idx) == len(points):
                return fit_plane(points, cfg, seed, device)
            sub = fit_plane(take(points, idx), cfg, seed, device)
            if sub is None:
                return None
            full = np.zeros(len(points), dtype=bool)
            full[np.compress(sub.inliers, idx)] = True
            return PlaneFit(sub.normal, sub.d, full)
        return fit
    return make


def find_support(points: np.ndarray, pixels: np.ndarray, min_height: float, max_height: float, leaf: float,
                 cfg: SupportConfig, ransac: PlaneConfig, device: str = "cpu",
                 fit: PlaneFitter | None = None) -> tuple[SupportCandidate | None, bool]:
    """The supporting plane of (N, 3) voxel centroids (metres; `pixels` per voxel) by the rule in this module's
    docstring, and whether it qualified (has objects on it); the height band is (min_height, max_height]
    metres. Planes are extracted in turn by `fit` (default: `host_fitter`), each among the points that are no
    earlier plane's inliers; where a plane crosses an earlier one, the points they share still connect its
    patches."""
    fit = fit or host_fitter(ransac, device)(points)
    remaining = np.ones(len(points), dtype=bool)
    found: list[SupportCandidate] = []
    for k in range(cfg.max_planes):
        if int(remaining.sum()) < cfg.min_plane_points:
            break
        plane = fit(remaining, ransac.seed + k)
        if plane is None or plane.inliers.sum() < cfg.min_plane_points:
            break
        bridge = ~remaining & (np.abs(plane.height(points)) <= ransac.distance_threshold) if found else None
        c = candidate(points, pixels, plane, min_height, max_height, cfg.footprint_cell, leaf, cfg.base_band, bridge,
                      cfg.max_footprint_cells)
        found.append(c)
        remaining &= ~plane.inliers
    return choose_support(found, points, cfg, max_height)


def choose_support(found: list[SupportCandidate], points: np.ndarray, cfg: SupportConfig,
                   max_height: float) -> tuple[SupportCandidate | None, bool]:
    """Apply the support rule to measured candidates: (the support, True), or (the largest real plane or None,
    False) when no candidate has objects on it. max_height: the top of the height band (metres)."""
    min_support, parallel = cfg.min_load, cfg.parallel_cosine
    real = [c for c in found if c.density >= cfg.min_plane_density and c.area >= cfg.min_plane_area
            and c.fit.inliers.sum() >= cfg.min_plane_points]

    def stands_on(c, o):
        share = np.compress(c.fit.inliers, o.on_top).mean()
        return share > (cfg.face_share_parallel if abs(o.fit.normal @ c.fit.normal) > parallel else cfg.face_share)

    free = [c for c in real if not any(o is not c and stands_on(c, o) and not stands_on(o, c) for o in real)]

    def bases(c):
        """c's bases, less those on other candidates that have objects on them and do not stand on c (the foot
        of a wall behind a table is not the table's)."""
        idx = np.flatnonzero(c.base)
        near = np.zeros(len(idx), dtype=bool)
        for o in real:
            if o is not c and o.support >= min_support and not stands_on(o, c):
                near |= np.abs(o.fit.height(take(points, idx))) <= cfg.base_band
        return int((~near).sum())

    counted = {id(c): bases(c) for c in free if c.support >= min_support}
    candidates = [c for c in free if id(c) in counted]
    supported = [c for c in candidates if counted[id(c)] >= max(cfg.min_bases, cfg.min_base_share * c.support)]
    # a plane parallel to a supported one, between it and the camera and above its height band (a table
    # above the floor) needs no bases: steep views hide the bases of tall or round objects, and a wall's
    # confusion of fronts with bases cannot arise between parallel planes
    supported += [c for c in candidates if all(c is not o for o in supported)
                  and any(abs(c.fit.normal @ o.fit.normal) > parallel and c.fit.d < o.fit.d - max_height
                          for o in supported)]
    if not supported:
        # with none qualified, a plane with a load, parallel to another plane farther by more than the height
        # band (a table above the floor whose few objects, like a single ball, show no bases, and under which
        # the floor's bases hide) is the support
        supported = [c for c in candidates
                     if any(abs(c.fit.normal @ o.fit.normal) > parallel and c.fit.d < o.fit.d - max_height
                            for o in real)]
    if not supported and candidates and cfg.dominant_without_bases:
        # still none: bases are evidence for choosing between loaded surfaces, and their absence is no evidence
        # against a surface (a steep view hides the bases of tall or round objects; a lone ball shows none).
        # Without a rival, the paper's choice stands: the dominant free plane, if it carries a load
        dominant = max(free, key=lambda c: c.pixels)
        if id(dominant) in counted and not any(c is not dominant and counted[id(c)] > 0 for c in candidates):
            supported = [dominant]
    # objects rest on the side of a support that faces the camera: of two qualifying planes whose camera sides
    # face away from each other (normals over 120 degrees apart), one is seen from below under any gravity, so
    # it cannot hold what stands on it in view (the underside of a robot arm over the table); the smaller goes
    supported = [c for c in supported if not any(o.fit.normal @ c.fit.normal < cfg.opposed_cosine
                                                 and o.fit.inliers.sum() > c.fit.inliers.sum() for o in supported)]
    # a parallel plane nearer by more than the height band is a table above the floor; within the band, two
    # loaded parallel surfaces are a surface and a raised part beside or on it (a robot's base plate next to
    # the table, a board on it), and the larger is the support
    supported = [c for c in supported if not any(abs(o.fit.normal @ c.fit.normal) > parallel
                                                 and abs(o.fit.d - c.fit.d) <= max_height and o.pixels > c.pixels
                                                 for o in supported)]
    if supported:
        return nearest(supported, points, cfg.base_band), True
    return (max(free or real, key=lambda c: c.pixels) if real else None), False


def nearer(a: SupportCandidate, b: SupportCandidate, points: np.ndarray, tol: float) -> bool:
    """Whether surface a lies between the camera and surface b, judged where the surfaces are: b's inliers beyond
    a's plane (median height below -tol metres) while a's are not beyond b's. Where neither or both are (parallel
    planes a few centimetres apart, a wall and a table), the plane offsets decide. A small patch of floor seen
    past a table's edge may fit a plane tilted from the floor's, whose offset d comes out smaller than the
    table's; its points still lie far below the table."""
    b_below_a = float(np.median(a.fit.height(select(points, b.fit.inliers)))) < -tol
    a_below_b = float(np.median(b.fit.height(select(points, a.fit.inliers)))) < -tol
    if b_below_a != a_below_b:
        return b_below_a
    if b_below_a:  # each beyond the other's plane: planes tilted apart; the larger plane's extent is the truer
        return int(a.fit.inliers.sum()) > int(b.fit.inliers.sum())
    return a.fit.d < b.fit.d


def nearest(supported: list[SupportCandidate], points: np.ndarray, tol: float) -> SupportCandidate:
    """The qualifying candidate nearest the camera by ``nearer`` (the table lies between the camera and the
    floor), taken in order of plane offset; tol: metres a surface must lie beyond another's plane."""
    ordered = sorted(supported, key=lambda c: c.fit.d)
    best = ordered[0]
    for c in ordered[1:]:
        if nearer(c, best, points, tol):
            best = c
    return best


@dataclass(frozen=True)
class Support:
    """The table: its plane (inliers over all voxels), its footprint (the convex hull of its largest patch of
    inliers) and whether objects stand on it."""

    fit: PlaneFit
    footprint: Footprint
    qualified: bool


def support_plane(points: np.ndarray, pixels: np.ndarray, in_workspace: np.ndarray, min_height: float,
                  max_height: float, leaf: float, ransac: PlaneConfig, cfg: SupportConfig,
                  device: str = "cpu", fitter: Callable[[np.ndarray], PlaneFitter] | None = None) -> Support | None:
    """The stage: the supporting plane among the workspace's voxels (centroids `points`, metres; `pixels` per
    voxel), by the support rule (`find_support`) or, without it, the dominant plane; None when there is none.
    `fitter` makes the plane fitter for the workspace's points (default `host_fitter`; the device path's fits
    on the voxels it holds, geomdet.device_plane)."""
    ws = np.flatnonzero(in_workspace)
    everywhere = len(ws) == len(points)
    pts = points if everywhere else take(points, ws)
    fit = (fitter or host_fitter(ransac, device))(pts)
    if cfg.rule:
        found, qualified = find_support(pts, pixels if everywhere else np.take(pixels, ws), min_height, max_height,
                                        leaf, cfg, ransac, device, fit)
        if found is None:
            return None
        plane, footprint = found.fit, found.footprint
    else:
        plane = fit(np.ones(len(pts), dtype=bool), ransac.seed)
        if plane is None or plane.inliers.sum() < cfg.min_plane_points:
            return None
        # for the filters, if they are on
        footprint = largest_patch(pts, plane, cfg.footprint_cell, max_cells=cfg.max_footprint_cells)[1]
        qualified = True
    inliers = np.zeros(len(points), dtype=bool)
    inliers[np.compress(plane.inliers, ws)] = True
    return Support(PlaneFit(plane.normal, plane.d, inliers), footprint, qualified)
