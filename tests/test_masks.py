"""Pinholes of the label image (geomdet.masks) on hand-built label and depth images."""
import numpy as np

from geomdet.masks import fill_label_holes


def scene():
    labels = np.zeros((120, 160), np.uint16)
    depth = np.full(labels.shape, 1.2, np.float32)  # the table behind
    labels[20:60, 20:70], depth[20:60, 20:70] = 1, 0.9
    labels[20:60, 70:120], depth[20:60, 70:120] = 2, 0.95
    return labels, depth


def test_pinholes_without_depth_or_at_the_surface_are_filled():
    labels, depth = scene()
    holes = labels.copy()
    holes[30:32, 30:33] = 0
    depth[30:32, 30:33] = 0.0  # no depth
    holes[40, 90] = 0  # depth at the object's surface, voxel of no object
    out = fill_label_holes(holes, depth)
    assert (out == labels).all()
    assert (holes[30:32, 30:33] == 0).all(), "the input is not changed"


def test_holes_that_see_through_gaps_and_open_regions_stay():
    labels, depth = scene()
    holes = labels.copy()
    holes[45:50, 40:45] = 0  # a handle's eye: the table 30 cm behind shows through
    depth[45:50, 40:45] = 1.2
    holes[25:35, 69:71] = 0  # a crack between the two objects: bordered by two labels
    holes[20:25, 100:110] = 0  # open to the outside
    out = fill_label_holes(holes, depth)
    assert (out == holes).all()


def test_large_holes_stay():
    labels, depth = scene()
    holes = labels.copy()
    holes[25:55, 25:60] = 0  # 1050 pixels, more than 1e-3 of the image (19.2)
    depth[25:55, 25:60] = 0.0
    assert (fill_label_holes(holes, depth) == holes).all()
    assert (fill_label_holes(holes, depth, max_hole_fraction=0.06) == labels).all()
    assert (fill_label_holes(np.zeros_like(holes), depth) == 0).all()
