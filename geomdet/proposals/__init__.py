"""The proposal stages of `geomdet.pipeline.Pipeline`, one module each, in the order a frame goes through them:

voxels (downsample) -> workspace (pass-through box) -> plane (support plane) -> height_band -> cluster ->
filters (table pieces, walls) -> split (creases) -> merge (occlusion) -> bases -> objects (measurements, image
boxes, crops). Each stage is a plain function over arrays taking its own sub-config of geomdet.config.
"""
