"""The judge of an executed throw: what the robot measured, beside what was planned.

``replay.py`` calls :func:`judge_execution` on an execution log (``execlog.py``, written by
``execute.py``). From the measured joint states alone it finds:

- how the run ended (completed, or the reflex the robot named), and the cycles it lost;
- the tracking error |q_measured - q_planned| (the plan at the cycle's stamp; under a feedforward the
  command sent differs from it by the correction), its maximum (joint, time) and at the release;
- the release: the instant the fingers parted, from the gripper's measured width where a gripper
  answered (``Execution.fingers_parted``), else the plan's release time; the measured state there
  is interpolated between the two cycles around it;
- the TCP's measured position and velocity at that instant from PyBullet's stock ``panda.urdf``
  (the FR3 shares the Panda's kinematics; ``replay_world.World``), and the ball's landing from
  there (closed-form flight, ``ballistics.crossing``), beside the landing of the planned state
  at the planned release, computed the same way;
- the measured release speed against the planned one, and the peak measured TCP speed against
  the robot's cap on it.

Units rad, m, s; the plan log's timeline. Paper Sec. IV (success: landing within 0.04 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

import ballistics
import robot
import spec
from execlog import Execution, columns_at
from planlog import Log
from replay_checks import CheckResult
from replay_world import BULLET_HAND, World


@dataclass
class ExecutionReport:
    """What the robot did with a plan, judged from its measured states."""

    outcome: str  # completed, reflex, stopped, failed
    errors: str  # the robot's error names ("" when none)
    where: str  # where the run ended (execute.py's words)
    lost_cycles: int
    cycles: int
    tracking_max: float  # [rad] max over joints and throw cycles of |q - q_planned|
    tracking_joint: str
    tracking_time: float  # [s]
    tracking_release: float  # [rad] max over joints at the release
    release_time: float  # [s] the measured release (fingers parted) or the planned one
    release_source: str  # "fingers parted (gripper width)" or "planned release (no gripper answered)"
    planned_release_time: float  # [s]
    release_speed: float | None  # [m/s] measured TCP speed at the release
    planned_release_speed: float  # [m/s] planned TCP speed at the planned release
    peak_tcp_speed: float  # [m/s] over the measured throw
    planned_peak_tcp_speed: float  # [m/s] over the plan, the same way
    landing: np.ndarray | None  # (3,) [m] of the ball released from the measured state
    landing_error: float  # [m] distance to the target in the plane z = h (inf: never came down)
    planned_landing_error: float  # [m] the planned state at the planned release, the same way
    covered: bool  # the measured cycles reach past the release

    def describe(self) -> str:
        """A few lines for a person: the run, tracking, the release and the landings."""
        why = f" ({self.errors})" if self.errors else ""
        lines = [f"executed: {self.outcome}{why}, {self.cycles} cycles, {self.lost_cycles} lost; "
                 f"ended {self.where}"]
        if math.isfinite(self.tracking_max):
            lines.append(
                f"tracking: max {1e3 * self.tracking_max:.1f} mrad ({self.tracking_joint} at "
                f"{self.tracking_time:.3f} s), {1e3 * self.tracking_release:.1f} mrad at the release"
            )
        speed = "-" if self.release_speed is None else f"{self.release_speed:.3f}"
        lines.append(
            f"release: {self.release_time:.4f} s ({self.release_source}; planned "
            f"{self.planned_release_time:.4f} s), TCP speed {speed} m/s measured against "
            f"{self.planned_release_speed:.3f} planned; peak measured {self.peak_tcp_speed:.3f} m/s"
        )
        err = "never came down" if not math.isfinite(self.landing_error) else f"{self.landing_error:.4f} m"
        lines.append(
            f"landing from the measured state: {err} from the target; "
            f"planned: {self.planned_landing_error:.4f} m"
        )
        return "\n".join(lines)

    def to_json(self) -> dict:
        """The report as JSON values: the landing a list, every non-finite number None."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["landing"] = None if self.landing is None else self.landing.tolist()
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in out.items()}


def _tcp(world: World, model: robot.ArmModel, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    world.set_arm(q, dq)
    p, v, _ = world.point_velocity(BULLET_HAND, model.tcp_d)
    return p, v


def _landing(
    p: np.ndarray, v: np.ndarray, target: np.ndarray, gravity: float
) -> tuple[np.ndarray | None, float]:
    pt, vt = torch.tensor(p)[None], torch.tensor(v)[None]
    c = ballistics.crossing(pt, vt, float(target[2]), gravity)
    if not bool(c.crosses[0]):
        return None, math.inf
    landing = c.point[0].numpy()
    return landing, float(np.linalg.norm(landing[:2] - target[:2]))


def judge_execution(log: Log, ex: Execution, description: robot.RobotDescription,
                    planned_peak_tcp_speed: float) -> ExecutionReport:
    """The :class:`ExecutionReport` of ``ex`` (the measured run of ``log``) for the robot ``description``;
    ``planned_peak_tcp_speed`` [m/s]: the plan's own peak as the replay measured it (``Series.tcp_speed``)."""
    plan = log.plans[-1]
    target = np.array(plan.target, dtype=np.float64)
    model = description.model
    info = ex.info
    names = description.joint_names
    world = World(gui=False, dt=1e-3, gravity=model.gravity)
    try:
        planned_p, planned_v = _tcp(
            world, model, columns_at(log.t, log.q, plan.release_time),
            columns_at(log.t, log.dq, plan.release_time)
        )
        _, planned_err = _landing(planned_p, planned_v, target, model.gravity)
        if ex.t.shape[0] == 0:
            return ExecutionReport(
                info.get("outcome", "failed"),
                info.get("errors", ""),
                info.get("where", ""),
                int(info.get("lost_cycles", 0) or 0),
                int(info.get("cycles", 0) or 0),
                math.nan,
                "",
                math.nan,
                math.nan,
                plan.release_time,
                "no measured cycle",
                plan.release_time,
                None,
                float(np.linalg.norm(planned_v)),
                math.nan,
                planned_peak_tcp_speed,
                None,
                math.inf,
                planned_err,
                False,
            )
        # Against the plan at the cycle's stamp, not the command sent: under a feedforward
        # (execute.py --feedforward) the two differ by the correction, and the plan is what must land.
        q_plan = columns_at(log.t, log.q, ex.t)
        # A stopped run's rows after Ctrl-C carry the stop's commands, not the plan's.
        track = np.abs(ex.q - (ex.q_c if info.get("outcome") == "stopped" else q_plan))
        i, j = np.unravel_index(np.argmax(track), track.shape)
        parted = ex.fingers_parted()
        release, source = (
            (parted, "fingers parted (gripper width)")
            if parted is not None
            else (plan.release_time, "planned release (no gripper answered)")
        )
        covered = bool(ex.t[0] <= release <= ex.t[-1])
        speeds = []
        for k in range(0, ex.t.shape[0], 5):
            speeds.append(np.linalg.norm(_tcp(world, model, ex.q[k], ex.dq[k])[1]))
        peak = float(max(speeds)) if speeds else math.nan
        if covered:
            q_r, dq_r = columns_at(ex.t, ex.q, release), columns_at(ex.t, ex.dq, release)
            p, v = _tcp(world, model, q_r, dq_r)
            landing, err = _landing(p, v, target, model.gravity)
            track_release = float(np.abs(q_r - columns_at(log.t, log.q, release)).max())
            speed = float(np.linalg.norm(v))
        else:
            landing, err, track_release, speed = None, math.inf, math.nan, None
    finally:
        world.close()
    return ExecutionReport(
        outcome=info.get("outcome", "completed"),
        errors=info.get("errors", ""),
        where=info.get("where", ""),
        lost_cycles=int(info.get("lost_cycles", 0) or 0),
        cycles=int(info.get("cycles", 0) or ex.t.shape[0]),
        tracking_max=float(track[i, j]),
        tracking_joint=names[j],
        tracking_time=float(ex.t[i]),
        tracking_release=track_release,
        release_time=float(release),
        release_source=source,
        planned_release_time=float(plan.release_time),
        release_speed=speed,
        planned_release_speed=float(np.linalg.norm(planned_v)),
        peak_tcp_speed=peak,
        planned_peak_tcp_speed=planned_peak_tcp_speed,
        landing=landing,
        landing_error=err,
        planned_landing_error=planned_err,
        covered=covered,
    )


def landing_at(log: Log, ex: Execution, description: robot.RobotDescription, t: float) -> float:
    """[m] How far from the target of ``log``'s last plan the ball lands, released from the measured
    state of ``ex`` at ``t`` [s] (plan timeline; q, dq interpolated between the two cycles around it),
    the same way :func:`judge_execution` finds ``landing_error``; inf when ``t`` lies outside the
    measured cycles or the ball never comes down to the box height. A gripper that opens ``dt``
    off its command: ``landing_at(log, ex, d, report.release_time + dt)``."""
    if ex.t.shape[0] == 0 or not ex.t[0] <= t <= ex.t[-1]:
        return math.inf
    model = description.model
    world = World(gui=False, dt=1e-3, gravity=model.gravity)
    try:
        p, v = _tcp(world, model, columns_at(ex.t, ex.q, t), columns_at(ex.t, ex.dq, t))
    finally:
        world.close()
    return _landing(p, v, np.array(log.plans[-1].target, dtype=np.float64), model.gravity)[1]


def execution_checks(r: ExecutionReport, description: robot.RobotDescription) -> list[CheckResult]:
    """The checks an executed log adds to the replay: the run reached its end with no reflex, and the
    ball released from the measured state lands within the tolerance."""
    tol = spec.SUCCESS_TOLERANCE
    ran = CheckResult(
        "executed: no reflex",
        r.outcome == "completed",
        float(r.outcome != "completed"),
        0.0,
        "<=",
        "",
        None,
        r.errors or r.outcome,
        f"{r.outcome}{': ' + r.errors if r.errors else ''} ({r.where}); {r.lost_cycles} cycles lost",
    )
    landed = CheckResult(
        "executed landing",
        bool(r.landing_error < tol),
        r.landing_error,
        tol,
        "<=",
        "m",
        r.release_time,
        "ball",
        f"from the measured state at the {r.release_source}; the plan's own state lands "
        f"{r.planned_landing_error:.4f} m off the same way",
    )
    out = [ran, landed]
    if description.stock_tcp_speed is not None and math.isfinite(r.peak_tcp_speed):
        out.append(
            CheckResult(
                "executed tcp speed",
                bool(r.peak_tcp_speed <= description.stock_tcp_speed),
                r.peak_tcp_speed,
                float(description.stock_tcp_speed),
                "<=",
                "m/s",
                None,
                "tcp",
                "measured joint states, PyBullet TCP velocity, every 5th cycle",
            )
        )
    return out
