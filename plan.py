"""Plan a throw in milliseconds, re-target it while the arm moves, and log it to MCAP (paper Sec. IV-C).

What a user runs:

    python plan.py --target 1.5 0.1                       # r = 1.5 m, h = 0.1 m, theta = 0
    python plan.py --target 1.5 0.1 --theta 0.4 --json    # one JSON object on stdout
    python plan.py --target 1.3 0.0 --retarget 1.9 0.3 --theta2 -0.3 --at 1.2
    python plan.py --target 1.5 0.1 --track box.json      # a box that keeps moving
    python plan.py --serve < requests.jsonl               # load once, answer one JSON line per request
    python replay.py plans/<the printed log>.mcap         # check it in PyBullet

The planner (``dmmp.Planner``, DMMFP + TMO + RS) samples n candidates for
tau = (R cos TH, R sin TH, H) and keeps the feasible ones. Which one is executed:

- without ``--q-current``: the one with the smallest predicted landing error, from its t = 0.
  Every decoded throw is at rest at t = 0 and t = T (``dmmp.rest_correction``), so the log
  starts at rest at that plan's first configuration, ``q_start`` in the summary: the robot must
  be moved there first;
- with ``--q-current q1..q7`` (the robot at rest there): the paper's nearest rule,
  (i*, t*) = argmin_{i, t < eta_i} |q_c - q_i(t)|, reached by a transition, so the log starts
  exactly at q_c, at rest.

Transitions are computed by Ruckig (time-optimal, jerk-limited, all joints synchronised,
durations on the 1 kHz grid) from the current (q, dq, ddq) to (q, dq, ddq) of the new plan at
t*, under the safety-margined velocity, acceleration and jerk limits, and then checked against
all 46 constraint rows at 1 kHz (torque, Cartesian speed, collision and floor are outside
Ruckig's model). A transition that fails is retried with the rate limits scaled by
``TransitionConfig.scales``, then with the next (i*, t*) candidates. Re-targeting runs under a
hard time budget (``TransitionConfig.budget_ms``), checked before every step; when it runs out,
or nothing is feasible, the current plan is kept and the summary says why.

Re-targeting (``--retarget R2 H2 [--theta2 TH2] --at T1``): the robot follows the first plan
until T1 and switches there. Tracking (``--track FILE``): FILE holds ``{"box": [[t, r, h,
theta], ...]}``, the box as reported at log times t (from 0, increasing); a report triggers a
replan at most every ``SWITCH_DELAY`` = 0.1 s, and a replan triggered at t switches at t + 0.1 s
from the executed trajectory's state then, so 0.1 s is its budget. No switch happens later than
``SAFE_SWITCH_MARGIN`` = 0.15 s before the current plan's release: the wind-up into a release is
where the arm is fastest, and a transition there would have to undo it.

The executed trajectory (plans and transitions, evaluated in float64 whatever the network's
dtype) is checked at 1 kHz against the safety-margined limits before anything is logged. It
ends at rest, at the last plan's t = T.

Exit codes: 0 a feasible plan was found and logged; 2 bad input (the message says what is
accepted); 3 no feasible candidate (nothing is logged); 4 no usable checkpoint (train one
with ``python train.py``). ``--serve`` exits 0 at end of input.

Units and frames: rad, s, m; targets in the robot base frame (z up, the floor at z = 0).
Log times are seconds from the executed trajectory's t = 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import math
import os
import sys
import time

import numpy as np
import torch
from ruckig import DurationDiscretization, InputParameter, Result, Ruckig, RuckigError, Trajectory

import dmmp
import planlog
import robot
import throw_task as tt
import trajopt

DEFAULT_CHECKPOINT = os.path.join("checkpoints", "dmmp.pt")
LOG_RATE_HZ = 1000.0  # /joint_states rate, also the rate of the feasibility check of the executed trajectory
SWITCH_DELAY = 0.1  # [s] tracking: a replan triggered at t switches at t + SWITCH_DELAY
SAFE_SWITCH_MARGIN = 0.15  # [s] no switch later than this before the current plan's release
RUCKIG_HEADROOM = 1e-6  # Ruckig's limits sit this fraction inside the checked ones (it saturates them)


# --------------------------------------------------------------------------------------
# Transitions (Ruckig)
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TransitionConfig:
    """How a transition into a new plan is searched, and the time bound of a replan."""

    scales: tuple = (1.0, 0.7, 0.5, 0.35)  # fractions of the margined dq, ddq, dddq limits, tried in turn
    max_candidates: int = 6  # (i*, t*) candidates tried, in the nearest rule's order
    lead: float = 0.05  # [s] the new plan is joined at t* < eta - lead (before its release)
    budget_ms: float = 85.0  # [ms] hard bound on one re-targeting call, checked before every step
    max_duration: float = 2.0  # [s] longer transitions are not checked (slow to check, late to release)
    check_us_per_state: float = 5.0  # [us] expected cost of checking one state: a step that would
    # not finish before the deadline is not started


@dataclasses.dataclass
class Boundary:
    """Joint state at one end of a transition: each (1, 7), float64."""

    q: torch.Tensor  # [rad]
    dq: torch.Tensor  # [rad/s]
    ddq: torch.Tensor  # [rad/s^2]


class RuckigTransition:
    """A jerk-limited, time-synchronised transition computed by Ruckig, on local time [0, duration]."""

    def __init__(self, trajectory, scale: float):
        self.trajectory = trajectory
        self.duration = float(trajectory.duration)  # [s], a multiple of 1 ms
        self.scale = scale  # of the margined rate limits it was computed with
        # Ruckig's profiles are piecewise-constant jerk. Per joint: each phase's end time, jerk and
        # start state (q, dq, ddq); the brake phases (when the start state exceeds the limits) first.
        self._phases = []
        self._exact = True  # False: a profile this class does not unpack; then Ruckig evaluates
        for p in trajectory.profiles[0]:
            if p.accel.duration > 0:
                self._exact = False
            used = [k for k in range(2) if p.brake.t[k] > 0]
            t = [p.brake.t[k] for k in used] + list(p.t)
            start = [[p.brake.p[k], p.brake.v[k], p.brake.a[k]] for k in used] + [
                [p.p[k], p.v[k], p.a[k]] for k in range(7)]
            self._phases.append((np.cumsum(t), np.array([p.brake.j[k] for k in used] + list(p.j)),
                                 np.array(start)))

    def states(self, t: np.ndarray) -> trajopt.States:
        """q, dq, ddq, dddq at local times ``t: (L,) [s]`` in [0, duration]: each (1, L, 7), float64.

        Evaluated in closed form from the phases (vectorised; no Python object per sample)."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration)
        out = np.empty((4, t.shape[0], 7))
        for i, (ends, jerk, start) in enumerate(self._phases):
            k = np.minimum(np.searchsorted(ends, t, side="right"), len(jerk) - 1)
            d = t - np.concatenate([[0.0], ends[:-1]])[k]
            j, (q0, v0, a0) = jerk[k], start[k].T
            out[0, :, i] = q0 + d * (v0 + d * (a0 / 2 + d * j / 6))
            out[1, :, i] = v0 + d * (a0 + d * j / 2)
            out[2, :, i] = a0 + d * j
            out[3, :, i] = j
        if not self._exact:
            pva = np.array([[*self.trajectory.at_time(float(x))] for x in t])  # (L, 3, 7)
            out[:3] = pva.transpose(1, 0, 2)
        return trajopt.States(*(torch.from_numpy(np.ascontiguousarray(out[k]))[None] for k in range(4)))


def ruckig_transition(start: Boundary, end: Boundary, limits, scale: float = 1.0) -> RuckigTransition | None:
    """The time-optimal transition from ``start`` to ``end`` (each (1, 7)) under ``scale`` x the
    velocity, acceleration and jerk limits of ``limits`` (``robot.PandaLimits``), all joints
    finishing together on the 1 kHz grid. None where Ruckig finds none (e.g. an end
    acceleration above the scaled limit)."""
    inp = InputParameter(7)
    inp.current_position, inp.current_velocity, inp.current_acceleration = (
        x[0].tolist() for x in (start.q, start.dq, start.ddq))
    inp.target_position, inp.target_velocity, inp.target_acceleration = (
        x[0].tolist() for x in (end.q, end.dq, end.ddq))
    scale = scale * (1.0 - RUCKIG_HEADROOM)  # Ruckig meets its limits exactly; the check wants <= 0
    inp.max_velocity = [scale * v for v in limits.dq_max]
    inp.max_acceleration = [scale * a for a in limits.ddq_max]
    inp.max_jerk = [scale * j for j in limits.dddq_max]
    inp.duration_discretization = DurationDiscretization.Discrete
    traj = Trajectory(7)
    try:
        result = Ruckig(7, 1.0 / LOG_RATE_HZ).calculate(inp, traj)
    except RuckigError:
        return None
    if result not in (Result.Working, Result.Finished):
        return None
    return RuckigTransition(traj, scale)


def transition_into(start: Boundary, end: Boundary, limits, cfg: TransitionConfig = TransitionConfig(),
                    deadline: float | None = None) -> tuple:
    """The first of Ruckig's transitions at ``cfg.scales`` x the rate limits that holds every row
    of ``limits`` at 1 kHz: ``(RuckigTransition or None, how many were tried)``. A transition that
    breaks a limit outside Ruckig's model (torque, Cartesian speed, collision, floor) is replaced
    by the next, slower one; one longer than ``cfg.max_duration`` is skipped. :class:`dmmp.OutOfTime`
    when the check would end past ``deadline``. The check runs eagerly (float64, a few thousand
    states: compiling it for each new length would cost more than it saves)."""
    for k, scale in enumerate(cfg.scales):
        dmmp.check_deadline(deadline, "a transition")
        tr = ruckig_transition(start, end, limits, scale)
        if tr is None or tr.duration > cfg.max_duration:
            continue
        states = tr.duration * LOG_RATE_HZ + 1
        if deadline is not None:
            dmmp.check_deadline(deadline - 1e-6 * cfg.check_us_per_state * states, "checking a transition")
        if transition_ok(tr, limits):
            return tr, k + 1
    return None, len(cfg.scales)


def transition_ok(tr: RuckigTransition, limits, compiled: bool = False) -> bool:
    """All 46 rows <= 0 against ``limits`` at every 1 kHz sample of the transition, both ends included."""
    n = int(round(tr.duration * LOG_RATE_HZ)) + 1
    st = tr.states(np.arange(n) / LOG_RATE_HZ)
    rows = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, limits, compiled=compiled)
    return bool(rows.amax() <= 0)


# --------------------------------------------------------------------------------------
# The nearest rule
# --------------------------------------------------------------------------------------
def nearest_switch(q_c: torch.Tensor, q: torch.Tensor, t: torch.Tensor, eta: torch.Tensor,
                   min_lead: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's (i*, t*) = argmin_{i, t < eta_i} |q_c - q_i(t)|, for every candidate.

    ``q_c: (7,)`` current configuration, ``q: (K, L, 7)`` candidates on the grid ``t: (L,)``,
    ``eta: (K,)``. Only t < eta_i - ``min_lead`` counts. Returns the per-candidate distance
    (K,) [rad] (inf if no admissible t) and the grid index of its t* (K,); the caller takes
    the argmin over candidates (or tries them in order of distance).
    """
    dist = torch.linalg.vector_norm(q - q_c.to(q.dtype), dim=-1)  # (K, L)
    dist = torch.where(t[None, :] < (eta[:, None] - min_lead), dist, torch.full_like(dist, math.inf))
    d, j = dist.min(-1)
    return d, j


@dataclasses.dataclass
class Ranking:
    """Candidates in the nearest rule's order: rows of ``dmmp.Candidates``, distance, t*."""

    rows: torch.Tensor  # (K,) long
    dist: torch.Tensor  # (K,) [rad], ascending (inf: no admissible t*)
    t_star: torch.Tensor  # (K,) [s] plan time of the switch into each


def nearest_rule(cands: dmmp.Candidates, t: torch.Tensor, q_c: torch.Tensor, lead: float) -> Ranking:
    """Rank ``cands`` (decoded on the grid ``t: (L,)``) by their distance to ``q_c: (7,)``."""
    dist, j = nearest_switch(q_c, cands.q, t, cands.eta, lead)
    order = torch.argsort(dist)
    # t* on the 1 kHz grid, so that the joined plan's samples are the ones its dense check saw
    t_star = torch.round(t[j[order]].double() * LOG_RATE_HZ) / LOG_RATE_HZ
    return Ranking(rows=order, dist=dist[order], t_star=t_star)


# --------------------------------------------------------------------------------------
# The executed trajectory
# --------------------------------------------------------------------------------------
@dataclasses.dataclass
class Piece:
    """One part of the executed trajectory, on the log's timeline [t0, t1] [s]."""

    kind: str  # "plan" or "transition"
    t0: float
    t1: float
    z: torch.Tensor | None = None  # plan: the latent (1, m)
    theta: float = 0.0  # plan: azimuth [rad]
    offset: float = 0.0  # plan: plan time = log time - t0 + offset
    transition: RuckigTransition | None = None


def sample_pieces(planner, pieces: list[Piece], t: torch.Tensor) -> trajopt.States:
    """Evaluate the executed trajectory at log times ``t: (L,) [s]``: each state (L, 7), float64."""
    t = t.to(torch.float64)
    eps = 1e-9  # [s] piece ends are sums of floats: 0.889 + (5 - 1.919) is 3.9699999999999998
    parts = []
    for k, pc in enumerate(pieces):
        last = k == len(pieces) - 1
        m = (t >= pc.t0 - eps) & ((t <= pc.t1 + eps) if last else (t < pc.t1 - eps))
        tk = t[m]
        if tk.numel() == 0:
            continue
        if pc.kind == "plan":
            d = planner.trajectory(pc.z, tk - pc.t0 + pc.offset, pc.theta)
            parts.append(trajopt.States(d.q[0], d.dq[0], d.ddq[0], d.dddq[0]))
        else:
            st = pc.transition.states((tk - pc.t0).numpy())
            parts.append(trajopt.States(st.q[0], st.dq[0], st.ddq[0], st.dddq[0]))
    return trajopt.States(*[torch.cat([getattr(p, f) for p in parts]) for f in ("q", "dq", "ddq", "dddq")])


def plan_state(planner, z: torch.Tensor, t: float, theta: float) -> Boundary:
    """(q, dq, ddq) of plan ``z: (1, m)`` at plan time ``t`` [s], joint 1 turned by theta: each (1, 7)."""
    d = planner.trajectory(z, torch.tensor([t], dtype=torch.float64), theta)
    return Boundary(d.q[:, 0], d.dq[:, 0], d.ddq[:, 0])


@dataclasses.dataclass
class PlanRecord:
    """One plan as the log's /plan topic describes it."""

    stamp: float  # [s] log time from which it is in effect (0, or a switch)
    tau: torch.Tensor  # (3,) [m] its target
    z: torch.Tensor  # (1, m)
    theta: float  # [rad]
    release_time: float  # [s] log time of its release
    eta: float  # [s] plan time of its release


@dataclasses.dataclass
class Replan:
    """One re-targeting attempt."""

    trigger: float  # [s] log time the replan started from (the box report it answers)
    switch: float  # [s] log time of the switch it planned
    target: list  # [m] (3,)
    ms: float  # wall time of the call
    ok: bool  # False: the current plan was kept
    reason: str = ""  # why not, when not ok

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class Throw:
    """Everything the log and the summary need about the executed throw."""

    tau: torch.Tensor  # (3,) [m] the final target
    pieces: list  # of Piece, back to back from t = 0
    release_time: float  # [s] log time of the release
    error: float  # [m] predicted landing error of the executed throw
    n_candidates: int
    n_feasible: int
    plan_ms: float  # the first planning call
    plans: list  # of PlanRecord, in time order; the last is executed
    replans: list = dataclasses.field(default_factory=list)  # of Replan

    @property
    def switch_times(self) -> tuple:
        """[s] log times where one piece hands over to the next (continuous in q, dq, ddq)."""
        return tuple(float(p.t0) for p in self.pieces[1:])

    @property
    def end_time(self) -> float:
        return float(self.pieces[-1].t1)


class NoFeasiblePlan(RuntimeError):
    """No candidate (or no transition) passed every check."""


@dataclasses.dataclass
class Join:
    """The pieces from a given state into one candidate, and which one."""

    pieces: list  # of Piece
    release_time: float  # [s] log time of the candidate's release
    row: int  # its row in the candidates
    tries: int  # Ruckig transitions computed and checked


def join(planner, cands: dmmp.Candidates, ranking: Ranking, current: Boundary, t_now: float,
         cfg: TransitionConfig, deadline: float | None = None) -> Join | None:
    """Pieces from state ``current`` (each (1, 7)) at log time ``t_now`` into the nearest candidate
    that can be joined: in the ranking's order (at most ``cfg.max_candidates``), a dense check of
    the candidate from t*, then a Ruckig transition per scale of ``cfg.scales`` until one holds
    every row at 1 kHz. None when nothing is feasible; :class:`dmmp.OutOfTime` past ``deadline``."""
    T = planner.model.cfg.horizon
    limits = planner.limits
    tries = 0
    for k in range(min(len(ranking.rows), cfg.max_candidates)):
        dist = float(ranking.dist[k])
        if not math.isfinite(dist):
            break  # ranked last: no time before its release to join it
        i, t_star = int(ranking.rows[k]), float(ranking.t_star[k])
        z = cands.z[i:i + 1]
        if deadline is not None:  # the dense check of [t*, T] must end before the deadline
            states = (T - t_star) * LOG_RATE_HZ
            dmmp.check_deadline(deadline - 1e-6 * cfg.check_us_per_state * states, "checking a candidate")
        if not planner.verify(z, cands.theta, t_from=t_star):
            continue
        release = float(cands.eta[i])
        end = plan_state(planner, z, t_star, cands.theta)
        at_rest = float(current.dq.abs().max()) == 0.0 and float(current.ddq.abs().max()) == 0.0
        if t_star == 0.0 and at_rest and float((end.q - current.q).abs().max()) == 0.0:
            return Join([Piece("plan", t_now, t_now + T, z=z, theta=cands.theta)], t_now + release, i, tries)
        tr, n_tried = transition_into(current, end, limits, cfg, deadline)
        tries += n_tried
        if tr is not None:
            t1 = t_now + tr.duration
            pieces = [Piece("transition", t_now, t1, transition=tr),
                      Piece("plan", t1, t1 + (T - t_star), z=z, theta=cands.theta, offset=t_star)]
            return Join(pieces, t1 + (release - t_star), i, tries)
    return None


def plan_throw(planner, tau: torch.Tensor, n: int, generator: torch.Generator,
               q_current: torch.Tensor | None = None, cfg: TransitionConfig = TransitionConfig()) -> Throw:
    """Plan (and, with ``q_current: (7,)`` at rest, join) a throw at ``tau: (3,)`` [m]."""
    t0 = time.perf_counter()
    T = planner.model.cfg.horizon
    if q_current is None:
        plan = planner.plan(tau, n, generator)
        if plan.n_feasible == 0:
            raise NoFeasiblePlan(f"none of {n} candidates passed rejection sampling", n)
        if not plan.feasible:
            raise NoFeasiblePlan(f"{plan.n_feasible} of {n} candidates passed the 100-point check, "
                                 "none the dense one")
        i = plan.chosen
        z, release = plan.z[i:i + 1], float(plan.eta[i])
        ms = 1e3 * (time.perf_counter() - t0)
        return Throw(tau, [Piece("plan", 0.0, T, z=z, theta=plan.theta)], release, float(plan.error[i]), n,
                     plan.n_feasible, ms, plans=[PlanRecord(0.0, tau, z, plan.theta, release, release)])
    cands = planner.candidates(tau, n, generator)
    if len(cands) == 0:
        raise NoFeasiblePlan(f"none of {n} candidates passed rejection sampling", n)
    q_c = q_current.to(torch.float64).reshape(1, 7)
    rest = Boundary(q_c, torch.zeros_like(q_c), torch.zeros_like(q_c))
    ranking = nearest_rule(cands, planner.t, q_c[0], cfg.lead)
    joined = join(planner, cands, ranking, rest, 0.0, cfg)
    if joined is None:
        raise NoFeasiblePlan(f"{len(cands)} candidates passed rejection sampling, but no feasible "
                             f"transition from --q-current into the nearest {cfg.max_candidates} was found")
    ms = 1e3 * (time.perf_counter() - t0)
    i = joined.row
    z, eta = cands.z[i:i + 1], float(cands.eta[i])
    records = [PlanRecord(pc.t0, tau, z, cands.theta, joined.release_time, eta) for pc in joined.pieces]
    return Throw(tau, joined.pieces, joined.release_time, float(cands.error[i]), n, len(cands), ms,
                 plans=records)


def state_at(planner, throw: Throw, t: float) -> Boundary:
    """The executed trajectory's (q, dq, ddq) at log time ``t`` [s]: each (1, 7)."""
    st = sample_pieces(planner, throw.pieces, torch.tensor([t], dtype=torch.float64))
    return Boundary(st.q[:1], st.dq[:1], st.ddq[:1])


def last_safe_switch(throw: Throw) -> float:
    """[s] the latest log time at which ``throw`` may still switch to another plan."""
    return throw.release_time - SAFE_SWITCH_MARGIN


def retarget(planner, throw: Throw, tau2: torch.Tensor, at: float, n: int, generator: torch.Generator,
             cfg: TransitionConfig = TransitionConfig(), trigger: float | None = None) -> Throw:
    """Follow ``throw`` until log time ``at`` [s], then switch to a plan for ``tau2: (3,)``.

    The call is bounded by ``cfg.budget_ms``. When the budget runs out, when nothing is
    feasible, or when ``at`` is past :func:`last_safe_switch`, the returned throw is ``throw``
    itself with one more :class:`Replan` saying why (``ok`` False). ``trigger`` (default ``at``)
    is the log time the replan answers, recorded with it.
    """
    start = time.perf_counter()
    deadline = start + cfg.budget_ms / 1e3
    trigger = at if trigger is None else trigger
    target = [float(x) for x in tau2]

    def kept(reason: str) -> Throw:
        ms = 1e3 * (time.perf_counter() - start)
        failed = Replan(trigger, at, target, ms, False, reason)
        return dataclasses.replace(throw, replans=[*throw.replans, failed])

    if at > last_safe_switch(throw) + 1e-9:
        return kept(f"the switch at {at:.3f} s would come after the last safe switch point "
                    f"{last_safe_switch(throw):.3f} s ({SAFE_SWITCH_MARGIN} s before the release)")
    current = state_at(planner, throw, at)
    try:
        cands = planner.candidates(tau2, n, generator, deadline)
        if len(cands) == 0:
            return kept(f"none of {n} candidates for the new target passed rejection sampling")
        ranking = nearest_rule(cands, planner.t, current.q[0], cfg.lead)
        joined = join(planner, cands, ranking, current, at, cfg, deadline)
    except dmmp.OutOfTime as exc:
        return kept(f"out of time ({cfg.budget_ms:.0f} ms budget): {exc}")
    if joined is None:
        return kept(f"no feasible transition into the nearest {cfg.max_candidates} of {len(cands)} "
                    "candidates")
    ms = 1e3 * (time.perf_counter() - start)
    i = joined.row
    z, eta = cands.z[i:i + 1], float(cands.eta[i])
    pieces = [dataclasses.replace(pc, t1=min(pc.t1, at)) for pc in throw.pieces if pc.t0 < at] + joined.pieces
    records = [pl for pl in throw.plans if pl.stamp < at] + [
        PlanRecord(pc.t0, tau2, z, cands.theta, joined.release_time, eta) for pc in joined.pieces]
    return Throw(tau2, pieces, joined.release_time, float(cands.error[i]), n, len(cands), throw.plan_ms,
                 plans=records, replans=[*throw.replans, Replan(trigger, at, target, ms, True)])


def track(planner, throw: Throw, reports: list, n: int, generator: torch.Generator,
          cfg: TransitionConfig = TransitionConfig()) -> Throw:
    """Follow a moving box: ``reports`` is a list of (t [s], tau (3,)) in time order.

    A report known at trigger time t_r (at most one trigger per ``SWITCH_DELAY``; the latest
    report known then wins) re-targets with a switch at t_r + ``SWITCH_DELAY`` from the state
    the executed trajectory has then. Each call is bounded by ``cfg.budget_ms``; the command
    line caps it at ``SWITCH_DELAY``, so that a plan is ready by its switch. Reports that leave
    the target unchanged trigger nothing. Once the next switch would fall after
    :func:`last_safe_switch`, later reports are ignored.
    """
    last_trigger, k = -math.inf, 0
    while k < len(reports):
        t_trig = _on_grid(max(reports[k][0], last_trigger + SWITCH_DELAY))
        while k + 1 < len(reports) and reports[k + 1][0] <= t_trig + 1e-9:
            k += 1  # the latest report known at the trigger
        tau = reports[k][1]
        k += 1
        if float((tau - throw.tau).abs().max()) < 1e-9:
            continue
        t_switch = _on_grid(t_trig + SWITCH_DELAY)
        if t_switch > last_safe_switch(throw) + 1e-9:
            break
        throw = retarget(planner, throw, tau, t_switch, n, generator, cfg, trigger=t_trig)
        last_trigger = t_trig
    return throw


def _on_grid(t: float) -> float:
    return round(t * LOG_RATE_HZ) / LOG_RATE_HZ


def executed_trajectory(planner, throw: Throw, rate_hz: float = LOG_RATE_HZ) -> tuple:
    """The executed trajectory at ``rate_hz`` over the whole throw, float64: t (L,), States (L, 7 each)."""
    n = int(math.floor(throw.end_time * rate_hz + 1e-9)) + 1
    t = torch.arange(n, dtype=torch.float64) / rate_hz
    return t, sample_pieces(planner, throw.pieces, t)


# --------------------------------------------------------------------------------------
# Input checks (shared by the command line and --serve)
# --------------------------------------------------------------------------------------
class BadInput(ValueError):
    """Bad input (exit 2 on the command line, an error answer in --serve)."""


def _finite(name: str, values) -> list[float]:
    out = []
    for v in values:
        if isinstance(v, bool):
            raise BadInput(f"{name}: {v!r} is not a number")
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise BadInput(f"{name}: {v!r} is not a number") from None
        if not math.isfinite(x):
            raise BadInput(f"{name}: {v!r} is not a finite number")
        out.append(x)
    return out


def _target(r: float, h: float, theta: float, flag: str) -> torch.Tensor:
    space = tt.TaskSpace()
    if not -math.pi <= theta <= math.pi:
        raise BadInput(f"{flag}: theta = {theta} rad; accepted: [-pi, pi]")
    tau = tt.task_from_polar(torch.tensor(r), torch.tensor(theta), torch.tensor(h)).float()
    try:
        space.check(tau)
    except ValueError as exc:
        raise BadInput(f"{flag}: {exc}") from None
    return tau


def _q_current(values, flag: str = "--q-current") -> torch.Tensor:
    """(7,) float64 [rad]: the commanded start must be the robot's configuration to the bit."""
    values = list(values)
    if len(values) != 7:
        raise BadInput(f"{flag}: {len(values)} numbers; accepted: 7 joint angles [rad]")
    lim = robot.PandaLimits()
    q = _finite(flag, values)
    bad = [i for i in range(7) if not lim.q_min[i] <= q[i] <= lim.q_max[i]]
    if bad:
        j = bad[0]
        raise BadInput(f"{flag}: joint {j + 1} = {q[j]} rad is outside its limits "
                       f"[{lim.q_min[j]}, {lim.q_max[j]}] rad")
    margin = tt.solver_limits()
    if any(not margin.q_min[i] <= q[i] <= margin.q_max[i] for i in range(7)):
        j = next(i for i in range(7) if not margin.q_min[i] <= q[i] <= margin.q_max[i])
        raise BadInput(f"{flag}: joint {j + 1} = {q[j]} rad is within 0.02 rad of its limit; the "
                       f"planner needs it inside [{margin.q_min[j]:.4f}, {margin.q_max[j]:.4f}] rad")
    return torch.tensor(q, dtype=torch.float64)


def _count(name: str, value, lo: int, hi: int) -> int:
    (x,) = _finite(name, [value])
    if x != int(x) or not lo <= x <= hi:
        raise BadInput(f"{name}: {value!r}; accepted: an integer in [{lo}, {hi}]")
    return int(x)


def read_track(path: str) -> list:
    """The box reports of a ``--track`` file: [(t [s], tau (3,) [m]), ...], checked."""
    try:
        with open(path) as f:
            doc = json.load(f)
    except OSError as exc:
        raise BadInput(f"--track: cannot read {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise BadInput(f"--track: {path} is not JSON ({exc})") from None
    rows = doc.get("box") if isinstance(doc, dict) else None
    if not isinstance(rows, list) or not rows:
        raise BadInput(f'--track: {path} must hold {{"box": [[t, r, h, theta], ...]}} with at least one '
                       'report')
    out, last = [], -math.inf
    for k, row in enumerate(rows):
        if not isinstance(row, (list, tuple)) or len(row) != 4:
            raise BadInput(f"--track: box[{k}] = {row!r}; accepted: [t, r, h, theta]")
        t, r, h, theta = _finite(f"--track box[{k}]", row)
        if t < 0 or t <= last:
            raise BadInput(f"--track: box[{k}] has t = {t} s; the times must start at >= 0 and increase")
        out.append((_on_grid(t), _target(r, h, theta, f"--track box[{k}]")))
        last = t
    return out


# --------------------------------------------------------------------------------------
# The log
# --------------------------------------------------------------------------------------
def checkpoint_identity(path: str, blob: dict) -> dict:
    """Model identity for the log: path, sha256 of the file, stage, preset, format version."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    extra = blob.get("extra", {})
    return {"model": "DMMFP + TMO + RS", "checkpoint": path, "sha256": h.hexdigest(),
            "stage": str(blob.get("stage")), "preset": str(extra.get("preset")),
            "format": f"{blob.get('format')} v{blob.get('format_version')}"}


def default_log_path() -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return os.path.join("plans", f"plan-{stamp}.mcap")


def nominal_margins(q, dq, ddq, dddq) -> dict:
    """Category -> the worst normalised row against the nominal limits over ``q .. dddq: (L, 7)``."""
    arr = [torch.as_tensor(x, dtype=torch.float64) for x in (q, dq, ddq, dddq)]
    worst = tt.category_worst(tt.constraint_vector(*arr, robot.PandaLimits())).amax(0)
    return {c: float(worst[i]) for i, c in enumerate(tt.CATEGORIES)}


def log_contents(planner, throw: Throw, t: torch.Tensor, st: trajopt.States, identity: dict, blob: dict,
                 argv: list, seed: int, margins: bool = True) -> dict:
    """The keyword arguments of :func:`planlog.write_log` for the executed throw (arrays, /plan
    messages, metadata, attachments): plain numpy and Python values, cheap to send to a writer.

    ``margins=False`` leaves the /plan messages' constraint margins to :func:`complete_contents`
    (the writer process computes them, off the planner's clock)."""
    worst = nominal_margins(st.q, st.dq, st.ddq, st.dddq) if margins else {}
    messages = []
    for pl in throw.plans:  # a superseded plan: its release had it run
        rel = plan_state(planner, pl.z, pl.eta, pl.theta)
        p, v = tt.release_state(rel.q, rel.dq)
        cross = tt.ballistic_crossing(p, v, float(pl.tau[2]))
        err = float(torch.linalg.vector_norm(cross.point[0] - pl.tau.double()))
        messages.append(planlog.PlanMessage(
            stamp=float(pl.stamp), target=tuple(float(x) for x in pl.tau),
            release_time=float(pl.release_time),
            release_position=tuple(float(x) for x in p[0]), release_velocity=tuple(float(x) for x in v[0]),
            predicted_landing=tuple(float(x) for x in cross.point[0]), predicted_error_m=err,
            constraint_margins=worst, model=identity))
    meta = {"command": {"argv": json.dumps(["plan.py", *argv])},
            "run": {"seed": str(seed), "switch_times": json.dumps(list(throw.switch_times)),
                    "plan_ms": f"{throw.plan_ms:.3f}",
                    "replans": json.dumps([r.to_json() for r in throw.replans])}}
    attachments = {"model_config.json": {"config": blob.get("config", {}), "extra": blob.get("extra", {})}}
    q, dq, ddq, dddq = (x.detach().double().cpu().numpy() for x in (st.q, st.dq, st.ddq, st.dddq))
    return {"t": t.numpy(), "q": q, "dq": dq, "ddq": ddq, "dddq": dddq, "plans": messages, "metadata": meta,
            "attachments": attachments}


def complete_contents(contents: dict) -> dict:
    """Fill the /plan messages' constraint margins that :func:`log_contents` left out."""
    if all(pm.constraint_margins for pm in contents["plans"]):
        return contents
    worst = nominal_margins(contents["q"], contents["dq"], contents["ddq"], contents["dddq"])
    plans = [dataclasses.replace(pm, constraint_margins=worst) for pm in contents["plans"]]
    return {**contents, "plans": plans}


def write_plan_log(path: str, planner, throw: Throw, t: torch.Tensor, st: trajopt.States, identity: dict,
                   blob: dict, argv: list, seed: int) -> str:
    """Write the executed throw through :func:`planlog.write_log` (atomically)."""
    return planlog.write_log(path, **log_contents(planner, throw, t, st, identity, blob, argv, seed))


def _writer_process(jobs) -> None:
    """The body of :class:`LogWriter`'s process: write each (path, contents) until None.

    It runs at a lower priority (nice 10): it takes the CPU that the planner leaves, and the
    answers, not the logs, are what a robot program waits for."""
    try:
        os.nice(10)
    except (AttributeError, OSError):  # not on this platform, or not permitted: run as it is
        pass
    torch.set_num_threads(1)

    while True:
        job = jobs.get()
        if job is None:
            return
        path, contents = job
        try:
            planlog.write_log(path, **complete_contents(contents))
        except Exception as exc:  # keep serving; say which log was lost and why
            print(f"plan.py: could not write {path}: {type(exc).__name__}: {exc}", file=sys.stderr,
                  flush=True)


class LogWriter:
    """Writes logs in a separate process, one at a time, in submission order.

    A log takes 0.2-0.4 s to encode (5,000 JSON messages and the frames), mostly pure Python:
    on a thread it would hold the interpreter lock against the planner, so it runs in its own
    process and the planner only hands it numpy arrays. ``submit`` returns at once; ``close``
    waits for every pending log. Each log is written atomically (a temporary file, then a
    rename), so none is ever left half-written.
    """

    def __init__(self):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # a clean interpreter: no forked torch threads
        self._jobs = ctx.Queue()
        self._proc = ctx.Process(target=_writer_process, args=(self._jobs,), name="plan-log-writer",
                                 daemon=True)
        self._proc.start()

    def submit(self, path: str, contents: dict) -> None:
        self._jobs.put((path, contents))

    def close(self) -> None:
        self._jobs.put(None)
        self._proc.join()


# --------------------------------------------------------------------------------------
# One request: plan, optionally re-target or track, check, summarise
# --------------------------------------------------------------------------------------
@dataclasses.dataclass
class Request:
    """What to plan (the command line's or one --serve line's)."""

    tau: torch.Tensor  # (3,) [m]
    n: int = 100
    seed: int = 0
    q_current: torch.Tensor | None = None  # (7,) float64 [rad]
    retarget: torch.Tensor | None = None  # (3,) [m]
    at: float | None = None  # [s]
    reports: list | None = None  # --track: [(t, tau)]
    out: str | None = None


def run_request(planner, req: Request, cfg: TransitionConfig = TransitionConfig()) -> tuple:
    """Plan ``req`` and check the executed trajectory: ``(throw, t, states, summary dict)``.

    Raises :class:`NoFeasiblePlan` (nothing to log) and :class:`BadInput`.
    """
    g = torch.Generator().manual_seed(req.seed)
    throw = plan_throw(planner, req.tau, req.n, g, req.q_current, cfg)
    if req.retarget is not None:
        if not 0.0 < req.at < throw.release_time:
            raise BadInput(f"--at must lie in (0, {throw.release_time:.3f}) s, before the first plan's "
                           f"release; got {req.at}")
        throw = retarget(planner, throw, req.retarget, req.at, req.n, g, cfg)
    if req.reports is not None:  # a replan must be ready by its switch, SWITCH_DELAY after its trigger
        tracking = dataclasses.replace(cfg, budget_ms=min(cfg.budget_ms, 1e3 * SWITCH_DELAY))
        throw = track(planner, throw, req.reports, req.n, g, tracking)
    t, st = executed_trajectory(planner, throw)
    rows = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, tt.solver_limits())
    if float(rows.amax()) > 0:  # never log an infeasible plan as feasible
        raise NoFeasiblePlan(f"the executed trajectory breaks a margined limit by {float(rows.amax()):.3g}")
    summary = {"target": [float(x) for x in throw.tau], "release_time": throw.release_time,
               "predicted_error_m": throw.error, "n_candidates": throw.n_candidates,
               "n_feasible": throw.n_feasible, "plan_ms": throw.plan_ms,
               "q_start": [float(x) for x in st.q[0]], "duration": float(t[-1])}
    if req.retarget is not None or req.reports is not None:
        summary.update(switch_times=list(throw.switch_times), replan_ms=[r.ms for r in throw.replans],
                       replans=[r.to_json() for r in throw.replans])
    return throw, t, st, summary


def _print_summary(summary: dict, throw: Throw, from_q_current: bool = False) -> None:
    x, y, z = summary["target"]
    print(f"target ({x:.3f}, {y:.3f}, {z:.3f}) m: release at {throw.release_time:.3f} s, predicted error "
          f"{1e3 * throw.error:.1f} mm, {throw.n_feasible}/{throw.n_candidates} feasible, planned in "
          f"{throw.plan_ms:.1f} ms")
    print("start at rest at q_start = [" + ", ".join(f"{q:.6f}" for q in summary["q_start"]) + "] rad  "
          + ("(= --q-current)" if from_q_current else "(move the robot there first)"))
    for r in throw.replans:
        tx, ty, tz = r.target
        what = (f"switched at {r.switch:.3f} s" if r.ok else f"kept the current plan: {r.reason}")
        print(f"replan at {r.trigger:.3f} s for ({tx:.3f}, {ty:.3f}, {tz:.3f}) m in {r.ms:.1f} ms: {what}")
    if "switch_times" in summary:
        print("switches at " + (", ".join(f"{s:.3f}" for s in summary["switch_times"]) or "none") + " s")
    print(f"log: {summary['log']}  (check it: python replay.py {summary['log']})")


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="Plan a throw with DMMP and log it to MCAP.",
                                 epilog="exit codes: 0 planned and logged, 2 bad input, "
                                        "3 no feasible candidate, 4 no usable checkpoint")
    ap.add_argument("--target", nargs=2, metavar=("R", "H"), default=None,
                    help="box distance r in [1.1, 2.0] m and height h in [0, 0.3] m")
    ap.add_argument("--theta", default="0", help="box azimuth [rad], in [-pi, pi] (default 0)")
    ap.add_argument("--n", default="100", help="candidates sampled (default 100)")
    ap.add_argument("--seed", default="0", help="sampling seed (default 0)")
    ap.add_argument("--q-current", nargs=7, metavar="Q", default=None,
                    help="current configuration at rest [rad]; joins the nearest plan by a transition")
    ap.add_argument("--retarget", nargs=2, metavar=("R2", "H2"), default=None,
                    help="the box moves to (R2, H2)")
    ap.add_argument("--theta2", default="0", help="the moved box's azimuth [rad] (default 0)")
    ap.add_argument("--at", default=None, help="log time [s] when the box moves (with --retarget)")
    ap.add_argument("--track", default=None, metavar="FILE",
                    help='JSON {"box": [[t, r, h, theta], ...]}: the box as reported while the arm moves')
    ap.add_argument("--budget-ms", default=str(TransitionConfig().budget_ms),
                    help="hard time bound of one re-targeting call [ms] "
                         f"(default {TransitionConfig().budget_ms:g})")
    ap.add_argument("--serve", action="store_true",
                    help="load once, then answer one JSON request per stdin line with one JSON line")
    ap.add_argument("--temperature", default="1", help="flow sampling temperature in (0, 1] (default 1, the "
                    "paper's sampler; 0.5 keeps about 1.6x as many candidates, less diverse)")
    ap.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    ap.add_argument("--out", default=None, help="MCAP path (default: a timestamped file under plans/)")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    ap.add_argument("--compile", action="store_true", help="torch.compile the checks (slow first call)")
    ap.add_argument("--device", default="cpu", help="torch device (default cpu; only the CPU is tested)")
    return ap


def main(argv=None, stdin=None, stdout=None) -> int:
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:  # argparse prints its own message
        return 2 if exc.code else 0
    try:
        return _run(args, argv if argv is not None else sys.argv[1:], stdin or sys.stdin,
                    stdout or sys.stdout)
    except BadInput as exc:
        print(f"plan.py: {exc}", file=sys.stderr)
        return 2
    except NoFeasiblePlan as exc:
        more = 3 * int(exc.args[1]) if len(exc.args) > 1 else 300
        print(f"plan.py: no feasible plan: {exc.args[0]}. Try more samples (--n {more}) or a nearer target; "
              "nothing was logged.", file=sys.stderr)
        return 3


def _request_from_args(args) -> Request:
    if args.target is None:
        raise BadInput("--target R H is required (or --serve)")
    r, h = _finite("--target", args.target)
    (theta,) = _finite("--theta", [args.theta])
    req = Request(tau=_target(r, h, theta, "--target"), n=_count("--n", args.n, 1, 100000),
                  seed=_count("--seed", args.seed, 0, 2 ** 62), out=args.out)
    if args.q_current is not None:
        req.q_current = _q_current(args.q_current)
    if args.retarget is not None and args.track is not None:
        raise BadInput("--retarget and --track exclude each other; a track can hold a single move")
    if args.retarget is not None:
        r2, h2 = _finite("--retarget", args.retarget)
        (theta2,) = _finite("--theta2", [args.theta2])
        req.retarget = _target(r2, h2, theta2, "--retarget")
        if args.at is None:
            raise BadInput("--retarget needs --at T1 (the log time [s] when the box moves)")
        (at,) = _finite("--at", [args.at])
        req.at = _on_grid(at)  # on the log's 1 kHz grid
    elif args.at is not None:
        raise BadInput("--at is only meaningful with --retarget R2 H2")
    if args.track is not None:
        req.reports = read_track(args.track)
    return req


def _run(args, argv: list, stdin, stdout) -> int:
    (temperature,) = _finite("--temperature", [args.temperature])
    if not 0.0 < temperature <= 1.0:
        raise BadInput(f"--temperature: {args.temperature!r}; accepted: a number in (0, 1]")
    (budget,) = _finite("--budget-ms", [args.budget_ms])
    if budget < 0:
        raise BadInput(f"--budget-ms: {args.budget_ms!r}; accepted: a number >= 0")
    cfg = TransitionConfig(budget_ms=budget)
    req = None if args.serve else _request_from_args(args)
    try:
        model, blob = dmmp.load_checkpoint(args.checkpoint)
    except (FileNotFoundError, ValueError) as exc:
        print(f"plan.py: {exc}\n  (the shipped model is checkpoints/dmmp.pt; train one with "
              "`python train.py`)", file=sys.stderr)
        return 4
    identity = checkpoint_identity(args.checkpoint, blob)
    planner = dmmp.Planner(model.to(args.device), compiled=args.compile, temperature=temperature)
    if args.compile or args.serve:  # compile (or warm up) outside the timed calls
        warm_up(planner)
    if args.serve:
        return serve(planner, identity, blob, stdin, stdout, cfg)
    throw, t, st, summary = run_request(planner, req, cfg)
    path = args.out or default_log_path()
    write_plan_log(path, planner, throw, t, st, identity, blob, argv, req.seed)
    summary["log"] = path
    if args.json:
        print(json.dumps(summary, allow_nan=False), file=stdout)
    else:
        _print_summary(summary, throw, from_q_current=req.q_current is not None)
    return 0


def warm_up(planner) -> None:
    """One planning and one re-targeting call on a fixed target, so the first answer is not the slowest."""
    g = torch.Generator().manual_seed(12345)
    tau = tt.task_from_polar(torch.tensor(1.5), torch.tensor(0.0), torch.tensor(0.1)).float()
    try:
        throw = plan_throw(planner, tau, 100, g)
        retarget(planner, throw, tau, _on_grid(0.5 * throw.release_time), 100, g)
    except NoFeasiblePlan:
        pass


# --------------------------------------------------------------------------------------
# --serve: a planner that stays loaded
# --------------------------------------------------------------------------------------
SERVE_FIELDS = ("target", "theta", "q_current", "n", "seed", "out")


def parse_request(line: str) -> Request:
    """One --serve request line -> :class:`Request`; :class:`BadInput` naming what is wrong."""
    try:
        obj = json.loads(line)
    except json.JSONDecodeError as exc:
        raise BadInput(f"not JSON ({exc.msg} at column {exc.colno})") from None
    if not isinstance(obj, dict):
        raise BadInput('a request is a JSON object, e.g. {"target": [1.5, 0.1], "theta": 0.2}')
    unknown = sorted(set(obj) - set(SERVE_FIELDS))
    if unknown:
        raise BadInput(f"unknown field(s) {', '.join(unknown)}; accepted: {', '.join(SERVE_FIELDS)}")
    target = obj.get("target")
    if not isinstance(target, list) or len(target) != 2:
        raise BadInput('"target" is required: [r, h] with r in [1.1, 2.0] m and h in [0, 0.3] m')
    r, h = _finite("target", target)
    (theta,) = _finite("theta", [obj.get("theta", 0.0)])
    req = Request(tau=_target(r, h, theta, "target"), n=_count("n", obj.get("n", 100), 1, 100000),
                  seed=_count("seed", obj.get("seed", 0), 0, 2 ** 62))
    if obj.get("q_current") is not None:
        if not isinstance(obj["q_current"], list):
            raise BadInput('"q_current" is a list of 7 joint angles [rad]')
        req.q_current = _q_current(obj["q_current"], "q_current")
    if obj.get("out") is not None:
        if not isinstance(obj["out"], str) or not obj["out"]:
            raise BadInput('"out" is a file path (a non-empty string)')
        req.out = obj["out"]
    return req


def serve(planner, identity: dict, blob: dict, stdin, stdout,
          cfg: TransitionConfig = TransitionConfig()) -> int:
    """Answer one JSON line per request line until end of input; logs are written in the background.

    Every answer holds ``"ok"``; a good one the fields of ``--json`` (its ``log`` may still be
    being written; end of input waits for every pending log), a bad one ``"error"``.
    """
    writer = LogWriter()
    try:
        for k, line in enumerate(stdin):
            if not line.strip():
                continue
            try:
                req = parse_request(line)
                throw, t, st, summary = run_request(planner, req, cfg)
                path = req.out or default_log_path()
                writer.submit(path, log_contents(planner, throw, t, st, identity, blob,
                                                 ["--serve", f"request {k + 1}"], req.seed, margins=False))
                answer = {"ok": True, **summary, "log": path}
            except (BadInput, NoFeasiblePlan) as exc:
                answer = {"ok": False, "error": str(exc.args[0]) if exc.args else type(exc).__name__}
            stdout.write(json.dumps(answer, allow_nan=False) + "\n")
            stdout.flush()
    finally:
        writer.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
