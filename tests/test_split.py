"""Splitting touching and stacked objects (geomdet.proposals.split)."""
import numpy as np
import pytest

from geomdet import CameraModel, Frame
from geomdet.pipeline import Pipeline, ProposalConfig
from scenes import KINECT, Scene, look_at, render

EYE, TARGET = (0.05, -0.65, 0.55), (0.0, 0.0, 0.05)


def detect(scene, split=True, noise_m=0.0015):
    depth = render(scene, EYE, TARGET, KINECT, noise_m=noise_m)
    return Pipeline(ProposalConfig.from_dict({"split": split})).detect(Frame.from_arrays(depth, None, CameraModel(KINECT)))


def world(det):
    R, c = look_at(EYE, TARGET)
    return [np.asarray(o.position) @ R.T + c for o in det.objects]


def inside(p, lo, hi, margin=0.01):
    return bool(np.all(p >= np.subtract(lo, margin)) and np.all(p <= np.add(hi, margin)))


CASES = {
    "box on a box": Scene(boxes=[((-0.12, -0.09, 0.0), (0.12, 0.09, 0.1)), ((-0.07, -0.05, 0.1), (0.05, 0.06, 0.17))]),
    "boxes face to face": Scene(boxes=[((-0.16, -0.07, 0.0), (0.0, 0.07, 0.12)), ((0.0, -0.04, 0.0), (0.1, 0.1, 0.2))]),
    "can against a box": Scene(boxes=[((-0.15, -0.06, 0.0), (0.0, 0.08, 0.15))], cylinders=[(0.04, 0.0, 0.04, 0.11)]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_touching_objects_are_split(name):
    scene = CASES[name]
    parts = [(lo, hi) for lo, hi in scene.boxes] + [((x - r, y - r, 0.0), (x + r, y + r, h))
                                                    for x, y, r, h in scene.cylinders]
    assert len(detect(scene, split=False).objects) == 1, "the paper's clustering merges them"
    det = detect(scene)
    assert len(det.objects) == len(parts), f"{name}: {len(det.objects)} objects"
    centres = world(det)
    for lo, hi in parts:
        assert sum(inside(p, lo, hi) for p in centres) == 1, f"{name}: no single detection inside {lo}-{hi}"


@pytest.mark.parametrize("scene", [
    Scene(boxes=[((-0.1, -0.07, 0.0), (0.1, 0.07, 0.15))]),
    Scene(cylinders=[(0.0, 0.0, 0.05, 0.14)]),
    Scene(boxes=[((-0.12, -0.08, 0.0), (0.12, 0.08, 0.08))], cylinders=[(0.3, 0.1, 0.035, 0.1)]),
], ids=["box", "can", "separate box and can"])
def test_convex_objects_are_not_split(scene):
    assert len(detect(scene).objects) == len(scene.boxes) + len(scene.cylinders)


YCB = ["025_mug", "024_bowl", "003_cracker_box", "006_mustard_bottle"]


@pytest.fixture(scope="module")
def synthesizer():
    from geomdet.synth import MeshLibrary, Synthesizer, default_meshes_dir

    meshes = default_meshes_dir()
    if not meshes.is_dir():
        pytest.skip(f"YCB meshes not found at {meshes}")

    return Synthesizer(MeshLibrary(meshes, texture_size=256), light_shadows=False)


@pytest.mark.slow
@pytest.mark.parametrize("mesh", YCB)
def test_single_ycb_objects_are_not_split(synthesizer, mesh):
    """A mug with its handle, a bowl, textured boxes: each one object from three views (texture edges cannot
    split what geometry joins)."""
    pipe = Pipeline()
    for index in range(3):
        scene = synthesizer.scene(seed=5, index=index, names=[mesh])
        frame = synthesizer.render(scene, synthesizer.poses(scene, 1)[0], np.random.default_rng(index))
        det = pipe.detect(Frame.from_arrays(frame.depth, frame.color, synthesizer.camera))
        assert len(det.objects) == 1, f"{mesh} view {index}: {len(det.objects)} objects"


def found_once(labels: np.ndarray, mask: np.ndarray) -> list[int]:
    """Ground-truth ids (mask values) found as exactly one proposal: one proposal holds more than half of the
    object's pixels and more than half of no other object's (geomdet.evaluation.segmentation's count)."""
    ids = [int(g) for g in np.unique(mask[mask > 0])]
    found = []
    for g in ids:
        gm = mask == g
        pieces = [p for p in np.unique(labels[gm]) if p and ((labels == p) & gm).sum() > 0.5 * gm.sum()]
        if len(pieces) == 1:
            pm = labels == pieces[0]
            if not any(h != g and ((mask == h) & pm).sum() > 0.5 * (mask == h).sum() for h in ids):
                found.append(g)
    return found


@pytest.mark.slow
def test_bowl_touching_a_can_stays_whole_and_apart(synthesizer):
    """A bowl's inside is a concave patch, not a junction: it must not cut the bowl, and the crease where a can
    touches the bowl (which runs into that patch) must still cut. Without the patch rule the bowl's inside and
    the junction form one wide crease and the bowl is not found as one object."""
    from geomdet.synth import Synthesizer
    from geomdet.synth.placement import SceneConfig

    touching = Synthesizer(synthesizer.library, scene=SceneConfig(touching=True), light_shadows=False)
    scene = touching.scene(seed=7, index=0, names=["024_bowl", "005_tomato_soup_can"])
    frame = touching.render(scene, touching.poses(scene, 1)[0], np.random.default_rng(0))
    rgbd = Frame.from_arrays(frame.depth, frame.color, touching.camera)
    assert sorted(np.unique(frame.mask[frame.mask > 0]).tolist()) == [1, 2]
    without = Pipeline(ProposalConfig.from_dict({"split": {"patch_reach": 0}})).detect(rgbd)
    assert len(found_once(without.labels, frame.mask)) < 2, "the case the rule is for"
    det = Pipeline().detect(rgbd)
    assert len(det.objects) == 2
    assert found_once(det.labels, frame.mask) == [1, 2]


@pytest.mark.slow
def test_a_patch_between_objects_of_different_colours_cuts(synthesizer):
    """Touching scenes 34 and 38 of the seed-2200 set (docs/segmentation.md): a small object pressed against a
    nearer one, its visible surface all crease band, is a concave patch, which does not cut, so the two were one
    proposal. Bordered by pieces of different colours, the patch is a junction (`patch_contrast` 25) and cuts:
    more objects found once, none lost."""
    from geomdet.synth import Synthesizer
    from geomdet.synth.placement import SceneConfig

    touching = Synthesizer(synthesizer.library, scene=SceneConfig(touching=True), light_shadows=False)
    old = Pipeline(ProposalConfig.from_dict({"split": {"patch_contrast": 0}}))
    new = Pipeline(ProposalConfig.from_dict({"split": {"patch_contrast": 25}}))
    for index in (34, 38):
        scene = touching.scene(2200, index)
        frame = touching.render(scene, touching.poses(scene, 1)[0], np.random.default_rng([2200, index, 0, 1]))
        rgbd = Frame.from_arrays(frame.depth, frame.color, touching.camera)
        before, after = found_once(old.detect(rgbd).labels, frame.mask), found_once(new.detect(rgbd).labels, frame.mask)
        assert set(before) < set(after), f"scene {index}: {before} -> {after}"
        depth_only = new.detect(Frame.from_arrays(frame.depth, None, touching.camera))
        assert found_once(depth_only.labels, frame.mask) == before, f"scene {index}: no colour, no colour test"


@pytest.mark.parametrize("field, value", [("patch_reach", -1), ("patch_grow", -2), ("min_patch", 0),
                                          ("piece_contrast", -1.0), ("patch_contrast", -1.0), ("patch_apart_contrast", -1.0), ("max_shared_outline", 1.5),
                                          ("min_roundness", -0.1)])
def test_patch_parameters_are_checked(field, value):
    with pytest.raises(ValueError, match=f"SplitConfig.{field}"):
        ProposalConfig.from_dict({"split": {field: value}})


def edge_voxels_world(scene, jump=0.02):
    """World positions of all voxels and of those behind a depth edge (geomdet.proposals.split.depth_edges), every
    voxel above the table kept."""
    from geomdet.config import VoxelConfig
    from geomdet.proposals.split import depth_edges
    from geomdet.proposals.voxels import VoxelHasher, voxelize

    depth = render(scene, EYE, TARGET, KINECT)
    cfg = VoxelConfig()
    voxels = voxelize(VoxelHasher(), depth, KINECT, cfg)
    R, c = look_at(EYE, TARGET)
    p = voxels.centroids.astype(np.float64) @ R.T + c
    keep = p[:, 2] > 0.005  # off the table top
    edge = depth_edges(voxels, keep, depth, cfg.pixel_stride, jump)
    return p, keep, edge


def test_depth_edges_lie_behind_the_nearer_objects_outline():
    """A low box in front of a tall one (touching it), seen from the front and above: the voxels behind a depth edge
    are the tall box's front face just beside the low box's side edges (where the low box hides the face 10 cm
    behind them; along its top edge the two meet without a jump); none lies on the low box, and one box alone
    has none (its own outline has only the table, not kept, behind it)."""
    low, tall = ((-0.1, -0.16, 0.0), (0.1, -0.06, 0.06)), ((-0.15, -0.06, 0.0), (0.15, 0.06, 0.2))
    p, keep, edge = edge_voxels_world(Scene(boxes=[low, tall]))
    assert edge.sum() >= 10, "the low box's side edges hide strips of the tall box's face"
    assert not (edge & ~keep).any()
    e = p[edge]
    assert np.all(np.abs(e[:, 1] + 0.06) < 0.005), "all on the tall box's front face (y = -6 cm), none on the low box"
    assert np.all((np.abs(e[:, 0]) > 0.095) & (np.abs(e[:, 0]) < 0.13)), "beside the low box's sides (x = +-10 cm)"
    assert np.all(e[:, 2] < 0.065), "no higher than the low box (6 cm)"
    assert (e[:, 0] > 0).any() and (e[:, 0] < 0).any(), "on both sides"
    _, keep_one, edge_one = edge_voxels_world(Scene(boxes=[tall]))
    assert keep_one.sum() > 100 and not edge_one.any()


def test_pieces_no_edge_puts_in_front_of_each_other_are_rejoined():
    """Hand-worked: crease piece 0 fell into pieces 0, 3 and 5 at depth edges; an edge has 3 in front of 0 and of 5,
    so 3 stays apart while 0 and 5 (the two visible sides of an object behind 3) are one again; crease piece 7 fell
    into 7 and 9 with no edge between them (rejoined); piece 10 came alone from crease piece 10 (kept)."""
    from geomdet.proposals.split import rejoin_unrelated

    label = np.array([0, 0, 3, 3, 5, 5, 7, 9, -1, 10])
    before = np.array([0, 0, 0, 0, 0, 0, 7, 7, -1, 10])
    across = np.array([[2, 0], [3, 5], [9, 9]])  # (near, far) voxels
    np.testing.assert_array_equal(rejoin_unrelated(label, before, across), [0, 0, 3, 3, 0, 0, 7, 7, -1, 10])


def labelled_frame(folder, name):
    from geomdet.evaluation.segmentation import read_ground_truth
    from geomdet.frame import load_png_pair

    camera_json = folder / "camera.json" if (folder / "camera.json").exists() else folder.parent / "camera.json"
    camera = CameraModel.load(camera_json)
    frame = load_png_pair(folder / f"{name}-color.png", folder / f"{name}-depth.png", camera)
    ids, _ = read_ground_truth(folder, name)
    return frame, np.where(ids >= 2, ids, 0)


def test_depth_edges_separate_real_stacked_boxes(mosd):
    """mOSD learn19 and learn21 (real Kinect frames of boxes standing on and before each other): with the depth-edge
    cue the proposals merge no two objects and find more objects once than the crease cut alone (learn21: all 3
    once, one split before; learn19: two boxes merged before)."""
    from geomdet.evaluation.segmentation import segmentation_metrics

    without = Pipeline(ProposalConfig.from_dict({"split": {"edge_jump": 0}}))
    for name, objects in (("learn19", 2), ("learn21", 3)):
        frame, gt = labelled_frame(mosd / "learn", name)
        assert len(np.unique(gt[gt > 0])) == objects
        before = segmentation_metrics(without.detect(frame).labels, gt)
        after = segmentation_metrics(Pipeline().detect(frame).labels, gt)
        assert after["merging"] == 0 and after["once"] > before["once"], (name, before, after)
    assert after["once"] == 3, "learn21: every box found once"


def test_an_object_seen_on_both_sides_of_a_nearer_one_stays_whole(samples):
    """Bundled mOSD learn0: a box before a wider one, whose two visible sides join only along a thin strip above the
    nearer box's top edge. The depth edge cuts that strip, and no edge puts one side in front of the other, so
    the two sides are one object again: both boxes found once, as by the crease cut alone."""
    from geomdet.evaluation.segmentation import segmentation_metrics
    from geomdet.proposals.split import depth_edges
    from geomdet.proposals.voxels import VoxelHasher, voxelize

    frame, gt = labelled_frame(samples, "learn0")
    voxels = voxelize(VoxelHasher(), frame.depth, frame.camera.depth, ProposalConfig().voxels)
    assert depth_edges(voxels, np.ones(len(voxels), bool), frame.depth, 2, 0.04).sum() >= 20, "edges to cut along"
    m = segmentation_metrics(Pipeline().detect(frame).labels, gt)
    assert m["once"] == 2 and m["split"] == 0 and m["merging"] == 0


@pytest.mark.parametrize("name", ["learn0", "learn36", "learn42"])
def test_the_edge_kernel_marks_what_the_numpy_definition_does(samples, name):
    """The Warp kernel behind the split's depth-edge cut marks exactly the far voxels of `depth_edge_pairs` (numpy),
    on bundled real frames with every voxel kept, every other voxel kept and the voxels of one image quarter kept,
    searching the whole image and only `pixel_window` (which must then be smaller than the image)."""
    from geomdet.proposals.split import _behind_edges, depth_edge_pairs, pixel_window
    from geomdet.proposals.voxels import VoxelHasher, voxelize
    from geomdet.warp_arrays import mask_to_warp

    frame, _ = labelled_frame(samples, name)
    voxels = voxelize(VoxelHasher(), frame.depth, frame.camera.depth, ProposalConfig().voxels)
    c = voxels.centroids
    quarter = (c[:, 0] < np.median(c[:, 0])) & (c[:, 1] < np.median(c[:, 1]))
    for keep in (np.ones(len(voxels), bool), np.arange(len(voxels)) % 2 == 0, quarter):
        expected = np.zeros(len(voxels), bool)
        expected[depth_edge_pairs(voxels, keep, frame.depth, 2, 0.04)[:, 1]] = True
        assert expected.sum() > 0 or keep is quarter
        cells = voxels.grid[keep]
        window = pixel_window(cells.min(axis=0), cells.max(axis=0), voxels.leaf, frame.camera.depth, 2,
                              frame.depth.shape)
        for w in (None, window):
            got = _behind_edges(voxels, mask_to_warp(keep, "cpu"), frame.depth, 2, 0.04, "cpu", w)
            np.testing.assert_array_equal(np.zeros(len(voxels), bool) if got is None else got.numpy() != 0, expected)
    r0, r1, c0, c1 = window
    assert (r1 - r0 + 1) * (c1 - c0 + 1) < 0.5 * 240 * 320


def components_oracle(voxels, keep, tolerance):
    """Component label (smallest member index, -1 not kept) over kept voxels whose centroids are within
    `tolerance` metres and whose cells are within ceil(tolerance / leaf) cells of each other (scipy)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    index = np.flatnonzero(keep)
    pairs = cKDTree(voxels.centroids[index].astype(np.float64)).query_pairs(tolerance, output_type="ndarray")
    reach = int(np.ceil(tolerance / voxels.leaf - 1e-9))
    near = np.abs(voxels.grid[index[pairs[:, 0]]] - voxels.grid[index[pairs[:, 1]]]).max(axis=1) <= reach
    pairs = pairs[near]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(index), len(index)))
    _, comp = connected_components(graph, directed=False)
    smallest = np.full(comp.max() + 1, len(voxels))
    np.minimum.at(smallest, comp, index)
    label = np.full(len(voxels), -1)
    label[index] = smallest[comp]
    return label


@pytest.mark.parametrize("name", ["learn0", "learn36"])
def test_joining_the_edge_voxels_to_the_pieces_matches_a_full_labelling(samples, name):
    """The split labels the pieces without the voxels behind depth edges, then the pieces with them (the crease
    pieces the rejoin compares with) by linking only those voxels to the pieces: on bundled real frames, with 3 %
    of the voxels (or most of one piece) set aside, both labellings equal scipy's connected components within the
    cluster tolerance, from scratch."""
    from geomdet.proposals.cluster import dense_grid, link_components
    from geomdet.proposals.split import _join_through
    from geomdet.proposals.voxels import VoxelHasher, voxelize

    frame, _ = labelled_frame(samples, name)
    cfg = ProposalConfig()
    voxels = voxelize(VoxelHasher(), frame.depth, frame.camera.depth, cfg.voxels)
    rng = np.random.default_rng(0)
    keep = rng.random(len(voxels)) < 0.5
    grid = dense_grid(voxels, keep, 10 ** 9)
    tol = cfg.cluster.tolerance
    whole = link_components(voxels, keep, tol, grid, "cpu")
    np.testing.assert_array_equal(whole, components_oracle(voxels, keep, tol))
    largest = whole == np.bincount(whole[keep]).argmax()
    for extra in (keep & (rng.random(len(voxels)) < 0.03), largest & (rng.random(len(voxels)) < 0.8)):
        label = link_components(voxels, keep & ~extra, tol, grid, "cpu")
        np.testing.assert_array_equal(label, components_oracle(voxels, keep & ~extra, tol))
        assert len(np.unique(label[label >= 0])) > len(np.unique(whole[whole >= 0]))
        np.testing.assert_array_equal(_join_through(voxels, label, extra, keep, tol, grid, "cpu"), whole)


def test_one_pass_dilates_both_masks_as_the_neighbourhood_definition_does(samples):
    """`dilate_pair` grows two masks (creases, voxels behind depth edges) by one cell over the kept voxels,
    each exactly as the 26-neighbourhood over grid cells says (numpy oracle), on a bundled real frame."""
    import warp as wp
    from scipy.spatial import cKDTree

    from geomdet.kernels import split as ks
    from geomdet.proposals.cluster import dense_grid
    from geomdet.proposals.voxels import VoxelHasher, voxelize
    from geomdet.warp_arrays import index_to_warp, mask_to_warp

    frame, _ = labelled_frame(samples, "learn0")
    voxels = voxelize(VoxelHasher(), frame.depth, frame.camera.depth, ProposalConfig().voxels)
    rng = np.random.default_rng(1)
    keep = rng.random(len(voxels)) < 0.7
    a, b = keep & (rng.random(len(voxels)) < 0.02), keep & (rng.random(len(voxels)) < 0.1)
    origin, dense = dense_grid(voxels, np.ones(len(voxels), bool), 10 ** 9)
    out = [wp.zeros(len(voxels), dtype=wp.int32), wp.zeros(len(voxels), dtype=wp.int32)]
    index = np.flatnonzero(keep)
    wp.launch(ks.dilate_pair, dim=len(index), inputs=[index_to_warp(index, "cpu"), voxels.wp_grid,
                                                      mask_to_warp(a, "cpu"), mask_to_warp(b, "cpu"), origin, dense],
              outputs=out, device="cpu")
    tree = cKDTree(voxels.grid.astype(np.float64))
    for mask, got in zip((a, b), out):
        expected = np.zeros(len(voxels), bool)
        for i in index:
            expected[i] = mask[tree.query_ball_point(voxels.grid[i].astype(np.float64), 1.0, p=np.inf)].any()
        assert expected.sum() > mask.sum()
        np.testing.assert_array_equal(got.numpy() != 0, expected)


@pytest.mark.slow
def test_a_cup_beside_a_box_keeps_the_piece_the_crease_band_ate(synthesizer):
    """A cup touching a cracker box, 1 m away: the crease band between them takes most of the cup's voxels, and
    its crease-free core (under 50 voxels) was dissolved into the box (both merged in all four views). Measured
    with its share of the crease, and with a colour unlike the box's, the cup is a piece of its own; without the
    colour image the colour test cannot pass and the old rule stands."""
    from geomdet.synth import Synthesizer
    from geomdet.synth.placement import SceneConfig

    touching = Synthesizer(synthesizer.library, scene=SceneConfig(touching=True), light_shadows=False)
    scene = touching.scene(seed=0, index=0, names=["003_cracker_box", "065-a_cups"])
    old = Pipeline(ProposalConfig.from_dict({"split": {"piece_with_crease": False}}))
    new = Pipeline()
    for k, pose in enumerate(touching.poses(scene, 4)):
        frame = touching.render(scene, pose, np.random.default_rng(k))
        rgbd = Frame.from_arrays(frame.depth, frame.color, touching.camera)
        assert found_once(old.detect(rgbd).labels, frame.mask) == [], f"view {k}: the case the rule is for"
        assert found_once(new.detect(rgbd).labels, frame.mask) == [1, 2], f"view {k}"
        depth_only = new.detect(Frame.from_arrays(frame.depth, None, touching.camera))
        assert found_once(depth_only.labels, frame.mask) == [], f"view {k}: no colour, no colour test"
