"""Transitions between joint states: jerk-limited, time-synchronised, by Ruckig (paper Sec. IV-C).

A re-target, or a plan joined from where the robot stands, needs a motion from the current
joint state (q, dq, ddq) into the new plan's state at its switch time t*. Ruckig computes it:
time-optimal under the velocity, acceleration and jerk limits, all joints finishing together,
its duration on the 1 kHz control grid. Its profiles are piecewise-constant jerk, so
:class:`RuckigTransition` evaluates them in closed form, vectorised. The rows Ruckig does not
model (torque, Cartesian speed, self-collision, floor, the FR3's position-based velocity
envelope) are checked at 1 kHz against every constraint row of the limits passed in
(``throw_task.row_layout``); a transition that breaks one is replaced by a slower one
(``TransitionConfig.scales``): first with less acceleration and jerk at the full velocity limit,
which lowers the torque that breaks most transitions (joint 2's, in 68 of the 73 row breaks over
200 Panda re-targets; the Cartesian speed in the other 5) and still reaches a plan's fast state at
t*, then with all three lowered. A lowered velocity or acceleration limit is raised, per joint, to
what the transition's two ends themselves need: a plan's state at t* is often faster than the
lowered limit, and Ruckig would otherwise find nothing (every slower try into 2 of the 200 Panda
re-targets of ``bench/plan.py`` that kept their plan). Ruckig is given the robot's constant
velocity maxima; where the robot's velocity limit also depends on the position, that check
catches what they miss.

Used by ``planner.py``; nothing here knows about the learned model. Time budgets: every step
that may be long checks a ``time.perf_counter()`` deadline first and raises
:class:`OutOfTime` past it.

Units rad, rad/s, rad/s^2, rad/s^3, s. States are float64, (1, D) per boundary, D the robot's
joints (``limits.dof``, 7).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import torch
from ruckig import DurationDiscretization, InputParameter, Result, Ruckig, RuckigError, Trajectory

import robot
import throw_task as tt
import trajopt

CONTROL_RATE_HZ = 1000.0  # the Franka arms' joint-position command rate: transitions end on its grid,
# and every executed trajectory is checked and logged at it
RUCKIG_HEADROOM = 1e-6  # Ruckig's limits sit this fraction inside the checked ones (it saturates them)
COARSE_EVERY = 8  # transition_ok checks every this-many-th 1 kHz sample of a transition first


class OutOfTime(RuntimeError):
    """A step was asked to start after its deadline (``time.perf_counter()`` seconds)."""


def check_deadline(deadline: float | None, what: str) -> None:
    """Raise :class:`OutOfTime` naming ``what`` when ``deadline`` has passed (None: no deadline)."""
    if deadline is not None and time.perf_counter() > deadline:
        raise OutOfTime(f"the time budget ran out before {what}")


@dataclasses.dataclass(frozen=True)
class TransitionConfig:
    """How a transition into a new plan is searched."""

    # (velocity, acceleration and jerk) fractions of the margined limits, tried in turn (a number: all three)
    scales: tuple = ((1.0, 1.0), (1.0, 0.7), (1.0, 0.5), (0.7, 0.7), (0.5, 0.5), (0.35, 0.35))
    max_duration: float = 2.0  # [s] longer transitions are not checked (slow to check, late to release)
    check_us_per_state: float = 5.0  # [us] expected cost of checking one state: a step that would
    # not finish before the deadline is not started


@dataclasses.dataclass
class Boundary:
    """Joint state at one end of a transition: each (1, D), float64."""

    q: torch.Tensor  # [rad]
    dq: torch.Tensor  # [rad/s]
    ddq: torch.Tensor  # [rad/s^2]


@dataclasses.dataclass(frozen=True, eq=False)
class CheckedSamples:
    """A transition's 1 kHz samples k = 0..n-1 (local time k ms) as :func:`transition_ok` checked them
    through ``report`` (a compiled ``throw_task.state_report_rows``, ``kernels.Kernels.report64``):
    the states ``q, dq, ddq, dddq: (n, D)`` and, per sample, its worst margined row ``(n,)``, its
    worst nominal row per category ``(n, n_cat)``, its torques ``(n, D)`` [N m] and TCP speed
    ``(n,)`` [m/s]. The executed check takes them instead of evaluating the samples again.
    ``handover``: the same for the one state the transition hands over to (the plan's own state at
    the switch, its jerk included), reported in the same call when :func:`transition_ok` was given
    it; it does not enter the transition's verdict."""

    report: Callable
    q: torch.Tensor
    dq: torch.Tensor
    ddq: torch.Tensor
    dddq: torch.Tensor
    worst: torch.Tensor
    nominal: torch.Tensor
    torque: torch.Tensor
    tcp_speed: torch.Tensor
    handover: "CheckedSamples | None" = None


class RuckigTransition:
    """A jerk-limited, time-synchronised transition computed by Ruckig, on local time [0, duration]."""

    def __init__(self, trajectory: Trajectory, scale: tuple) -> None:
        """``trajectory``: Ruckig's result; ``scale``: ``(velocity, acceleration and jerk)`` fractions of
        the margined rate limits it was computed with."""
        self.trajectory = trajectory
        self.duration = float(trajectory.duration)  # [s], a multiple of 1 ms
        # (velocity, acceleration and jerk): the fractions of the margined rate limits it was computed with
        self.scale = scale
        # Ruckig's profiles are piecewise-constant jerk. Per joint: each phase's end time, jerk and
        # start state (q, dq, ddq); the brake phases (when the start state exceeds the limits) first.
        self._phases = []
        self._exact = True  # False: a profile this class does not unpack; then Ruckig evaluates
        dof = len(trajectory.profiles[0])
        for p in trajectory.profiles[0]:
            if p.accel.duration > 0:
                self._exact = False
            used = [k for k in range(2) if p.brake.t[k] > 0]
            t = [p.brake.t[k] for k in used] + list(p.t)
            start = [[p.brake.p[k], p.brake.v[k], p.brake.a[k]] for k in used] + [
                [p.p[k], p.v[k], p.a[k]] for k in range(len(p.t))]  # a profile's 7 phases
            self._phases.append((np.cumsum(t), np.array([p.brake.j[k] for k in used] + list(p.j)),
                                 np.array(start)))
        self.dof = dof  # D, one profile per joint
        # what :func:`transition_ok` found at each 1 kHz sample when it held through a compiled report
        self.checked: CheckedSamples | None = None

    def checked_samples(self, t: torch.Tensor, report: Callable | None) -> torch.Tensor | None:
        """Indices into :attr:`checked` of local times ``t: (L,)`` [s], when every one of them is a
        1 kHz sample that ``report`` (the same compiled report) checked; else None."""
        c = self.checked
        if c is None or report is None or c.report is not report:
            return None
        x = t.to(torch.float64) * CONTROL_RATE_HZ
        j = torch.round(x)
        if not bool(((x - j).abs() < 1e-6).all()):
            return None  # between two samples
        if j.numel() and not (0 <= float(j.min()) and float(j.max()) < c.worst.shape[0]):
            return None  # beyond the transition
        return j.long()

    def states(self, t: np.ndarray) -> trajopt.States:
        """q, dq, ddq, dddq at local times ``t: (L,) [s]`` in [0, duration]: each (1, L, D), float64.

        Evaluated in closed form from the phases (vectorised; no Python object per sample)."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration)
        out = np.empty((4, t.shape[0], self.dof))
        for i, (ends, jerk, start) in enumerate(self._phases):
            k = np.minimum(np.searchsorted(ends, t, side="right"), len(jerk) - 1)
            d = t - np.concatenate([[0.0], ends[:-1]])[k]
            j, (q0, v0, a0) = jerk[k], start[k].T
            out[0, :, i] = q0 + d * (v0 + d * (a0 / 2 + d * j / 6))
            out[1, :, i] = v0 + d * (a0 + d * j / 2)
            out[2, :, i] = a0 + d * j
            out[3, :, i] = j
        if not self._exact:
            pva = np.array([[*self.trajectory.at_time(float(x))] for x in t])  # (L, 3, D)
            out[:3] = pva.transpose(1, 0, 2)
        return trajopt.States(*(torch.from_numpy(np.ascontiguousarray(out[k]))[None] for k in range(4)))


def _scaled(limit: tuple, scale: float, *ends: torch.Tensor) -> list[float]:
    """Per joint: ``scale`` x ``limit`` [D], raised to 1.001 x what the boundary states ``ends`` (each
    (1, D)) reach there (a transition cannot end beyond its own limit), and never above ``limit`` less
    Ruckig's headroom."""
    need = torch.stack([e[0].abs() for e in ends]).amax(0).tolist()
    top = 1.0 - RUCKIG_HEADROOM
    return [min(top * x, max(scale * x, n * (1.0 + 1e-3))) for x, n in zip(limit, need)]


def ruckig_transition(start: Boundary, end: Boundary, limits: robot.Limits,
                      scale: float | tuple = 1.0) -> RuckigTransition | None:
    """The time-optimal transition from ``start`` to ``end`` (each (1, D)) under ``scale`` x the
    constant velocity, acceleration and jerk limits of ``limits`` (D = ``limits.dof`` joints),
    all joints finishing together on the 1 kHz grid. None where Ruckig finds none (e.g. an end
    acceleration above the scaled limit). ``scale``: one fraction for all three, or ``(velocity,
    acceleration and jerk)``."""
    dof = limits.dof
    inp = InputParameter(dof)
    inp.current_position, inp.current_velocity, inp.current_acceleration = (
        x[0].tolist() for x in (start.q, start.dq, start.ddq))
    inp.target_position, inp.target_velocity, inp.target_acceleration = (
        x[0].tolist() for x in (end.q, end.dq, end.ddq))
    v_scale, a_scale = (float(scale), float(scale)) if np.ndim(scale) == 0 else (float(x) for x in scale)
    # Ruckig meets its limits exactly; the check wants <= 0
    v_scale, a_scale = (x * (1.0 - RUCKIG_HEADROOM) for x in (v_scale, a_scale))
    # a scaled limit never below what the two ends themselves need (a plan's state at t* is often
    # faster than a scaled limit, and Ruckig would find nothing), nor above the limit
    inp.max_velocity = _scaled(limits.dq_max, v_scale, start.dq, end.dq)
    inp.max_acceleration = _scaled(limits.ddq_max, a_scale, start.ddq, end.ddq)
    inp.max_jerk = [a_scale * j for j in limits.dddq_max]
    inp.duration_discretization = DurationDiscretization.Discrete
    traj = Trajectory(dof)
    try:
        result = Ruckig(dof, 1.0 / CONTROL_RATE_HZ).calculate(inp, traj)
    except RuckigError:
        return None
    if result not in (Result.Working, Result.Finished):
        return None
    return RuckigTransition(traj, (v_scale, a_scale))


def transition_into(start: Boundary, end: Boundary, limits: robot.Limits, model: robot.ArmModel,
                    cfg: TransitionConfig = TransitionConfig(), deadline: float | None = None,
                    report: Callable | None = None,
                    handover: trajopt.States | None = None) -> tuple[RuckigTransition | None, int]:
    """The first of Ruckig's transitions at ``cfg.scales`` x the rate limits that holds every row
    of ``limits`` of the arm ``model`` at 1 kHz: ``(RuckigTransition or None, how many were
    tried)``. A transition that breaks a limit outside Ruckig's model (torque, Cartesian speed,
    collision, floor, a position-based velocity envelope) is replaced by the next, slower one; one
    longer than ``cfg.max_duration`` is skipped. :class:`OutOfTime` when the check would end past
    ``deadline``. The check runs in float64, eager, or through ``report`` (the robot's compiled
    float64 report for ``limits``, ``kernels.Kernels.report64``: the transition returned keeps what
    it found, :attr:`RuckigTransition.checked`). ``handover``: the state it hands over to, as
    :func:`transition_ok` takes it."""
    if not isinstance(model, robot.ArmModel):
        raise TypeError(f"transition_into(start, end, limits, model, cfg, deadline): model must be a "
                        f"robot.ArmModel (the robot's description.model), got {type(model).__name__}")
    broke = set()  # the durations [1 kHz samples] of the tries that broke a row
    for k, scale in enumerate(cfg.scales):
        check_deadline(deadline, "a transition")
        tr = ruckig_transition(start, end, limits, scale)
        if tr is None or tr.duration > cfg.max_duration:
            continue
        samples = int(round(tr.duration * CONTROL_RATE_HZ))
        # as long as a try that broke a row: the ends' needs set the pace, not the scale, and this is
        # the same motion but for its jerk ramps (an FR3 re-target into a wrist at 4.4 rad/s checked 19)
        if samples in broke:
            continue
        if deadline is not None:
            # a profile Ruckig evaluates has its coarse samples reported twice when it holds (transition_ok)
            again = 1.0 if tr._exact or report is None else 1.0 + 1.0 / COARSE_EVERY
            states = (samples + 1) * again + (handover is not None)  # the handed-over state: one more
            check_deadline(deadline - 1e-6 * cfg.check_us_per_state * states, "checking a transition")
        if transition_ok(tr, limits, model, report=report, handover=handover):
            return tr, k + 1
        broke.add(samples)
    return None, len(cfg.scales)


def transition_ok(tr: RuckigTransition, limits: robot.Limits, model: robot.ArmModel,
                  compiled: bool = False, report: Callable | None = None,
                  handover: trajopt.States | None = None) -> bool:
    """Every row of ``limits`` (``throw_task.row_layout``) <= 0 for the arm ``model`` at every 1 kHz
    sample of the transition, both ends included (eager, or through ``torch.compile``: ``compiled``).

    Without a report, every :data:`COARSE_EVERY`-th sample (and the last) first, then the others: a
    transition that breaks a row breaks it over tens of samples (a candidate's join tries a
    transition that fails at 3 ms for 750 samples), so most failures end after the first eighth of
    the work.

    ``report``: the compiled ``throw_task.state_report_rows`` of ``limits`` and the robot's nominal
    limits (``kernels.Kernels.report64``; states (7, N) each), run instead of the rows on two or more
    samples. Then every sample's state is evaluated at once and reported in one call: a package
    call's fixed cost outweighs the samples' (0.29 ms for the ~80 coarse samples of a re-target's
    transition, 0.64 ms for all ~640, medians), and 85 % of those transitions hold, so reporting the
    coarse samples first cost more than it saved. Only a profile Ruckig itself evaluates one sample
    at a time (one the closed form does not unpack) has its coarse samples evaluated and reported
    first, and is reported whole when they pass (the coarse samples again). It keeps its samples and
    what the report found at each (:attr:`RuckigTransition.checked`). Each state's report depends on
    that state alone, so the verdict and the numbers are those of reporting the parts apart.

    ``handover`` (with a report): the plan's state at the switch, ``q, dq, ddq, dddq`` each ``(1, 1,
    D)`` float64 (its jerk, not the transition's), reported as one more column of the same call and
    kept as ``checked.handover`` for the executed check, which would otherwise report that one state
    in a call of its own. It does not enter the verdict."""
    n = int(round(tr.duration * CONTROL_RATE_HZ)) + 1
    coarse = np.zeros(n, dtype=bool)
    coarse[::COARSE_EVERY] = True
    coarse[-1] = True
    if report is not None and n >= 2:  # the kernels take 2 or more states
        def columns(st: trajopt.States) -> list:  # (D, k) each
            return [x[0].T.contiguous() for x in (st.q, st.dq, st.ddq, st.dddq)]

        if not tr._exact:  # Ruckig evaluates one sample at a time: the coarse ones alone first
            first_states = columns(tr.states(np.flatnonzero(coarse) / CONTROL_RATE_HZ))
            if not bool(report(*first_states)[0].amax() <= 0):  # a NaN breaks too
                return False
        st = tr.states(np.arange(n) / CONTROL_RATE_HZ)  # the closed form: every state at once
        states = columns(st)
        if handover is not None:  # one more column: the state handed over to
            extra = columns(handover)
            states = [torch.cat([x, e], 1) for x, e in zip(states, extra)]
        rows, nominal, torque, tcp_speed = report(*states)
        worst = rows.amax(0)  # torch's amax keeps a NaN, so a NaN row breaks
        if not bool(worst[:n].amax() <= 0):
            return False
        after = None if handover is None else CheckedSamples(
            report, *(x[0] for x in (handover.q, handover.dq, handover.ddq, handover.dddq)), worst=worst[n:],
            nominal=nominal[:, n:].T, torque=torque[:, n:].T, tcp_speed=tcp_speed[n:])
        tr.checked = CheckedSamples(report, st.q[0], st.dq[0], st.ddq[0], st.dddq[0], worst=worst[:n],
                                    nominal=nominal[:, :n].T, torque=torque[:, :n].T, tcp_speed=tcp_speed[:n],
                                    handover=after)
        return True
    for part in (coarse, ~coarse):
        k = np.flatnonzero(part)
        if k.size == 0:
            continue
        st = tr.states(k / CONTROL_RATE_HZ)
        rows = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, limits, model, compiled=compiled)
        if not bool(rows.amax() <= 0):  # a NaN row breaks
            return False
    return True
