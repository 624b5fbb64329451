"""The replay's PyBullet world: the logged arm driven through headless PyBullet, and the balls it throws.

:func:`simulate` measures what ``replay_checks.judge`` judges, without the project's own
kinematics and dynamics: PyBullet's stock ``panda.urdf`` (pybullet_data) drives the
kinematics, link velocities and mesh distances, for the Panda and the FR3 alike (the FR3 has
the Panda's kinematics, SPEC section 9: the same DH joint origins, flange and hand);
``calculateInverseDynamics`` on ``robot.urdf_text(description.model, description.joint_names)``
gives the torques, so each robot's inertials are its own (the FR3's from its URDF's inertial
blocks); and one PyBullet ball simulation flies the released balls.

Conventions
-----------
Units rad, m, s, N m; world frame = robot base, z up, gravity -z. The arm is kinematic: its
joints are reset to the logged state (cubic Hermite interpolation onto the 1 kHz physics clock
when the log has another rate) at every physics tick, the fingers stay closed, and nothing in
the world moves by itself. At the release time of the last plan a ball leaves PyBullet's TCP
(the hand frame moved ``tcp_d`` of the description along its z, libfranka's F_T_EE, not
``panda_grasptarget``) with PyBullet's TCP velocity; it collides with nothing and flies, in a
world of its own at ``ReplayConfig.ball_physics_rate`` (5 kHz), until it comes down through the
target height (the balls of a claimed release window fly with it). With ``--gui`` the arm's
world shows that same ball's flight (a sphere that only draws). Shapes: L log samples, J joints,
K physics ticks.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

import robot
from planlog import Log
from replay_checks import Measured, ReplayConfig, Series

# PyBullet link indices of pybullet_data's franka_panda/panda.urdf (link0 is the base, -1).
# The hand's collision meshes include both fingers (9, 10): they are part of the Franka Hand,
# and the hand capsules of a description are drawn around them.
BULLET_LINKS = {"link0": (-1,), "link1": (0,), "link2": (1,), "link3": (2,), "link4": (3,),
                "link5": (4,), "link6": (5,), "link7": (6,), "hand": (8, 9, 10)}
BULLET_WRIST = 6  # panda_link7: its frame origin is the wrist of a Cartesian limit
BULLET_FLANGE = 7  # panda_link8
BULLET_HAND = 8  # panda_hand: the hand frame of robot.FRAMES
BULLET_ARM_JOINTS = 7  # the revolute joints 0..6 of the stock panda.urdf


class ReplayError(RuntimeError):
    """The replay cannot run here (e.g. ``--gui`` without a display, or a robot PyBullet cannot drive)."""


def hermite(t: np.ndarray, y: np.ndarray, dy: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of samples ``y, dy: (L, J)`` on the uniform ``t: (L,)`` at ``tq: (K,)``."""
    h = (t[-1] - t[0]) / (t.shape[0] - 1)
    i = np.clip(np.floor((tq - t[0]) / h).astype(int), 0, t.shape[0] - 2)
    s = ((tq - t[i]) / h)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * y[i] + h10 * h * dy[i] + h01 * y[i + 1] + h11 * h * dy[i + 1]


class World:
    """A PyBullet client with the stock ``panda.urdf`` (kinematics, velocities, meshes), the floor,
    and URDFs of descriptions' inertials (torques only, :meth:`add_inertials`)."""

    def __init__(self, gui: bool, dt: float, gravity: float) -> None:
        import pybullet as p
        import pybullet_data

        if gui and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or
                                                           os.environ.get("WAYLAND_DISPLAY")):
            raise ReplayError("--gui needs a display (DISPLAY is not set); run without --gui")
        self.p = p
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise ReplayError("PyBullet could not open a " + ("GUI" if gui else "DIRECT") + " client")
        try:
            self.call(p.setGravity, 0, 0, -gravity)
            self.call(p.setTimeStep, dt)
            data = pybullet_data.getDataPath()
            stock = os.path.join(data, "franka_panda", "panda.urdf")
            self.arm = self.call(p.loadURDF, stock, useFixedBase=True)
            self.floor = self.call(p.loadURDF, os.path.join(data, "plane.urdf"))
        except BaseException:
            self.close()
            raise

    def add_inertials(self, model: robot.ArmModel, joint_names: tuple) -> int:
        """Load a URDF of ``model``'s own kinematics and inertials (``robot.urdf_text``); its body id."""
        with tempfile.TemporaryDirectory() as tmp:
            urdf = os.path.join(tmp, "arm_dmmp.urdf")
            with open(urdf, "w") as f:
                f.write(robot.urdf_text(model, joint_names, hand_as_link=True))
            return self.call(self.p.loadURDF, urdf, useFixedBase=True,
                             flags=self.p.URDF_USE_INERTIA_FROM_FILE)

    def call(self, fn: Callable, *args: object, **kw: object) -> object:
        """``fn(*args, **kw)`` on this world's PyBullet client."""
        return fn(*args, physicsClientId=self.client, **kw)

    def close(self) -> None:
        self.p.disconnect(self.client)

    def set_arm(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Reset the arm joints to ``q, dq: (J,)``."""
        for j in range(q.shape[0]):
            self.call(self.p.resetJointState, self.arm, j, float(q[j]), float(dq[j]))

    def link_state(self, link: int) -> tuple:
        """PyBullet's state of ``link`` with its velocities (``getLinkState``)."""
        return self.call(self.p.getLinkState, self.arm, link, computeLinkVelocity=1,
                         computeForwardKinematics=1)

    def point_velocity(self, link: int, offset: float, state: tuple | None = None) -> tuple:
        """Position and linear velocity of the link frame's origin moved ``offset`` along its z,
        and the link's angular velocity (from ``state``, a :meth:`link_state`, when given).
        PyBullet reports the COM's velocity: move it rigidly."""
        st = self.link_state(link) if state is None else state
        R = np.array(self.call(self.p.getMatrixFromQuaternion, st[5])).reshape(3, 3)
        x = np.array(st[4]) + offset * R[:, 2]
        w = np.array(st[7])
        return x, np.array(st[6]) + np.cross(w, x - np.array(st[0])), w

    def distance(self, body_a: int, links_a: tuple, body_b: int, links_b: tuple, query: float) -> float:
        """Smallest signed mesh distance [m] between two link groups; ``query`` if farther."""
        best = query
        for la in links_a:
            for lb in links_b:
                for pt in self.call(self.p.getClosestPoints, body_a, body_b, query, linkIndexA=la,
                                    linkIndexB=lb):
                    best = min(best, pt[8])
        return float(best)

    def torques(self, body: int, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """``calculateInverseDynamics`` of ``body`` (:meth:`add_inertials`) at each of
        ``q, dq, ddq: (L, J)``."""
        return np.array([self.call(self.p.calculateInverseDynamics, body, q[i].tolist(), dq[i].tolist(),
                                   ddq[i].tolist()) for i in range(q.shape[0])])


def _bullet_links(frame: str) -> tuple:
    if frame not in BULLET_LINKS:
        raise ReplayError(f"the stock panda.urdf has no link for the frame {frame!r}; it has "
                          f"{', '.join(BULLET_LINKS)}")
    return BULLET_LINKS[frame]


def floor_links(model: robot.ArmModel) -> tuple:
    """The links of ``model.floor_capsules``, in the order of ``model.capsules``."""
    out = []
    for name, frame, *_ in model.capsules:
        if name in model.floor_capsules and frame not in out:
            out.append(frame)
    return tuple(out)


class ArmProbe:
    """Speeds every tick, mesh distances every ``stride`` ticks, of the arm as the world holds it."""

    def __init__(self, world: World, n_ticks: int, stride: int, point: tuple, model: robot.ArmModel,
                 config: ReplayConfig) -> None:
        self.world, self.stride, self.point, self.config = world, stride, point, config
        self.tcp = (BULLET_HAND, model.tcp_d)
        self.speed, self.w_hand, self.tcp_speed = np.zeros(n_ticks), np.zeros(n_ticks), np.zeros(n_ticks)
        self.pairs = [(f"{a}-{b}", _bullet_links(a), _bullet_links(b)) for a, b in model.checked_link_pairs]
        self.pair_min = {name: (math.inf, 0.0) for name, _, _ in self.pairs}
        self.floor_links = floor_links(model)
        self.floor = [(name, _bullet_links(name)) for name in self.floor_links]
        self.floor_min = (math.inf, 0.0, "")

    def measure(self, k: int, t: float, last: bool) -> None:
        w, q = self.world, self.config.query_distance
        link, offset = self.point
        hand = w.link_state(BULLET_HAND)
        own = hand if link == BULLET_HAND else None
        self.speed[k] = np.linalg.norm(w.point_velocity(link, offset, own)[1])
        self.w_hand[k] = np.linalg.norm(w.point_velocity(BULLET_HAND, 0.0, hand)[2])
        self.tcp_speed[k] = (self.speed[k] if self.point == self.tcp else
                             np.linalg.norm(w.point_velocity(*self.tcp, hand)[1]))
        if k % self.stride and not last:
            return
        for name, links_a, links_b in self.pairs:
            d = w.distance(w.arm, links_a, w.arm, links_b, q)
            if d < self.pair_min[name][0]:
                self.pair_min[name] = (d, t)
        for name, links in self.floor:
            d = w.distance(w.arm, links, w.floor, (-1,), q)
            if d < self.floor_min[0]:
                self.floor_min = (d, t, name)


@dataclass
class Flight:
    """One ball released from the logged arm at ``release_time + offset``."""

    offset: float  # [s] from the last plan's release time
    landing: np.ndarray | None  # (3,) [m] where it comes down through the target height
    time: float  # [s] log time of that crossing
    why: str  # why it has no landing, or ""
    start: tuple  # (position (3,) [m], velocity (3,) [m/s]) of PyBullet's TCP at the release
    path: list | None = None  # [(log time [s], position (3,) [m])] of its flight, kept for the planned ball


def release_offsets(log: Log, config: ReplayConfig) -> np.ndarray:
    """[s] the release instants judged: the planned one, and across a claimed window (both ends)."""
    plan = log.plans[-1]
    if plan.release_window_ms is None:
        return np.zeros(1)
    early, late = plan.release_window_ms
    return np.unique(np.concatenate([np.linspace(-early, late, config.window_instants),
                                     [-early, 0.0, late]])) / 1e3


def flights(world: World, log: Log, offsets: np.ndarray, model: robot.ArmModel,
            config: ReplayConfig) -> list[Flight]:
    """Balls released from the logged arm at the last plan's release time + ``offsets`` [s]: the
    replay's one ball simulation.

    The TCP state at each instant is PyBullet's, of the arm set to the log (cubic Hermite between
    samples); the balls then fly drag-free in a world of their own at ``ball_physics_rate``, all
    at once (they collide with nothing), and each lands where it comes down through the target
    height. An instant outside the log, or a ball that never comes down through the height, has
    no landing (and says why). The planned ball (offset 0) keeps its path."""
    plan = log.plans[-1]
    times = plan.release_time + offsets
    inside = (times >= log.t[0]) & (times <= log.t[-1])
    clipped = np.clip(times, log.t[0], log.t[-1])
    q, dq = hermite(log.t, log.q, log.dq, clipped), hermite(log.t, log.dq, log.ddq, clipped)
    starts = []
    for i in range(len(times)):
        world.set_arm(q[i], dq[i])
        p_tcp, v_tcp, _ = world.point_velocity(BULLET_HAND, model.tcp_d)
        starts.append((p_tcp, v_tcp))
    p = world.p
    client = p.connect(p.DIRECT)
    h = plan.target[2]
    out = [Flight(float(d), None, math.nan, "outside the log", starts[i]) for i, d in enumerate(offsets)]
    kept = {i: [(float(times[i]), starts[i][0])] for i, d in enumerate(offsets) if d == 0.0}
    try:
        dt = 1.0 / config.ball_physics_rate
        p.setGravity(0, 0, -model.gravity, physicsClientId=client)
        p.setTimeStep(dt, physicsClientId=client)
        shape = p.createCollisionShape(p.GEOM_SPHERE, radius=config.ball_radius, physicsClientId=client)
        flying = {}
        for i, (p0, v0) in enumerate(starts):
            if not inside[i]:
                continue
            body = p.createMultiBody(baseMass=config.ball_mass, baseCollisionShapeIndex=shape,
                                     basePosition=p0.tolist(), physicsClientId=client)
            p.setCollisionFilterGroupMask(body, -1, 0, 0, physicsClientId=client)
            p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
            p.resetBaseVelocity(body, linearVelocity=v0.tolist(), physicsClientId=client)
            flying[body] = (i, p0)
        for step in range(int(config.max_flight_time / dt) + 2):
            if not flying:
                break
            p.stepSimulation(physicsClientId=client)
            for body, (i, prev) in list(flying.items()):
                cur = np.array(p.getBasePositionAndOrientation(body, physicsClientId=client)[0])
                if i in kept:
                    kept[i].append((float(times[i]) + (step + 1) * dt, cur))
                if cur[2] < prev[2] and cur[2] < h:  # falling, and below the target height
                    if prev[2] >= h:
                        a = (prev[2] - h) / (prev[2] - cur[2])
                        when = float(times[i]) + (step + a) * dt
                        out[i] = Flight(out[i].offset, prev + a * (cur - prev), when, "", starts[i])
                    else:
                        why = "its apex stayed below the target height"
                        out[i] = Flight(out[i].offset, None, math.nan, why, starts[i])
                    del flying[body]
                else:
                    flying[body] = (i, cur)
        for i, _ in flying.values():
            out[i] = Flight(out[i].offset, None, math.nan,
                            f"still in flight {config.max_flight_time:g} s after the release", starts[i])
    finally:
        p.disconnect(client)
    for i, path in kept.items():
        out[i].path = path
    return out


class _ShownBall:
    """``--gui``: a sphere in the arm's world that only draws, following the planned ball's flight."""

    def __init__(self, world: World, path: list, radius: float) -> None:
        p = world.p
        self.world, self.path, self.next = world, path, 0
        shape = world.call(p.createVisualShape, p.GEOM_SPHERE, radius=radius, rgbaColor=[1.0, 0.4, 0.0, 1.0])
        self.body = world.call(p.createMultiBody, baseMass=0.0, baseVisualShapeIndex=shape,
                               basePosition=path[0][1].tolist())

    @property
    def done(self) -> bool:
        return self.next >= len(self.path)

    def show(self, t: float) -> None:
        """Put the ball where the planned flight has it at log time ``t`` [s] (its last point once landed)."""
        while self.next < len(self.path) and self.path[self.next][0] <= t + 1e-12:
            self.next += 1
        position = self.path[max(self.next - 1, 0)][1]
        self.world.call(self.world.p.resetBasePositionAndOrientation, self.body, position.tolist(),
                        [0.0, 0.0, 0.0, 1.0])


def simulate(log: Log, description: robot.RobotDescription, log_description: robot.RobotDescription,
             gui: bool, config: ReplayConfig) -> Measured:
    """Drive PyBullet along ``log`` and throw the balls of its last plan (module docstring).

    ``description``: the robot judged (its Cartesian-limit point, capsule pairs, floor links,
    inertials); ``log_description``: the log's own robot, whose inertials the logged effort is
    compared with (the same object, or one with the same model, costs nothing extra). Every
    physics tick resets the arm to the log and measures it; with ``gui``, the planned ball's
    flight (:func:`flights`) is shown in real time.
    """
    if description.dof != BULLET_ARM_JOINTS or log.q.shape[1] != description.dof:
        raise ReplayError(f"PyBullet's stock panda.urdf has {BULLET_ARM_JOINTS} arm joints; the "
                          f"{description.name} has {description.dof} and the log {log.q.shape[1]}")
    model = description.model
    plan = log.plans[-1]
    dt = 1.0 / config.physics_rate
    n_ticks = int(math.floor(float(log.t[-1]) / dt + 1e-9)) + 1
    t_sim = np.arange(n_ticks) * dt
    q_sim = hermite(log.t, log.q, log.dq, t_sim)  # (K, J); exact at the samples of a 1 kHz log
    dq_sim = hermite(log.t, log.dq, log.ddq, t_sim)
    stride = max(1, int(round(config.collision_period / dt)))
    point = {"wrist": (BULLET_WRIST, 0.0), "flange": (BULLET_FLANGE, 0.0),
             "tcp": (BULLET_HAND, model.tcp_d)}[description.limits.cartesian_point]
    world = World(gui, dt, model.gravity)
    try:
        # Torques at the log samples themselves (no interpolation), so they compare with the effort.
        body = world.add_inertials(model, description.joint_names)
        torque = world.torques(body, log.q, log.dq, log.ddq)
        if (log_description.model, log_description.joint_names) == (model, description.joint_names):
            log_torque = torque
        else:
            own = world.add_inertials(log_description.model, log_description.joint_names)
            log_torque = world.torques(own, log.q, log.dq, log.ddq)
        thrown = flights(world, log, release_offsets(log, config), model, config)
        planned = next(f for f in thrown if f.offset == 0.0)
        probe = ArmProbe(world, n_ticks, stride, point, model, config)
        shown = None
        k = 0
        while k < n_ticks or (shown is not None and not shown.done):
            if k < n_ticks:
                world.set_arm(q_sim[k], dq_sim[k])
                probe.measure(k, float(t_sim[k]), k == n_ticks - 1)
            if gui:
                if shown is None and k * dt >= plan.release_time and planned.path:
                    shown = _ShownBall(world, planned.path, config.ball_radius)
                if shown is not None:
                    shown.show(k * dt)
                time.sleep(dt)
            k += 1
    finally:
        world.close()
    p_tcp, v_tcp = planned.start
    release_error = (float(np.linalg.norm(p_tcp - plan.release_position)),
                     float(np.linalg.norm(v_tcp - plan.release_velocity)))
    target = np.array(plan.target[:2])
    window = [] if plan.release_window_ms is None else [
        (f.offset, math.inf if f.landing is None else float(np.linalg.norm(f.landing[:2] - target)), f.why)
        for f in thrown]
    series = Series(t=t_sim, point_speed=probe.speed, hand_angular_speed=probe.w_hand, torque=torque,
                    tcp_speed=probe.tcp_speed)
    return Measured(series=series, log_torque=log_torque, pair_min=probe.pair_min, floor_min=probe.floor_min,
                    floor_links=probe.floor_links, release_error=release_error, landing=planned.landing,
                    landing_time=planned.time, failure=planned.why, stride=stride, window=window)
