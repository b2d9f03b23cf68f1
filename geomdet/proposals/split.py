"""Stage 7 (beyond the paper): split clusters of touching or stacked objects at concave creases.

Each object alone is mostly convex; where two objects touch or one stands on another, their surfaces meet in
a concave crease. Crease voxels are set aside, the rest of each cluster falls into pieces by connected
components, small pieces are dissolved, and crease and dissolved voxels join the nearest piece of their
cluster. A cluster with no crease stays whole. A concave surface of one object (a bowl's inside) is a crease
patch, not a line: patches (the crease mask's morphological opening) and creases wider than a junction do not
cut. Where one object stands in front of another, the depth image jumps at the front one's outline (a depth
edge): the voxels behind such a jump cut as creases do, wherever the surfaces' creases are too faint or too
wide to cut. A small object beside a larger one loses most of its voxels to the crease band between them, so a
piece is measured with its share of the crease; one that is small without that share stands apart only if it
looks like an object of its own (its colour differs from every piece it touches, or it is round and mostly
bordered by the table), else it is a strip of its neighbour and joins it. The parameters are
geomdet.config.SplitConfig's fields.
"""
from __future__ import annotations

import math

import numpy as np
import warp as wp

from ..camera import Intrinsics
from ..config import ClusterConfig, SplitConfig
from ..kernels import components as kc
from ..kernels import split as ks
from ..warp_arrays import index_to_warp, mask_to_warp, to_warp
from .cluster import cell_reach, dense_grid, grow_labels, link_components
from .voxels import VoxelCloud


def _surface_creases(voxels: VoxelCloud, crease_label: np.ndarray, max_width: float) -> np.ndarray:
    """Crease components wider than max_width metres (+-2 sigma across their length): concave surfaces such as
    a bowl's inside, not junctions between objects."""
    members = np.flatnonzero(crease_label >= 0)
    ids, label = np.unique(np.take(crease_label, members), return_inverse=True)
    n = np.bincount(label, minlength=len(ids)).astype(np.float64)
    big = np.flatnonzero(n >= 8)  # components of fewer voxels never count as wide
    wide = np.zeros(len(voxels), dtype=bool)
    if len(big) == 0:
        return wide
    p = np.take(voxels.centroids, members, axis=0).astype(np.float64)
    mean = np.stack([np.bincount(label, p[:, a], len(ids)) for a in range(3)], 1)[big] / n[big, None]
    second = np.zeros((len(big), 3, 3))
    for a, b in ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2)):  # the lower triangle, all eigvalsh reads
        second[:, a, b] = np.bincount(label, p[:, a] * p[:, b], len(ids))[big]
    cov = second / n[big, None, None] - mean[:, :, None] * mean[:, None, :]
    width = 4.0 * np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, 1], 0.0))
    flag = np.zeros(len(ids), dtype=bool)
    flag[big] = width > max_width
    wide[members] = flag[label]
    return wide


def depth_edge_pairs(voxels: VoxelCloud, keep: np.ndarray, depth: np.ndarray, stride: int,
                     jump: float) -> np.ndarray:
    """(K, 2) voxel indices (near, far) across depth edges: 4-neighbouring pixels of the `stride` grid (the hashed
    ones) in different kept voxels, the far one's depth (metres) more than `jump` times the nearer depth behind
    the near one's. At 2 % such jumps are 72 % of the pixel pairs across two objects' shared outline and under
    0.5 % of those inside one object (synthetic touching set, mOSD learn); 4 % keeps the objects' own steps out."""
    slot = voxels.pixel_slot[::stride, ::stride]
    kept = np.append(keep, False)  # index -1 (no voxel) maps to not kept
    pv = np.where(slot >= 0, np.append(voxels.slot_voxel, -1)[slot], -1)
    on = kept[pv]
    rows, cols = np.flatnonzero(on.any(axis=1)), np.flatnonzero(on.any(axis=0))
    if len(rows) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    window = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))  # the kept voxels' pixels
    pv, on = pv[window], on[window]
    z = np.asarray(depth, dtype=np.float32)[::stride, ::stride][window]
    on &= z > 0
    n = len(voxels)
    codes = []
    for a, b, za, zb, oa, ob in ((pv[:, :-1], pv[:, 1:], z[:, :-1], z[:, 1:], on[:, :-1], on[:, 1:]),
                                 (pv[:-1], pv[1:], z[:-1], z[1:], on[:-1], on[1:])):
        pair = oa & ob & (a != b)
        step = jump * np.minimum(za, zb)
        behind_a, behind_b = pair & (za > zb + step), pair & (zb > za + step)
        codes += [b[behind_a].astype(np.int64) * n + a[behind_a], a[behind_b].astype(np.int64) * n + b[behind_b]]
    code = np.unique(np.concatenate(codes))
    return np.stack([code // n, code % n], axis=1)


def depth_edges(voxels: VoxelCloud, keep: np.ndarray, depth: np.ndarray, stride: int, jump: float) -> np.ndarray:
    """Kept voxels behind a depth edge (the far side of `depth_edge_pairs`), as a mask over the voxels."""
    edge = np.zeros(len(voxels), dtype=bool)
    edge[depth_edge_pairs(voxels, keep, depth, stride, jump)[:, 1]] = True
    return edge


def rejoin_unrelated(label: np.ndarray, before: np.ndarray, pairs) -> np.ndarray:
    """`label` (pieces after the depth-edge cut) with the pieces of one piece of `before` (the crease cut alone)
    rejoined where no depth edge has one in front of the other: a depth edge separates a nearer object from the
    one behind it, not the two visible parts of an object seen on both sides of a nearer one. `pairs`: (near, far)
    voxels across the edges, or a function returning them (called only when a crease piece fell apart)."""
    n = len(label)
    placed = np.flatnonzero((label >= 0) & (before >= 0))
    code, count = np.unique(label[placed].astype(np.int64) * n + before[placed], return_counts=True)
    if len(code) == 0:
        return label
    owner = {}
    for piece, old, size in zip((code // n).tolist(), (code % n).tolist(), count.tolist()):
        if size > owner.get(piece, (0, -1))[0]:
            owner[piece] = (size, old)  # the crease piece most of this piece came from
    if len(owner) == len(set(old for _, old in owner.values())):
        return label  # no crease piece fell apart at the depth edges
    pairs = pairs() if callable(pairs) else pairs
    near, far = label[pairs[:, 0]], label[pairs[:, 1]]
    across = (near >= 0) & (far >= 0) & (near != far)
    front = set(zip(near[across].tolist(), far[across].tolist()))
    groups: dict[int, list[list[int]]] = {}
    for piece, (_, old) in sorted(owner.items()):
        groups.setdefault(old, []).append([piece])
    join = {}
    for parts in groups.values():
        merged: list[list[int]] = []
        for part in parts:
            for m in merged:
                if not any((x, y) in front or (y, x) in front for x in m for y in part):
                    m += part
                    break
            else:
                merged.append(part)
        for m in merged:
            for piece in m:
                join[piece] = min(m)
    out = label.copy()
    on = out >= 0
    out[on] = [join.get(k, k) for k in out[on].tolist()]
    return out


def voxel_lab(centroids: np.ndarray, color: np.ndarray, camera) -> np.ndarray:
    """(N, 3) CIE Lab colour (D65) of each voxel centroid (metres, depth frame) in the colour image (uint8 RGB),
    sampled at its projection (`camera`: a CameraModel, paper eq. 1); NaN where it falls outside the image."""
    uv = np.floor(camera.project_to_color(centroids) + 0.5)
    h, w = color.shape[:2]
    inside = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    u, v = np.where(inside, uv[:, 0], 0).astype(np.int64), np.where(inside, uv[:, 1], 0).astype(np.int64)
    rgb = color[v, u].astype(np.float64) / 255.0
    rgb = np.where(rgb > 0.04045, ((rgb + 0.055) / 1.055) ** 2.4, rgb / 12.92)
    xyz = rgb @ np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]).T
    xyz /= np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    lab = np.stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], axis=1)
    lab[~inside] = np.nan
    return lab


def adjacent_labels(label: np.ndarray, voxels: VoxelCloud, origin, dense: wp.array,
                    of: np.ndarray | None = None) -> set[tuple[int, int]]:
    """Pairs (a, b) of different labels held by two voxels in face-neighbouring cells (6-neighbourhood) of the dense
    grid (`dense_grid`'s origin cell and cell -> voxel array), a being one of the labels flagged in `of` (a mask
    over label values; None: every label). Holds both orders where both labels are flagged."""
    cells = dense.numpy()
    on = np.flatnonzero(label >= 0)
    if of is not None:
        on = on[of[label[on]]]
    at = np.take(voxels.grid, on, axis=0).astype(np.int64) - np.array([origin[0], origin[1], origin[2]])
    shape, a = np.array(cells.shape), label[on]
    codes = []
    for step in np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]):
        there = at + step
        inside = np.flatnonzero(((there >= 0) & (there < shape)).all(axis=1))
        other = cells[tuple(there[inside].T)]
        b = np.where(other >= 0, label[np.maximum(other, 0)], -1)
        differ = (b >= 0) & (b != a[inside])
        codes.append(a[inside][differ].astype(np.int64) * len(label) + b[differ])
    code = np.unique(np.concatenate(codes))
    return set(zip((code // len(label)).tolist(), (code % len(label)).tolist()))


def outline_shared(label: np.ndarray, pieces: np.ndarray, voxels: VoxelCloud, stride: int,
                   window: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Per label value (an array over them, NaN for labels not in `pieces`): the fraction of the outline of that
    label's pixels on the `stride` grid of hashed pixels (pairs of 4-neighbouring pixels, one in the piece, one
    outside) whose outside pixel belongs to another labelled voxel (another piece); the rest is the table,
    background, an unsplit object or no depth. `window`: (first row, last row, first column, last column) of
    that grid holding every pixel of the pieces (`pixel_window`), searched alone when given (same result)."""
    shared = np.full(len(label), np.nan)
    slot = voxels.pixel_slot[::stride, ::stride]
    if window is not None:
        r0, r1, c0, c1 = window
        slot = slot[max(r0 - 1, 0):r1 + 2, max(c0 - 1, 0):c1 + 2]  # one grid pixel more: the outline's far side
    pixel = np.append(label, -1)[np.where(slot >= 0, np.append(voxels.slot_voxel, -1)[slot], -1)]
    want = np.zeros(len(label) + 1, dtype=bool)
    want[pieces] = True
    mine = want[pixel]
    rows, cols = np.flatnonzero(mine.any(axis=1)), np.flatnonzero(mine.any(axis=0))
    if len(rows) == 0:
        return shared
    r0, r1 = max(rows[0] - 1, 0), min(rows[-1] + 2, pixel.shape[0])
    c0, c1 = max(cols[0] - 1, 0), min(cols[-1] + 2, pixel.shape[1])
    window = pixel[r0:r1, c0:c1]
    border = np.zeros(len(label) + 1)
    touching = np.zeros(len(label) + 1)
    for a, b in ((window[:, :-1], window[:, 1:]), (window[:-1], window[1:])):
        for inner, outer in ((a, b), (b, a)):
            edge = want[inner] & (outer != inner)
            border += np.bincount(inner[edge], minlength=len(label) + 1)
            touching += np.bincount(inner[edge & (outer >= 0)], minlength=len(label) + 1)
    seen = want[:-1] & (border[:-1] > 0)
    shared[seen] = touching[:-1][seen] / border[:-1][seen]
    return shared


def keep_separate(label: np.ndarray, core: np.ndarray, sized: np.ndarray, saved: np.ndarray,
                  shared: np.ndarray | None, max_shared: float, lab=None, contrast: float = 0.0,
                  adjacent: set[tuple[int, int]] | None = None, centroids: np.ndarray | None = None,
                  min_roundness: float = 0.0) -> np.ndarray:
    """`label` (the pieces after dissolving small ones) with the `saved` pieces of `core` (small by their
    crease-free voxels, not with their share of the crease, `sized`) restored where they look like objects of
    their own: less than `max_shared` of their outline borders other pieces (`shared`, per label, from
    `outline_shared`: a small object beside another is bordered by it only along the contact), or their median
    Lab colour differs by more than `contrast` (CIE76 delta E) from the core of the piece they were dissolved into
    and of every piece of `sized` next to them (`adjacent` label pairs). With `centroids` (metres) and
    `min_roundness`, the outline test holds only for pieces whose second principal spread (standard deviation) is
    at least that fraction of their first (a banana's cut-off tip is thin). A strip of an object (a bowl's inside,
    a plate's rim around a box) is mostly bordered by the rest of it and has its colour. `lab`: voxel indices ->
    their (k, 3) Lab colours (NaN where unknown; `voxel_lab`), or None (no colour test)."""
    out = label.copy()
    target = {}
    for piece in np.flatnonzero(saved).tolist():
        into = label[core == piece]
        into = into[into >= 0]
        if len(into):
            target[piece] = int(np.bincount(into).argmax())
    if not target:
        return out
    median = {}
    others = {p: {t} | {q for a, q in (adjacent or ()) if a == p and q != p} for p, t in target.items()}
    if lab is not None and contrast > 0:
        wanted = np.zeros(len(core) + 1, dtype=bool)
        wanted[list(set(target) | set().union(*others.values()))] = True
        median = median_lab(lab, np.flatnonzero(wanted[np.where(core >= 0, core, len(core))]), core)
    for piece, t in target.items():
        alone = shared is not None and max_shared > 0 and shared[piece] < max_shared  # NaN: not seen, not alone
        if alone and centroids is not None and min_roundness > 0:
            p = centroids[sized == piece].astype(np.float64)
            spread = np.linalg.eigvalsh(np.cov(p.T)) if len(p) > 3 else np.zeros(3)
            alone = spread[2] > 0 and np.sqrt(max(spread[1], 0.0) / spread[2]) >= min_roundness
        differs = piece in median and all(
            q not in median or float(np.linalg.norm(median[piece] - median[q])) > contrast for q in others[piece])
        if alone or differs:
            out[(sized == piece) & (label == t)] = piece
    return out


def median_lab(lab, index: np.ndarray, labels: np.ndarray) -> dict[int, np.ndarray]:
    """The median CIE Lab colour of each label's voxels among `index` (`lab`: voxel indices -> (k, 3) Lab,
    `voxel_lab`; labels: a label per voxel), voxels without a finite colour left out."""
    colours = lab(index)
    good = np.isfinite(colours).all(axis=1)
    index, colours = index[good], colours[good]
    order = np.argsort(labels[index], kind="stable")
    ids, first = np.unique(labels[index][order], return_index=True)
    return {int(i): np.median(c, axis=0) for i, c in zip(ids, np.split(colours[order], first[1:]))}


def patch_verdicts(voxels: VoxelCloud, keep: np.ndarray, cut: np.ndarray, patches: np.ndarray, lab,
                   tolerance: float, cfg: SplitConfig, grid: tuple, device: str) -> tuple[np.ndarray, np.ndarray]:
    """Two masks over the voxels of the concave patches (`_crease_patches`), judged by the colours around them
    (CIE76 delta E of median Lab colours, `lab`: voxel indices -> (k, 3) Lab, `voxel_lab`), against the
    neighbouring pieces (the kept voxels less every crease, `cut`, linked within `tolerance` metres; those of at
    least cfg.min_piece voxels):
    - junctions: patches whose neighbouring pieces differ in colour, two of them by more than cfg.patch_contrast:
      a patch between objects, which cuts;
    - apart: patches whose own colour differs from every neighbouring piece by more than cfg.patch_apart_contrast:
      an object of its own whose visible surface the crease band covers (a small far object pressed against a
      nearer one), which does not cut and is linked on its own. A mug's inside, darker than its wall, passes too
      (synthetic plain scene 28: the mug in two), which is why it is off by default.
    A bowl's inside has the bowl's colour and is bordered by the bowl's own wall and rim: neither."""
    origin, dense = grid
    n = len(voxels)
    junction, apart = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    pieces = link_components(voxels, keep & ~cut, tolerance, grid, device)
    patch = link_components(voxels, patches, cfg.crease_link * voxels.leaf, grid, device)
    size = np.bincount(np.compress(pieces >= 0, pieces), minlength=n)
    combined = np.where(patch >= 0, patch, np.where(size[np.maximum(pieces, 0)] >= cfg.min_piece, pieces, -1))
    of = np.zeros(n, dtype=bool)
    of[patch[patch >= 0]] = True
    touching: dict[int, set[int]] = {}
    for p, q in adjacent_labels(combined, voxels, origin, dense, of):
        if not of[q]:
            touching.setdefault(p, set()).add(q)
    if not touching:
        return junction, apart
    wanted = np.zeros(n, dtype=bool)
    wanted[list(set().union(*touching.values()) | set(touching))] = True
    group = np.where(patch >= 0, patch, pieces)  # labels are member voxels: patch and piece labels never clash
    median = median_lab(lab, np.flatnonzero(wanted[np.maximum(group, 0)] & (group >= 0)), group)
    for p, qs in touching.items():
        c = [median[q] for q in qs if q in median]
        if cfg.patch_contrast > 0 and any(float(np.linalg.norm(a - b)) > cfg.patch_contrast
                                          for k, a in enumerate(c) for b in c[k + 1:]):
            junction |= patch == p
        elif cfg.patch_apart_contrast > 0 and p in median and c and all(
                float(np.linalg.norm(median[p] - b)) > cfg.patch_apart_contrast for b in c):
            apart |= patch == p
    return junction, apart


def _crease_patches(voxels: VoxelCloud, crease: wp.array, wp_keep: wp.array, index: wp.array, grid: tuple,
                    cfg: SplitConfig, device: str) -> np.ndarray:
    """Crease voxels in concave patches (a bowl's inside): the crease mask opened by cfg.patch_reach cells,
    from cores (crease voxels whose kept neighbours within cfg.patch_reach cells are all creases) of at least
    cfg.min_patch voxels. A junction between two objects is a crease line with the objects' own surfaces on both
    sides, and a pocket where several objects meet a small core: opening removes them, also where they run into
    a patch."""
    n, reach = len(voxels), int(cfg.patch_reach)
    origin, dense = grid
    core = wp.zeros(n, dtype=wp.int32, device=device)
    wp.launch(ks.erode, dim=index.shape[0], inputs=[index, voxels.wp_grid, crease, wp_keep, origin, dense, reach],
              outputs=[core], device=device)
    inner = core.numpy() != 0
    if not inner.any():
        return inner
    label = link_components(voxels, inner, cfg.crease_link * voxels.leaf, grid, device)
    size = np.bincount(np.compress(inner, label), minlength=n)
    inner &= size[np.maximum(label, 0)] >= cfg.min_patch
    if not inner.any():
        return inner
    core = mask_to_warp(inner, device)
    count = int(inner.sum())
    for _ in range(reach + int(cfg.patch_grow)):
        grown = wp.zeros(n, dtype=wp.int32, device=device)
        wp.launch(ks.dilate_within, dim=index.shape[0], inputs=[index, voxels.wp_grid, core, crease, origin, dense],
                  outputs=[grown], device=device)
        core = grown
        grown_count = int(np.count_nonzero(core.numpy()))
        if grown_count == count:
            break  # nothing grew: the patches fill their creases, and further steps would change nothing
        count = grown_count
    return core.numpy() != 0


def pixel_window(lo_cell, hi_cell, leaf: float, intrinsics: Intrinsics, stride: int, image_shape: tuple,
                 margin: int = 2) -> tuple[int, int, int, int] | None:
    """(first row, last row, first column, last column) of the `stride` pixel grid over an (H, W) image that holds
    every pixel whose point lies in the box of voxel cells lo_cell..hi_cell (inclusive; `leaf` metres a cell): the
    image of the box's corners (a pinhole camera sees the box's points within them), widened by `margin` grid
    pixels; None when the box reaches behind the camera."""
    x0, y0, z0 = (float(c) * leaf for c in lo_cell)
    x1, y1, z1 = ((float(c) + 1.0) * leaf for c in hi_cell)
    if z0 <= 0.0:
        return None
    u = [intrinsics.fx * x / z + intrinsics.cx for x in (x0, x1) for z in (z0, z1)]
    v = [intrinsics.fy * y / z + intrinsics.cy for y in (y0, y1) for z in (z0, z1)]
    rows, columns = -(-image_shape[0] // stride), -(-image_shape[1] // stride)
    r0, r1 = math.floor(min(v) / stride) - margin, math.ceil(max(v) / stride) + margin
    c0, c1 = math.floor(min(u) / stride) - margin, math.ceil(max(u) / stride) + margin
    return max(r0, 0), min(r1, rows - 1), max(c0, 0), min(c1, columns - 1)


def _pieces_window(voxels: VoxelCloud, label: np.ndarray, pieces: np.ndarray, intrinsics: Intrinsics | None,
                   stride: int) -> tuple[int, int, int, int] | None:
    """`pixel_window` of the voxels whose label is flagged in `pieces` (a mask over label values); None without
    the depth camera's intrinsics or when the box reaches behind the camera."""
    if intrinsics is None:
        return None
    cells = np.take(voxels.grid, np.flatnonzero(pieces[np.maximum(label, 0)] & (label >= 0)), axis=0)
    if len(cells) == 0:
        return None
    return pixel_window(cells.min(axis=0), cells.max(axis=0), voxels.leaf, intrinsics, stride,
                        voxels.pixel_slot.shape)


def _behind_edges(voxels: VoxelCloud, wp_keep: wp.array, depth: np.ndarray, stride: int, jump: float,
                  device: str, window: tuple[int, int, int, int] | None = None) -> wp.array | None:
    """The voxels behind a depth edge (`depth_edge_pairs`' far side) as an int32 mask on the Warp device, by one
    kernel over the hashed pixels (those in `window`, `pixel_window`'s grid rows and columns, when given); None
    when there are none."""
    far = wp.zeros(len(voxels), dtype=wp.int32, device=device)
    h, w = voxels.pixel_slot.shape
    r0, r1, c0, c1 = window or (0, -(-h // stride) - 1, 0, -(-w // stride) - 1)
    if r1 < r0 or c1 < c0:
        return None
    columns = c1 - c0 + 1
    run = 16 if wp.get_device(device).is_cuda else columns  # grid pixels per thread along a row
    wp.launch(ks.behind_depth_edges, dim=(r1 - r0 + 1, -(-columns // run)),
              inputs=[voxels.wp_pixel_slot, voxels.wp_slot_voxel, wp_keep,
                      to_warp(np.ascontiguousarray(depth, dtype=np.float32), wp.float32, device), int(stride),
                      int(run), float(jump), r0, c0, c1], outputs=[far], device=device)
    return far if far.numpy().any() else None


def _dilate(mask: wp.array, index: wp.array, voxels: VoxelCloud, origin, dense, device: str) -> wp.array:
    """`mask` (int32 per voxel) grown by one cell over the voxels listed in `index`."""
    grown = wp.zeros(len(voxels), dtype=wp.int32, device=device)
    wp.launch(ks.dilate, dim=index.shape[0], inputs=[index, voxels.wp_grid, mask, origin, dense], outputs=[grown],
              device=device)
    return grown


def _join_through(voxels: VoxelCloud, label: np.ndarray, extra: np.ndarray, keep: np.ndarray, tolerance: float,
                  grid: tuple, device: str) -> np.ndarray:
    """Component labels (as `link_components` over `keep`) from those of `label` (over `keep` less the voxels in
    `extra`): the components that the `extra` voxels join, by linking only those voxels to their neighbours."""
    if not extra.any():
        return label.copy()
    n = len(voxels)
    parent = to_warp(np.where(label >= 0, label, np.arange(n)).astype(np.int32), wp.int32, device)
    origin, dense = grid
    wp.launch(kc.link_all_neighbours_dense, dim=int(extra.sum()),
              inputs=[index_to_warp(np.flatnonzero(extra), device), voxels.wp_grid, voxels.wp_centroids,
                      mask_to_warp(keep, device), origin, dense, cell_reach(tolerance, voxels.leaf), float(tolerance)],
              outputs=[parent], device=device)
    root = wp.full(n, -1, dtype=wp.int32, device=device)
    index = np.flatnonzero(keep)
    wp.launch(kc.flatten_roots, dim=len(index), inputs=[index_to_warp(index, device), parent], outputs=[root],
              device=device)
    return root.numpy()


def split_clusters(voxels: VoxelCloud, root: np.ndarray, tolerance: float, cfg: SplitConfig, device: str = "cpu",
                   max_dense_cells: int = ClusterConfig.max_dense_cells, grid: tuple | None = None,
                   depth: np.ndarray | None = None, stride: int = 1,
                   intrinsics: Intrinsics | None = None, lab=None) -> np.ndarray:
    """New component labels (smallest member index; -1 = not kept) after splitting each cluster of `root` at
    concave creases: voxels whose neighbours (within cfg.normal_reach cells) sit more than cfg.crease_depth
    metres (beyond cfg.crease_range metres of depth, times the squared ratio) in front of their tangent plane,
    grown by cfg.crease_dilation cells to close gaps. Concave patches (`_crease_patches`) and creases wider than
    cfg.max_crease_width metres are concave surfaces and do not cut. With the frame's `depth` image (metres; its
    pixels hashed every `stride`), voxels behind a depth edge (`depth_edge_pairs`, cfg.edge_jump), grown likewise,
    cut too (except in concave patches, where the edge is an object's own rim over its inside, as a bowl's), and
    the pieces of one crease piece that no edge puts in front of each other are rejoined (`rejoin_unrelated`).
    Pieces under cfg.min_piece voxels are dissolved into their neighbours; crease voxels no piece reaches in
    cfg.grow_steps cells join their cluster's largest piece. Pieces connect within `tolerance` metres. `grid`: a
    `dense_grid` holding at least the clusters' voxels (else one is built). The depth camera's `intrinsics`, when
    given, let the edge search skip the pixels outside the grid box's image (`pixel_window`; same result). With
    cfg.piece_with_crease a piece is measured with its share of the crease; one small without that share stays
    only if little of its outline borders other pieces (cfg.max_shared_outline) or, given `lab` (voxel indices ->
    their (k, 3) Lab colours, `voxel_lab`), its colour differs from every piece it touches (cfg.piece_contrast;
    `keep_separate`)."""
    keep = root >= 0
    n = len(voxels)
    if not keep.any():
        return root
    if grid is None:
        grid = dense_grid(voxels, keep, max_dense_cells, device)
    if grid is None:
        return root
    origin, dense = grid
    wp_keep = mask_to_warp(keep, device)
    index = index_to_warp(np.flatnonzero(keep), device)
    crease = wp.zeros(n, dtype=wp.int32, device=device)
    wp.launch(ks.crease_voxels, dim=index.shape[0],
              inputs=[index, voxels.wp_grid, voxels.wp_centroids, wp_keep, origin, dense, int(cfg.normal_reach),
                      int(cfg.min_neighbours), float(cfg.crease_depth), float(cfg.crease_range)],
              outputs=[crease], device=device)
    edge = None
    if depth is not None and cfg.edge_jump > 0:
        shape = dense.shape
        window = None if intrinsics is None else pixel_window(
            origin, [origin[a] + shape[a] - 1 for a in range(3)], voxels.leaf, intrinsics, stride,
            voxels.pixel_slot.shape)  # the grid's box holds every kept voxel
        edge = _behind_edges(voxels, wp_keep, depth, stride, cfg.edge_jump, device, window)
    for _ in range(cfg.crease_dilation):
        if edge is None:
            crease = _dilate(crease, index, voxels, origin, dense, device)
            continue
        grown = wp.zeros(n, dtype=wp.int32, device=device), wp.zeros(n, dtype=wp.int32, device=device)
        wp.launch(ks.dilate_pair, dim=index.shape[0], inputs=[index, voxels.wp_grid, crease, edge, origin, dense],
                  outputs=list(grown), device=device)
        crease, edge = grown
    cut = keep & (crease.numpy() != 0)
    if not cut.any() and edge is None:
        return root
    patches, apart = None, None
    if cut.any():
        if cfg.patch_reach > 0:
            patches = _crease_patches(voxels, crease, wp_keep, index, grid, cfg, device)
            if patches.any() and lab is not None and (cfg.patch_contrast > 0 or cfg.patch_apart_contrast > 0):
                junction, apart = patch_verdicts(voxels, keep, cut, patches, lab, tolerance, cfg, grid, device)
                patches &= ~junction
                if not apart.any():
                    apart = None
            cut &= ~patches
        crease_label = link_components(voxels, cut, cfg.crease_link * voxels.leaf, grid, device)
        cut &= ~_surface_creases(voxels, crease_label, cfg.max_crease_width)
    before = None

    def pieces_of(mask: np.ndarray) -> np.ndarray:
        if apart is None:
            return link_components(voxels, mask, tolerance, grid, device)
        alone = link_components(voxels, mask & apart, tolerance, grid, device)  # patches apart link on their own
        return np.where(mask & apart, alone, link_components(voxels, mask & ~apart, tolerance, grid, device))

    if edge is not None:
        behind = keep & (edge.numpy() != 0) & ~cut
        if patches is not None:
            behind &= ~patches  # behind a bowl's rim: its own inside
        label = pieces_of(keep & ~cut & ~behind)
        before = _join_through(voxels, label, behind, keep & ~cut, tolerance, grid, device)
        cut |= behind
    else:
        label = pieces_of(keep & ~cut)
    size = np.bincount(np.compress(label >= 0, label), minlength=n)
    small = size < cfg.min_piece
    grown, saved, core, share = None, None, None, None
    tested = cfg.max_shared_outline > 0 or (lab is not None and cfg.piece_contrast > 0)
    if cfg.piece_with_crease and ((label >= 0) & small[np.maximum(label, 0)]).any():
        share = grow_labels(voxels, label, root, origin, dense, cfg.grow_steps, device)  # the crease shared out
        saved = small & (np.bincount(np.compress(share >= 0, share), minlength=n) >= cfg.min_piece)
        if not tested or not saved.any():
            small &= ~saved  # measured with their share: no colour test
            if not small[np.maximum(label, 0)][label >= 0].any():
                grown = share  # nothing more dissolved: the growth below would repeat this one
            saved = None
        else:
            core = label.copy()  # small by the core: dissolved, then restored where they look like objects
    if grown is None:
        label[(label >= 0) & small[np.maximum(label, 0)]] = -1
        if (keep & (label < 0)).any():
            label = grow_labels(voxels, label, root, origin, dense, cfg.grow_steps, device)
    else:
        label = grown
    lost = np.flatnonzero(keep & (label < 0))
    if len(lost):
        # voxels no piece reached join the largest piece of their cluster, or keep the cluster if none survived
        placed = np.flatnonzero(keep & (label >= 0))
        pairs, sizes = np.unique(np.take(root, placed).astype(np.int64) * n + np.take(label, placed),
                                 return_counts=True)
        largest = {}
        for cluster, piece, size in zip((pairs // n).tolist(), (pairs % n).tolist(), sizes.tolist()):
            if size > largest.get(cluster, (0, -1))[0]:
                largest[cluster] = (size, piece)
        label[lost] = [largest.get(r, (0, r))[1] for r in root[lost].tolist()]
    if saved is not None:
        colour = lab is not None and cfg.piece_contrast > 0
        label = keep_separate(label, core, share, saved,
                              outline_shared(share, np.flatnonzero(saved), voxels, stride,
                                             _pieces_window(voxels, share, saved, intrinsics, stride))
                              if cfg.max_shared_outline > 0 else None, cfg.max_shared_outline, lab, cfg.piece_contrast,
                              adjacent_labels(share, voxels, origin, dense, saved) if colour else None,
                              voxels.centroids, cfg.min_roundness)
    if before is not None:
        label = rejoin_unrelated(label, before, lambda: depth_edge_pairs(voxels, keep, depth, stride, cfg.edge_jump))
    return np.where(keep, label, -1).astype(np.int32)


def split_objects(voxels: VoxelCloud, objects: list[np.ndarray], extents: list[np.ndarray], root: np.ndarray,
                  grid: tuple | None, tolerance: float, cfg: SplitConfig,
                  max_dense_cells: int = ClusterConfig.max_dense_cells, device: str = "cpu",
                  depth: np.ndarray | None = None, stride: int = 1,
                  intrinsics: Intrinsics | None = None, color: np.ndarray | None = None,
                  camera=None) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """The stage: split the objects (voxel index arrays; `root`: their cluster label per voxel) of at least
    cfg.min_voxels voxels at creases (and, given the frame's `depth` image hashed every `stride` pixels, at depth
    edges). Returns the objects that stay whole with their extents, and the piece label per voxel (-1
    elsewhere) of those that fell apart, whose pieces go through the filters again. `intrinsics`: the depth
    camera's, to search for edges only where the objects are (same result, less time). `color` (uint8 RGB) and
    `camera` (its CameraModel): the frame's colour image, for cfg.piece_contrast."""
    candidates = np.full(len(voxels), -1, dtype=np.int32)
    for c in objects:
        if len(c) >= cfg.min_voxels:
            candidates[c] = root[c]
    lab = None if color is None or camera is None else (  # sampled only for the pieces the colour test looks at
        lambda index: voxel_lab(np.take(voxels.centroids, index, axis=0), color, camera))
    pieces = split_clusters(voxels, candidates, tolerance, cfg, device, max_dense_cells, grid, depth, stride,
                            intrinsics, lab)
    kept, kept_extents, cut = [], [], np.full(len(voxels), -1, dtype=np.int32)
    for c, e in zip(objects, extents):
        if candidates[c[0]] < 0 or len(np.unique(pieces[c])) == 1:
            kept.append(c)  # not split: the filters' verdict stands
            kept_extents.append(e)
        else:
            cut[c] = pieces[c]
    return kept, kept_extents, cut
