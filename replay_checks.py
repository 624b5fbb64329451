"""The judge's checks on arrays: a logged throw and what PyBullet measured of it, against a robot's
nominal limits. Pure numpy; the PyBullet world is ``replay_world.py``, the command line ``replay.py``.

Every limit is read from the robot description judged against (``robot.RobotDescription``:
``robots.PANDA``, ``robots.FR3``, or a variant of one from ``with_limits``), as the paper's
evaluation (Sec. IV) judges: the log is never trusted to say it is within limits.

- Limits at every logged sample: joint position; velocity (constant ``dq_max``, or the FR3's
  position-based rule, ``Limits.velocity_bounds``); acceleration; jerk; torque (PyBullet's
  inverse dynamics on the description's inertials); the Cartesian speed of
  ``Limits.cartesian_point`` and, where ``w_max`` is set, the hand's angular speed, every
  physics tick; self-collision and floor clearance from PyBullet's mesh distances.
- The log's consistency: logged derivatives against differences of the logged signal
  (:func:`fd_check`, :func:`bracket_check`), the logged effort against PyBullet's torques on
  the inertials of the log's own robot, the plan's release state against PyBullet's TCP, the
  landing and the claimed release window of PyBullet's balls.
- Robot-ready (:func:`robot_ready_checks`): what a 1 kHz joint-position controller (libfranka,
  franky, franka_ros) sees when it is sent the logged positions: the stream is at 1 kHz, the
  first and last samples are at rest (|dq| <= 1e-3 rad/s, |ddq| within what one cycle of the
  jerk limit reaches from standing), and the positions differenced backwards, standing before
  the first sample and after the last, keep the velocity (with the position-based rule where the
  robot has it), acceleration and jerk limits.
- The stock arm (:func:`stock_arm`): the peak measured TCP speed against the stock arm's own
  bound (``RobotDescription.stock_tcp_speed``); a check where the judged limits hold the TCP to
  it (the FR3's), informational where they do not (the Panda's paper limits).

Units rad, m, s, N m. Shapes: L log samples, J joints, K physics ticks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

import robot
import spec
from planlog import BALL_RADIUS, Log

CONTROLLER_RATE = 1000.0  # [Hz] what libfranka / franky / franka_ros stream joint positions at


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
    # logged RNEA: 3e-10 to 1.3e-9 N m measured on dataset throws in float64. The planner logs
    # the RNEA of its check's float32 pass over the float64 states (planner_check), within
    # 3e-5 N m of float64's; 1e-4 leaves room for both. A wrong inertial or a stale effort
    # column is off by far more (N m).
    torque_agreement: float = 1e-4  # [N m]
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
    point_speed: np.ndarray  # (K,) [m/s] PyBullet, the Cartesian-limit point (Limits.cartesian_point)
    hand_angular_speed: np.ndarray  # (K,) [rad/s] PyBullet, hand
    torque: np.ndarray  # (L, J) [N m] PyBullet inverse dynamics at the log samples, the judged robot's
    tcp_speed: np.ndarray  # (K,) [m/s] PyBullet, the TCP (what the stock arm's controller measures)


@dataclass
class Measured:
    """What the PyBullet run measured (``replay_world.simulate``); judged by :func:`judge`."""

    series: Series  # the time series: speeds per tick, torques per log sample
    log_torque: np.ndarray  # (L, J) [N m] PyBullet ID on the inertials of the log's own robot
    pair_min: dict  # "linkA-linkB" -> (min mesh distance [m], time [s])
    floor_min: tuple  # (lowest mesh distance to the floor [m], time [s], link)
    floor_links: tuple  # the links whose distance to the floor is measured
    release_error: tuple  # ([m], [m/s]) PyBullet's TCP against the plan's release state
    landing: np.ndarray | None  # (3,) [m] crossing of z = h going down
    landing_time: float  # [s]
    failure: str  # why the ball did not come down through z = h, or ""
    stride: int  # collision checks every this many ticks
    window: list = field(default_factory=list)  # [(release offset [s], landing error [m] or inf, why)]


@dataclass
class StockArm:
    """Would the stock arm's safety controller accept the throw? Its bound on the measured TCP speed."""

    accepts: bool
    peak_tcp_speed: float  # [m/s] PyBullet's TCP, every physics tick
    time: float  # [s] of the peak
    bound: float  # [m/s] RobotDescription.stock_tcp_speed
    source: str  # RobotDescription.stock_tcp_speed_source
    checked: bool  # whether a check of the report holds the throw to it (else informational)

    def to_json(self) -> dict:
        return {"accepts": self.accepts, "peak_tcp_speed": self.peak_tcp_speed, "time": self.time,
                "bound": self.bound, "source": self.source, "checked": self.checked}


@dataclass
class Report:
    """Result of ``replay.replay``."""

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
    robot: str = ""  # the robot judged against (its nominal limits)
    robot_fingerprint: str = ""  # its description's fingerprint
    log_robot: str = ""  # the robot the log was written for
    robot_notes: tuple = ()  # how the robot was decided: an old log, --robot, an edited description
    stock_arm: StockArm | None = None  # None where the stock arm's bound is not known
    execution: object | None = None  # replay_measured.ExecutionReport of an execution log, else None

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
        return {"file": self.file, "ok": self.ok, "robot": self.robot,
                "robot_fingerprint": self.robot_fingerprint, "log_robot": self.log_robot,
                "robot_notes": list(self.robot_notes), "landing_error_m": self.landing_error_m,
                "landing_point": self.landing_point, "predicted_landing": self.predicted_landing,
                "landing_vs_predicted_m": self.landing_vs_predicted_m, "release_time": self.release_time,
                "checks": [c.to_json() for c in self.checks],
                "pair_minima": {k: {"distance": d, "time": t} for k, (d, t) in self.pair_minima.items()},
                "stock_arm": None if self.stock_arm is None else self.stock_arm.to_json(),
                "execution": None if self.execution is None else self.execution.to_json()}

    def table(self) -> str:
        """A readable report."""
        lines = [f"replay of {self.file}: {self.duration:.3f} s at {self.rate:.0f} Hz, release at "
                 f"{self.release_time:.4f} s, nominal limits of the {self.robot}"]
        lines += [f"  ({note})" for note in self.robot_notes]
        rows = [("check", "", "worst", "limit", "t [s]", "where")]
        for c in self.checks:
            rows.append((c.name, "ok" if c.ok else "FAIL", f"{c.worst:.6g} {c.unit}",
                         f"{c.sense} {c.limit:.6g} {c.unit}", "-" if c.time is None else f"{c.time:.3f}",
                         c.where))
        widths = [max(len(r[k]) for r in rows) for k in range(6)]
        lines.append("")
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
        lines.append(self.stock_arm_line())
        if self.execution is not None:
            lines.append(self.execution.describe())
        if self.ok:
            lines.append("RESULT: OK")
        else:
            lines.append("RESULT: FAIL: " + "; ".join(
                f"{c.name} ({c.worst:.6g} {c.unit}, limit {c.sense} {c.limit:.6g} {c.unit}"
                + ("" if c.time is None else f" at {c.time:.3f} s")
                + (f", {c.where}" if c.where else "") + ")" for c in self.failed))
        return "\n".join(lines)

    def stock_arm_line(self) -> str:
        """One line: would the stock arm accept the throw, and is that a check here or information."""
        s = self.stock_arm
        if s is None:
            return f"stock arm: no bound on the {self.robot}'s measured TCP speed is known"
        verdict = "would accept" if s.accepts else "would refuse"
        how = ("a check here (the Cartesian limit judged is that bound)" if s.checked else
               "informational, not a check: the Cartesian limit judged here is another")
        return (f"stock arm: a stock {self.robot} {verdict} this throw: peak TCP speed "
                f"{s.peak_tcp_speed:.3f} m/s at {s.time:.3f} s, its bound {s.bound:g} m/s ({s.source}); "
                f"{how}")


# --------------------------------------------------------------------------------------
# Checks on arrays
# --------------------------------------------------------------------------------------
def joint_check(name: str, values: np.ndarray, limit: tuple, t: np.ndarray, names: tuple, unit: str,
                note: str = "") -> CheckResult:
    """|values| <= limit for ``values: (L, J)``, ``limit: (J,)``, ``t: (L,)``, ``names: (J,)``; the
    worst is the largest ratio."""
    limit = np.asarray(limit, dtype=np.float64)
    ratio = np.abs(values) / limit
    i, j = np.unravel_index(np.argmax(ratio), ratio.shape)
    return CheckResult(name, bool(ratio.max() <= 1.0), float(abs(values[i, j])), float(limit[j]), "<=",
                       unit, float(t[i]), names[j], note)


def position_check(q: np.ndarray, limits: robot.Limits, t: np.ndarray, names: tuple) -> CheckResult:
    """q_min <= q <= q_max for ``q: (L, J)``; the worst is the sample nearest its bound (in half ranges)."""
    lo, hi = np.array(limits.q_min), np.array(limits.q_max)
    half = 0.5 * (hi - lo)
    excess = np.maximum((q - hi) / half, (lo - q) / half)  # <= 0 inside, in half ranges
    i, j = np.unravel_index(np.argmax(excess), excess.shape)
    upper = (q[i, j] - hi[j]) >= (lo[j] - q[i, j])
    return CheckResult("joint position", bool(excess.max() <= 0.0), float(q[i, j]),
                       float(hi[j] if upper else lo[j]), "<=" if upper else ">=", "rad", float(t[i]),
                       names[j], "logged positions, every sample; worst = nearest its bound")


def velocity_check(name: str, dq: np.ndarray, q_at: np.ndarray, limits: robot.Limits, t: np.ndarray,
                   names: tuple, note: str = "") -> CheckResult:
    """The velocity limits for ``dq: (L, J)`` [rad/s] at the positions ``q_at: (L, J)`` [rad].

    Constant ``|dq| <= dq_max`` (:func:`joint_check`), or, where the robot has it, the
    position-based rule of ``Limits.velocity_bounds`` (libfranka >= 0.10): ``lower(q) <= dq <=
    upper(q)``, the worst being the largest excess over its bound in units of ``dq_max``.
    """
    if not limits.position_based_velocity:
        return joint_check(name, dq, limits.dq_max, t, names, "rad/s", note)
    lower, upper = limits.velocity_bounds(q_at)
    scale = np.asarray(limits.dq_max, dtype=np.float64)
    over, under = (dq - upper) / scale, (lower - dq) / scale
    excess = np.maximum(over, under)
    i, j = np.unravel_index(np.argmax(excess), excess.shape)
    up = bool(over[i, j] >= under[i, j])
    bound = upper[i, j] if up else lower[i, j]
    return CheckResult(name, bool(excess.max() <= 0.0), float(dq[i, j]), float(bound), "<=" if up else ">=",
                       "rad/s", float(t[i]), names[j],
                       note + "; position-based: min(dq_max, max(0, -offset + sqrt(2 decel room)))")


def fd_check(name: str, f: np.ndarray, df: np.ndarray, limit: tuple, t: np.ndarray, names: tuple, unit: str,
             fraction: float, next_limit: tuple | None = None) -> CheckResult:
    """Central differences of ``f: (L, J)`` against the logged derivative ``df`` on interior samples.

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
                       "<=", unit, float(t[i + 1]), names[j], note)


def bracket_check(name: str, f: np.ndarray, df: np.ndarray, limit: tuple, t: np.ndarray, names: tuple,
                  unit: str, fraction: float, skip: tuple = ()) -> CheckResult:
    """The logged derivative ``df: (L, J)`` of ``f`` lies between the backward and the forward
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
    d = np.diff(f, axis=0) / h  # (L - 1, J)
    lo, hi = np.minimum(d[:-1], d[1:]), np.maximum(d[:-1], d[1:])
    x = df[1:-1]
    err = np.maximum(lo - x, x - hi).clip(min=0.0)
    for ts in skip:
        err[np.abs(t[1:-1] - ts) <= 1.5 * h] = 0.0
    # Where the logged derivative itself steps by more than the tolerance, a phase of it may be
    # shorter than a sample (Ruckig's are), and then no sample difference brackets it: those
    # samples are left out. A derivative that is wrong over any span of samples is still seen.
    step = np.abs(np.diff(df, axis=0))  # (L - 1, J)
    err[np.maximum(step[:-1], step[1:]) > fraction * limit] = 0.0
    ratio = err / limit
    i, j = np.unravel_index(np.argmax(ratio), ratio.shape)
    return CheckResult(name, bool(ratio.max() <= fraction), float(err[i, j]), float(fraction * limit[j]),
                       "<=", unit, float(t[i + 1]), names[j],
                       f"distance of the logged value outside [backward, forward difference] <= {fraction:g} "
                       f"x limit, h = {h * 1e3:.3g} ms")


def robot_ready_checks(t: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
                       description: robot.RobotDescription, rest_speed: float = 1e-3) -> list[CheckResult]:
    """The controller's view of a log (``t: (L,)``, ``q, dq, ddq: (L, J)``): what a 1 kHz
    joint-position controller of ``description``'s robot would see if it were sent ``q`` sample
    by sample.

    - the log is at the controller's rate;
    - the first and the last sample are at rest: |dq| <= ``rest_speed`` and |ddq| <= the jerk
      limit x h, so that stepping into it from standing keeps the jerk within the limit;
    - the positions, differenced backwards as the controller does (standing at the first
      sample before it and at the last one after it), keep the nominal velocity, acceleration
      and jerk limits; the velocity limit of a robot with the position-based rule is taken at the
      position each difference starts from (the last commanded one, as libfranka's rate limiter
      does). This sees what the exact derivatives of the log do not: float32 rounding (1e-7 rad)
      becomes 1e2-1e3 rad/s^3 in a third difference at 1 kHz, and a motion that does not start
      or end at rest becomes a step.
    """
    limits, names = description.limits, description.joint_names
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
            names[j], f"|dq| <= {rest_speed:g} rad/s and |ddq| <= jerk limit x h at the "
            f"{'first' if k == 0 else 'last'} sample"))
    padded = np.concatenate([np.repeat(q[:1], 3, 0), q, np.repeat(q[-1:], 3, 0)])
    t_pad = t[0] + h * (np.arange(padded.shape[0]) - 3)
    note = "backward differences of the logged positions, standing before and after"
    velocity = np.diff(padded, axis=0) / h
    out.append(velocity_check("controller velocity", velocity, padded[:-1], limits, t_pad[1:], names, note))
    x = velocity
    for name, lim, unit in (("controller acceleration", limits.ddq_max, "rad/s^2"),
                            ("controller jerk", limits.dddq_max, "rad/s^3")):
        x = np.diff(x, axis=0) / h
        out.append(joint_check(name, x, lim, t_pad[-x.shape[0]:], names, unit, note))
    return out


def stock_arm(description: robot.RobotDescription, series: Series) -> StockArm | None:
    """The peak of PyBullet's TCP speed against ``description.stock_tcp_speed`` (None if unknown)."""
    bound = description.stock_tcp_speed
    if bound is None:
        return None
    k = int(np.argmax(series.tcp_speed))
    peak = float(series.tcp_speed[k])
    lim = description.limits
    checked = lim.cartesian_point == "tcp" and lim.v_max <= bound
    return StockArm(accepts=peak <= bound, peak_tcp_speed=peak, time=float(series.t[k]), bound=float(bound),
                    source=description.stock_tcp_speed_source, checked=checked)


# --------------------------------------------------------------------------------------
# Every check of a replay
# --------------------------------------------------------------------------------------
def judge(log: Log, m: Measured, description: robot.RobotDescription,
          config: ReplayConfig) -> list[CheckResult]:
    """Every check of the replay of ``log`` (what PyBullet measured: ``m``) against
    ``description``'s nominal limits, in report order."""
    t, plan, limits, names = log.t, log.plans[-1], description.limits, description.joint_names
    each = "logged, every sample"
    every = f"every {m.stride / config.physics_rate * 1e3:.3g} ms"
    checks = [
        position_check(log.q, limits, t, names),
        velocity_check("joint velocity", log.dq, log.q, limits, t, names, each),
        joint_check("joint acceleration", log.ddq, limits.ddq_max, t, names, "rad/s^2", each),
        joint_check("joint jerk", log.dddq, limits.dddq_max, t, names, "rad/s^3", each),
        joint_check("joint torque", m.series.torque, limits.torque_max, t, names, "N m",
                    "PyBullet calculateInverseDynamics, robot.urdf_text inertials, every sample"),
    ]
    agree = np.abs(m.log_torque - log.effort)
    i, j = np.unravel_index(np.argmax(agree), agree.shape)
    how = "|PyBullet ID - logged effort|, every sample"
    if log.robot != description.name:
        how += f" (on the {log.robot}'s inertials: the log's robot, whose effort it holds)"
    checks.append(CheckResult("logged torque", bool(agree.max() <= config.torque_agreement),
                              float(agree[i, j]), config.torque_agreement, "<=", "N m", float(t[i]),
                              names[j], how))
    cartesian = [(f"{limits.cartesian_point} speed", m.series.point_speed, limits.v_max, "m/s",
                  limits.cartesian_point)]
    if limits.w_max is not None:
        cartesian.append(("hand angular speed", m.series.hand_angular_speed, limits.w_max, "rad/s", "hand"))
    for name, series, limit, unit, where in cartesian:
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
                              f"mesh distance of {m.floor_links[0]}..{m.floor_links[-1]} (fingers incl.) to "
                              f"plane.urdf, {every}"))
    frac = config.fd_fraction
    checks += [
        fd_check("velocity = d/dt position", log.q, log.dq, limits.dq_max, t, names, "rad/s", frac),
        # The jerk may step (at a switch, inside a Ruckig transition); q, dq and ddq stay continuous.
        fd_check("acceleration = d/dt velocity", log.dq, log.ddq, limits.ddq_max, t, names, "rad/s^2", frac,
                 next_limit=limits.dddq_max),
        bracket_check("jerk = d/dt acceleration", log.ddq, log.dddq, limits.dddq_max, t, names, "rad/s^3",
                      frac, skip=tuple(pm.stamp for pm in log.plans if pm.stamp > 0)),
        CheckResult("release position", m.release_error[0] <= config.release_position_tol,
                    m.release_error[0], config.release_position_tol, "<=", "m", plan.release_time, "tcp",
                    "plan's release_position vs PyBullet's TCP at the release time"),
        CheckResult("release velocity", m.release_error[1] <= config.release_velocity_tol,
                    m.release_error[1], config.release_velocity_tol, "<=", "m/s", plan.release_time, "tcp",
                    "plan's release_velocity vs PyBullet's TCP velocity at the release time"),
    ]
    checks += robot_ready_checks(t, log.q, log.dq, log.ddq, description)
    how = f"PyBullet ball at {config.ball_physics_rate:g} Hz; distance to the target in the plane z = h"
    tol = spec.SUCCESS_TOLERANCE
    if m.landing is not None:
        error = float(np.linalg.norm(m.landing[:2] - np.array(plan.target[:2])))
        checks.append(CheckResult("landing", error < tol, error, tol, "<=", "m", m.landing_time, "ball", how))
    else:
        checks.append(CheckResult("landing", False, math.inf, tol, "<=", "m", None, "ball",
                                  f"never came down through z = {plan.target[2]:.3f} m: {m.failure}"))
    if m.window:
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
