"""`geomdet sim pick`: a simulated Panda clears seeded tabletop scenes using only geomdet's replies.

For each proposal configuration (default: the full pipeline and the paper's, ProposalConfig.paper()) it
starts `geomdet serve` in a separate process, then for each seeded scene drops 1-8 YCB objects on the table
(some touching, some stacked), and loops: the simulated camera publishes a frame on ``geomdet/<cam>/frames``,
the controller asks for the latest frame in the base frame, grasps the nearest object with the suction cup,
lifts it and lays it in the tray, and asks again, until the service reports nothing left to pick. The physics
judges each pick (the object ends in the tray); the simulator's ground truth then names the cause of each
failure. See docs/sim.md.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

CAUSES = ("not_found", "wrong_class", "position_off", "merged", "unreachable", "dropped", "knocked_off")
"""Why an object was not placed: the service never reported it; it carried another label than asked; the cup
met no object face where the reply put it; the reply's box held two or more objects; no joint angles reach the
grasp, or the hand or wrist hit a neighbour on the way down; the cup held it but it did not end in the tray; it left the table without being held."""


@dataclass
class Attempt:
    """One pick: which scene, what the reply said, what the physics did, and the cause when it failed."""

    scene: int
    index: int
    label: str
    position: list
    queries: int
    latency_ms: float
    service_ms: float
    ok: bool
    cause: str | None
    sealed: bool
    body: str | None
    sim_s: float
    tilt_deg: float = 0.0
    """the approach's tilt from straight down the table normal (degrees)."""


@dataclass
class SceneResult:
    scene: int
    objects: list[str]
    placed: int
    causes: dict
    attempts: list[Attempt] = field(default_factory=list)


class Judge:
    """Ground truth for the verdicts only: which objects a reply's box covers and which one a position hits."""

    def __init__(self, cell):
        self.cell = cell

    def covered(self, obj, remaining) -> list:
        """Objects on the table whose AABB centre lies in the reply's base-frame box grown by 1 cm."""
        lo = np.asarray(obj.box3d.min) - 0.01
        hi = np.asarray(obj.box3d.max) + 0.01
        out = []
        for o in remaining:
            a, b = self.cell.aabb(o)
            c = (a + b) / 2
            if np.all(c >= lo) and np.all(c <= hi):
                out.append(o)
        return out

    def matched(self, position, remaining):
        """The object whose AABB (grown by 1 cm) holds the position, nearest centre first; else None."""
        best, best_d = None, np.inf
        for o in remaining:
            a, b = self.cell.aabb(o)
            if np.all(position >= a - 0.01) and np.all(position <= b + 0.01):
                d = float(np.linalg.norm((a + b) / 2 - position))
                if d < best_d:
                    best, best_d = o, d
        return best


def run_scene(cell, arm, camera, perception, publish, rng, scene: int, names: list[str], want: list[str],
              record: Path | None, max_attempts: int | None = None) -> SceneResult:
    """Drop the objects, then pick until the service reports nothing pickable; classify what is left."""
    from .arm import PARK, Unreachable
    from .controller import choose, plan_grasp

    objs = cell.new_scene(rng, names)
    arm.release()
    arm.set_joints(PARK)
    judge = Judge(cell)
    placed, last_cause, fails, felt_at = [], {}, [], []
    res = SceneResult(scene, [o.name for o in objs], 0, {})
    max_attempts = max_attempts or 2 * len(objs) + 2
    by_body = {o.body: o for o in objs}
    for k in range(max_attempts):
        color, depth, _ = camera.render(rng)
        frame_id = f"scene{scene}-look{k}"
        publish(color, depth, frame_id)
        look = perception.look(frame_id, republish=lambda: publish(color, depth, frame_id))
        result = look.result
        remaining = [o for o in objs if o not in placed and cell.on_table(o)]
        target = choose(result, fails) if result.plane is not None else None
        if target is None:
            break
        t0 = time.perf_counter()
        # what the robot itself felt at this place before (its IK or its hand blocked, or no seal) changes
        # the move instead of repeating it
        felt = {f for p, f in zip(fails, felt_at) if np.linalg.norm(np.asarray(target.position) - p) < 0.03}
        grasp = plan_grasp(target, result.plane, result.objects, retry="no_seal" in felt)
        covered = judge.covered(target, remaining)
        aimed = judge.matched(np.asarray(target.position), remaining)
        cause, sealed, held, tilt = None, False, None, 0.0
        try:
            cause, sealed, held, tilt = _execute(cell, arm, grasp, slot=len(placed), tilted="blocked" in felt)
        except Unreachable:
            cause = "unreachable"
            arm.release()
            arm.set_joints(PARK)
            cell.settle(1.0, min_s=0.1)
        held_obj = by_body.get(held)
        ok = cause is None and held_obj is not None and cell.in_tray(held_obj)
        if ok:
            placed.append(held_obj)
            if want and held_obj.label not in want:
                ok, cause = False, "wrong_class"
        elif cause is None:
            cause = "dropped" if sealed else "merged" if len(covered) >= 2 else "position_off"
        if not ok:
            fails.append(np.asarray(target.position))
            felt_at.append("blocked" if cause == "unreachable" else "no_seal" if not sealed else "lost")
            for o in (covered or ([aimed] if aimed is not None else [])):
                last_cause[o.body] = cause
        att = Attempt(scene, k, target.label, [round(x, 4) for x in target.position], look.queries,
                      round(float(sum(look.latencies_ms)), 2), float(result.timing_ms.get("service", 0.0)), ok,
                      cause, sealed, held_obj.name if held_obj is not None else None,
                      round(time.perf_counter() - t0, 3), round(tilt, 1))
        res.attempts.append(att)
        if record is not None:
            _record(record, color, result, target, att)
    causes = Counter()
    for o in objs:
        if o in placed or cell.in_tray(o):
            continue
        causes["knocked_off" if not cell.on_table(o) else last_cause.get(o.body, "not_found")] += 1
    res.placed = sum(1 for o in objs if cell.in_tray(o))
    res.causes = dict(causes)
    return res


def _execute(cell, arm, grasp, slot: int, tilted: bool = False):
    """Reach, descend, seal, lift, carry to tray slot ``slot`` and release; (cause or None, sealed, held body,
    the approach's tilt in degrees). ``tilted``: only tilted approaches (straight down was blocked here)."""
    from .arm import DOWN, FINGERS, PARK, REST
    from .controller import approaches

    cfg = cell.config
    normal = -grasp.approach
    # the hand's pose where the cup meets the top (1 cm pressed in): straight down at the clearest yaw, or
    # tilted away from the neighbours when they crowd it
    touch = grasp.top + 0.01 * grasp.approach
    arm.yaw, a = arm.clearest_pose(touch, grasp.obstacles, np.array(REST), approaches(normal)[1 if tilted else 0:],
                                   straight=not tilted)
    arm.approach = a
    grasp = grasp.tilted(a)
    low = grasp.lowest(normal)  # down to 1.5 cm above the table at most
    q_low = arm.solve(low, seed=np.array(REST))
    q_pre = arm.solve(grasp.pre_grasp, seed=q_low)
    arm.move_free(q_pre)
    cell.step(12)
    hit = arm.linear(grasp.pre_grasp, low, arm.config.descend_speed, stop_on_contact=True)
    sealed = hit is not None and arm.seal(hit, grasp.approach)
    blocked = not sealed and hit is not None and hit[4] not in FINGERS and hit[0] not in (cell.table, cell.tray)
    here = arm.tcp()
    lift = here.copy()
    lift[2] = min(max(grasp.top[2] + 0.1, 0.3 + grasp.height), 0.6)
    held = arm.held
    arm.linear(here, lift, arm.config.lift_speed)
    arm.approach = np.array(DOWN)
    if sealed:
        above, q_above = _tray_approach(arm, cfg, slot, lift[2])
        arm.move_physics(q_above, arm.config.carry_s)
        release = above.copy()
        release[2] = grasp.height + 0.04
        arm.linear(arm.tcp(), release, arm.config.lift_speed)
        arm.release()
        cell.step(int(0.2 / cfg.time_step))
    arm.set_joints(PARK)
    cell.settle(0.8, min_s=0.1)
    tilt = float(np.degrees(np.arccos(np.clip(-a @ normal, -1.0, 1.0))))
    return ("unreachable" if blocked else None), sealed, held, tilt


def _tray_approach(arm, cfg, slot: int, z: float):
    """A point above the tray the arm reaches with the object held, and its joint angles: the slot at the lift
    height, else lower, else the tray's centre. Unreachable when none is."""
    from .arm import Unreachable

    for xy in (tray_slot(cfg, slot), cfg.tray):
        for h in (z, 0.45, 0.35):
            p = np.array([*xy, min(z, h)])
            try:
                return p, arm.solve(p, seed=arm.joints())
            except Unreachable:
                continue
    raise Unreachable("no point above the tray is reachable")


def tray_slot(cfg, k: int) -> tuple[float, float]:
    """Where the k-th object of a scene is laid: a 3x3 grid over the tray (metres, base frame)."""
    i, j = divmod(k % 9, 3)
    step = cfg.tray_size / 3.6
    return cfg.tray[0] + (i - 1) * step, cfg.tray[1] + (j - 1) * step


def _record(folder: Path, color: np.ndarray, result, target, att: Attempt) -> None:
    import cv2

    img = np.ascontiguousarray(color[..., ::-1])
    for o in result.objects:
        c = (0, 0, 255) if o is target else (0, 200, 0)
        cv2.rectangle(img, o.box[:2], (o.box[2] - 1, o.box[3] - 1), c, 2)
    verdict = "placed" if att.ok else att.cause
    cv2.putText(img, f"scene {att.scene} pick {att.index}: {verdict}", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                (255, 255, 255), 2)
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / f"scene{att.scene:03d}-pick{att.index:02d}.png"), img)


def write_strip(folder: Path, out: Path, n: int = 6, width: int = 320, columns: int = 3) -> None:
    """The first ``n`` recorded pick pictures of ``folder`` in rows of ``columns``, each ``width`` pixels wide."""
    import cv2

    files = sorted(folder.glob("scene*-pick*.png"))[:n]
    if not files:
        return
    tiles = [cv2.resize(cv2.imread(str(f)), (width, width * 3 // 4), interpolation=cv2.INTER_AREA) for f in files]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % columns)
    rows = [np.concatenate(tiles[i:i + columns], axis=1) for i in range(0, len(tiles), columns)]
    cv2.imwrite(str(out), np.concatenate(rows, axis=0))


# -- one configuration: service process + simulator ----------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_service(camera_id: str, port: int, proposal: dict, model: str | None, log_path: Path,
                  workers: int) -> subprocess.Popen:
    """`geomdet serve` in its own process on tcp/127.0.0.1:<port> with the given ProposalConfig fields."""
    cfg = log_path.with_suffix(".proposal.json")
    cfg.write_text(json.dumps(proposal))
    cmd = [sys.executable, "-m", "geomdet.cli", "serve", "--camera-id", camera_id, "--listen",
           f"tcp/127.0.0.1:{port}", "--workers", str(workers), "--proposal-config", str(cfg)]
    if model:
        cmd += ["--model", model]
    log = open(log_path, "w")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def stop_service(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def run_config(name: str, proposal: dict, args, meshes, work: Path, done: list[dict] = ()) -> dict:
    """All scenes under one proposal configuration; the summary row and every attempt. ``done``: rows of
    configurations already run (written with this one's to ``--json``)."""
    from tqdm import tqdm

    from geomdet.clients import DetectClient, DetectError

    from .arm import PandaArm
    from .camera import SimCamera
    from .controller import Perception
    from .world import Cell

    port = free_port()
    camera_id = f"sim{os.getpid()}"  # runs side by side must never answer each other
    proc = start_service(camera_id, port, proposal, args.model, work / f"serve-{name}.log", args.workers)
    cell = Cell(meshes)
    arm = PandaArm(cell)
    camera = SimCamera(cell.pb)
    scenes: list[SceneResult] = []
    try:
        with DetectClient(camera_id, connect=[f"tcp/127.0.0.1:{port}"]) as client:
            try:
                client.wait_for_service(timeout=args.service_timeout)
            except DetectError as e:
                tail = (work / f"serve-{name}.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"geomdet serve did not come up ({e}); its log ends:\n{tail}") from None
            camera_json = camera.camera_json()

            def publish(color, depth, frame_id):
                client.publish_frame(color, depth, camera_json, frame_id=frame_id, stamp=time.time())

            perception = Perception(client, args.want)
            names = sorted(meshes)
            record = Path(args.record) / name if args.record else None
            ids = args.only or range(args.scenes)
            for s in tqdm(ids, desc=f"sim pick [{name}]", unit="scene", disable=args.quiet):
                rng = np.random.default_rng([args.seed, s])
                n = int(rng.integers(args.objects[0], args.objects[1] + 1))
                chosen = [names[i] for i in rng.choice(len(names), n, replace=False)]
                scenes.append(run_scene(cell, arm, camera, perception, publish, rng, s, chosen, args.want,
                                        record if (record and len(scenes) < args.record_scenes) else None))
                if args.json:  # after every scene, so that an interrupted run keeps what it measured
                    write_json(args.json, [*done, summarize(name, proposal, scenes)])
    finally:
        arm.close()
        cell.close()
        stop_service(proc)
    if record is not None:
        write_strip(record, record / "strip.png")
    return summarize(name, proposal, scenes)


def summarize(name: str, proposal: dict, scenes: list[SceneResult]) -> dict:
    """Object- and pick-level counts, failure causes, queries and latency per pick."""
    attempts = [a for s in scenes for a in s.attempts]
    objects = sum(len(s.objects) for s in scenes)
    placed = sum(s.placed for s in scenes)
    obj_causes = Counter()
    for s in scenes:
        obj_causes.update(s.causes)
    lat = np.array([a.latency_ms for a in attempts]) if attempts else np.zeros(1)
    svc = np.array([a.service_ms for a in attempts]) if attempts else np.zeros(1)
    return {"config": name, "proposal": proposal, "scenes": len(scenes), "objects": objects, "placed": placed,
            "placed_pct": round(100.0 * placed / max(objects, 1), 1),
            "object_failures": {c: obj_causes.get(c, 0) for c in CAUSES},
            "attempts": len(attempts), "succeeded": sum(a.ok for a in attempts),
            "attempt_failures": {c: sum(a.cause == c for a in attempts) for c in CAUSES},
            "queries_per_pick": round(float(np.mean([a.queries for a in attempts])) if attempts else 0.0, 2),
            "latency_ms_per_pick": {"p50": round(float(np.median(lat)), 1), "p90": round(float(np.percentile(lat, 90)), 1)},
            "service_ms": {"p50": round(float(np.median(svc)), 1)},
            "sim_s_per_pick": round(float(np.mean([a.sim_s for a in attempts])) if attempts else 0.0, 2),
            "scene_results": [asdict(s) for s in scenes]}


def table(rows: list[dict]) -> str:
    """The results as a Markdown table, one column per configuration."""
    head = "| | " + " | ".join(r["config"] for r in rows) + " |\n|---|" + "---|" * len(rows) + "\n"
    lines = [("scenes", lambda r: r["scenes"]), ("objects on the table", lambda r: r["objects"]),
             ("**placed in the tray**", lambda r: f"**{r['placed']} ({r['placed_pct']} %)**")]
    lines += [(f"not placed: {c.replace('_', ' ')}", lambda r, c=c: r["object_failures"][c]) for c in CAUSES]
    lines += [("picks attempted", lambda r: r["attempts"]), ("picks succeeded", lambda r: r["succeeded"])]
    lines += [(f"failed picks: {c.replace('_', ' ')}", lambda r, c=c: r["attempt_failures"][c])
              for c in CAUSES if c not in ("not_found", "knocked_off")]
    lines += [("detect queries per pick", lambda r: r["queries_per_pick"]),
              ("perception round trip per pick, p50 / p90 (ms)",
               lambda r: f"{r['latency_ms_per_pick']['p50']} / {r['latency_ms_per_pick']['p90']}"),
              ("service time per query, p50 (ms)", lambda r: r["service_ms"]["p50"]),
              ("simulated arm, wall time per pick (s)", lambda r: r["sim_s_per_pick"])]
    return head + "".join(f"| {t} | " + " | ".join(str(f(r)) for r in rows) + " |\n" for t, f in lines)


# -- command line --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", required=True)
    p = sub.add_parser("pick", help="a simulated arm picks every object using only geomdet's replies",
                       description=__doc__.split("\n")[0])
    p.add_argument("--scenes", type=int, default=50, help="seeded scenes per configuration (default 50)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene set (default 0)")
    p.add_argument("--only", type=_ids, metavar="I,J,...",
                   help="run only these scenes of the seeded set (0-based; overrides --scenes), e.g. to rerun failures")
    p.add_argument("--objects", type=_range, default=(1, 8), metavar="MIN-MAX",
                   help="objects per scene (default 1-8)")
    p.add_argument("--configs", default="default,paper",
                   help="comma-separated proposal configurations: 'default', 'paper' (ProposalConfig.paper()) "
                        "or a JSON file of ProposalConfig fields, nested or flat (default: default,paper)")
    p.add_argument("--want", nargs="*", default=[], metavar="CLASS",
                   help="pick only these classes (needs --model; default: every object, nearest first)")
    p.add_argument("--model", metavar="DIR", help="classifier for the service (labels.json + model.onnx)")
    p.add_argument("--ycb", metavar="DIR", help="YCB meshes (default $GEOMDET_YCB or ../shared/data/ycb)")
    p.add_argument("--workers", type=int, default=1, help="service workers (default 1)")
    p.add_argument("--record", metavar="DIR", help="write a picture per pick and strip.png per configuration")
    p.add_argument("--record-scenes", type=int, default=3, help="scenes to record with --record (default 3)")
    p.add_argument("--json", metavar="FILE", help="write the summaries and every attempt as JSON")
    p.add_argument("--service-timeout", type=float, default=120.0, help="seconds to wait for the service to start")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    t = sub.add_parser("table", help="one results table from the --json files of several runs")
    t.add_argument("files", nargs="+", metavar="JSON")


def _range(text: str) -> tuple[int, int]:
    lo, _, hi = text.partition("-")
    try:
        a, b = int(lo), int(hi or lo)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN-MAX, got {text!r}") from None
    if not 1 <= a <= b:
        raise argparse.ArgumentTypeError(f"need 1 <= MIN <= MAX, got {text!r}")
    return a, b


def _ids(text: str) -> list[int]:
    try:
        ids = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected scene numbers like 3,17,44, got {text!r}") from None
    if not ids or min(ids) < 0:
        raise argparse.ArgumentTypeError(f"expected scene numbers >= 0, got {text!r}")
    return ids


def paper_config() -> dict:
    """The paper's pipeline (`ProposalConfig.paper()`: no support rule, filters, split, merge or regrown bases) in
    the nested JSON form `geomdet serve --proposal-config` reads."""
    from geomdet.config import ProposalConfig

    return ProposalConfig.paper().to_dict()


def _configs(text: str) -> list[tuple[str, dict]]:
    out = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        if item == "default":
            out.append(("default", {}))
        elif item == "paper":
            out.append(("paper", paper_config()))
        elif os.path.isfile(item):
            d = json.loads(Path(item).read_text())
            if not isinstance(d, dict):
                raise ValueError(f"--configs: {item} must hold a JSON object of ProposalConfig fields")
            out.append((Path(item).stem, d))
        else:
            raise ValueError(f"--configs: {item!r} is neither 'default', 'paper' nor a JSON file")
    if not out:
        raise ValueError("--configs lists no configuration")
    return out


def run(args: argparse.Namespace) -> int:
    if args.sim_command == "table":
        try:
            rows = [r for f in args.files for r in json.loads(Path(f).read_text())]
        except (OSError, json.JSONDecodeError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(table(rows))
        return 0
    return run_pick(args)


def run_pick(args: argparse.Namespace) -> int:
    from geomdet.pipeline import ProposalConfig

    from .objects import SimError, list_meshes

    try:
        import pybullet  # noqa: F401
    except ImportError:
        print("error: geomdet sim needs PyBullet: pip install 'geomdet[sim]'", file=sys.stderr)
        return 2
    try:
        configs = _configs(args.configs)
        for _, d in configs:
            ProposalConfig.from_dict(d)
        if args.scenes < 1:
            raise ValueError("--scenes must be at least 1")
        if args.want and not args.model:
            raise ValueError("--want needs --model: without a classifier every object is labelled 'object'")
        ycb = Path(args.ycb or os.environ.get("GEOMDET_YCB") or Path(__file__).resolve().parents[2].parent /
                   "shared" / "data" / "ycb")
        meshes = list_meshes(ycb)
    except (ValueError, OSError, SimError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = []
    previous = signal.signal(signal.SIGTERM, _interrupt)  # `kill` stops the service as Ctrl-C does
    try:
        with tempfile.TemporaryDirectory(prefix="geomdet-sim-") as tmp:
            status = _run_configs(configs, args, meshes, Path(tmp), rows)
    finally:
        signal.signal(signal.SIGTERM, previous)
    if status:
        return status
    print(table(rows))
    if args.json:
        write_json(args.json, rows)
    return 0


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _run_configs(configs, args, meshes, tmp: Path, rows: list[dict]) -> int:
    """Run every configuration, appending its summary to ``rows``; the exit status (0: all ran)."""
    from geomdet.clients import DetectError

    for name, proposal in configs:
        try:
            rows.append(run_config(name, proposal, args, meshes, tmp, rows))
        except (RuntimeError, OSError, DetectError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            print("interrupted; the service was stopped", file=sys.stderr)
            return 130
    return 0


def write_json(path, rows: list[dict]) -> None:
    tmp = Path(f"{path}.tmp")
    tmp.write_text(json.dumps(rows, indent=1, default=_plain))
    tmp.replace(path)


def _plain(x):
    """numpy scalars and arrays for json.dumps."""
    return x.tolist() if hasattr(x, "tolist") else str(x)
