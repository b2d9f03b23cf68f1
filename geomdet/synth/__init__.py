"""Synthetic RGB-D tabletop frames with exact ground truth (see docs/synth.md).

meshes (textured OBJ meshes, the mesh library, occluder shapes) -> textures (procedural table, floor and wall
textures) -> placement (the scene: table, room, objects, light) -> camera_paths (views and camera motion) ->
raycast (Warp / Open3D ray casting) -> sensor (shading and the Kinect-like depth and colour sensor model) ->
synthesizer (frames, ground truth, files). The command line is geomdet.cli.synth.
"""
from .camera_paths import MOTIONS, ViewConfig, camera_path, look_at
from .errors import SynthError
from .meshes import UNKNOWN, MeshLibrary, Model, default_meshes_dir
from .placement import Scene, SceneConfig, sample_scene
from .sensor import SensorConfig
from .synthesizer import SynthFrame, Synthesizer, default_camera, generate, rig_camera, write_camera, write_frame
from .textures import TABLE_TEXTURES, TextureBank

__all__ = ["MOTIONS", "TABLE_TEXTURES", "UNKNOWN", "MeshLibrary", "Model", "Scene", "SceneConfig", "SensorConfig",
           "SynthError", "SynthFrame", "Synthesizer", "TextureBank", "ViewConfig", "camera_path", "default_camera",
           "default_meshes_dir", "generate", "look_at", "rig_camera", "sample_scene", "write_camera", "write_frame"]
