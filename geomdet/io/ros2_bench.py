"""Benchmark `serve --ros2` on a 30 Hz 640x480 RGB-D stream: how many frames it processes, how many it drops.

A camera process publishes the bundled mOSD frames (colour rgb8 + aligned 16UC1 depth + CameraInfo) on rmw_zenoh
keys at ``--rate`` Hz over loopback; this process runs `Ros2Detector` and counts the Detection3DArray messages
it publishes. The baseline is `Pipeline.detect` alone on the same frames in this process (median ms).

    python -m geomdet.io.ros2_bench --seconds 20 --rate 30 [--workers 1,2]
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "data" / "mosd"


def _frames():
    from geomdet.frame import find_frames, read_color, read_depth

    return [(read_color(c), read_depth(d)) for _, c, d in find_frames(DATA)]


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def publish(endpoint: str, rate: float, seconds: float) -> int:
    """The camera: publish colour, depth and CameraInfo at ``rate`` Hz for ``seconds``; returns frames sent."""
    from geomdet.clients import open_session

    from . import ros2_messages as rm
    from .ros2 import Node
    from .ros2_bridge import Ros2Topics
    from .ros_images import array_to_image_fields

    cam = json.loads((DATA / "camera.json").read_text())
    frames = _frames()
    ts = rm.typestore()
    topics = Ros2Topics()
    with open_session(connect=[endpoint]) as s:
        node = Node(s, ts, name="camera", namespace="/camera")
        pubs = {k: node.create_publisher(t, typ) for k, t, typ in
                (("color", topics.color, rm.IMAGE), ("depth", topics.depth, rm.IMAGE), ("info", topics.info,
                                                                                         rm.CAMERA_INFO))}
        k = np.array([cam["fx"], 0, cam["cx"], 0, cam["fy"], cam["cy"], 0, 0, 1], float)
        time.sleep(1.0)  # let the detector's subscriptions reach us
        n, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < seconds:
            color, depth = frames[n % len(frames)]
            stamp = time.time()
            hdr = rm.header(ts, stamp, "camera_color_optical_frame")
            pubs["info"].publish(rm.build(ts, rm.CAMERA_INFO, header=hdr, width=cam["width"], height=cam["height"],
                                          k=k, distortion_model="plumb_bob", d=np.zeros(5)))
            pubs["depth"].publish(rm.build(ts, rm.IMAGE, header=hdr, **array_to_image_fields(depth, "16UC1")))
            pubs["color"].publish(rm.build(ts, rm.IMAGE, header=hdr, **array_to_image_fields(color, "rgb8")))
            n += 1
            time.sleep(max(0.0, t0 + n / rate - time.monotonic()))
        time.sleep(1.0)
        node.close()
    return n


def baseline_ms(pipeline, frames, repeats: int = 3) -> float:
    from geomdet.camera import CameraModel
    from geomdet.frame import Frame

    cam = CameraModel.load(DATA / "camera.json")
    times = []
    for _ in range(repeats):
        for color, depth in frames:
            t = time.perf_counter()
            pipeline.detect(Frame.from_arrays(depth, color, cam))
            times.append((time.perf_counter() - t) * 1e3)
    return float(np.median(times))


def run_once(workers: int, rate: float, seconds: float) -> dict:
    """One stream of ``seconds`` at ``rate`` Hz through a Ros2Detector with ``workers`` pipelines."""
    from geomdet.clients import open_session
    from geomdet.pipeline import Pipeline

    from . import ros2_messages as rm
    from .ros2_bridge import Ros2Detector

    pipelines = [Pipeline() for _ in range(workers)]
    pipelines[0].warmup()
    base = baseline_ms(pipelines[0], _frames())
    endpoint = _free_endpoint()
    received = []
    with open_session(listen=[endpoint]) as s:
        ts = rm.typestore()
        key = f"0/geomdet/detections_3d/vision_msgs::msg::dds_::Detection3DArray_/{ts.hash_rihs01(rm.DETECTION_3D)}"
        sub = s.declare_subscriber(key, lambda sample: received.append(time.monotonic()))
        with Ros2Detector(s, pipelines) as node:
            t_cpu, t_wall = os.times(), time.monotonic()
            cam = subprocess.run([sys.executable, "-m", "geomdet.io.ros2_bench", "--publish", endpoint, "--rate",
                                  str(rate), "--seconds", str(seconds)], capture_output=True, text=True,
                                 timeout=seconds + 120)
            if cam.returncode != 0:
                raise RuntimeError(f"camera process failed: {cam.stderr}")
            sent = int(cam.stdout.split()[-1])
            time.sleep(1.0)
            st = node.stats()
            end, wall = os.times(), time.monotonic() - t_wall
        sub.undeclare()
    span = (received[-1] - received[0]) if len(received) > 1 else float("nan")
    cpu = end.user + end.system - t_cpu.user - t_cpu.system
    return {"workers": workers, "rate_hz": rate, "seconds": seconds, "frames_sent": sent, "depth_in": st["depth"],
            "color_in": st["color"], "paired": st["paired"], "processed": st["processed"],
            "dropped_replaced": st["dropped"], "unpaired": st["unpaired_color"] + st["unpaired_depth"],
            "detections_received": len(received),
            "output_hz": round((len(received) - 1) / span, 2) if len(received) > 1 else 0.0,
            "latency_ms_p50": st["latency_ms_p50"], "latency_ms_p95": st["latency_ms_p95"],
            "pipeline_alone_ms_median": round(base, 2),
            "kept_fraction": round(st["processed"] / max(1, sent), 3),
            "detector_cpu_cores": round(cpu / wall, 2),
            "detector_cpu_ms_per_processed_frame": round(cpu * 1e3 / max(1, st["processed"]), 1),
            "camera_cpu_cores": round((end.children_user + end.children_system - t_cpu.children_user
                                       - t_cpu.children_system) / wall, 2),
            "load_average_1min": round(os.getloadavg()[0], 2)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m geomdet.io.ros2_bench", description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--rate", type=float, default=30.0)
    p.add_argument("--workers", default="1", help="comma-separated worker counts, run one after another")
    p.add_argument("--publish", metavar="ENDPOINT", help=argparse.SUPPRESS)  # the camera process
    args = p.parse_args(argv)
    if args.publish:
        print(publish(args.publish, args.rate, args.seconds))
        return 0
    for workers in (int(w) for w in args.workers.split(",")):
        print(json.dumps(run_once(workers, args.rate, args.seconds)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
