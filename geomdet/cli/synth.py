"""`geomdet synth scenes|objects`: render synthetic RGB-D tabletop frames with ground truth (geomdet.synth)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..camera import CameraError, CameraModel
from ..synth import (MOTIONS, TABLE_TEXTURES, MeshLibrary, SceneConfig, SensorConfig, SynthError, Synthesizer,
                     ViewConfig, default_camera, default_meshes_dir, generate, rig_camera)
from ..synth.raycast import RayCastError


def _range(text: str) -> tuple[int, int]:
    try:
        parts = [int(p) for p in text.split("-")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or LO-HI, got {text!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or not 0 <= parts[0] <= parts[1]:
        raise argparse.ArgumentTypeError(f"expected N or LO-HI with 0 <= LO <= HI, got {text!r}")
    return parts[0], parts[1]


def _csv(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.split(",") if p.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--meshes", type=Path, default=None,
                        help=f"folder of mesh folders (default: $GEOMDET_YCB or {default_meshes_dir()})")
    common.add_argument("--out", type=Path, required=True, help="output folder")
    common.add_argument("--count", type=int, default=10, help="number of frames (default 10)")
    common.add_argument("--seed", type=int, default=0, help="random seed; same seed, same frames (default 0)")
    common.add_argument("--camera", type=Path, default=None,
                        help="camera.json for the depth camera (default: the bundled mOSD Kinect)")
    common.add_argument("--color-offset", type=float, default=0.025,
                        help="colour camera offset along the depth camera's +x, metres, when the camera.json has "
                             "no colour camera (default 0.025)")
    common.add_argument("--table", type=_csv, default=TABLE_TEXTURES,
                        help=f"table textures to draw from, comma-separated (default {','.join(TABLE_TEXTURES)})")
    common.add_argument("--motion", choices=MOTIONS, default="none", help="camera path per scene (default none)")
    common.add_argument("--frames-per-scene", type=int, default=None,
                        help="frames along each scene's camera path (default 1, or 8 with --motion)")
    common.add_argument("--distance", type=float, nargs=2, default=(0.5, 1.2), metavar=("MIN", "MAX"),
                        help="camera distance to the table target, metres (default 0.5 1.2)")
    common.add_argument("--elevation", type=float, nargs=2, default=(30.0, 70.0), metavar=("MIN", "MAX"),
                        help="look-down angle, degrees (default 30 70)")
    common.add_argument("--occluders", type=float, default=0.0, metavar="P",
                        help="probability of 1-2 occluders (class 'occluder') in front of the objects (default 0)")
    common.add_argument("--ideal", action="store_true", help="perfect sensor: no noise, dropouts or blur")
    common.add_argument("--no-shadows", action="store_true", help="no cast shadows from the light (faster)")
    common.add_argument("--texture-size", type=int, default=1024, help="mesh texture resolution cap (default 1024)")
    common.add_argument("--device", default="cpu", help="cpu or cuda:N (default cpu)")
    common.add_argument("--backend", choices=("auto", "open3d", "warp"), default="auto",
                        help="ray casting: auto = Open3D on cpu, Warp on cuda (default auto)")
    common.add_argument("--workers", type=int, default=1,
                        help="render in this many processes (CPU: use the number of cores; default 1)")
    common.add_argument("--no-progress", action="store_true", help="no progress bar")
    sub = parser.add_subparsers(dest="synth_command", metavar="{scenes,objects}", required=True)
    scenes = sub.add_parser("scenes", parents=[common], help="tabletop scenes with 1-8 objects")
    scenes.add_argument("--objects", type=_range, default=(1, 8), help="object count N or LO-HI (default 1-8)")
    scenes.add_argument("--labels", type=_csv, default=None,
                        help="classes or mesh folders to draw from, comma-separated (default all)")
    scenes.add_argument("--no-unknown", action="store_true", help="leave out meshes that are in no class")
    scenes.add_argument("--touching", action="store_true", help="pack objects against each other (clutter)")
    scenes.add_argument("--gap", type=float, default=0.03, help="clearance between objects, metres (default 0.03)")
    objects = sub.add_parser("objects", parents=[common], help="one object of a class per scene (dataset acquisition)")
    objects.add_argument("--label", required=True, help="class (see the meshes' CLASSES.md) or mesh folder")


def run(args: argparse.Namespace) -> int:
    try:
        library = MeshLibrary(args.meshes, texture_size=args.texture_size)
        camera = CameraModel.load(args.camera) if args.camera else default_camera()
        camera = rig_camera(camera, args.color_offset)
        if args.synth_command == "objects":
            library.names_for(args.label)
            scene_cfg = SceneConfig(objects=(1, 1), table_textures=args.table, occluder_prob=args.occluders,
                                    spread=0.3)
            label, prefix = args.label, f"{args.label}-"
        else:
            scene_cfg = SceneConfig(objects=args.objects, labels=args.labels, include_unknown=not args.no_unknown,
                                    min_gap=args.gap, touching=args.touching, occluder_prob=args.occluders,
                                    table_textures=args.table)
            label, prefix = None, "scene"
        view = ViewConfig(distance=tuple(args.distance), elevation=tuple(args.elevation), motion=args.motion)
        fps_scene = args.frames_per_scene if args.frames_per_scene is not None else 1 if args.motion == "none" else 8
        sensor = SensorConfig.ideal() if args.ideal else SensorConfig()
        synth = Synthesizer(library, camera, scene_cfg, view, sensor, device=args.device, backend=args.backend,
                            light_shadows=not args.no_shadows)
        rate = generate(synth, args.out, args.count, args.seed, fps_scene, label, prefix, not args.no_progress,
                        args.workers)
    except (SynthError, CameraError, RayCastError, OSError) as e:
        print(f"geomdet synth: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.count} frame{'s' if args.count != 1 else ''} to {args.out} "
          f"({rate:.1f} frames/s on {synth.renderer.caster.device}, mesh loading included)")
    return 0
