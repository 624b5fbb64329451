"""An independent replay of a logged throw in headless PyBullet, judged against the nominal limits.

The log format (writer, reader, schemas) is ``planlog.py``; this module only judges a log:
:func:`replay` checks it without the project's own kinematics and dynamics:
PyBullet's stock ``panda.urdf`` drives the kinematics, link velocities, mesh distances and the
flight of a simulated ball; ``calculateInverseDynamics`` on a URDF of the project's inertials
gives the torques. Every limit is the nominal ``robot.PandaLimits()`` (SPEC section 2), as the
paper's evaluation (Sec. IV) judges; the log is never trusted to say it is within limits.

Usage::

    python replay.py runs/plan.mcap                      # table of checks; exit 0, 1 or 2
    python replay.py runs/plan.mcap --json               # exactly one JSON object on stdout
    python replay.py runs/plan.mcap --plot fig7.png      # the paper's Fig. 7: trajectories vs limits
    python replay.py runs/plan.mcap --gui                # watch it (PyBullet GUI, real time)

Exit codes: 0 = the ball lands within ``spec.SUCCESS_TOLERANCE`` (0.04 m) and every check
holds; 1 = a check fails (the report says which, where and by how much); 2 = the file is
missing, unreadable, truncated, not MCAP or not a plan log, or the arguments are bad.

Replay conventions
------------------
Units rad, m, s, N m; world frame = robot base, z up, gravity -z. The arm is kinematic: its
7 joints are reset to the logged state (cubic Hermite interpolation onto the 1 kHz physics
clock when the log has another rate) at every physics tick, the fingers stay closed, and
physics steps run from the release on (before it nothing in the world moves by itself).
At the release time of the last plan a ball is
created at PyBullet's TCP (the hand frame moved 0.1034 m along its z, libfranka's F_T_EE, not
``panda_grasptarget``) with PyBullet's TCP velocity; it collides with nothing and flies, in a
world of its own at ``ReplayConfig.ball_physics_rate`` (5 kHz), until it comes down through the
target height (the balls of a claimed release window fly with it). With ``--gui`` a ball also
flies in the arm's world at 1 kHz, to be seen. Shapes: L log samples, K physics ticks.

Checks (all against the nominal limits; tolerances and their reasons in :class:`ReplayConfig`):
joint position, velocity, acceleration and jerk from the logged values at every sample; the
torque from ``calculateInverseDynamics`` on ``robot.urdf_text`` (the project's inertials, not
the stock URDF's placeholders) at every sample, and its agreement with the logged effort;
the wrist speed (``PandaLimits.cartesian_point``) and the hand's angular speed from PyBullet's
link velocities at every tick; self-collision as the stock meshes' distances on
``robot.PANDA.checked_link_pairs`` and floor clearance as the distance of link3..hand to
``plane.urdf``, both every 10 ms (the meshes are convex hulls, slightly larger than SPEC's
capsules: a throw the capsules pass can touch here, see tests/test_robot.py); the logged
derivatives against differences of the logged signal (a jerk that steps within the jerk
limit, as Ruckig's does, is admitted: see :func:`_fd_check`, :func:`_bracket_check`); the
plan's release state against PyBullet's TCP; the landing error in the plane z = h against
``spec.SUCCESS_TOLERANCE``; and, where the last plan claims a release window, the landings of
balls released across it, both ends included (:func:`_window_flights`).

Robot-ready (:func:`robot_ready_checks`): what a 1 kHz joint-position controller (libfranka,
franky, franka_ros) sees when it is sent the logged positions: the stream is at 1 kHz, the
first and last samples are at rest (|dq| <= 1e-3 rad/s, |ddq| within what one cycle of the
jerk limit reaches from standing), and the positions differenced backwards, standing before
the first sample and after the last, keep the nominal velocity, acceleration and jerk limits.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

import robot
import spec
from planlog import BALL_RADIUS, Log, LogError, read_log


class ReplayError(RuntimeError):
    """The replay cannot run here (e.g. ``--gui`` without a display)."""

# --------------------------------------------------------------------------------------
# Replay in PyBullet
# --------------------------------------------------------------------------------------
# PyBullet link indices of pybullet_data's franka_panda/panda.urdf (link0 is the base, -1).
# The hand's collision meshes include both fingers (9, 10): they are part of the Franka Hand,
# and SPEC's hand capsules are drawn around them.
BULLET_LINKS = {"link0": (-1,), "link1": (0,), "link2": (1,), "link3": (2,), "link4": (3,),
                "link5": (4,), "link6": (5,), "link7": (6,), "hand": (8, 9, 10)}
BULLET_WRIST = 6  # panda_link7: its frame origin is the wrist of the Cartesian limit
BULLET_FLANGE = 7  # panda_link8
BULLET_HAND = 8  # panda_hand: the hand frame of robot.FRAMES
FLOOR_LINKS = ("link3", "link4", "link5", "link6", "link7", "hand")  # SPEC section 5


@dataclass(frozen=True)
class ReplayConfig:
    """How the replay simulates and how strictly it judges (limits are always the nominal ones)."""

    physics_rate: float = 1000.0  # [Hz] physics tick; the arm is reset to the log at every tick
    collision_period: float = 0.01  # [s] mesh distances (self and floor) every this often (10 ticks)
    query_distance: float = 1.0  # [m] search radius of getClosestPoints; farther reads as this
    ball_radius: float = BALL_RADIUS  # [m]
    ball_mass: float = 0.05  # [kg]
    max_flight_time: float = 5.0  # [s] after the release; a ball still up by then has failed
    # Derivative consistency: |central difference - logged| <= fd_fraction x the limit of the
    # logged derivative, on the log's own samples. The error of (f(t+h) - f(t-h)) / 2h against
    # f'(t) is h^2/6 |f'''|. At 1 kHz, 1 % of the limit allows |q'''| up to 6 * 0.01 * 2.175
    # / h^2 = 1.3e5 rad/s^3 for the velocity, 13x the largest jerk limit, so no log within the
    # jerk limit can fail it (3.3e4 at 500 Hz, still above); |q''''| up to 4.5e5 rad/s^4 and
    # |q^(5)| up to 2.3e8 rad/s^5 for the acceleration and jerk, orders above any smooth throw
    # (dataset throws use < 1e-5 of the limit). A logged derivative off by more than 1 % of
    # its limit is not the derivative of the logged signal.
    fd_fraction: float = 0.01
    # PyBullet's Featherstone ID on robot.urdf_text (10 significant digits) against the
    # logged RNEA: 3e-10 to 1.3e-9 N m measured on dataset throws; 1e-6 leaves room for the
    # rounding of the URDF; a wrong inertial or a stale effort column is off by far more.
    torque_agreement: float = 1e-6  # [N m]
    # The plan's release state against PyBullet's TCP at the logged release time (measured
    # 1e-8 m, 1e-7 m/s; the tolerances admit a float32 planner).
    release_position_tol: float = 1e-3  # [m]
    release_velocity_tol: float = 1e-2  # [m/s]
    # The landing: balls fly in a world of their own at ball_physics_rate, because PyBullet's
    # semi-implicit Euler lets a ball fall g dt t / 2 too far (4.9 mm after 1 s at 1 kHz, 1 mm at
    # 5 kHz), which near the tolerance decides a landing. The claimed release window: a ball
    # released at each of window_instants instants across it (both ends included) must land
    # within the tolerance too.
    window_instants: int = 21
    ball_physics_rate: float = 5000.0  # [Hz] of every judged ball's flight, the planned release's too


@dataclass
class CheckResult:
    """One check of the replay: ``worst`` against ``limit`` in the sense ``sense``."""

    name: str
    ok: bool
    worst: float  # the worst value over the check's samples
    limit: float  # what it is compared with, same unit
    sense: str  # "<=": worst must not exceed limit; ">=" / ">": worst must stay above it
    unit: str
    time: float | None  # [s] on the log's timeline where the worst value happened
    where: str  # joint, link pair or link of the worst value
    note: str = ""  # how it was measured

    def to_json(self) -> dict:
        worst = self.worst if math.isfinite(self.worst) else None  # JSON has no infinity
        return {"name": self.name, "ok": self.ok, "worst": worst, "limit": self.limit, "sense": self.sense,
                "unit": self.unit, "time": self.time, "where": self.where, "note": self.note}


@dataclass
class Series:
    """Time series the report keeps for the plot."""

    t: np.ndarray  # (K,) [s] physics ticks
    point_speed: np.ndarray  # (K,) [m/s] PyBullet, the Cartesian-limit point (the wrist by default)
    hand_angular_speed: np.ndarray  # (K,) [rad/s] PyBullet, hand
    torque: np.ndarray  # (L, 7) [N m] PyBullet inverse dynamics at the log samples


@dataclass
class Report:
    """Result of :func:`replay`."""

    file: str
    checks: list  # [CheckResult]
    landing_error_m: float | None  # [m] in the plane z = h; None if the ball never came down through h
    landing_point: tuple | None  # (3,) [m] PyBullet's crossing of z = h
    predicted_landing: tuple  # (3,) [m] from the plan
    release_time: float  # [s]
    duration: float  # [s] of the log
    rate: float  # [Hz] of the log
    pair_minima: dict  # "linkA-linkB" -> (min mesh distance [m], time [s])
    series: Series | None = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def failed(self) -> list:
        return [c for c in self.checks if not c.ok]

    @property
    def landing_vs_predicted_m(self) -> float | None:
        """[m] horizontal distance between PyBullet's landing and the plan's prediction."""
        if self.landing_point is None:
            return None
        return float(np.linalg.norm(np.subtract(self.landing_point, self.predicted_landing)[:2]))

    def to_json(self) -> dict:
        return {"file": self.file, "ok": self.ok, "landing_error_m": self.landing_error_m,
                "landing_point": self.landing_point, "predicted_landing": self.predicted_landing,
                "landing_vs_predicted_m": self.landing_vs_predicted_m, "release_time": self.release_time,
                "checks": [c.to_json() for c in self.checks],
                "pair_minima": {k: {"distance": d, "time": t} for k, (d, t) in self.pair_minima.items()}}

    def table(self) -> str:
        """A readable report."""
        lines = [f"replay of {self.file}: {self.duration:.3f} s at {self.rate:.0f} Hz, release at "
                 f"{self.release_time:.4f} s, nominal limits", ""]
        rows = [("check", "", "worst", "limit", "t [s]", "where")]
        for c in self.checks:
            rows.append((c.name, "ok" if c.ok else "FAIL", f"{c.worst:.6g} {c.unit}",
                         f"{c.sense} {c.limit:.6g} {c.unit}", "-" if c.time is None else f"{c.time:.3f}",
                         c.where))
        widths = [max(len(r[k]) for r in rows) for k in range(6)]
        for r in rows:
            lines.append("  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip())
        notes = [f"  {c.name}: {c.note}" for c in self.checks if c.note]
        if notes:
            lines += ["", "how:"] + notes
        if self.pair_minima:
            lines += ["", "self-distance per checked pair (stock panda.urdf meshes):"]
            for name, (d, t) in sorted(self.pair_minima.items(), key=lambda kv: kv[1][0]):
                lines.append(f"  {name:<12} {d:8.4f} m at {t:.3f} s")
        lines.append("")
        if self.landing_error_m is None:
            lines.append("landing: the ball never came down through the target height")
        else:
            lines.append(f"landing: {self.landing_error_m:.4f} m from the target in PyBullet; "
                         f"{self.landing_vs_predicted_m:.4f} m from the plan's predicted landing")
        if self.ok:
            lines.append("RESULT: OK")
        else:
            lines.append("RESULT: FAIL: " + "; ".join(
                f"{c.name} ({c.worst:.6g} {c.unit}, limit {c.sense} {c.limit:.6g} {c.unit}"
                + ("" if c.time is None else f" at {c.time:.3f} s")
                + (f", {c.where}" if c.where else "") + ")" for c in self.failed))
        return "\n".join(lines)


def _hermite(t: np.ndarray, y: np.ndarray, dy: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of samples ``y, dy: (L, 7)`` on the uniform ``t: (L,)`` at ``tq: (K,)``."""
    h = (t[-1] - t[0]) / (t.shape[0] - 1)
    i = np.clip(np.floor((tq - t[0]) / h).astype(int), 0, t.shape[0] - 2)
    s = ((tq - t[i]) / h)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * y[i] + h10 * h * dy[i] + h01 * y[i + 1] + h11 * h * dy[i + 1]


def _joint_check(name: str, values: np.ndarray, limit: tuple, t: np.ndarray, unit: str,
                 note: str = "") -> CheckResult:
    """|values| <= limit for ``values: (L, 7)``, ``limit: (7,)``; the worst is the largest ratio."""
    limit = np.asarray(limit, dtype=np.float64)
    ratio = np.abs(values) / limit
    i, j = np.unravel_index(np.argmax(ratio), ratio.shape)
    return CheckResult(name, bool(ratio.max() <= 1.0), float(abs(values[i, j])), float(limit[j]), "<=",
                       unit, float(t[i]), robot.JOINT_NAMES[j], note)


def _position_check(q: np.ndarray, limits: robot.PandaLimits, t: np.ndarray) -> CheckResult:
    lo, hi = np.array(limits.q_min), np.array(limits.q_max)
    half = 0.5 * (hi - lo)
    excess = np.maximum((q - hi) / half, (lo - q) / half)  # <= 0 inside, in half ranges
    i, j = np.unravel_index(np.argmax(excess), excess.shape)
    upper = (q[i, j] - hi[j]) >= (lo[j] - q[i, j])
    return CheckResult("joint position", bool(excess.max() <= 0.0), float(q[i, j]),
                       float(hi[j] if upper else lo[j]), "<=" if upper else ">=", "rad", float(t[i]),
                       robot.JOINT_NAMES[j], "logged positions, every sample; worst = nearest its bound")


def _fd_check(name: str, f: np.ndarray, df: np.ndarray, limit: tuple, t: np.ndarray, unit: str,
              fraction: float, next_limit: tuple | None = None) -> CheckResult:
    """Central differences of ``f: (L, 7)`` against the logged derivative ``df`` on interior samples.

    Tolerance ``fraction`` x ``limit``. ``next_limit`` (the limit of the derivative of ``df``)
    admits every motion within it, whose ``df`` may bend anywhere between samples: a jerk-limited
    generator's (Ruckig's) jerk steps, in phases that can be shorter than a sample. For such a
    ``df``, |central difference - df| <= h / 2 x the largest |d(df)/dt| (``df`` is Lipschitz with
    that constant over the stencil), and that is added to the tolerance.
    """
    limit = np.asarray(limit, dtype=np.float64)
    h = (t[-1] - t[0]) / (t.shape[0] - 1)
    fd = (f[2:] - f[:-2]) / (2 * h)
    err = np.abs(fd - df[1:-1])
    allowed = fraction * limit
    note = f"|central difference - logged| <= {fraction:g} x limit, h = {h * 1e3:.3g} ms"
    if next_limit is not None:
        allowed = allowed + 0.5 * h * np.asarray(next_limit, dtype=np.float64)
        note += " (+ h/2 x the next derivative's limit: any motion within it)"
    ratio = err / allowed
    i, j = np.unravel_index(np.argmax(ratio), ratio.shape)
    return CheckResult(name, bool(ratio.max() <= 1.0), float(err[i, j]), float(allowed[j]),
                       "<=", unit, float(t[i + 1]), robot.JOINT_NAMES[j], note)


def _bracket_check(name: str, f: np.ndarray, df: np.ndarray, limit: tuple, t: np.ndarray, unit: str,
                   fraction: float, skip: tuple = ()) -> CheckResult:
    """The logged derivative ``df: (L, 7)`` of ``f`` lies between the backward and the forward
    difference of ``f`` at every interior sample, within ``fraction`` x ``limit``.

    Exact for a derivative that is smooth (both differences are within O(h) of it, on either
    side) and for one that steps between samples, as a jerk-limited profile's jerk does (the
    difference over the interval with the step is a mean of the values on both sides).
    ``skip``: times [s] of switches between pieces, whose first phase may be shorter than a
    sample (a new jerk that lasts less than h after the switch); their neighbours are left out,
    as are the samples where ``df`` itself steps (see the comment in the body).
    """
    limit = np.asarray(limit, dtype=np.float64)
    h = (t[-1] - t[0]) / (t.shape[0] - 1)
    d = np.diff(f, axis=0) / h  # (L - 1, 7)
    lo, hi = np.minimum(d[:-1], d[1:]), np.maximum(d[:-1], d[1:])
    x = df[1:-1]
    err = np.maximum(lo - x, x - hi).clip(min=0.0)
    for ts in skip:
        err[np.abs(t[1:-1] - ts) <= 1.5 * h] = 0.0
    # Where the logged derivative itself steps by more than the tolerance, a phase of it may be
    # shorter than a sample (Ruckig's are), and then no sample difference brackets it: those
    # samples are left out. A derivative that is wrong over any span of samples is still seen.
    step = np.abs(np.diff(df, axis=0))  # (L - 1, 7)
    err[np.maximum(step[:-1], step[1:]) > fraction * limit] = 0.0
    ratio = err / limit
    i, j = np.unravel_index(np.argmax(ratio), ratio.shape)
    return CheckResult(name, bool(ratio.max() <= fraction), float(err[i, j]), float(fraction * limit[j]),
                       "<=", unit, float(t[i + 1]), robot.JOINT_NAMES[j],
                       f"distance of the logged value outside [backward, forward difference] <= {fraction:g} "
                       f"x limit, h = {h * 1e3:.3g} ms")


CONTROLLER_RATE = 1000.0  # [Hz] what libfranka / franky / franka_ros stream joint positions at


def robot_ready_checks(t: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
                       limits: robot.PandaLimits, rest_speed: float = 1e-3) -> list[CheckResult]:
    """The controller's view of a log (``t: (L,)``, ``q, dq, ddq: (L, 7)``): what a 1 kHz
    joint-position controller would see if it were sent ``q`` sample by sample.

    - the log is at the controller's rate;
    - the first and the last sample are at rest: |dq| <= ``rest_speed`` and |ddq| <= the jerk
      limit x h, so that stepping into it from standing keeps the jerk within the limit;
    - the positions, differenced backwards as the controller does (standing at the first
      sample before it and at the last one after it), keep the nominal velocity, acceleration
      and jerk limits. This sees what the exact derivatives of the log do not: float32
      rounding (1e-7 rad) becomes 1e2-1e3 rad/s^3 in a third difference at 1 kHz, and a
      motion that does not start or end at rest becomes a step.
    """
    h = (t[-1] - t[0]) / (t.shape[0] - 1)
    rate = 1.0 / h
    out = [CheckResult("stream rate", bool(abs(rate - CONTROLLER_RATE) <= 1e-3 * CONTROLLER_RATE), rate,
                       CONTROLLER_RATE, "=", "Hz", None, "/joint_states",
                       "samples are streamed one per controller cycle")]
    jerk_h = np.asarray(limits.dddq_max) * h
    for name, k in (("start at rest", 0), ("end at rest", -1)):
        v = np.abs(dq[k]) / rest_speed
        a = np.abs(ddq[k]) / jerk_h
        ratio = np.maximum(v, a)
        j = int(np.argmax(ratio))
        speed = bool(v[j] >= a[j])
        out.append(CheckResult(
            name, bool(ratio.max() <= 1.0), float(abs(dq[k, j]) if speed else abs(ddq[k, j])),
            float(rest_speed if speed else jerk_h[j]), "<=", "rad/s" if speed else "rad/s^2", float(t[k]),
            robot.JOINT_NAMES[j], f"|dq| <= {rest_speed:g} rad/s and |ddq| <= jerk limit x h at the "
            f"{'first' if k == 0 else 'last'} sample"))
    padded = np.concatenate([np.repeat(q[:1], 3, 0), q, np.repeat(q[-1:], 3, 0)])
    t_pad = t[0] + h * (np.arange(padded.shape[0]) - 3)
    x = padded
    for name, lim, unit in (("controller velocity", limits.dq_max, "rad/s"),
                            ("controller acceleration", limits.ddq_max, "rad/s^2"),
                            ("controller jerk", limits.dddq_max, "rad/s^3")):
        x = np.diff(x, axis=0) / h
        check = _joint_check(name, x, lim, t_pad[-x.shape[0]:], unit,
                             "backward differences of the logged positions, standing before and after")
        out.append(check)
    return out


@dataclass
class _Measured:
    """What the PyBullet run measured (internal); judged by :func:`_judge`."""

    series: Series  # the time series: point and hand speeds per tick, torques per log sample
    pair_min: dict  # "linkA-linkB" -> (min mesh distance [m], time [s])
    floor_min: tuple  # (lowest mesh distance to the floor [m], time [s], link)
    release_error: tuple  # ([m], [m/s]) PyBullet's TCP against the plan's release state
    landing: np.ndarray | None  # (3,) [m] crossing of z = h going down
    landing_time: float  # [s]
    failure: str  # why the ball did not come down through z = h, or ""
    stride: int  # collision checks every this many ticks
    window: list = field(default_factory=list)  # [(release offset [s], landing error [m] or inf, why)]


class _World:
    """A PyBullet client with the stock ``panda.urdf`` (kinematics, velocities, meshes), the floor,
    and a URDF of the project's inertials (torques only)."""

    def __init__(self, gui: bool, dt: float, model: robot.PandaModel):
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
            self.call(p.setGravity, 0, 0, -model.gravity)
            self.call(p.setTimeStep, dt)
            data = pybullet_data.getDataPath()
            stock = os.path.join(data, "franka_panda", "panda.urdf")
            self.arm = self.call(p.loadURDF, stock, useFixedBase=True)
            self.floor = self.call(p.loadURDF, os.path.join(data, "plane.urdf"))
            with tempfile.TemporaryDirectory() as tmp:
                urdf = os.path.join(tmp, "panda_dmmp.urdf")
                with open(urdf, "w") as f:
                    f.write(robot.urdf_text(model, hand_as_link=True))
                self.dyn = self.call(p.loadURDF, urdf, useFixedBase=True,
                                     flags=p.URDF_USE_INERTIA_FROM_FILE)
        except BaseException:
            self.close()
            raise

    def call(self, fn, *args, **kw):
        return fn(*args, physicsClientId=self.client, **kw)

    def close(self) -> None:
        self.p.disconnect(self.client)

    def set_arm(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Reset the 7 arm joints to ``q, dq: (7,)``."""
        for j in range(robot.N_JOINTS):
            self.call(self.p.resetJointState, self.arm, j, float(q[j]), float(dq[j]))

    def point_velocity(self, link: int, offset: float) -> tuple:
        """Position and linear velocity of the link frame's origin moved ``offset`` along its z,
        and the link's angular velocity. PyBullet reports the COM's velocity: move it rigidly."""
        st = self.call(self.p.getLinkState, self.arm, link, computeLinkVelocity=1,
                       computeForwardKinematics=1)
        R = np.array(self.call(self.p.getMatrixFromQuaternion, st[5])).reshape(3, 3)
        x = np.array(st[4]) + offset * R[:, 2]
        w = np.array(st[7])
        return x, np.array(st[6]) + np.cross(w, x - np.array(st[0])), w

    def distance(self, body_a, links_a, body_b, links_b, query: float) -> float:
        """Smallest signed mesh distance [m] between two link groups; ``query`` if farther."""
        best = query
        for la in links_a:
            for lb in links_b:
                for pt in self.call(self.p.getClosestPoints, body_a, body_b, query, linkIndexA=la,
                                    linkIndexB=lb):
                    best = min(best, pt[8])
        return float(best)

    def torques(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """``calculateInverseDynamics`` on the project's inertials at each of ``q, dq, ddq: (L, 7)``."""
        return np.array([self.call(self.p.calculateInverseDynamics, self.dyn, q[i].tolist(), dq[i].tolist(),
                                   ddq[i].tolist()) for i in range(q.shape[0])])


class _ArmProbe:
    """Speeds every tick, mesh distances every ``stride`` ticks, of the arm as the world holds it."""

    def __init__(self, world: _World, n_ticks: int, stride: int, point: tuple, config: ReplayConfig):
        self.world, self.stride, self.point, self.config = world, stride, point, config
        self.speed, self.w_hand = np.zeros(n_ticks), np.zeros(n_ticks)
        self.pair_min = {f"{a}-{b}": (math.inf, 0.0) for a, b in robot.PANDA.checked_link_pairs}
        self.floor_min = (math.inf, 0.0, "")

    def measure(self, k: int, t: float, last: bool) -> None:
        w, q = self.world, self.config.query_distance
        self.speed[k] = np.linalg.norm(w.point_velocity(*self.point)[1])
        self.w_hand[k] = np.linalg.norm(w.point_velocity(BULLET_HAND, 0.0)[2])
        if k % self.stride and not last:
            return
        for a, b in robot.PANDA.checked_link_pairs:
            d = w.distance(w.arm, BULLET_LINKS[a], w.arm, BULLET_LINKS[b], q)
            if d < self.pair_min[f"{a}-{b}"][0]:
                self.pair_min[f"{a}-{b}"] = (d, t)
        for name in FLOOR_LINKS:
            d = w.distance(w.arm, BULLET_LINKS[name], w.floor, (-1,), q)
            if d < self.floor_min[0]:
                self.floor_min = (d, t, name)


class _Ball:
    """The ball shown in ``--gui``: in the arm's world, from the TCP at the release until it comes
    down through the target height (what is judged is :func:`_flights`'s)."""

    def __init__(self, world: _World, log: Log, k: int, dt: float, config: ReplayConfig):
        plan = log.plans[-1]
        self.world, self.dt, self.h = world, dt, plan.target[2]
        self.max_steps = int(config.max_flight_time / dt) + 2
        self.config = config
        # The arm at the exact release time, then the ball at PyBullet's TCP with its velocity.
        eta = np.array([plan.release_time])
        world.set_arm(_hermite(log.t, log.q, log.dq, eta)[0], _hermite(log.t, log.dq, log.ddq, eta)[0])
        p_tcp, v_tcp, _ = world.point_velocity(BULLET_HAND, robot.PANDA.tcp_d)
        p = world.p
        shape = world.call(p.createCollisionShape, p.GEOM_SPHERE, radius=config.ball_radius)
        self.body = world.call(p.createMultiBody, baseMass=config.ball_mass, baseCollisionShapeIndex=shape,
                               basePosition=p_tcp.tolist())
        world.call(p.setCollisionFilterGroupMask, self.body, -1, 0, 0)  # collides with nothing
        world.call(p.changeDynamics, self.body, -1, linearDamping=0.0, angularDamping=0.0)
        world.call(p.resetBaseVelocity, self.body, linearVelocity=v_tcp.tolist())
        self.prev, self.t = p_tcp, plan.release_time
        first = (k + 1) * dt - plan.release_time  # a first step to the next tick keeps it on the clock
        self.step = first if first > 1e-9 else dt
        self.steps, self.landing, self.landing_time, self.failure = 0, None, 0.0, ""

    @property
    def done(self) -> bool:
        return self.landing is not None or bool(self.failure)

    def advance(self) -> None:
        """One physics step; notes the crossing of z = h going down, or why there is none."""
        w = self.world
        w.call(w.p.setTimeStep, self.step)
        w.call(w.p.stepSimulation)
        w.call(w.p.setTimeStep, self.dt)
        self.steps += 1
        cur = np.array(w.call(w.p.getBasePositionAndOrientation, self.body)[0])
        if cur[2] < self.prev[2] and cur[2] < self.h:  # falling, and below the target height
            if self.prev[2] >= self.h:  # came down through it during this step
                a = (self.prev[2] - self.h) / (self.prev[2] - cur[2])
                self.landing, self.landing_time = self.prev + a * (cur - self.prev), self.t + a * self.step
            else:
                self.failure = "its apex stayed below the target height"
        elif self.steps > self.max_steps:
            self.failure = f"still in flight {self.config.max_flight_time:g} s after the release"
        self.prev, self.t, self.step = cur, self.t + self.step, self.dt


@dataclass
class _Flight:
    """One ball released from the logged arm at ``release_time + offset``."""

    offset: float  # [s] from the last plan's release time
    landing: np.ndarray | None  # (3,) [m] where it comes down through the target height
    time: float  # [s] log time of that crossing
    why: str  # why it has no landing, or ""
    start: tuple  # (position (3,) [m], velocity (3,) [m/s]) of PyBullet's TCP at the release


def _release_offsets(log: Log, config: ReplayConfig) -> np.ndarray:
    """[s] the release instants judged: the planned one, and across a claimed window (both ends)."""
    plan = log.plans[-1]
    if plan.release_window_ms is None:
        return np.zeros(1)
    early, late = plan.release_window_ms
    return np.unique(np.concatenate([np.linspace(-early, late, config.window_instants),
                                     [-early, 0.0, late]])) / 1e3


def _flights(world: _World, log: Log, offsets: np.ndarray, config: ReplayConfig) -> list[_Flight]:
    """Balls released from the logged arm at the last plan's release time + ``offsets`` [s].

    The TCP state at each instant is PyBullet's, of the arm set to the log (cubic Hermite between
    samples); the balls then fly drag-free in a world of their own at ``ball_physics_rate``, all
    at once (they collide with nothing), and each lands where it comes down through the target
    height. An instant outside the log, or a ball that never comes down through the height, has
    no landing (and says why)."""
    plan = log.plans[-1]
    times = plan.release_time + offsets
    inside = (times >= log.t[0]) & (times <= log.t[-1])
    clipped = np.clip(times, log.t[0], log.t[-1])
    q, dq = _hermite(log.t, log.q, log.dq, clipped), _hermite(log.t, log.dq, log.ddq, clipped)
    starts = []
    for i in range(len(times)):
        world.set_arm(q[i], dq[i])
        p_tcp, v_tcp, _ = world.point_velocity(BULLET_HAND, robot.PANDA.tcp_d)
        starts.append((p_tcp, v_tcp))
    p = world.p
    client = p.connect(p.DIRECT)
    h = plan.target[2]
    out = [_Flight(float(d), None, math.nan, "outside the log", starts[i]) for i, d in enumerate(offsets)]
    try:
        dt = 1.0 / config.ball_physics_rate
        p.setGravity(0, 0, -robot.PANDA.gravity, physicsClientId=client)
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
                if cur[2] < prev[2] and cur[2] < h:  # falling, and below the target height
                    if prev[2] >= h:
                        a = (prev[2] - h) / (prev[2] - cur[2])
                        when = float(times[i]) + (step + a) * dt
                        out[i] = _Flight(out[i].offset, prev + a * (cur - prev), when, "", starts[i])
                    else:
                        why = "its apex stayed below the target height"
                        out[i] = _Flight(out[i].offset, None, math.nan, why, starts[i])
                    del flying[body]
                else:
                    flying[body] = (i, cur)
        for i, _ in flying.values():
            out[i] = _Flight(out[i].offset, None, math.nan,
                             f"still in flight {config.max_flight_time:g} s after the release", starts[i])
    finally:
        p.disconnect(client)
    return out


def _simulate(log: Log, gui: bool, config: ReplayConfig, limits: robot.PandaLimits) -> _Measured:
    """Drive PyBullet along ``log`` and throw the balls of its last plan (module docstring).

    Every physics tick resets the arm to the log and measures it; with ``gui``, from the release
    tick on, a ball also takes one physics step per tick to be seen (it collides with nothing,
    so the arm, reset at every tick, never disturbs it). The judged balls fly in
    :func:`_flights`.
    """
    model = robot.PANDA
    plan = log.plans[-1]
    dt = 1.0 / config.physics_rate
    n_ticks = int(math.floor(float(log.t[-1]) / dt + 1e-9)) + 1
    t_sim = np.arange(n_ticks) * dt
    q_sim = _hermite(log.t, log.q, log.dq, t_sim)  # (K, 7); exact at the samples of a 1 kHz log
    dq_sim = _hermite(log.t, log.dq, log.ddq, t_sim)
    stride = max(1, int(round(config.collision_period / dt)))
    point = {"wrist": (BULLET_WRIST, 0.0), "flange": (BULLET_FLANGE, 0.0),
             "tcp": (BULLET_HAND, model.tcp_d)}[limits.cartesian_point]
    k_release = min(int(math.floor(plan.release_time / dt + 1e-9)), n_ticks - 1)
    world = _World(gui, dt, model)
    try:
        # Torques at the log samples themselves (no interpolation), so they compare with the effort.
        torque = world.torques(log.q, log.dq, log.ddq)
        probe = _ArmProbe(world, n_ticks, stride, point, config)
        ball, k = None, 0
        while k < n_ticks or (ball is not None and not ball.done):
            if k < n_ticks:
                world.set_arm(q_sim[k], dq_sim[k])
                probe.measure(k, float(t_sim[k]), k == n_ticks - 1)
            if gui and ball is None and k == k_release:
                ball = _Ball(world, log, k, dt, config)
            if ball is not None and not ball.done:
                ball.advance()
            if gui:
                time.sleep(dt)
            k += 1
        flights = _flights(world, log, _release_offsets(log, config), config)
    finally:
        world.close()
    planned = next(f for f in flights if f.offset == 0.0)
    p_tcp, v_tcp = planned.start
    release_error = (float(np.linalg.norm(p_tcp - plan.release_position)),
                     float(np.linalg.norm(v_tcp - plan.release_velocity)))
    target = np.array(plan.target[:2])
    window = [] if plan.release_window_ms is None else [
        (f.offset, math.inf if f.landing is None else float(np.linalg.norm(f.landing[:2] - target)), f.why)
        for f in flights]
    series = Series(t=t_sim, point_speed=probe.speed, hand_angular_speed=probe.w_hand, torque=torque)
    return _Measured(series=series, pair_min=probe.pair_min, floor_min=probe.floor_min,
                     release_error=release_error, landing=planned.landing, landing_time=planned.time,
                     failure=planned.why, stride=stride, window=window)


def _judge(log: Log, m: _Measured, config: ReplayConfig, limits: robot.PandaLimits) -> list[CheckResult]:
    """Every check of the replay, in report order."""
    t, plan = log.t, log.plans[-1]
    every = f"every {m.stride / config.physics_rate * 1e3:.3g} ms"
    checks = [
        _position_check(log.q, limits, t),
        _joint_check("joint velocity", log.dq, limits.dq_max, t, "rad/s", "logged, every sample"),
        _joint_check("joint acceleration", log.ddq, limits.ddq_max, t, "rad/s^2", "logged, every sample"),
        _joint_check("joint jerk", log.dddq, limits.dddq_max, t, "rad/s^3", "logged, every sample"),
        _joint_check("joint torque", m.series.torque, limits.torque_max, t, "N m",
                     "PyBullet calculateInverseDynamics, robot.urdf_text inertials, every sample"),
    ]
    agree = np.abs(m.series.torque - log.effort)
    i, j = np.unravel_index(np.argmax(agree), agree.shape)
    checks.append(CheckResult("logged torque", bool(agree.max() <= config.torque_agreement),
                              float(agree[i, j]), config.torque_agreement, "<=", "N m", float(t[i]),
                              robot.JOINT_NAMES[j], "|PyBullet ID - logged effort|, every sample"))
    for name, series, limit, unit, where in (
            (f"{limits.cartesian_point} speed", m.series.point_speed, limits.v_max, "m/s",
             limits.cartesian_point),
            ("hand angular speed", m.series.hand_angular_speed, limits.w_max, "rad/s", "hand")):
        k = int(np.argmax(series))
        checks.append(CheckResult(name, bool(series.max() <= limit), float(series[k]), limit, "<=", unit,
                                  float(m.series.t[k]), where,
                                  f"PyBullet link velocity, {config.physics_rate:g} Hz"))
    pair = min(m.pair_min, key=lambda name: m.pair_min[name][0])
    d_pair, t_pair = m.pair_min[pair]
    checks.append(CheckResult("self-collision", bool(d_pair > limits.min_self_distance), d_pair,
                              limits.min_self_distance, ">", "m", t_pair, pair,
                              f"stock panda.urdf mesh distances, {len(m.pair_min)} checked pairs "
                              f"(hand = hand + fingers), {every}"))
    d_floor, t_floor, link = m.floor_min
    checks.append(CheckResult("floor clearance", bool(d_floor > limits.min_floor_clearance), d_floor,
                              limits.min_floor_clearance, ">", "m", t_floor, link,
                              f"mesh distance of link3..hand (fingers incl.) to plane.urdf, {every}"))
    frac = config.fd_fraction
    checks += [
        _fd_check("velocity = d/dt position", log.q, log.dq, limits.dq_max, t, "rad/s", frac),
        # The jerk may step (at a switch, inside a Ruckig transition); q, dq and ddq stay continuous.
        _fd_check("acceleration = d/dt velocity", log.dq, log.ddq, limits.ddq_max, t, "rad/s^2", frac,
                  next_limit=limits.dddq_max),
        _bracket_check("jerk = d/dt acceleration", log.ddq, log.dddq, limits.dddq_max, t, "rad/s^3", frac,
                       skip=tuple(pm.stamp for pm in log.plans if pm.stamp > 0)),
        CheckResult("release position", m.release_error[0] <= config.release_position_tol,
                    m.release_error[0], config.release_position_tol, "<=", "m", plan.release_time, "tcp",
                    "plan's release_position vs PyBullet's TCP at the release time"),
        CheckResult("release velocity", m.release_error[1] <= config.release_velocity_tol,
                    m.release_error[1], config.release_velocity_tol, "<=", "m/s", plan.release_time, "tcp",
                    "plan's release_velocity vs PyBullet's TCP velocity at the release time"),
    ]
    checks += robot_ready_checks(t, log.q, log.dq, log.ddq, limits)
    how = f"PyBullet ball at {config.ball_physics_rate:g} Hz; distance to the target in the plane z = h"
    if m.landing is not None:
        error = float(np.linalg.norm(m.landing[:2] - np.array(plan.target[:2])))
        tol = spec.SUCCESS_TOLERANCE
        checks.append(CheckResult("landing", error < tol, error, tol, "<=", "m", m.landing_time, "ball", how))
    else:
        checks.append(CheckResult("landing", False, math.inf, spec.SUCCESS_TOLERANCE, "<=", "m", None, "ball",
                                  f"never came down through z = {plan.target[2]:.3f} m: {m.failure}"))
    if m.window:
        tol = spec.SUCCESS_TOLERANCE
        misses = [w for w in m.window if not w[1] < tol]
        offset, worst, why = misses[0] if misses else max(m.window, key=lambda w: w[1])
        early, late = plan.release_window_ms
        note = (f"PyBullet balls released at {len(m.window)} instants across the claimed window "
                f"[-{early:.2f}, +{late:.2f}] ms, {config.ball_physics_rate:g} Hz"
                + (f"; {len(misses)} missed, the first at {1e3 * offset:+.2f} ms" if misses else "")
                + (f" ({why})" if why else ""))
        checks.append(CheckResult("release window", not misses, worst, tol, "<=", "m",
                                  plan.release_time + offset, f"release {1e3 * offset:+.2f} ms", note))
    return checks


def replay(log: Log, gui: bool = False, config: ReplayConfig = ReplayConfig()) -> Report:
    """Replay ``log``'s last plan in PyBullet and check it against the nominal limits.

    ``log.t: (L,)``, ``log.q .. log.effort: (L, 7)``. The arm follows the log at
    ``config.physics_rate`` (K ticks); see the module docstring for what is simulated and
    :class:`ReplayConfig` for the tolerances. Returns a :class:`Report`; a failing throw is
    a report with failed checks, not an exception.
    """
    limits = robot.PandaLimits()
    m = _simulate(log, gui, config, limits)
    plan = log.plans[-1]
    error = None if m.landing is None else float(np.linalg.norm(m.landing[:2] - np.array(plan.target[:2])))
    t = log.t
    return Report(file=log.path, checks=_judge(log, m, config, limits), landing_error_m=error,
                  landing_point=None if m.landing is None else tuple(float(x) for x in m.landing),
                  predicted_landing=tuple(plan.predicted_landing), release_time=plan.release_time,
                  duration=float(t[-1]), rate=(t.shape[0] - 1) / float(t[-1] - t[0]), pair_minima=m.pair_min,
                  series=m.series)


# --------------------------------------------------------------------------------------
# Plot (the paper's Fig. 7)
# --------------------------------------------------------------------------------------
def plot(log: Log, report: Report, path: str) -> None:
    """Joint positions, velocities, accelerations, torques and Cartesian speeds over time,
    each normalised by its nominal limit (+-1 dashed), the release time marked; a PNG at ``path``.

    Raises ``ImportError`` when matplotlib is missing.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lim = robot.PandaLimits()
    lo, hi = np.array(lim.q_min), np.array(lim.q_max)
    panels = [
        ("position\n(q - mid) / half range", log.t, (log.q - 0.5 * (lo + hi)) / (0.5 * (hi - lo))),
        ("velocity / limit", log.t, log.dq / np.array(lim.dq_max)),
        ("acceleration / limit", log.t, log.ddq / np.array(lim.ddq_max)),
        ("torque / limit", log.t, report.series.torque / np.array(lim.torque_max)),
    ]
    fig, axes = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    for ax, (label, t, y) in zip(axes, panels):
        for j in range(robot.N_JOINTS):
            ax.plot(t, y[:, j], lw=1, label=f"J{j + 1}")
        ax.set_ylabel(label)
    s = report.series
    axes[4].plot(s.t, s.point_speed / lim.v_max, lw=1,
                 label=f"{lim.cartesian_point} speed / {lim.v_max:g} m/s")
    axes[4].plot(s.t, s.hand_angular_speed / lim.w_max, lw=1,
                 label=f"hand angular speed / {lim.w_max:g} rad/s")
    axes[4].set_ylabel("Cartesian / limit")
    axes[4].legend(loc="upper right", fontsize=7)
    axes[0].legend(loc="upper right", ncol=7, fontsize=7)
    for k, ax in enumerate(axes):
        for y in ((-1, 1) if k < 4 else (1,)):
            ax.axhline(y, color="k", ls="--", lw=0.8)
        ax.axvline(report.release_time, color="r", lw=0.8)
    axes[-1].set_xlabel("t [s] (red: release)")
    err = "no landing" if report.landing_error_m is None else f"landing error {report.landing_error_m:.3f} m"
    axes[0].set_title(f"{os.path.basename(report.file)}: {err}, {'OK' if report.ok else 'FAIL'}")
    fig.tight_layout()
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
def _replay_quietly(log: Log, gui: bool) -> Report:
    """:func:`replay` with file descriptor 1 sent to stderr, so that nothing PyBullet prints from C
    can reach stdout, which ``--json`` keeps for the one JSON object."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        return replay(log, gui=gui)
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="replay.py", description="Check a DMMP plan log (.mcap) in PyBullet: "
                                 "limits, self-collision, floor, derivatives and where the ball lands. "
                                 "Exit 0 = lands within 0.04 m and every check holds, 1 = a check fails, "
                                 "2 = unreadable file or bad arguments.")
    ap.add_argument("path", help="plan log written by plan.py (planlog.write_log)")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    ap.add_argument("--gui", action="store_true", help="show the replay in PyBullet's GUI, in real time")
    ap.add_argument("--plot", metavar="PNG", help="write the paper's Fig. 7 for this log (needs matplotlib)")
    args = ap.parse_args(argv)
    try:
        log = read_log(args.path)
    except LogError as exc:
        print(f"replay.py: {exc}", file=sys.stderr)
        return 2
    try:
        report = _replay_quietly(log, args.gui) if args.json else replay(log, gui=args.gui)
    except ReplayError as exc:
        print(f"replay.py: {exc}", file=sys.stderr)
        return 2
    if args.plot:
        try:
            plot(log, report, args.plot)
        except ImportError:
            print("replay.py: matplotlib is not installed; no plot written", file=sys.stderr)
        except OSError as exc:
            print(f"replay.py: cannot write the plot {args.plot}: {exc}", file=sys.stderr)
            return 2
        else:
            print(f"replay.py: wrote {args.plot}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(report.to_json(), allow_nan=False))
    else:
        print(report.table())
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
