"""`geomdet` command line: each subcommand's front end is its own module, imported only when used: the modules of
this package, and for `serve` and `loadtest` geomdet.service.server and geomdet.clients.loadtest (they ship with
the service and the light client library)."""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help). Each module defines add_arguments(parser) and run(args) -> int.
COMMANDS = {
    "detect": ("geomdet.cli.detect", "detect objects in RGB-D frames (the contract in docs/contracts.md)"),
    "bench": ("geomdet.cli.bench", "benchmark the proposal stages against Open3D"),
    "synth": ("geomdet.cli.synth", "render synthetic RGB-D tabletop frames with ground truth"),
    "collect": ("geomdet.cli.collect", "store labelled crops of one known object (dataset acquisition)"),
    "enroll": ("geomdet.cli.enroll", "add an object as a class from its own views, without retraining"),
    "train": ("geomdet.cli.train", "train a classifier in JAX and export it to ONNX"),
    "calibrate": ("geomdet.cli.calibrate", "calibrate a model's open-set rule on real labelled frames"),
    "eval": ("geomdet.cli.eval", "evaluate recognition over a scene suite"),
    "eval-seg": ("geomdet.cli.eval_seg", "evaluate segmentation against ground-truth masks"),
    "eval-real": ("geomdet.cli.eval_real", "score detection and recognition on real frames against box labels"),
    "serve": ("geomdet.service.server", "serve detect queries over zenoh"),
    "loadtest": ("geomdet.clients.loadtest", "load-test a running detect service"),
    "camera": ("geomdet.io.realsense", "publish a live RGB-D camera (RealSense) on geomdet/<id>/frames"),
    "sim": ("geomdet.sim.pick", "simulated arm picks objects using only geomdet's replies (needs geomdet[sim])"),
}

# optional module -> the extra that installs it (pyproject.toml)
EXTRAS = {"jax": "train", "jaxlib": "train", "onnx": "train", "open3d": "synth", "rosbags": "ros", "rerun": "viz",
          "pyrealsense2": "realsense", "matplotlib": "plot", "pybullet": "sim"}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="geomdet", description="Geometry-based tabletop object detection")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        parser.print_help() if not argv or argv[0] in ("-h", "--help") else parser.error(f"unknown command {argv[0]!r}")
        return 0
    name = argv[0]
    try:
        module = importlib.import_module(COMMANDS[name][0])
        cmd = argparse.ArgumentParser(prog=f"geomdet {name}", description=COMMANDS[name][1])
        module.add_arguments(cmd)
        args = cmd.parse_args(argv[1:])
        return int(module.run(args) or 0)
    except ModuleNotFoundError as e:
        extra = EXTRAS.get((e.name or "").split(".")[0])
        if extra == "synth" and name == "bench":
            extra = "bench"
        if extra is None:
            raise
        print(f"geomdet {name}: error: this needs {e.name}, which the lean install leaves out: "
              f"pip install 'geomdet[{extra}]'", file=sys.stderr)
        return 2
