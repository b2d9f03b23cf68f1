"""geomdet.config: validation, the nested and the earlier flat config files, and ProposalConfig.paper() as the
paper's pipeline (checked against brute-force connected components above its plane)."""
import json
from dataclasses import replace

import numpy as np
import pytest

from geomdet import CameraModel, load_png_pair
from geomdet.config import ProposalConfig, SplitConfig, SupportConfig, VoxelConfig, WorkspaceConfig
from geomdet.pipeline import Pipeline
from geomdet.proposals.cluster import cell_reach
from geomdet.proposals.voxels import VoxelHasher
from oracles import brute_force_components

# `geomdet detect --config` file of the defaults as written before the sub-configs (flat keys)
FLAT_DEFAULTS = {
    "leaf_size": 0.01, "min_depth": 0.2, "max_depth": 4.0, "pixel_stride": 2, "workspace": None,
    "distance_threshold": 0.015, "num_hypotheses": 256, "num_scored": 512, "max_planes": 4, "min_plane_points": 300,
    "min_plane_area": 0.06, "min_plane_density": 0.15, "min_height": 0.005, "base_height": 0.006, "max_height": 0.5,
    "cluster_tolerance": 0.02, "min_cluster_size": 50, "max_cluster_size": 25000, "min_thickness": 0.012,
    "fragment_height": 0.03, "max_fragment_width": 0.5, "min_on_table": 0.5, "table_margin": 0.1, "split": True,
    "crease_depth": 0.002, "merge_occluded": True, "border": 0.4, "seed": 0}


def test_bad_values_are_named():
    with pytest.raises(ValueError, match="leaf_size"):
        VoxelConfig(leaf_size=0)
    with pytest.raises(ValueError, match="workspace"):
        WorkspaceConfig(((0, 0, 0), (0, 1, 1)))
    with pytest.raises(ValueError, match="leaf_size"):
        ProposalConfig.from_dict({"leaf_size": -1})
    with pytest.raises(ValueError, match="unknown proposal parameter.*leaf"):
        ProposalConfig.from_dict({"leaf": 0.01})
    with pytest.raises(ValueError, match="unknown split parameter.*depth"):
        ProposalConfig.from_dict({"split": {"depth": 0.01}})
    with pytest.raises(ValueError, match="cluster"):
        ProposalConfig.from_dict({"cluster": 3})


def test_nested_form_round_trips_through_json():
    cfg = ProposalConfig(workspace=WorkspaceConfig(((-1, -1, 0.2), (1, 1, 2))), split=SplitConfig(crease_depth=0.003))
    assert ProposalConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert ProposalConfig.from_dict(ProposalConfig.paper().to_dict()) == ProposalConfig.paper()


def test_flat_files_of_earlier_versions_still_read():
    old = ProposalConfig.from_dict(FLAT_DEFAULTS)
    assert old.band.min_height == 0.005 and old.cut_height == ProposalConfig().cut_height  # below it: no effect
    assert replace(old, band=ProposalConfig().band) == ProposalConfig()
    cfg = ProposalConfig.from_dict({"split": False, "merge_occluded": False, "leaf_size": 0.02,
                                    "workspace": [[-1, -1, 0], [1, 1, 2]]})
    assert not cfg.split.enabled and not cfg.merge.enabled and cfg.voxels.leaf_size == 0.02
    assert cfg.workspace.box == ((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0))


def test_min_cluster_size_keeps_its_four_jobs_in_flat_files():
    cfg = ProposalConfig.from_dict({"min_cluster_size": 30})
    assert cfg.cluster.min_voxels == 30 and cfg.support.min_load == 30 and cfg.support.min_bases == 6
    assert cfg.split.min_piece == 30 and cfg.split.min_voxels == 60
    nested = ProposalConfig.from_dict({"cluster": {"min_voxels": 30}})
    assert nested.cluster.min_voxels == 30 and nested.split.min_piece == ProposalConfig().split.min_piece


def test_band_floor_is_never_below_the_ransac_distance():
    assert ProposalConfig().cut_height == ProposalConfig().plane.distance_threshold
    assert ProposalConfig.from_dict({"min_height": 0.005}).cut_height == 0.015
    assert ProposalConfig.from_dict({"min_height": 0.03}).cut_height == 0.03


def test_paper_turns_off_every_stage_beyond_the_paper():
    paper = ProposalConfig.paper()
    assert not (paper.support.rule or paper.filters.enabled or paper.split.enabled or paper.merge.enabled
                or paper.bases.enabled)
    assert paper.voxels == VoxelConfig() and paper.cluster == ProposalConfig().cluster


def test_paper_pipeline_objects_are_the_components_above_its_plane(samples):
    """With paper(), the objects are exactly the connected components (brute force, k-d tree) of the voxels in
    the height band above the reported plane, of min..max voxels."""
    cam = CameraModel.load(samples / "camera.json")
    cfg = ProposalConfig.paper()
    for name in ("learn0", "learn20", "learn42"):
        frame = load_png_pair(samples / f"{name}-color.png", samples / f"{name}-depth.png", cam)
        det = Pipeline(cfg).detect(frame)
        v = cfg.voxels
        vox = VoxelHasher()(frame.depth, cam.depth, v.leaf_size, v.min_depth, v.max_depth, v.pixel_stride)
        h = vox.centroids @ np.asarray(det.plane.normal).astype(np.float32) + np.float32(det.plane.d)
        keep = (h > cfg.cut_height) & (h <= cfg.band.max_height)
        idx, labels = brute_force_components(vox.centroids, vox.grid, keep, cfg.cluster.tolerance,
                                             cell_reach(cfg.cluster.tolerance, v.leaf_size))
        sizes = sorted((s for s in np.bincount(labels) if cfg.cluster.min_voxels <= s <= cfg.cluster.max_voxels),
                       reverse=True)
        assert [o.n_voxels for o in det.objects] == sizes, name
        assert det.objects and not det.warnings


def test_without_the_support_rule_the_filters_still_apply(samples):
    """Rule off, filters on: where the rule chose the dominant plane anyway (same plane), the objects are the
    default pipeline's, footprint filters included."""
    cam = CameraModel.load(samples / "camera.json")
    default, no_rule = Pipeline(), Pipeline(ProposalConfig(support=SupportConfig(rule=False)))
    same = 0
    for name in ("learn0", "learn5", "learn12", "learn20", "learn28", "learn36", "learn42"):
        frame = load_png_pair(samples / f"{name}-color.png", samples / f"{name}-depth.png", cam)
        a, b = default.detect(frame), no_rule.detect(frame)
        if a.plane == b.plane:
            same += 1
            assert [o.to_dict() for o in a.objects] == [o.to_dict() for o in b.objects], name
    assert same >= 1
