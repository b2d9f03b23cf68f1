"""The simulated work cell: a table, a Franka Panda at its edge, a tray behind the arm, YCB objects dropped on
the table in random poses (some touching, some stacked). Robot base frame = world frame: x forward over the
table, z up, the table top at z = 0 (metres).

Ground truth (object poses, the tray's contents) is read here only to judge outcomes, never by the controller.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .objects import MeshInfo, SimError, collision_file

Vec2 = tuple[float, float]


@dataclass(frozen=True)
class CellConfig:
    """Geometry of the cell (metres, base frame). region: (x_min, y_min, x_max, y_max) where objects are dropped;
    table: (x_min, y_min, x_max, y_max) of the table top at z = 0; tray: tray centre (x, y) and edge length;
    time_step: physics step (seconds)."""

    region: tuple[float, float, float, float] = (0.36, -0.2, 0.66, 0.2)
    table: tuple[float, float, float, float] = (-0.25, -0.7, 1.35, 0.7)
    tray: Vec2 = (-0.3, 0.42)
    tray_size: float = 0.5
    time_step: float = 1.0 / 240.0
    touch_fraction: float = 0.3
    """share of objects dropped against an earlier one."""
    stack_fraction: float = 0.2
    """share of objects dropped on top of an earlier one."""


@dataclass
class SimObject:
    """An object in the scene: PyBullet body id, mesh name, class label."""

    body: int
    name: str
    label: str


class Cell:
    """One PyBullet physics client holding the cell; ``new_scene`` replaces the objects."""

    def __init__(self, meshes: dict[str, MeshInfo], config: CellConfig = CellConfig(), cache: Path | None = None):
        import pybullet as pb
        import pybullet_data
        from pybullet_utils.bullet_client import BulletClient

        self.meshes = meshes
        self.config = config
        self.cache = cache
        self.pb = BulletClient(pb.DIRECT)
        self.pb.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.pb.setGravity(0, 0, -9.81)
        self.pb.setTimeStep(config.time_step)
        self.table = self._table()
        self.pb.loadURDF("plane.urdf", [0, 0, -0.75])
        s = config.tray_size / 0.6035  # traybox.urdf is 0.6 m across (incl. rim)
        self.tray = self.pb.loadURDF("tray/traybox.urdf", [*config.tray, 0.0], globalScaling=s, useFixedBase=True)
        self.robot = self.pb.loadURDF("franka_panda/panda.urdf", [0, 0, 0], useFixedBase=True,
                                      flags=self.pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT)
        self.objects: list[SimObject] = []
        self._shapes: dict[str, tuple[int, int]] = {}

    def close(self) -> None:
        self.pb.disconnect()

    def _table(self) -> int:
        x0, y0, x1, y1 = self.config.table
        half = [(x1 - x0) / 2, (y1 - y0) / 2, 0.02]
        col = self.pb.createCollisionShape(self.pb.GEOM_BOX, halfExtents=half)
        vis = self.pb.createVisualShape(self.pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.62, 0.5, 0.38, 1])
        body = self.pb.createMultiBody(0, col, vis, [(x0 + x1) / 2, (y0 + y1) / 2, -0.02])
        self.pb.changeDynamics(body, -1, lateralFriction=0.8)
        return body

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.pb.stepSimulation()

    # -- objects -----------------------------------------------------------------------------------------

    def _shape(self, name: str) -> tuple[int, int]:
        if name not in self._shapes:
            m = self.meshes[name]
            col = self.pb.createCollisionShape(self.pb.GEOM_MESH, fileName=str(collision_file(self.pb, m, self.cache)))
            vis = self.pb.createVisualShape(self.pb.GEOM_MESH, fileName=str(m.visual))
            if col < 0 or vis < 0:
                raise SimError(f"PyBullet could not load the mesh of {name}")
            self._shapes[name] = (col, vis)
        return self._shapes[name]

    def clear(self) -> None:
        for o in self.objects:
            self.pb.removeBody(o.body)
        self.objects = []

    def new_scene(self, rng: np.random.Generator, names: list[str], settle_s: float = 2.0) -> list[SimObject]:
        """Drop the named meshes on the table (random yaw, some on their side, some touching or stacked on an
        earlier one) and let them settle; objects that leave the drop region's table are removed."""
        self.clear()
        for name in names:
            self._drop(rng, name)
            self.step(int(0.15 / self.config.time_step))
        self.settle(settle_s)
        for o in list(self.objects):
            if not self.on_table(o):
                self.pb.removeBody(o.body)
                self.objects.remove(o)
        return list(self.objects)

    def _drop(self, rng: np.random.Generator, name: str) -> None:
        m = self.meshes[name]
        col, vis = self._shape(name)
        roll = 0.0 if rng.random() < 0.7 else float(rng.choice([-1, 1])) * math.pi / 2
        orn = self.pb.getQuaternionFromEuler([roll, 0.0, float(rng.uniform(-math.pi, math.pi))])
        body = self.pb.createMultiBody(m.mass, col, vis, [0, 0, 1.0], orn, baseInertialFramePosition=m.centroid)
        self.pb.changeDynamics(body, -1, lateralFriction=0.8, rollingFriction=0.002, spinningFriction=0.002,
                               restitution=0.05)
        x0, y0, x1, y1 = self.config.region
        others = [(o, *self.footprint(o)) for o in self.objects]
        r = self.footprint_of(body, name)[1]
        mode = rng.choice(["free", "touch", "stack"], p=[1 - self.config.touch_fraction - self.config.stack_fraction,
                                                          self.config.touch_fraction, self.config.stack_fraction])
        xy, z0 = None, 0.004
        if others and mode == "stack":
            o, c, ro = others[int(rng.integers(len(others)))]
            xy = c + rng.uniform(-0.3, 0.3, 2) * ro
            z0 = self.aabb(o)[1][2] + 0.01
        elif others and mode == "touch":
            o, c, ro = others[int(rng.integers(len(others)))]
            a = rng.uniform(0, 2 * math.pi)
            xy = c + (ro + r) * 0.8 * np.array([math.cos(a), math.sin(a)])
        if xy is None or not (x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1):
            xy = self._free_spot(rng, r, others)
        self._place(body, name, xy, z0)
        if mode == "touch":
            self._push_out(body, xy, others)
        self.objects.append(SimObject(body, name, m.label))

    def _free_spot(self, rng, r: float, others) -> np.ndarray:
        x0, y0, x1, y1 = self.config.region
        best, best_gap = None, -np.inf
        for _ in range(40):
            xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            gap = min((np.linalg.norm(xy - c) - ro - r for _, c, ro in others), default=np.inf)
            if gap > 0.01:
                return xy
            if gap > best_gap:
                best, best_gap = xy, gap
        return best

    def _place(self, body: int, name: str, xy, z_bottom: float) -> None:
        p = self.points(body, name)
        lo, hi = p.min(axis=0), p.max(axis=0)
        pos, orn = self.pb.getBasePositionAndOrientation(body)
        shift = np.array([xy[0] - (lo[0] + hi[0]) / 2, xy[1] - (lo[1] + hi[1]) / 2, z_bottom - lo[2]])
        self.pb.resetBasePositionAndOrientation(body, np.array(pos) + shift, orn)

    def _push_out(self, body: int, xy, others) -> None:
        """Slide a body dropped against a neighbour away from it until they no longer interpenetrate."""
        for o, c, _ in others:
            d = np.asarray(xy) - c
            d = d / (np.linalg.norm(d) + 1e-9)
            for _ in range(30):
                pts = self.pb.getClosestPoints(body, o.body, 0.0)
                if not pts or min(p[8] for p in pts) > -0.001:
                    break
                pos, orn = self.pb.getBasePositionAndOrientation(body)
                self.pb.resetBasePositionAndOrientation(body, np.array(pos) + 0.004 * np.array([*d, 0.0]), orn)

    def settle(self, max_s: float, min_s: float = 0.5) -> None:
        """Step until every object has been at rest (below 1 cm/s and 0.2 rad/s) at three checks 0.05 s apart
        (a body at the top of a bounce is still for one instant), or max_s seconds have passed."""
        dt = self.config.time_step
        calm = 0
        for i in range(int(max_s / dt)):
            self.step()
            if i % 12 == 0:
                calm = calm + 1 if all(self._at_rest(o.body) for o in self.objects) else 0
                if i * dt >= min_s and calm >= 3:
                    return

    def _at_rest(self, body: int) -> bool:
        v, w = self.pb.getBaseVelocity(body)
        return np.linalg.norm(v) < 0.01 and np.linalg.norm(w) < 0.2

    # -- ground truth (for judging only) -----------------------------------------------------------------

    def points(self, body: int, name: str) -> np.ndarray:
        """(N, 3) mesh vertices of a body at its current pose (metres, base frame)."""
        pos, orn = self.pb.getBasePositionAndOrientation(body)  # the centre-of-mass frame
        R = np.array(self.pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return (self.meshes[name].points - self.meshes[name].centroid) @ R.T + np.array(pos)

    def aabb(self, o: SimObject) -> tuple[np.ndarray, np.ndarray]:
        """Tight axis-aligned box of the object's mesh (metres, base frame); PyBullet's own AABB of a compound
        of convex parts is loose by centimetres."""
        p = self.points(o.body, o.name)
        return p.min(axis=0), p.max(axis=0)

    def footprint(self, o: SimObject) -> tuple[np.ndarray, float]:
        return self.footprint_of(o.body, o.name)

    def footprint_of(self, body: int, name: str) -> tuple[np.ndarray, float]:
        """Centre (x, y) and radius (metres) of the circle around a body's footprint box."""
        p = self.points(body, name)
        lo, hi = p.min(axis=0), p.max(axis=0)
        return (lo[:2] + hi[:2]) / 2, float(np.linalg.norm(hi[:2] - lo[:2]) / 2)

    def on_table(self, o: SimObject) -> bool:
        """Resting on (or above) the table top within reach: centre inside the drop region grown by 0.15 m."""
        lo, hi = self.aabb(o)
        c = (lo + hi) / 2
        x0, y0, x1, y1 = self.config.region
        return lo[2] > -0.03 and x0 - 0.15 <= c[0] <= x1 + 0.15 and y0 - 0.15 <= c[1] <= y1 + 0.15

    def in_tray(self, o: SimObject) -> bool:
        """The object's AABB centre lies inside the tray's walls, below its rim plus 5 cm."""
        lo, hi = self.aabb(o)
        c = (lo + hi) / 2
        half = self.config.tray_size / 2 - 0.01
        tx, ty = self.config.tray
        return abs(c[0] - tx) < half and abs(c[1] - ty) < half and lo[2] < 0.1
