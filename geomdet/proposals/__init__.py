"""The proposal stages of `geomdet.pipeline.Pipeline`, one module each, in the order a frame goes through them:

voxels (downsample) -> workspace (pass-through box) -> plane (support plane) -> height_band -> cluster ->
filters (table pieces, walls) -> split (creases) -> height_band.drop_cut_objects (cut by the band's top) ->
merge (occlusion) -> bases -> objects (measurements, image boxes, crops) -> masks (pinholes filled). With a
classifier, geomdet.recognition.classifier names the objects and geomdet.recognition.glue rejoins the pieces of
one recognised object. Each stage is a plain function over arrays taking its own sub-config of geomdet.config.
"""
