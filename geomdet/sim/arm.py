"""The Franka Panda of the cell with a suction cup between its closed fingertips.

Free-space moves (parked <-> above the target, tray -> parked) are kinematic: the arm's joints are set along an
interpolated path above the objects. Everything that touches the world runs in the physics: the descent along
minus the table normal until the fingertips touch something, the seal (a fixed constraint, made only when a
fingertip touches an object's surface facing the cup within ``seal_angle``), the lift, the carry to the tray and
the release. Inverse kinematics runs on a second, kinematic copy of the arm, whose residual tells an unreachable
target.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ARM_JOINTS = tuple(range(7))
FINGERS = (9, 10)
TCP = 11
"""panda_grasptarget: the point between the fingertips (the cup)."""
PARK = (-2.2, -0.5, 0.0, -2.5, 0.0, 2.0, 0.785)
"""joint angles (radians) of the parked arm: folded behind it, away from the tray, out of the camera's view."""
YAWS = tuple(np.linspace(-np.pi, np.pi, 12, endpoint=False))
"""hand yaw angles (radians) tried for clearance."""
HALF_YAWS = tuple(np.linspace(-np.pi / 2, np.pi / 2, 6, endpoint=False))
"""yaws tried for a tilted approach: the hand looks the same turned by half a turn."""
DOWN = (0.0, 0.0, -1.0)
"""the vertical approach (base frame)."""
WRIST_LINKS = (4, 5, 6, 7, 8, 9, 10)
REST = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785)
"""IK null-space rest pose (radians)."""
SEEDS = (REST, (0.0, 0.2, 0.0, -2.7, 0.0, 2.9, 0.785), (0.0, -0.6, 0.0, -1.6, 0.0, 1.0, 0.785))
"""IK starting poses tried in turn (radians): the rest pose, folded (near the base), stretched (far)."""


class Unreachable(Exception):
    """Inverse kinematics found no joint angles placing the cup at the target."""


@dataclass(frozen=True)
class ArmConfig:
    """Motion limits and tolerances. Lengths in metres, angles in radians, speeds in metres per second."""

    ik_tolerance: float = 0.01
    descend_speed: float = 0.15
    lift_speed: float = 0.4
    carry_s: float = 0.8
    seal_angle: float = math.radians(45)
    max_force: float = 240.0


class PandaArm:
    """The arm of a `geomdet.sim.world.Cell`."""

    def __init__(self, cell, config: ArmConfig = ArmConfig()):
        import pybullet as pb
        import pybullet_data
        from pybullet_utils.bullet_client import BulletClient

        self.cell = cell
        self.pb = cell.pb
        self.robot = cell.robot
        self.config = config
        self.ik = BulletClient(pb.DIRECT)
        self.ik.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.ik_robot = self.ik.loadURDF("franka_panda/panda.urdf", [0, 0, 0], useFixedBase=True)
        info = [self.pb.getJointInfo(self.robot, j) for j in ARM_JOINTS]
        self._lower = [i[8] for i in info]
        self._upper = [i[9] for i in info]
        self.yaw = 0.0
        self.approach = np.array(DOWN)
        self.grip: int | None = None
        self.held: int | None = None
        for j in FINGERS:
            self.pb.resetJointState(self.robot, j, 0.0)
            self.pb.setJointMotorControl2(self.robot, j, self.pb.POSITION_CONTROL, 0.0, force=50)
        self.set_joints(PARK)

    def close(self) -> None:
        self.ik.disconnect()

    # -- kinematics --------------------------------------------------------------------------------------

    def joints(self) -> np.ndarray:
        return np.array([s[0] for s in self.pb.getJointStates(self.robot, ARM_JOINTS)])

    def set_joints(self, q) -> None:
        """Place the arm kinematically (no physics) and hold it there."""
        for j, a in zip(ARM_JOINTS, q):
            self.pb.resetJointState(self.robot, j, float(a))
        self._command(q)

    def _command(self, q) -> None:
        self.pb.setJointMotorControlArray(self.robot, ARM_JOINTS, self.pb.POSITION_CONTROL, targetPositions=list(q),
                                          forces=[self.config.max_force] * 7)

    def tcp(self) -> np.ndarray:
        return np.array(self.pb.getLinkState(self.robot, TCP, computeForwardKinematics=True)[4])

    def orientation(self, yaw: float, approach) -> tuple:
        """The hand's quaternion with the cup pointing along ``approach`` (unit, base frame), turned by ``yaw``
        (radians) about it: the downward hand at that yaw, tilted by the shortest rotation onto ``approach``."""
        down = self.pb.getQuaternionFromEuler([math.pi, 0.0, yaw])
        a = np.asarray(approach, dtype=np.float64) / np.linalg.norm(approach)
        axis = np.cross(DOWN, a)
        sin = float(np.linalg.norm(axis))
        if sin < 1e-9:
            return down
        tilt = self.pb.getQuaternionFromAxisAngle((axis / sin).tolist(), math.atan2(sin, float(np.dot(DOWN, a))))
        return self.pb.multiplyTransforms([0, 0, 0], tilt, [0, 0, 0], down)[1]

    def solve(self, target, seed=None, yaw: float | None = None, approach=None) -> np.ndarray:
        """Joint angles putting the cup at ``target`` (metres, base frame) pointing along ``approach`` (default:
        the arm's current ``approach``, straight down unless a grasp tilted it), the hand turned by ``yaw``
        (radians; default: the arm's current ``yaw``); Unreachable when the best solution stays more than
        ``ik_tolerance`` away."""
        seed = self.joints() if seed is None else seed
        down = self.orientation(self.yaw if yaw is None else yaw, self.approach if approach is None else approach)
        best, best_err = None, np.inf
        for start in (seed, *SEEDS):
            q, err = self._ik(target, down, start)
            if err < best_err:
                best, best_err = q, err
            if err < 0.002:
                break
        if best_err > self.config.ik_tolerance:
            raise Unreachable(f"inverse kinematics misses {np.round(target, 3).tolist()} by {best_err * 100:.1f} cm")
        if best is not q:
            self._ik_set(best)
        return best

    def _ik_set(self, q) -> None:
        for j, a in zip(ARM_JOINTS, q):
            self.ik.resetJointState(self.ik_robot, j, float(a))

    def _ik(self, target, down, seed) -> tuple[np.ndarray, float]:
        """One IK solve on the kinematic copy from ``seed``; (joint angles, cup position error in metres)."""
        for j, a in zip(ARM_JOINTS, seed):
            self.ik.resetJointState(self.ik_robot, j, float(a))
        ranges = [u - lo for lo, u in zip(self._lower, self._upper)]
        q = np.asarray(seed, dtype=np.float64)
        err = np.inf
        for _ in range(4):
            q = np.array(self.ik.calculateInverseKinematics(
                self.ik_robot, TCP, list(map(float, target)), down, lowerLimits=self._lower,
                upperLimits=self._upper, jointRanges=ranges, restPoses=list(REST), maxNumIterations=200,
                residualThreshold=1e-5)[:7])
            q = np.clip(q, self._lower, self._upper)
            for j, a in zip(ARM_JOINTS, q):
                self.ik.resetJointState(self.ik_robot, j, float(a))
            reached = np.array(self.ik.getLinkState(self.ik_robot, TCP, computeForwardKinematics=True)[4])
            err = float(np.linalg.norm(reached - target))
            if err < 0.002:
                break
        return q, err

    def clearest_yaw(self, target, obstacles, seed, approach=DOWN, yaws=YAWS) -> tuple[float, float]:
        """The hand yaw (of ``yaws``) whose wrist, hand and fingers, with the cup at ``target`` pointing along
        ``approach``, stay farthest from the obstacles, upright cylinders [(centre xy, radius, top z), ...]
        (metres, base frame), and that gap (metres, negative: overlap). A pose whose wrist or hand (not a
        fingertip) dips below the table top does not count. Unreachable when no yaw reaches ``target``."""
        best, best_gap = None, -np.inf
        for yaw in yaws:
            try:
                self.solve(target, seed=seed, yaw=yaw, approach=approach)
            except Unreachable:
                continue
            gap = np.inf
            for link in WRIST_LINKS:
                lo, hi = (np.array(v) for v in self.ik.getAABB(self.ik_robot, link))
                if link not in FINGERS and lo[2] < 0.0:
                    gap = -np.inf
                for centre, radius, top in obstacles:
                    gap = min(gap, _cylinder_gap(lo, hi, centre, radius, top))
            if best is None or gap > best_gap + 1e-4:
                best, best_gap = yaw, gap
        if best is None:
            raise Unreachable(f"no hand yaw reaches {np.round(target, 3).tolist()}")
        return float(best), float(best_gap)

    def clearest_pose(self, target, obstacles, seed, approaches, margin: float = 0.01,
                      straight: bool = True) -> tuple[float, np.ndarray]:
        """(yaw, approach) for the cup at ``target``: with ``straight``, the first of ``approaches`` (straight down)
        at its clearest yaw while that keeps ``margin`` metres from every obstacle, else the approach of the
        others (tilted ones) that keeps farthest, if it gains more than ``margin`` over straight down; without,
        the approach that keeps farthest. Unreachable when none reaches ``target``."""
        options = []
        for k, a in enumerate(approaches):
            preferred = straight and k == 0
            try:
                yaw, gap = self.clearest_yaw(target, obstacles, seed, a, YAWS if preferred else HALF_YAWS)
            except Unreachable:
                continue
            options.append((gap, preferred, yaw, np.asarray(a, dtype=np.float64)))
            if preferred and gap >= margin:
                break
        if not options:
            raise Unreachable(f"no hand pose reaches {np.round(target, 3).tolist()}")
        first = options[0] if options[0][1] else None
        gap, _, yaw, a = max(options, key=lambda o: o[0])
        if first is not None and gap < first[0] + margin:
            gap, _, yaw, a = first
        return yaw, a

    # -- motions -----------------------------------------------------------------------------------------

    def move_free(self, q) -> None:
        """Move with nothing held: kinematically when the arm at ``q`` touches nothing, else through the physics
        (from where it is) so that it pushes what is in the way instead of jumping into it."""
        q0 = self.joints()
        self.set_joints(q)
        self.pb.performCollisionDetection()
        if any(c[2] != self.robot for c in self.pb.getContactPoints(bodyA=self.robot)):
            self.set_joints(q0)
            self.move_physics(q, 1.0)

    def move_physics(self, q, seconds: float) -> None:
        """Drive the joints to ``q`` along a straight joint-space path in ``seconds`` of simulated time."""
        q0 = self.joints()
        n = max(1, int(seconds / self.cell.config.time_step))
        for i in range(1, n + 1):
            s = i / n
            self._command(q0 + (np.asarray(q) - q0) * (3 * s * s - 2 * s * s * s))
            self.cell.step()
        self.cell.step(int(0.05 / self.cell.config.time_step))

    def linear(self, start, end, speed: float, stop_on_contact: bool = False):
        """Move the cup in a straight line (physics); with stop_on_contact, stop at the first robot contact and
        return it as (body, link, position on body, normal on body), else None."""
        start, end = np.asarray(start, float), np.asarray(end, float)
        dist = float(np.linalg.norm(end - start))
        dt = self.cell.config.time_step
        n = max(1, int(dist / speed / dt))
        q = self.joints()
        for i in range(1, n + 1):
            if i % 4 == 1 or i == n:
                try:
                    q = self.solve(start + (end - start) * i / n, seed=q)
                except Unreachable:  # the path leaves the arm's reach: stop where it is
                    break
            self._command(q)
            self.cell.step()
            if stop_on_contact:
                hit = self._contact()
                if hit is not None:
                    return hit
        for _ in range(int(0.1 / dt)):
            self.cell.step()
            if stop_on_contact and (hit := self._contact()) is not None:
                return hit
        return None

    def _contact(self):
        for c in self.pb.getContactPoints(bodyA=self.robot):
            if c[2] != self.robot and c[8] < 0.001:
                return c[2], c[4], np.array(c[6]), np.array(c[7]), c[3]
        return None

    # -- the cup -----------------------------------------------------------------------------------------

    def seal(self, hit, down) -> bool:
        """Attach the touched body when a fingertip touched it on a face turned toward the cup."""
        body, link, _, normal, robot_link = hit
        if body in (self.cell.table, self.cell.tray) or robot_link not in FINGERS:
            return False
        if float(np.dot(normal, -np.asarray(down))) < math.cos(self.config.seal_angle):
            return False
        ee = self.pb.getLinkState(self.robot, TCP, computeForwardKinematics=True)
        obj = self.pb.getBasePositionAndOrientation(body)
        inv = self.pb.invertTransform(*obj)
        pos, orn = self.pb.multiplyTransforms(*inv, ee[0], ee[1])  # both frames at the links' centres of mass
        self.grip = self.pb.createConstraint(self.robot, TCP, body, -1, self.pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                             pos, parentFrameOrientation=[0, 0, 0, 1], childFrameOrientation=orn)
        self.pb.changeConstraint(self.grip, maxForce=60)
        self.held = body
        return True

    def release(self) -> None:
        if self.grip is not None:
            self.pb.removeConstraint(self.grip)
        self.grip, self.held = None, None


def _cylinder_gap(lo, hi, centre, radius: float, top: float) -> float:
    """Distance (metres) from an axis-aligned box to an upright cylinder standing on z = 0; minus the overlap
    (the smaller of the horizontal and the vertical) when they intersect."""
    d_xy = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo[:2] - centre, centre - hi[:2])))) - radius
    d_z = float(lo[2] - top)
    if d_xy < 0 and d_z < 0:
        return max(d_xy, d_z)
    return float(np.hypot(max(d_xy, 0.0), max(d_z, 0.0)))
