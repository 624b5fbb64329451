"""Online planning: one object that plans a throw, re-targets it and tracks a moving box (paper Sec. IV-C).

Usage (``plan.py`` is the command line over this; ``logwriter.py`` writes what it returns)::

    import checkpoint_io, planner
    model, blob = checkpoint_io.load_checkpoint("checkpoints/dmmp.pt")
    p = planner.Planner(model, planner.PlannerConfig())       # load once, ask many times
    throw = p.plan(planner.target(1.6, 0.1, theta=0.3), seed=0)
    throw = p.retarget(throw, planner.target(1.8, 0.2, theta=-0.2), at=0.8, seed=1)

What it does, in the paper's terms (DMMFP + TMO + RS):

- :meth:`Planner.candidates` samples n latents from the flow p(z | r, h), decodes them on a
  cached grid of ``check_points`` times, and keeps those whose 46 constraint rows hold at every
  point (safety-margined limits) and whose predicted landing is within the success tolerance.
  An azimuth theta is served by turning joint 1 (the task is symmetric about the base axis).
- :meth:`Planner.plan` picks, without ``q_current``, the kept candidate of smallest predicted
  error that also passes a dense 1 kHz check; it starts at rest at that plan's first
  configuration. With ``q_current`` (the robot at rest there) it applies the paper's nearest
  rule, (i*, t*) = argmin_{i, t < eta_i} |q_c - q_i(t)|, and joins the candidate at t* by a
  Ruckig transition (``transitions.py``).
- :meth:`Planner.retarget` follows the current throw until a switch time and joins a plan for
  the new target there, under a hard time budget; when it runs out, or nothing is feasible, the
  current plan is kept and the result says why.
- :meth:`Planner.track` follows a box that keeps moving: each report re-targets, at most one
  per ``switch_delay``, switching ``switch_delay`` after it.

Every public verb returns an :class:`ExecutedThrow`: the trajectory a robot is sent, evaluated in
float64 on the 1 kHz control grid (plans and transitions spliced), checked against every
margined constraint row at every sample, with the float64 predicted landing of each plan in it
and its release window (:func:`release_window`): the widest interval around the planned release
over which the ball still lands within the success tolerance minus ``window_margin``, so that a
gripper opening a few ms early or late still scores. Kept candidates are ranked by an estimate
of that window (widest first). ``release_lead`` is the gripper's latency: the throw's
``open_command_time`` is its release minus the lead, and once that has passed no replan may
change the release.
Only that check constructs one, so a log (``logwriter.write_plan_log``) can hold nothing else.
This module does no file I/O, argument parsing or log writing.

Random numbers: every call takes its own ``seed`` (or ``generator``), so a re-target's samples
do not depend on what an earlier call drew.

Units rad, s, m; targets tau = (x, y, z) in the robot base frame (z up, the floor at z = 0).
Plan time runs from a plan's own t = 0; log time from the executed trajectory's t = 0.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
import types

import numpy as np
import torch

import dmmp
import robot
import spec
import throw_task as tt
import trajopt
from transitions import (CONTROL_RATE_HZ, Boundary, OutOfTime, RuckigTransition, TransitionConfig,
                         check_deadline, transition_into)


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Everything the planner decides with, apart from the model."""

    check_points: int = 100  # times per candidate of the rejection check (the paper's 100)
    dense_hz: float = CONTROL_RATE_HZ  # rate of the dense check of a chosen candidate [Hz]
    success_tol: float = spec.SUCCESS_TOLERANCE  # [m] kept candidates land at most this far off
    temperature: float = 1.0  # of the flow's x0 ~ N(0, temperature^2 I); 1 = the paper's sampler
    compiled: bool = False  # torch.compile the constraint rows (a slow first call, then faster)
    max_candidates: int = 6  # (i*, t*) candidates tried per join, in the nearest rule's order
    lead: float = 0.05  # [s] a plan is joined at t* < eta - lead (before its release)
    budget_ms: float = 85.0  # [ms] hard bound on one re-targeting call, checked before every step
    switch_delay: float = 0.1  # [s] tracking: a replan triggered at t switches at t + switch_delay
    safe_switch_margin: float = 0.15  # [s] no switch later than this before the current release:
    # the wind-up into a release is where the arm is fastest, and a transition would have to undo it
    transitions: TransitionConfig = TransitionConfig()
    # The release window (see release_window): the widest interval around the planned release
    # over which the ball lands within success_tol - window_margin at every instant. The margin
    # covers what an independent judge's flight may differ by (replay.py's is within 0.5 mm).
    window_margin: float = 0.002  # [m]
    window_cap: float = 0.05  # [s] a side is searched this far; a window reported at the cap is wider
    window_step: float = 1e-3  # [s] coarse scan of the window, then refined to window_fine
    window_fine: float = 5e-5  # [s]
    window_probes: tuple = (0.005, 0.010)  # [s] release offsets at which candidates' windows are estimated
    prefer_wide_windows: bool = True  # rank kept candidates by their estimated window, then by error
    release_lead: float = 0.0  # [s] the gripper's latency: its open command goes out this long before
    # the release (open_command_time); once it has, no replan may change the release

    def __post_init__(self):
        if not 0.0 < self.temperature <= 1.0:
            raise ValueError(f"PlannerConfig.temperature = {self.temperature}; accepted: (0, 1]")
        if self.budget_ms < 0:
            raise ValueError(f"PlannerConfig.budget_ms = {self.budget_ms}; accepted: >= 0")
        if self.check_points < 2 or self.dense_hz < CONTROL_RATE_HZ:
            raise ValueError(f"PlannerConfig: check_points = {self.check_points} (>= 2) and dense_hz = "
                             f"{self.dense_hz} (>= {CONTROL_RATE_HZ:g}, the control rate)")


class BadInput(ValueError):
    """A request outside what the planner accepts; the message says what is accepted."""


class NoFeasiblePlan(RuntimeError):
    """No candidate (or no transition) passed every check. ``n_sampled``: how many were drawn."""

    def __init__(self, message: str, n_sampled: int | None = None):
        super().__init__(message)
        self.n_sampled = n_sampled


def on_grid(t: float) -> float:
    """``t`` [s] rounded to the 1 kHz control grid."""
    return round(t * CONTROL_RATE_HZ) / CONTROL_RATE_HZ


def target(r: float, h: float, theta: float = 0.0, what: str = "target") -> torch.Tensor:
    """The target tau: (3,) float32 [m] of a box at distance ``r`` [m], height ``h`` [m] and azimuth
    ``theta`` [rad]; :class:`BadInput` (naming ``what``) outside the task space or theta in [-pi, pi]."""
    values = [r, h, theta]
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in values):
        raise BadInput(f"{what}: r, h, theta = {values!r}; accepted: finite numbers")
    if not -math.pi <= theta <= math.pi:
        raise BadInput(f"{what}: theta = {theta} rad; accepted: [-pi, pi]")
    r_, theta_, h_ = (torch.tensor(float(x)) for x in (r, theta, h))
    tau = tt.task_from_polar(r_, theta_, h_).float()
    try:
        tt.TaskSpace().check(tau)
    except ValueError as exc:
        raise BadInput(f"{what}: {exc}") from None
    return tau


def check_q_current(q, what: str = "q_current") -> torch.Tensor:
    """A start configuration ``q: (7,)`` [rad] -> (7,) float64, or :class:`BadInput` saying why not.

    It must lie inside the margined joint range (0.02 rad inside each limit): the planner's plans
    do, and a transition from outside it would break the check at its first sample."""
    values = [float(x) for x in torch.as_tensor(q, dtype=torch.float64).reshape(-1)]
    if len(values) != 7:
        raise BadInput(f"{what}: {len(values)} numbers; accepted: 7 joint angles [rad]")
    if not all(math.isfinite(x) for x in values):
        raise BadInput(f"{what}: {values}; accepted: 7 finite joint angles [rad]")
    lim, margin = robot.PandaLimits(), tt.solver_limits()
    for j, x in enumerate(values):
        if not lim.q_min[j] <= x <= lim.q_max[j]:
            raise BadInput(f"{what}: joint {j + 1} = {x} rad is outside its limits "
                           f"[{lim.q_min[j]}, {lim.q_max[j]}] rad")
        if not margin.q_min[j] <= x <= margin.q_max[j]:
            raise BadInput(f"{what}: joint {j + 1} = {x} rad is within 0.02 rad of its limit; the "
                           f"planner needs it inside [{margin.q_min[j]:.4f}, {margin.q_max[j]:.4f}] rad")
    return torch.tensor(values, dtype=torch.float64)


# --------------------------------------------------------------------------------------
# What one sampling call keeps, and how it is ranked
# --------------------------------------------------------------------------------------
@dataclasses.dataclass
class Candidates:
    """The latents that passed rejection sampling for one target, in sampling order (K of them)."""

    tau: torch.Tensor  # (3,) [m] target
    theta: float  # [rad] azimuth served by turning joint 1
    z: torch.Tensor  # (K, m)
    eta: torch.Tensor  # (K,) [s] release times (plan time)
    error: torch.Tensor  # (K,) [m] predicted landing errors (the network's dtype)
    q: torch.Tensor  # (K, L, 7) [rad] on the planner's check grid ``Planner.t``, joint 1 turned by theta
    n_sampled: int
    ms: dict  # wall time per phase [ms]: sample, decode, check
    window_est: torch.Tensor | None = None  # (K,) [s] estimated min(early, late) of each release window

    def __len__(self) -> int:
        return int(self.z.shape[0])


@dataclasses.dataclass
class Selection:
    """The outcome of rejection sampling ranked by predicted error. Only ``chosen`` has passed
    the dense check."""

    tau: torch.Tensor  # (3,) [m] target
    theta: float  # [rad] azimuth served by turning joint 1
    z: torch.Tensor  # (K, m) latents of the K candidates kept, best first
    eta: torch.Tensor  # (K,) [s] their release times
    error: torch.Tensor  # (K,) [m] their predicted landing errors
    n_candidates: int  # n sampled
    chosen: int | None  # row of z that passed the dense check; None: no feasible plan
    ms: dict  # wall time per phase [ms]: sample, decode, check, verify, total

    @property
    def feasible(self) -> bool:
        return self.chosen is not None

    @property
    def n_feasible(self) -> int:
        return int(self.z.shape[0])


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
    """Candidates in the nearest rule's order: rows of :class:`Candidates`, distance, t*."""

    rows: torch.Tensor  # (K,) long
    dist: torch.Tensor  # (K,) [rad], ascending (inf: no admissible t*)
    t_star: torch.Tensor  # (K,) [s] plan time of the switch into each


def nearest_rule(cands: Candidates, t: torch.Tensor, q_c: torch.Tensor, lead: float) -> Ranking:
    """Rank ``cands`` (decoded on the grid ``t: (L,)``) by their distance to ``q_c: (7,)``; equal
    distances by the wider estimated release window."""
    dist, j = nearest_switch(q_c, cands.q, t, cands.eta, lead)
    order = torch.arange(len(dist))
    if cands.window_est is not None:
        order = torch.argsort(-cands.window_est, stable=True)
    order = order[torch.argsort(dist[order], stable=True)]
    # t* on the 1 kHz grid, so that the joined plan's samples are the ones its dense check saw
    t_star = torch.round(t[j[order]].double() * CONTROL_RATE_HZ) / CONTROL_RATE_HZ
    return Ranking(rows=order, dist=dist[order], t_star=t_star)


# --------------------------------------------------------------------------------------
# The executed trajectory: pieces, the plans in effect, replans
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


@dataclasses.dataclass
class ActivePlan:
    """The plan in effect from log time ``stamp``: what the log's /plan topic describes."""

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
class Schedule:
    """The pieces and plans of a throw, before its 1 kHz check (the planner's working record)."""

    tau: torch.Tensor  # (3,) [m] the final target
    pieces: list  # of Piece, back to back from t = 0
    release_time: float  # [s] log time of the release
    n_candidates: int
    n_feasible: int
    plan_ms: float  # the first planning call, up to its ranked candidates (their 1 kHz check: check_ms)
    plans: list  # of ActivePlan, in time order; the last is executed
    replans: list = dataclasses.field(default_factory=list)  # of Replan
    release_lead: float = 0.0  # [s] the gripper's open command goes out this long before the release
    phases: dict = dataclasses.field(default_factory=dict)  # [ms] of the first planning call, by phase

    @property
    def open_command_time(self) -> float:
        """[s] log time at which the gripper is commanded to open, so that it opens at the release."""
        return self.release_time - self.release_lead

    @property
    def switch_times(self) -> tuple:
        """[s] log times where one piece hands over to the next (continuous in q, dq, ddq)."""
        return tuple(float(p.t0) for p in self.pieces[1:])

    @property
    def end_time(self) -> float:
        return float(self.pieces[-1].t1)

    def last_safe_switch(self, margin: float) -> float:
        """[s] the latest log time at which this throw may still switch to another plan."""
        return self.release_time - margin


@dataclasses.dataclass(frozen=True)
class LandingPrediction:
    """Where a plan's ball lands, from its float64 release state (drag-free flight)."""

    release_position: tuple  # (3,) [m] TCP at the release
    release_velocity: tuple  # (3,) [m/s]
    landing: tuple  # (3,) [m] where the ball comes down through the target's height
    error: float  # [m] from the landing to the target
    window: tuple = (0.0, 0.0)  # [s] (early, late): the release window, see release_window()


def release_window(lands, release_time: float, cap: float, step: float = 1e-3, fine: float = 5e-5,
                   lands_at_release: bool | None = None) -> tuple[float, float]:
    """The release window [release_time - early, release_time + late] of a throw: ``(early, late)`` [s].

    ``lands(t: (N,) float64 numpy [s]) -> (N,) bool``: whether a ball released at each log time t
    lands within the tolerance (the caller's, margin included). The window is the widest
    interval around ``release_time`` whose every instant lands: each side is scanned outwards at
    the multiples of ``step`` (the 1 kHz control grid, where an executed trajectory is already
    evaluated) up to ``cap``, and the interval between the last instant that landed and the first
    that missed is refined every ``fine``, so a side is exact to ``fine`` (given that no miss
    hides between two fine samples). A side that lands all the way to ``cap`` is reported as
    ``cap``. ``(0, 0)`` when the planned instant itself misses (``lands_at_release``, when the
    caller knows it; else asked of ``lands``).
    """
    if lands_at_release is None:
        lands_at_release = bool(lands(np.array([release_time]))[0])
    if not lands_at_release:
        return 0.0, 0.0
    n = int(math.floor(cap / step + 1e-9)) + 1
    k = np.arange(1, n + 1)
    grid = [(math.ceil(release_time / step - 1e-9) - k) * step,
            (math.floor(release_time / step + 1e-9) + k) * step]
    grid = [g[np.abs(g - release_time) <= cap + 1e-12] for g in grid]  # (early, late) instants, outwards
    ok = lands(np.concatenate(grid))
    ok = (ok[:grid[0].size], ok[grid[0].size:])
    sides, refine = [cap, cap], []
    for side in (0, 1):
        miss = np.flatnonzero(~ok[side])
        if miss.size:
            m = miss[0]
            last = release_time if m == 0 else float(grid[side][m - 1])  # the last instant that landed
            refine.append((side, last, float(grid[side][m])))
    if refine:  # between the last instant that landed and the first that missed, every ``fine``
        times, spans = [], []
        for side, last, first_miss in refine:
            j = np.arange(1, int(math.ceil(abs(first_miss - last) / fine - 1e-9)) + 1) * fine
            spans.append(j)
            times.append(last + np.sign(first_miss - last) * np.minimum(j, abs(first_miss - last)))
        ok = lands(np.concatenate(times))
        start = 0
        for (side, last, first_miss), j in zip(refine, spans):
            part = ok[start:start + j.size]
            start += j.size
            miss = np.flatnonzero(~part)
            d = abs(last - release_time) + (j[miss[0] - 1] if miss.size and miss[0] > 0 else 0.0)
            if not miss.size:  # the coarse miss landed when re-tested: count up to it
                d = abs(first_miss - release_time)
            sides[side] = min(d, cap)
    return float(sides[0]), float(sides[1])


def grid_hermite(pieces: list, grid: trajopt.States, t: np.ndarray, rate: float = CONTROL_RATE_HZ):
    """``(q, dq)``, each ``(N, 7)`` float64, at log times ``t: (N,)`` [s] from the trajectory's
    samples ``grid`` at ``rate`` (from t = 0): exact at a sample; between two samples, the quintic
    Hermite interpolant of q (from q, dq, ddq at both) and of dq (from dq, ddq, dddq). None unless
    every t lies on the grid or between two samples of one plan piece, where the trajectory is
    smooth (a transition's jerk jumps, and is evaluated exactly by the caller). Its error is of
    order h^6 q^(6) / 46080 for q (h^6 q^(7) / 46080 for dq) with h = 1 ms: within 1e-11 rad and
    1e-8 rad/s of the exact evaluation in the tests."""
    x = np.asarray(t, dtype=np.float64) * rate
    i0 = np.floor(x + 1e-6).astype(np.int64)
    s = x - i0
    on = np.abs(s) < 1e-6
    s = np.where(on, 0.0, s)
    last = grid.q.shape[0] - 1
    if (i0 < 0).any() or (i0 > last).any() or ((~on) & (i0 + 1 > last)).any():
        return None
    if not on.all():
        smooth = np.zeros(x.shape, dtype=bool)
        for k, pc in enumerate(pieces):  # both samples owned by one plan piece, as sample_pieces
            if pc.kind != "plan":        # owns them: a piece's end sample belongs to the next one
                continue
            last_piece = k == len(pieces) - 1
            end_ok = (i0 + 1 <= pc.t1 * rate + 1e-6) if last_piece else (i0 + 1 < pc.t1 * rate - 1e-6)
            smooth |= (i0 >= pc.t0 * rate - 1e-6) & end_ok
        if not (smooth | on).all():
            return None
    i1 = np.minimum(i0 + 1, last)
    s_t = torch.from_numpy(s)[:, None]
    a, b = torch.from_numpy(i0), torch.from_numpy(i1)
    h = 1.0 / rate
    q = dmmp.quintic_hermite(s_t, h, grid.q[a], grid.dq[a], grid.ddq[a], grid.q[b], grid.dq[b], grid.ddq[b])
    dq = dmmp.quintic_hermite(s_t, h, grid.dq[a], grid.ddq[a], grid.dddq[a], grid.dq[b], grid.ddq[b],
                              grid.dddq[b])
    return q, dq


_CHECKED = object()  # only Planner._execute holds it: the one way to make an ExecutedThrow


class ExecutedThrow:
    """A throw as the robot executes it, checked at 1 kHz in float64. Made only by the planner's check.

    - ``t: (L,) [s]`` the 1 kHz grid from 0 to the end (at rest at both ends);
    - ``q, dq, ddq, dddq: (L, 7)`` [rad, rad/s, rad/s^2, rad/s^3] float64 numpy arrays, read-only;
    - ``schedule``: its pieces, plans and replans; ``predictions``: one
      :class:`LandingPrediction` per plan of ``schedule.plans``, float64;
    - ``effort: (L, 7)`` [N m] the rigid-body torques (RNEA, no friction) of every sample, and
      ``margins``: category -> its worst row against the nominal limits, both from the same
      float64 pass as the verdict (``throw_task.state_report``);
    - ``worst_row``: the largest of the 46 margined constraint rows over every sample (<= 0);
    - ``check_ms``: the wall time of the float64 trajectory and its check; ``seeds``: the seed of
      each call that made it, in order (None for a call given a generator); ``window_margin``:
      the margin [m] of the release windows in ``predictions``.
    """

    __slots__ = ("schedule", "t", "q", "dq", "ddq", "dddq", "effort", "margins", "predictions", "worst_row",
                 "check_ms", "seeds", "window_margin")

    def __init__(self, schedule: Schedule, t: np.ndarray, states: tuple, effort: np.ndarray, margins: dict,
                 predictions: tuple, worst_row: float, check_ms: float, seeds: tuple, window_margin: float, *,
                 key=None):
        if key is not _CHECKED:
            raise TypeError("an ExecutedThrow is made only by the planner's 1 kHz check "
                            "(Planner.plan, .retarget or .track)")
        self.schedule = schedule
        arrays = [np.array(x, dtype=np.float64) for x in (t, *states, effort)]
        for a in arrays:
            a.flags.writeable = False
        self.t, self.q, self.dq, self.ddq, self.dddq, self.effort = arrays
        self.margins = types.MappingProxyType({str(k): float(v) for k, v in margins.items()})
        self.predictions = tuple(predictions)
        self.worst_row = float(worst_row)
        self.check_ms = float(check_ms)
        self.seeds = tuple(seeds)
        self.window_margin = float(window_margin)  # [m] the release windows' margin

    # the schedule's facts, read through
    @property
    def tau(self) -> torch.Tensor:
        return self.schedule.tau

    @property
    def release_time(self) -> float:
        return self.schedule.release_time

    @property
    def replans(self) -> list:
        return self.schedule.replans

    @property
    def switch_times(self) -> tuple:
        return self.schedule.switch_times

    @property
    def predicted_error(self) -> float:
        """[m] the executed plan's float64 predicted landing error."""
        return self.predictions[-1].error

    @property
    def release_window(self) -> tuple:
        """[s] (early, late) of the executed plan's release window (:func:`release_window`)."""
        return self.predictions[-1].window

    @property
    def open_command_time(self) -> float:
        """[s] log time to command the gripper open (``release_time`` - the release lead)."""
        return self.schedule.open_command_time

    def summary(self) -> dict:
        """The JSON fields of ``plan.py --json`` and of a ``--serve`` answer (the log path aside)."""
        s = self.schedule
        out = {"target": [float(x) for x in s.tau], "release_time": s.release_time,
               "predicted_error_m": self.predicted_error, "n_candidates": s.n_candidates,
               "n_feasible": s.n_feasible, "plan_ms": s.plan_ms, "check_ms": self.check_ms,
               "release_window_ms": [1e3 * w for w in self.release_window],
               "release_window_margin_m": self.window_margin,
               "phases_ms": dict(s.phases),
               "open_command_time": s.open_command_time, "release_lead_ms": 1e3 * s.release_lead,
               "q_start": [float(x) for x in self.q[0]], "duration": float(self.t[-1])}
        if s.replans:
            out.update(switch_times=list(s.switch_times), replan_ms=[r.ms for r in s.replans],
                       replans=[r.to_json() for r in s.replans])
        return out


@dataclasses.dataclass
class _Join:
    """The pieces from a given state into one candidate, and which one."""

    pieces: list  # of Piece
    release_time: float  # [s] log time of the candidate's release
    row: int  # its row in the candidates
    tries: int  # Ruckig transitions computed and checked


def _generator(seed: int, generator: torch.Generator | None) -> torch.Generator:
    if generator is not None:
        return generator
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 63:
        raise BadInput(f"seed = {seed!r}; accepted: an integer in [0, 2^63)")
    return torch.Generator().manual_seed(seed)


def _count(n) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 100000:
        raise BadInput(f"n = {n!r}; accepted: an integer number of candidates in [1, 100000]")
    return n


def grid_window(ok: torch.Tensor, step: float) -> torch.Tensor:
    """(early, late) [s] of releases on a grid: ``ok: (K, 2n + 1)`` bool, whether a release at
    eta + (k - n) step lands, k = 0..2n -> (K, 2): per side the largest multiple of ``step``
    whose every instant from eta on lands (0 where eta itself misses)."""
    n = (ok.shape[1] - 1) // 2
    late = torch.cumprod(ok[:, n:].long(), 1).sum(1) - 1  # steps after eta that all land
    early = torch.cumprod(ok[:, :n + 1].flip(1).long(), 1).sum(1) - 1
    return torch.stack([early, late], 1).clamp_min(0).double() * step


# --------------------------------------------------------------------------------------
# The planner
# --------------------------------------------------------------------------------------
class Planner:
    """Rejection-sampling planner over a trained DMMP (the paper's DMMFP + TMO + RS).

    ``model``: a trained :class:`dmmp.DMMP`; ``config``: a :class:`PlannerConfig`. The network
    runs in its own dtype (float32) to sample and check candidates; what a robot is sent
    (:meth:`trajectory`) runs a float64 copy of the decoder, so the positions carry no float32
    rounding. Construction caches the time basis on the check grid and on the 1 kHz grid
    (about 150 MB); keep one planner per process.
    """

    def __init__(self, model: dmmp.DMMP, config: PlannerConfig = PlannerConfig(), kernels=None):
        """``kernels``: loaded AOTInductor kernels (``kernels.load()``) for the float32 rejection
        rows and the float64 one-pass check; None runs them eager (or, with ``config.compiled``,
        the rows through ``torch.compile``)."""
        self.config = config
        self.kernels = kernels
        self.model = model.eval()
        self.decoder64 = copy.deepcopy(model.decoder).double().eval()
        T = model.cfg.horizon
        self.horizon = T
        dtype, device = next(model.parameters()).dtype, next(model.parameters()).device
        self.t = torch.linspace(0.0, T, config.check_points, dtype=dtype, device=device)
        self.dense_hz = config.dense_hz
        self.t_dense = torch.linspace(0.0, T, int(math.ceil(config.dense_hz * T)) + 1, dtype=dtype,
                                      device=device)
        self.cache = dmmp.BasisCache(model.decoder, self.t)
        self.dense_cache = dmmp.BasisCache(model.decoder, self.t_dense)
        # What the robot is sent, in float64, on the same 1 kHz grid: (N_b, L 7) x 4, about 110 MB.
        t64 = torch.linspace(0.0, T, self.t_dense.shape[0], dtype=torch.float64, device=device)
        self.dense_cache64 = dmmp.BasisCache(self.decoder64, t64)
        self.limits = tt.solver_limits()
        self.nominal = robot.PandaLimits()

    # ---- sampling, rejection, verification ------------------------------------------
    def _rows(self, d: dmmp.Decoded, theta: float) -> torch.Tensor:
        q = tt.rotate_joint1(d.q, theta) if theta else d.q
        kernel = self.kernels.rows32 if self.kernels is not None and q.dtype == torch.float32 else None
        return tt.constraint_vector(q, d.dq, d.ddq, d.dddq, self.limits, compiled=self.config.compiled,
                                    kernel=kernel)

    def sample(self, tau: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n latents ``(n, m)`` from p(z | tau) for the canonical (theta = 0) target of ``tau: (3,)``."""
        cond = dmmp.DMMP.condition(tau.reshape(1, 3)).expand(n, 2).to(self.t.dtype)
        return self.model.flow.sample(cond, generator=generator, temperature=self.config.temperature)

    def candidates(self, tau: torch.Tensor, n: int = 100, generator: torch.Generator | None = None,
                   deadline: float | None = None) -> Candidates:
        """Sample n latents for ``tau: (3,)`` [m] (any azimuth) and keep the feasible ones.

        ``deadline`` (a ``time.perf_counter()`` time) is checked before each phase; past it,
        :class:`transitions.OutOfTime` is raised.
        """
        tt.TaskSpace().check(tau)
        tau = tau.to(dtype=self.t.dtype, device=self.t.device)
        _, theta_t, _ = tt.polar_from_task(tau)
        theta = float(theta_t)
        with torch.no_grad():
            check_deadline(deadline, "sampling")
            t0 = time.perf_counter()
            z = self.sample(tau, n, generator)
            check_deadline(deadline, "decoding")
            t1 = time.perf_counter()
            psi = self.model.decoder.psi(z)  # (n, N_b): shared by every decoding below
            d = self.cache.decode(self.model.decoder, z, psi=psi)
            check_deadline(deadline, "the rejection check")
            t2 = time.perf_counter()
            ok_rows = self._rows(d, theta).amax((1, 2)) <= 0
            # the release state between the dense cache's 1 kHz samples (no basis network)
            q_eta, dq_eta = dmmp.decode_between_rows(self.dense_cache, self.model.decoder, z, d.eta, psi)
            q_eta = tt.rotate_joint1(q_eta, theta) if theta else q_eta
            err, crosses = tt.task_error(q_eta, dq_eta, tau.expand(z.shape[0], 3), task_space=None)
            keep = ok_rows & crosses & (err < self.config.success_tol)
            t3 = time.perf_counter()
            window = self.window_estimate(z[keep], d.eta[keep], err[keep], tau, theta, psi=psi[keep])
            t4 = time.perf_counter()
        q = d.q[keep]
        return Candidates(tau=tau, theta=theta, z=z[keep], eta=d.eta[keep], error=err[keep],
                          q=tt.rotate_joint1(q, theta) if theta else q, n_sampled=n,
                          ms={"sample": 1e3 * (t1 - t0), "decode": 1e3 * (t2 - t1), "check": 1e3 * (t3 - t2),
                              "window": 1e3 * (t4 - t3)},
                          window_est=window)

    def window_estimate(self, z: torch.Tensor, eta: torch.Tensor, error: torch.Tensor, tau: torch.Tensor,
                        theta: float, psi: torch.Tensor | None = None) -> torch.Tensor:
        """min(early, late) [s] of the release windows of ``z: (K, m)`` released at ``eta: (K,)``
        with landing errors ``error: (K,)`` there, for ``tau: (3,)``: (K,).

        From the landings at the 1 kHz grid instants nearest eta -+ each of
        ``PlannerConfig.window_probes`` (the dense basis cache, network dtype), each side where
        the error, linear between probes, first reaches ``success_tol - window_margin``; a side
        that lands at every probe counts as the largest probe. A ranking device, cheap enough
        for every candidate; the executed plan's window is measured exactly
        (:func:`release_window`). ``psi: (K, N_b)``: ``decoder.psi(z)`` when already computed."""
        K = z.shape[0]
        probes = torch.tensor(self.config.window_probes, dtype=eta.dtype, device=eta.device)
        if K == 0 or probes.numel() == 0:
            return torch.zeros(K, dtype=eta.dtype, device=eta.device)
        offsets = torch.cat([-probes.flip(0), probes])  # (2P,) ascending
        # each probe at the nearest instant of the 1 kHz grid, read from the dense basis cache
        last = self.t_dense.shape[0] - 1
        rows = torch.round((eta[:, None] + offsets) * self.dense_hz).long().clamp(0, last)  # (K, 2P)
        d = dmmp.decode_at_rows(self.dense_cache, self.model.decoder, z, rows, order=1, eta=eta,
                                psi=psi)  # (K, 2P, 7)
        q = tt.rotate_joint1(d.q, theta) if theta else d.q
        e, crosses = tt.task_error(q, d.dq, tau.expand(K, offsets.numel(), 3), task_space=None)
        probes = (rows[:, offsets.numel() // 2:] / self.dense_hz - eta[:, None]).abs()  # (K, P) as read
        probes_early = (eta[:, None] - rows[:, :offsets.numel() // 2].flip(1) / self.dense_hz).abs()
        tol = self.config.success_tol - self.config.window_margin
        e = torch.where(crosses, e, torch.full_like(e, math.inf))
        P = probes.shape[1]
        sides = []
        for errs, at in ((e[:, :P].flip(1), probes_early), (e[:, P:], probes)):  # (K, P), outwards
            x = torch.cat([torch.zeros(K, 1, dtype=eta.dtype, device=eta.device), at], 1)  # (K, P + 1)
            ys = torch.cat([error[:, None], errs], 1)  # (K, P + 1)
            side = at[:, -1].clone()
            done = torch.zeros(K, dtype=torch.bool, device=eta.device)
            for k in range(P):  # the first probe interval in which the error reaches tol
                y0, y1 = ys[:, k], ys[:, k + 1]
                hit = ~done & (y1 >= tol)
                frac = ((tol - y0) / (y1 - y0).clamp_min(1e-12)).clamp(0.0, 1.0)
                frac = torch.where(torch.isfinite(y1), frac, torch.zeros_like(frac))
                side = torch.where(hit, x[:, k] + frac * (x[:, k + 1] - x[:, k]), side)
                done = done | hit
            sides.append(side)
        return torch.minimum(*sides)

    def select(self, tau: torch.Tensor, n: int = 100, generator: torch.Generator | None = None) -> Selection:
        """Rejection sampling for ``tau: (3,)`` [m], ranked by estimated release window (widest
        first; ``PlannerConfig.prefer_wide_windows``), then by predicted error; the first kept
        candidate that passes the dense check is ``chosen``."""
        t0 = time.perf_counter()
        c = self.candidates(tau, n, generator)
        order = self._ranking(c)
        z, err, eta = c.z[order], c.error[order], c.eta[order]
        t1 = time.perf_counter()
        chosen = next((i for i in range(z.shape[0]) if self.verify(z[i:i + 1], c.theta)), None)
        t2 = time.perf_counter()
        ms = {**c.ms, "verify": 1e3 * (t2 - t1), "total": 1e3 * (t2 - t0)}
        return Selection(tau=c.tau, theta=c.theta, z=z, eta=eta, error=err, n_candidates=n, chosen=chosen,
                         ms=ms)

    def measure_windows(self, z: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor, theta: float,
                        cap: float = 0.025, step: float = 5e-4, chunk: int = 16) -> torch.Tensor:
        """Release windows of many plans on their own trajectories, float64, to ``step``: (K, 2) [s].

        ``z: (K, m)`` released at ``eta: (K,)`` [s], for ``tau: (3,)`` at azimuth ``theta``. Each
        side is the largest multiple of ``step`` up to ``cap`` whose every release instant from eta
        lands within ``success_tol - window_margin`` (:func:`release_window`'s definition on a
        grid; a side at ``cap`` may be wider). For statistics over candidates (benchmarks); the
        executed plan's window is :func:`release_window`'s, exact to ``window_fine``."""
        n = int(round(cap / step))
        off = torch.arange(-n, n + 1, dtype=torch.float64) * step  # (2n + 1,), 0 at index n
        tol = self.config.success_tol - self.config.window_margin
        out = []
        with torch.no_grad():
            for k in range(0, z.shape[0], chunk):
                zk, ek = z[k:k + chunk].double(), eta[k:k + chunk].double()
                d = self.decoder64.at_times(zk, (ek[:, None] + off).clamp(0.0, self.horizon), order=1)
                q = tt.rotate_joint1(d.q, theta) if theta else d.q
                err, crosses = tt.task_error(q, d.dq, tau.double().expand(zk.shape[0], off.numel(), 3),
                                             task_space=None)
                out.append(grid_window(crosses & (err < tol), step))
        return torch.cat(out) if out else torch.zeros(0, 2, dtype=torch.float64)

    def verify(self, z: torch.Tensor, theta: float, t_from: float = 0.0) -> bool:
        """Dense check of one latent ``z: (1, m)`` (>= 1 kHz over [t_from, T], margined limits)."""
        k = int(math.floor(t_from * self.dense_hz + 1e-9))
        with torch.no_grad():
            d = self.dense_cache.decode(self.model.decoder, z, rows=slice(k, None))
            return bool(self._rows(d, theta).amax() <= 0)

    def trajectory(self, z: torch.Tensor, t: torch.Tensor, theta: float, order: int = 3) -> dmmp.Decoded:
        """The throw of ``z: (1, m)`` at plan times ``t: (L,) [s]``, joint 1 turned by ``theta``, in
        float64 (the decoder's float64 copy): q, dq, ddq, dddq (1, L, 7) up to ``order`` (higher
        ones None), eta (1,).

        Times on the 1 kHz grid are read from the float64 basis cache; others are evaluated.
        """
        t = t.to(dtype=torch.float64, device=self.t.device)
        z = z.to(torch.float64)
        k = torch.round(t * self.dense_hz)
        on_grid_ = bool(((t * self.dense_hz - k).abs() < 1e-6).all()) and bool(
            ((k >= 0) & (k < self.t_dense.shape[0])).all())
        with torch.no_grad():
            if on_grid_:
                k = k.long()
                consecutive = k.numel() > 0 and bool((torch.diff(k) == 1).all())
                rows = slice(int(k[0]), int(k[-1]) + 1) if consecutive else k  # a slice is a view: no copy
                d = self.dense_cache64.decode(self.decoder64, z, order=order, rows=rows)
            else:
                d = self.decoder64(z, t, order=order)
        return dmmp.Decoded(d.eta, tt.rotate_joint1(d.q, theta) if theta else d.q, d.dq, d.ddq, d.dddq)

    # ---- the executed trajectory ----------------------------------------------------
    def _plan_state(self, z: torch.Tensor, t: float, theta: float) -> Boundary:
        """(q, dq, ddq) of plan ``z: (1, m)`` at plan time ``t`` [s], joint 1 turned by theta: each (1, 7)."""
        d = self.trajectory(z, torch.tensor([t], dtype=torch.float64), theta)
        return Boundary(d.q[:, 0], d.dq[:, 0], d.ddq[:, 0])

    def sample_pieces(self, pieces: list, t: torch.Tensor, order: int = 3) -> trajopt.States:
        """The trajectory of ``pieces`` at ascending log times ``t: (L,) [s]``: each state (L, 7),
        float64, up to the derivative ``order`` (higher ones None)."""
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
                d = self.trajectory(pc.z, tk - pc.t0 + pc.offset, pc.theta, order)
                parts.append([x[0] for x in (d.q, d.dq, d.ddq, d.dddq)[:order + 1]])
            else:
                st = pc.transition.states((tk - pc.t0).numpy())
                parts.append([x[0] for x in (st.q, st.dq, st.ddq, st.dddq)[:order + 1]])
        cat = [torch.cat([p[k] for p in parts]) for k in range(order + 1)]
        return trajopt.States(*cat, *[None] * (3 - order))

    def _state_at(self, schedule: Schedule, t: float) -> Boundary:
        """The scheduled trajectory's (q, dq, ddq) at log time ``t`` [s]: each (1, 7)."""
        st = self.sample_pieces(schedule.pieces, torch.tensor([t], dtype=torch.float64))
        return Boundary(st.q[:1], st.dq[:1], st.ddq[:1])

    def predict_landing(self, plan: ActivePlan, pieces: list | None = None,
                        grid: trajopt.States | None = None) -> LandingPrediction:
        """The float64 landing of ``plan`` released at its eta (drag-free flight to its target
        height), and its release window (:func:`release_window`, margined by
        ``PlannerConfig.window_margin``): on the executed trajectory ``pieces`` when given (the
        plan that is executed; ``grid``: its states on the 1 kHz grid from t = 0, read instead of
        evaluated there), else on the plan's own trajectory (a superseded plan)."""
        at = None
        if grid is not None and pieces is not None:
            at = grid_hermite(pieces, grid, np.array([plan.release_time]))
        if at is not None:  # the executed plan's release, from its 1 kHz samples
            p, v = tt.release_state(*at)
        else:
            rel = self._plan_state(plan.z, plan.eta, plan.theta)
            p, v = tt.release_state(rel.q, rel.dq)
        cross = tt.ballistic_crossing(p, v, float(plan.tau[2]))
        err = float(torch.linalg.vector_norm(cross.point[0] - plan.tau.double()))
        cfg = self.config
        at_release = bool(cross.crosses[0]) and err < cfg.success_tol - cfg.window_margin
        window = release_window(self._lands(plan, pieces, grid), plan.release_time, cfg.window_cap,
                                cfg.window_step, cfg.window_fine, lands_at_release=at_release)
        return LandingPrediction(tuple(float(x) for x in p[0]), tuple(float(x) for x in v[0]),
                                 tuple(float(x) for x in cross.point[0]), err, window)

    def _lands(self, plan: ActivePlan, pieces: list | None, grid: trajopt.States | None = None):
        """``lands(t)`` for :func:`release_window`: a ball released at log times ``t: (N,)`` [s] lands
        within ``success_tol - window_margin`` of ``plan``'s target (float64, drag-free)."""
        tol = self.config.success_tol - self.config.window_margin
        tau = plan.tau.double()
        if pieces is not None:
            lo, hi = float(pieces[0].t0), float(pieces[-1].t1)
        else:
            lo = plan.release_time - plan.eta
            hi = lo + self.horizon

        def lands(t: np.ndarray) -> np.ndarray:
            out = np.zeros(t.shape, dtype=bool)
            inside = (t >= lo) & (t <= hi)
            if not inside.any():
                return out
            order = np.argsort(t[inside], kind="stable")  # sample_pieces returns its times in order
            tk = torch.from_numpy(t[inside][order])
            between = None if grid is None or pieces is None else grid_hermite(pieces, grid, t[inside][order])
            if between is not None:  # on the 1 kHz grid, or between two of its samples in one plan piece
                q, dq = between
            elif pieces is not None:
                st = self.sample_pieces(pieces, tk, order=1)
                q, dq = st.q, st.dq
            else:
                d = self.trajectory(plan.z, tk - plan.release_time + plan.eta, plan.theta, order=1)
                q, dq = d.q[0], d.dq[0]
            err, crosses = tt.task_error(q, dq, tau.expand(q.shape[0], 3), task_space=None)
            ok = np.empty(order.shape, dtype=bool)
            ok[order] = (crosses & (err < tol)).numpy()
            out[inside] = ok
            return out

        return lands

    def _execute(self, schedule: Schedule, seed: int | None, previous: ExecutedThrow | None = None
                 ) -> ExecutedThrow:
        """The 1 kHz float64 check of ``schedule``: an :class:`ExecutedThrow`, or
        :class:`NoFeasiblePlan` when a sample breaks a margined row. A schedule whose pieces are
        those of ``previous`` (a kept plan) reuses its checked arrays."""
        t0 = time.perf_counter()
        seeds = (*(previous.seeds if previous is not None else ()), seed)
        if previous is not None and schedule.pieces is previous.schedule.pieces:
            arrays = (previous.q, previous.dq, previous.ddq, previous.dddq)
            return ExecutedThrow(schedule, previous.t, arrays, previous.effort, previous.margins,
                                 previous.predictions, previous.worst_row, previous.check_ms, seeds,
                                 previous.window_margin, key=_CHECKED)
        n = int(math.floor(schedule.end_time * CONTROL_RATE_HZ + 1e-9)) + 1
        t = torch.arange(n, dtype=torch.float64) / CONTROL_RATE_HZ
        st = self.sample_pieces(schedule.pieces, t)
        t1 = time.perf_counter()
        # One pass: the verdict (margined rows), the nominal margins and the effort for the log.
        report = tt.state_report(st.q, st.dq, st.ddq, st.dddq, self.limits, self.nominal,
                                 kernel=None if self.kernels is None else self.kernels.report64)
        worst = float(report.rows.amax())
        t2 = time.perf_counter()
        if not worst <= 0:  # never hand out an infeasible throw as feasible
            raise NoFeasiblePlan(f"the executed trajectory breaks a margined limit by {worst:.3g}")
        last = len(schedule.plans) - 1  # the executed plan: its window on the executed trajectory
        predictions = tuple(self.predict_landing(pl, schedule.pieces, st) if i == last
                            else self.predict_landing(pl) for i, pl in enumerate(schedule.plans))
        t3 = time.perf_counter()
        ms = 1e3 * (t3 - t0)
        schedule = dataclasses.replace(schedule, phases={
            **schedule.phases, "trajectory64": 1e3 * (t1 - t0), "rows64": 1e3 * (t2 - t1),
            "landing_window": 1e3 * (t3 - t2)})
        states = tuple(x.detach().cpu().numpy() for x in (st.q, st.dq, st.ddq, st.dddq))
        margins = dict(zip(tt.CATEGORIES, report.nominal_worst.tolist()))
        return ExecutedThrow(schedule, t.numpy(), states, report.torque.detach().cpu().numpy(), margins,
                             predictions, worst, ms, seeds, self.config.window_margin, key=_CHECKED)

    # ---- joining a candidate from a state -------------------------------------------
    def _join(self, cands: Candidates, ranking: Ranking, current: Boundary, t_now: float,
              deadline: float | None = None) -> _Join | None:
        """Pieces from state ``current`` (each (1, 7)) at log time ``t_now`` into the nearest
        candidate that can be joined: in the ranking's order (at most ``max_candidates``), a dense
        check of the candidate from t*, then a Ruckig transition per scale until one holds every
        row at 1 kHz. None when nothing is feasible; :class:`OutOfTime` past ``deadline``."""
        cfg = self.config
        T = self.horizon
        tries = 0
        for k in range(min(len(ranking.rows), cfg.max_candidates)):
            dist = float(ranking.dist[k])
            if not math.isfinite(dist):
                break  # ranked last: no time before its release to join it
            i, t_star = int(ranking.rows[k]), float(ranking.t_star[k])
            z = cands.z[i:i + 1]
            if deadline is not None:  # the dense check of [t*, T] must end before the deadline
                states = (T - t_star) * CONTROL_RATE_HZ
                check_deadline(deadline - 1e-6 * cfg.transitions.check_us_per_state * states,
                               "checking a candidate")
            if not self.verify(z, cands.theta, t_from=t_star):
                continue
            release = float(cands.eta[i])
            end = self._plan_state(z, t_star, cands.theta)
            at_rest = float(current.dq.abs().max()) == 0.0 and float(current.ddq.abs().max()) == 0.0
            if t_star == 0.0 and at_rest and float((end.q - current.q).abs().max()) == 0.0:
                whole = Piece("plan", t_now, t_now + T, z=z, theta=cands.theta)
                return _Join([whole], t_now + release, i, tries)
            tr, n_tried = transition_into(current, end, self.limits, cfg.transitions, deadline)
            tries += n_tried
            if tr is not None:
                t1 = t_now + tr.duration
                pieces = [Piece("transition", t_now, t1, transition=tr),
                          Piece("plan", t1, t1 + (T - t_star), z=z, theta=cands.theta, offset=t_star)]
                return _Join(pieces, t1 + (release - t_star), i, tries)
        return None

    # ---- the user's verbs -----------------------------------------------------------
    def plan(self, tau: torch.Tensor, n: int = 100, seed: int = 0, q_current: torch.Tensor | None = None,
             generator: torch.Generator | None = None, release_lead: float | None = None) -> ExecutedThrow:
        """Plan a throw at ``tau: (3,)`` [m] from n candidates (``seed`` or ``generator``).

        Without ``q_current``: the kept candidate with the widest estimated release window (ties:
        the smallest predicted error), from its t = 0 (the robot must first be moved, at rest, to
        its first configuration, ``ExecutedThrow.q[0]``). With ``q_current: (7,)`` [rad] (the
        robot at rest there): the nearest rule, joined by a transition, so the throw starts
        exactly at q_current. ``release_lead`` [s] (default ``PlannerConfig.release_lead``): the
        gripper's latency; the throw's ``open_command_time`` is its release time minus it.
        Raises :class:`BadInput` and :class:`NoFeasiblePlan`.
        """
        g = _generator(seed, generator)
        n = _count(n)
        self._check_target(tau)
        lead = self.config.release_lead if release_lead is None else release_lead
        if isinstance(lead, bool) or not isinstance(lead, (int, float)) or not 0.0 <= lead < math.inf:
            raise BadInput(f"release lead = {lead!r} s; accepted: a finite number >= 0")
        seed_ = None if generator is not None else seed
        if q_current is not None:
            schedule = self._plan(tau, n, g, check_q_current(q_current))
            return self._execute(self._with_lead(schedule, lead), seed_)
        # From rest at the plan's own start: the executed trajectory is the candidate itself, so its
        # float64 1 kHz check is the dense check, one pass; a candidate that fails it gives way to
        # the next in the ranking.
        t0 = time.perf_counter()
        c = self.candidates(tau, n, g)
        if len(c) == 0:
            raise NoFeasiblePlan(f"none of {n} candidates passed rejection sampling", n)
        order = self._ranking(c)
        ms = 1e3 * (time.perf_counter() - t0)
        for i in order.tolist():
            z, release = c.z[i:i + 1], float(c.eta[i])
            whole = Piece("plan", 0.0, self.horizon, z=z, theta=c.theta)
            active = ActivePlan(0.0, tau, z, c.theta, release, release)
            schedule = self._with_lead(Schedule(tau, [whole], release, n, len(c), ms, plans=[active],
                                                phases={**c.ms, "rank": ms - sum(c.ms.values())}), lead)
            try:
                return self._execute(schedule, seed_)
            except NoFeasiblePlan:
                continue
        raise NoFeasiblePlan(f"{len(c)} of {n} candidates passed the 100-point check, none the 1 kHz one", n)

    @staticmethod
    def _with_lead(schedule: Schedule, lead: float) -> Schedule:
        """``schedule`` with the gripper's lead; :class:`BadInput` when its open command would come
        before the throw starts."""
        schedule = dataclasses.replace(schedule, release_lead=float(lead))
        if schedule.open_command_time < 0.0:
            raise BadInput(f"release lead {1e3 * lead:g} ms is longer than the plan's release time "
                           f"{schedule.release_time:.3f} s: the gripper would have to be commanded before "
                           "the throw starts; accepted: a lead shorter than the release time")
        return schedule

    def _ranking(self, c: Candidates) -> torch.Tensor:
        """Rows of ``c`` in the order they are tried: the widest estimated window first
        (``prefer_wide_windows``), ties (and without it, all) by predicted error."""
        order = torch.argsort(c.error)
        if self.config.prefer_wide_windows and c.window_est is not None:
            order = order[torch.argsort(-c.window_est[order], stable=True)]
        return order

    def _check_target(self, tau: torch.Tensor) -> None:
        try:
            tt.TaskSpace().check(tau)
        except ValueError as exc:
            raise BadInput(f"target: {exc}") from None

    def _plan(self, tau: torch.Tensor, n: int, g: torch.Generator, q_current: torch.Tensor) -> Schedule:
        """The schedule from ``q_current: (7,)`` at rest into the nearest candidate (the nearest rule)."""
        t0 = time.perf_counter()
        cands = self.candidates(tau, n, g)
        if len(cands) == 0:
            raise NoFeasiblePlan(f"none of {n} candidates passed rejection sampling", n)
        q_c = q_current.to(torch.float64).reshape(1, 7)
        rest = Boundary(q_c, torch.zeros_like(q_c), torch.zeros_like(q_c))
        ranking = nearest_rule(cands, self.t, q_c[0], self.config.lead)
        joined = self._join(cands, ranking, rest, 0.0)
        if joined is None:
            raise NoFeasiblePlan(f"{len(cands)} candidates passed rejection sampling, but no feasible "
                                 f"transition from q_current into the nearest {self.config.max_candidates} "
                                 "was found", n)
        ms = 1e3 * (time.perf_counter() - t0)
        i = joined.row
        z, eta = cands.z[i:i + 1], float(cands.eta[i])
        records = [ActivePlan(pc.t0, tau, z, cands.theta, joined.release_time, eta) for pc in joined.pieces]
        return Schedule(tau, joined.pieces, joined.release_time, n, len(cands), ms, plans=records)

    def retarget(self, throw: ExecutedThrow, tau2: torch.Tensor, at: float, n: int = 100, seed: int = 0,
                 generator: torch.Generator | None = None, budget_ms: float | None = None) -> ExecutedThrow:
        """Follow ``throw`` until log time ``at`` [s] (rounded to 1 ms), then switch to a plan for
        ``tau2: (3,)`` [m], drawing n candidates from ``seed`` (or ``generator``).

        The call is bounded by ``budget_ms`` (default ``PlannerConfig.budget_ms``). When the
        budget runs out, when nothing is feasible, or when ``at`` is past the last safe switch
        point, the returned throw executes ``throw``'s trajectory, with one more :class:`Replan`
        saying why (``ok`` False). ``at`` outside (0, release) is :class:`BadInput`.
        """
        self._require_executed(throw)
        g = _generator(seed, generator)
        n = _count(n)
        self._check_target(tau2)
        if not (isinstance(at, (int, float)) and 0.0 < at < throw.release_time):
            raise BadInput(f"at must lie in (0, {throw.release_time:.3f}) s, before the current plan's "
                           f"release; got {at}")
        budget = self.config.budget_ms if budget_ms is None else budget_ms
        schedule = self._retarget(throw.schedule, tau2, on_grid(at), n, g, budget)
        return self._execute(schedule, None if generator is not None else seed, previous=throw)

    def _retarget(self, schedule: Schedule, tau2: torch.Tensor, at: float, n: int, g: torch.Generator,
                  budget_ms: float, trigger: float | None = None) -> Schedule:
        start = time.perf_counter()
        deadline = start + budget_ms / 1e3
        trigger = at if trigger is None else trigger
        target_ = [float(x) for x in tau2]
        safe = schedule.last_safe_switch(self.config.safe_switch_margin)

        def kept(reason: str) -> Schedule:
            ms = 1e3 * (time.perf_counter() - start)
            failed = Replan(trigger, at, target_, ms, False, reason)
            return dataclasses.replace(schedule, replans=[*schedule.replans, failed])

        if schedule.release_lead > 0.0 and at > schedule.open_command_time - 1e-9:
            return kept(f"the gripper's open command goes out at {schedule.open_command_time:.3f} s "
                        f"({1e3 * schedule.release_lead:g} ms before the release), before the switch at "
                        f"{at:.3f} s: the release can no longer change")
        if at > safe + 1e-9:
            return kept(f"the switch at {at:.3f} s would come after the last safe switch point "
                        f"{safe:.3f} s ({self.config.safe_switch_margin} s before the release)")
        current = self._state_at(schedule, at)
        try:
            cands = self.candidates(tau2, n, g, deadline)
            if len(cands) == 0:
                return kept(f"none of {n} candidates for the new target passed rejection sampling")
            # the new release must come later than the gripper's lead after the switch
            ranking = nearest_rule(cands, self.t, current.q[0], max(self.config.lead, schedule.release_lead))
            joined = self._join(cands, ranking, current, at, deadline)
        except OutOfTime as exc:
            return kept(f"out of time ({budget_ms:.0f} ms budget): {exc}")
        if joined is None:
            return kept(f"no feasible transition into the nearest {self.config.max_candidates} of "
                        f"{len(cands)} candidates")
        ms = 1e3 * (time.perf_counter() - start)
        i = joined.row
        z, eta = cands.z[i:i + 1], float(cands.eta[i])
        before = [dataclasses.replace(pc, t1=min(pc.t1, at)) for pc in schedule.pieces if pc.t0 < at]
        pieces = before + joined.pieces
        records = [pl for pl in schedule.plans if pl.stamp < at] + [
            ActivePlan(pc.t0, tau2, z, cands.theta, joined.release_time, eta) for pc in joined.pieces]
        return Schedule(tau2, pieces, joined.release_time, n, len(cands), schedule.plan_ms, plans=records,
                        replans=[*schedule.replans, Replan(trigger, at, target_, ms, True)],
                        release_lead=schedule.release_lead)

    def track(self, throw: ExecutedThrow, reports: list, n: int = 100, seed: int = 0,
              generator: torch.Generator | None = None, budget_ms: float | None = None) -> ExecutedThrow:
        """Follow a moving box: ``reports`` is a list of (t [s], tau (3,) [m]) in time order.

        A report known at trigger time t_r (at most one trigger per ``switch_delay``; the latest
        report known then wins) re-targets with a switch at t_r + ``switch_delay`` from the state
        the executed trajectory has then. Each replan is bounded by ``budget_ms`` (default: the
        smaller of ``PlannerConfig.budget_ms`` and ``switch_delay``, so a plan is ready by its
        switch). Reports that leave the target unchanged trigger nothing. Once the next switch
        would fall after the last safe switch point, later reports are ignored. The replans
        draw from one generator, seeded by ``seed``.
        """
        self._require_executed(throw)
        g = _generator(seed, generator)
        n = _count(n)
        cfg = self.config
        budget = min(cfg.budget_ms, 1e3 * cfg.switch_delay) if budget_ms is None else budget_ms
        schedule = throw.schedule
        last_trigger, k = -math.inf, 0
        while k < len(reports):
            t_trig = on_grid(max(reports[k][0], last_trigger + cfg.switch_delay))
            while k + 1 < len(reports) and reports[k + 1][0] <= t_trig + 1e-9:
                k += 1  # the latest report known at the trigger
            tau = reports[k][1]
            k += 1
            if float((tau - schedule.tau).abs().max()) < 1e-9:
                continue
            self._check_target(tau)
            t_switch = on_grid(t_trig + cfg.switch_delay)
            if schedule.release_lead > 0.0 and t_switch > schedule.open_command_time - 1e-9:
                schedule = self._retarget(schedule, tau, t_switch, n, g, budget, trigger=t_trig)  # kept: why
                break
            if t_switch > schedule.last_safe_switch(cfg.safe_switch_margin) + 1e-9:
                break
            schedule = self._retarget(schedule, tau, t_switch, n, g, budget, trigger=t_trig)
            last_trigger = t_trig
        return self._execute(schedule, None if generator is not None else seed, previous=throw)

    def kernel_names(self) -> dict:
        """Which kernels this planner runs: ``{"rejection_check": "aot" | "compiled" | "eager",
        "executed_check": "aot" | "eager"}`` (what every answer reports)."""
        aot = self.kernels is not None
        return {"rejection_check": "aot" if aot else "compiled" if self.config.compiled else "eager",
                "executed_check": "aot" if aot else "eager"}

    def warm_up(self) -> None:
        """One planning and one re-targeting call on a fixed target: the first answer is not the slowest."""
        tau = target(1.5, 0.1)
        try:
            throw = self.plan(tau, 100, seed=12345)
            self.retarget(throw, tau, on_grid(0.5 * throw.release_time), 100, seed=12346)
        except NoFeasiblePlan:
            pass

    @staticmethod
    def _require_executed(throw) -> None:
        if not isinstance(throw, ExecutedThrow):
            raise TypeError(f"expected the ExecutedThrow of an earlier plan, got {type(throw).__name__}")
