"""Warp kernels: one device-agnostic source for cpu and cuda:N (deprojection, voxel hashing, RANSAC scoring,
connected components, per-object pixel statistics)."""
import warp as wp

wp.config.log_level = wp.LOG_WARNING
