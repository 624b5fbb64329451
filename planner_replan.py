"""Re-planning: the nearest rule, joining a candidate from a moving state by a Ruckig transition,
re-targeting a throw under a time budget, and tracking a box that keeps moving.

Part of the online planner (``planner.py`` is the one entry point; paper Sec. IV-C). Each step
returns a :class:`planner_timeline.Schedule`; the planner hands it to the float64 check
(``planner_check.py``), which alone makes the executed throw.

- The nearest rule: (i*, t*) = argmin_{i, t < eta_i} |q_c - q_i(t)| over the kept candidates
  (:func:`nearest_switch`, :func:`nearest_rule`).
- Joining (:meth:`Replanner.join`): in that order, the candidate's constraint rows on the check grid
  (evaluated as the ranking reaches it, so that only the candidates tried are checked), then a
  jerk-limited transition from the current state into it (``transitions.transition_into``:
  Ruckig, slower in turn, until one holds every constraint row of the robot at 1 kHz).
- Re-targeting (:meth:`Replanner.retarget`): follow the current throw until a switch time and join
  a plan for the new target there, bounded by a deadline checked before every step, the float64
  check of the new executed throw included (a joined candidate that fails it gives way to the
  next); when the budget runs out, or nothing is feasible, the current plan is kept and the
  replan record says why.
- Tracking (:meth:`Replanner.track`): each box report re-targets, at most one per
  ``switch_delay``, switching ``switch_delay`` after it.

Units rad, s, m; states float64, (1, 7) per boundary; log time from the executed trajectory's t = 0.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator

import torch

import robot
import transitions
from planner_sampling import RejectionSampler
from planner_timeline import Piece, PlanTrajectories, Schedule
from planner_types import (ActivePlan, Candidates, NoFeasiblePlan, PlannerConfig, Replan, Screened,
                           check_target, on_grid)
from transitions import CONTROL_RATE_HZ, Boundary, OutOfTime, check_deadline

# The float64 check of a re-targeted schedule: (schedule, deadline, the checked throw it replans
# from, or None for the call's own) -> its checked throw, or NoFeasiblePlan when a sample breaks a
# row, or OutOfTime when it would end past the deadline.
Check = Callable[[Schedule, float, object], object]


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
    """Candidates in the nearest rule's order: rows of :class:`planner_types.Candidates`, distance, t*."""

    rows: torch.Tensor  # (K,) long
    dist: torch.Tensor  # (K,) [rad], ascending (inf: no admissible t*)
    t_star: torch.Tensor  # (K,) [s] plan time of the switch into each


def nearest_rule(cands: Candidates | Screened, t: torch.Tensor, q_c: torch.Tensor, lead: float) -> Ranking:
    """Rank ``cands`` (their positions ``q`` on the grid ``t: (L,)``) by their distance to ``q_c: (7,)``;
    equal distances by the wider estimated release window."""
    dist, j = nearest_switch(q_c, cands.q, t, cands.eta, lead)
    order = torch.arange(len(dist))
    if cands.window_est is not None:
        order = torch.argsort(-cands.window_est, stable=True)
    order = order[torch.argsort(dist[order], stable=True)]
    # t* on the 1 kHz grid, so that the joined plan's samples are the 1 kHz samples of its own trajectory
    t_star = torch.round(t[j[order]].double() * CONTROL_RATE_HZ) / CONTROL_RATE_HZ
    return Ranking(rows=order, dist=dist[order], t_star=t_star)


@dataclasses.dataclass
class Join:
    """The pieces from a given state into one candidate, and which one."""

    pieces: list  # of planner_timeline.Piece
    release_time: float  # [s] log time of the candidate's release
    row: int  # its row in the candidates
    tries: int  # Ruckig transitions computed and checked


@dataclasses.dataclass
class Tally:
    """What :meth:`Replanner.joins` has looked at so far, in the ranking's order."""

    checked: int = 0  # candidates the ranking reached whose constraint rows were evaluated
    kept: int = 0  # of them, those whose rows all held (the ones a join is tried for)
    unjoinable: bool = False  # the ranking ended at candidates that release too soon to be joined


class Replanner:
    """Joins, re-targets and tracks for one robot.

    ``sampler``: the rejection sampler (candidates and their dense check); ``plans``: the float64
    trajectories; ``limits``: the margined limits every transition holds at 1 kHz;
    ``description``: the robot (its arm model for the rows Ruckig does not model).
    """

    def __init__(self, sampler: RejectionSampler, plans: PlanTrajectories, limits: robot.Limits,
                 description: robot.RobotDescription, config: PlannerConfig):
        self.sampler = sampler
        self.plans = plans
        self.limits = limits
        self.robot = description
        self.config = config
        # the float64 report of the robot's margined limits, compiled, when loaded. Not the executed
        # check's float32 pass with its guard: a Ruckig transition is time-optimal, so its rate rows
        # reach their limits and the guard would run both passes. A transition that holds keeps what
        # it found at each sample, which the executed check then takes (``ThrowCheck._report``)
        k = sampler.kernels
        self._report64 = None if k is None else k.report64

    def joins(self, cands: Candidates | Screened, ranking: Ranking, current: Boundary, t_now: float,
              deadline: float | None = None, tally: Tally | None = None) -> Iterator[Join]:
        """Pieces from state ``current`` (each (1, 7)) at log time ``t_now`` into each candidate that
        can be joined, in the ranking's order (at most ``max_candidates`` kept ones tried): a Ruckig
        transition per scale until one holds every row at 1 kHz (the joined plan's own samples
        from t* are the caller's float64 check). ``cands``: kept by rejection sampling
        (:class:`planner_types.Candidates`), or
        on target (:class:`planner_types.Screened`), whose rows are then checked here, one by one in
        the ranking's order, a candidate whose rows break being passed over; ``tally`` counts them.
        :class:`transitions.OutOfTime` past ``deadline``."""
        cfg = self.config
        T = self.plans.horizon
        tally = Tally() if tally is None else tally
        lazy = isinstance(cands, Screened)
        tries = 0
        joinable = ranking.rows[torch.isfinite(ranking.dist)].tolist()  # ranked first
        verdicts = self.sampler.in_order(cands, joinable, deadline) if lazy else None
        for k in range(len(ranking.rows)):
            if tally.kept >= cfg.max_candidates:
                return
            dist = float(ranking.dist[k])
            if not math.isfinite(dist):
                tally.unjoinable = True
                return  # ranked last: no time before its release to join it
            i, t_star = int(ranking.rows[k]), float(ranking.t_star[k])
            tally.checked += 1  # kept candidates had their rows evaluated before; the others here
            if lazy:
                j, held = next(verdicts)
                assert j == i
                if not held:
                    continue
            tally.kept += 1
            z = cands.z[i:i + 1]
            # no dense check of the candidate here: the caller's float64 1 kHz check of the joined
            # schedule covers [t*, T] (1.5 % of kept Panda candidates fail it; they cost a transition)
            release = float(cands.eta[i])
            # the state joined into, its jerk included: the transition's report takes it as one more
            # column, for the executed check (``transitions.transition_ok``)
            into = self.plans.plan_states(z, t_star, cands.theta, eta=cands.eta[i:i + 1])
            end = Boundary(into.q[:, 0], into.dq[:, 0], into.ddq[:, 0])
            at_rest = float(current.dq.abs().max()) == 0.0 and float(current.ddq.abs().max()) == 0.0
            if t_star == 0.0 and at_rest and float((end.q - current.q).abs().max()) == 0.0:
                whole = Piece("plan", t_now, t_now + T, z=z, theta=cands.theta)
                yield Join([whole], t_now + release, i, tries)
                continue
            tr, n_tried = transitions.transition_into(current, end, self.limits, self.robot.model,
                                                      cfg.transitions, deadline, report=self._report64,
                                                      handover=into)
            tries += n_tried
            if tr is not None:
                t1 = t_now + tr.duration
                pieces = [Piece("transition", t_now, t1, transition=tr),
                          Piece("plan", t1, t1 + (T - t_star), z=z, theta=cands.theta, offset=t_star)]
                yield Join(pieces, t1 + (release - t_star), i, tries)

    def join(self, cands: Candidates | Screened, ranking: Ranking, current: Boundary, t_now: float,
             deadline: float | None = None, tally: Tally | None = None) -> Join | None:
        """The first of :meth:`joins`, or None when nothing can be joined."""
        return next(self.joins(cands, ranking, current, t_now, deadline, tally), None)

    def on_target(self, tau: torch.Tensor, n: int, g: torch.Generator,
                  deadline: float | None = None) -> Screened:
        """n candidates for ``tau: (3,)`` screened for their landing, with their positions on the check
        grid for the nearest rule; their rows are checked as :meth:`joins` reaches them. Their windows
        are not estimated: the nearest rule orders by distance, a window only breaking exact ties
        (which continuous distances do not have)."""
        s = self.sampler.screen(tau, n, g, deadline, windows=False)
        return self.sampler.with_positions(s) if len(s) else s

    @staticmethod
    def none_kept(n: int, s: Screened, tally: Tally) -> str:
        """Why no candidate could be tried, or an empty string when one was kept."""
        if tally.kept:
            return ""
        if tally.unjoinable:
            return (f"none of {n} candidates can be joined: the rest of the {len(s)} on target release too "
                    f"soon after the switch" + (f" (the rows of the {tally.checked} before them broken)"
                                                if tally.checked else ""))
        return (f"none of {n} candidates passed rejection sampling ({len(s)} on target"
                + (f", the rows of all {tally.checked} checked broken)" if tally.checked else ")"))

    def from_rest(self, tau: torch.Tensor, n: int, g: torch.Generator, q_current: torch.Tensor,
                  check: Callable[[Schedule], object]) -> object:
        """The checked throw from ``q_current: (7,)`` at rest into the nearest candidate (the nearest
        rule): ``check(schedule)`` (the float64 check: the checked throw, or
        :class:`planner_types.NoFeasiblePlan`) of each joined candidate in turn, until one passes."""
        t0 = time.perf_counter()
        s = self.on_target(tau, n, g)
        if len(s) == 0:
            raise NoFeasiblePlan(f"none of {n} candidates passed rejection sampling ({s.miss()})", n)
        q_c = q_current.to(torch.float64).reshape(1, self.robot.dof)
        rest = Boundary(q_c, torch.zeros_like(q_c), torch.zeros_like(q_c))
        ranking = nearest_rule(s, self.sampler.t, q_c[0], self.config.lead)
        tally, failed = Tally(), 0
        for joined in self.joins(s, ranking, rest, 0.0, tally=tally):
            ms = 1e3 * (time.perf_counter() - t0)
            i = joined.row
            z, eta = s.z[i:i + 1], float(s.eta[i])
            records = [ActivePlan(pc.t0, tau, z, s.theta, joined.release_time, eta) for pc in joined.pieces]
            try:
                return check(Schedule(tau, joined.pieces, joined.release_time, n, tally.checked, tally.kept,
                                      ms, plans=records))
            except NoFeasiblePlan:
                failed += 1
        why = f" ({failed} joined but failed the float64 1 kHz check)" if failed else ""
        raise NoFeasiblePlan(self.none_kept(n, s, tally) or (
            f"{tally.kept} candidates passed rejection sampling, but no feasible transition from "
            f"q_current into the nearest {self.config.max_candidates} was found{why}"), n)

    def retarget(self, schedule: Schedule, tau2: torch.Tensor, at: float, n: int, g: torch.Generator,
                 budget_ms: float, check: Check, trigger: float | None = None,
                 start: float | None = None,
                 previous: object | None = None) -> tuple[Schedule, object | None]:
        """``schedule`` followed until log time ``at`` [s] (on the 1 kHz grid), then joined into a plan
        for ``tau2: (3,)`` [m] from n candidates, the whole within ``budget_ms`` from ``start`` (a
        ``time.perf_counter()`` time; default now): sampling, rejection, joining and ``check``, the
        float64 check of the new executed throw (``check(schedule, deadline)``: the checked throw,
        :class:`planner_types.NoFeasiblePlan`, or :class:`transitions.OutOfTime` when it would end
        past the deadline). A joined candidate that fails it gives way to the next. Returns
        ``(new schedule, its checked throw)``, its Replan's ``ms`` the whole call, or ``(schedule
        with one more failed Replan saying why, None)``: the current plan is kept.
        ``trigger``: the log time of the report it answers (default ``at``); ``previous``: the checked
        throw of ``schedule``, handed to ``check`` (None: the call's own)."""
        start = time.perf_counter() if start is None else start
        deadline = start + budget_ms / 1e3
        trigger = at if trigger is None else trigger
        target_ = [float(x) for x in tau2]
        safe = schedule.last_safe_switch(self.config.safe_switch_margin)

        def kept(reason: str) -> tuple[Schedule, None]:
            ms = 1e3 * (time.perf_counter() - start)
            failed = Replan(trigger, at, target_, ms, False, reason)
            return dataclasses.replace(schedule, replans=[*schedule.replans, failed]), None

        if schedule.release_lead > 0.0 and at > schedule.open_command_time - 1e-9:
            return kept(f"the gripper's open command goes out at {schedule.open_command_time:.3f} s "
                        f"({1e3 * schedule.release_lead:g} ms before the release), before the switch at "
                        f"{at:.3f} s: the release can no longer change")
        if at > safe + 1e-9:
            return kept(f"the switch at {at:.3f} s would come after the last safe switch point "
                        f"{safe:.3f} s ({self.config.safe_switch_margin} s before the release)")
        failed_checks = 0
        tally, cands = Tally(), None
        try:
            check_deadline(deadline, "sampling")
            current = self.plans.state_at(schedule, at)
            cands = self.on_target(tau2, n, g, deadline)
            if len(cands) == 0:
                return kept(f"none of {n} candidates for the new target passed rejection sampling "
                            f"({cands.miss()})")
            # the new release must come later than the gripper's lead after the switch
            ranking = nearest_rule(cands, self.sampler.t, current.q[0],
                                   max(self.config.lead, schedule.release_lead))
            before = [dataclasses.replace(pc, t1=min(pc.t1, at)) for pc in schedule.pieces if pc.t0 < at]
            for joined in self.joins(cands, ranking, current, at, deadline, tally):
                i = joined.row
                z, eta = cands.z[i:i + 1], float(cands.eta[i])
                records = [pl for pl in schedule.plans if pl.stamp < at] + [
                    ActivePlan(pc.t0, tau2, z, cands.theta, joined.release_time, eta) for pc in joined.pieces]
                new = Schedule(tau2, before + joined.pieces, joined.release_time, n, tally.checked,
                               tally.kept, schedule.plan_ms, plans=records, replans=list(schedule.replans),
                               release_lead=schedule.release_lead)
                try:
                    checked = check(new, deadline, previous)
                except NoFeasiblePlan:
                    failed_checks += 1
                    continue
                ms = 1e3 * (time.perf_counter() - start)  # the whole call, its float64 check included
                done = Replan(trigger, at, target_, ms, True)
                return dataclasses.replace(new, replans=[*schedule.replans, done]), checked
        except OutOfTime as exc:
            return kept(f"out of time ({budget_ms:.0f} ms budget, the float64 check included): {exc}")
        if not tally.kept:
            why = self.none_kept(n, cands, tally)
            return kept(why.replace("candidates", "candidates for the new target", 1))
        failed = f" ({failed_checks} joined but failed the float64 1 kHz check)" if failed_checks else ""
        return kept(f"no feasible transition into the nearest {tally.kept} kept candidates ({tally.checked} "
                    f"checked){failed}")

    def track(self, schedule: Schedule, reports: list, n: int, g: torch.Generator,
              budget_ms: float, check: Check) -> tuple[Schedule, object | None]:
        """``schedule`` re-targeted at the box ``reports`` (a list of (t [s], tau (3,) [m]) in time
        order): a report known at trigger time t_r (at most one trigger per ``switch_delay``; the
        latest report known then wins) re-targets with a switch at t_r + ``switch_delay``, each
        within ``budget_ms``, its float64 check included (:meth:`retarget`). Reports that leave the
        target unchanged trigger nothing; once the next switch would fall after the last safe
        switch point, later reports are ignored. Returns the final schedule and the checked throw
        of its pieces (None: still those of the given ``schedule``)."""
        cfg = self.config
        last_trigger, k = -math.inf, 0
        checked = None
        while k < len(reports):
            t_trig = on_grid(max(reports[k][0], last_trigger + cfg.switch_delay))
            while k + 1 < len(reports) and reports[k + 1][0] <= t_trig + 1e-9:
                k += 1  # the latest report known at the trigger
            tau = reports[k][1]
            k += 1
            if float((tau - schedule.tau).abs().max()) < 1e-9:
                continue
            check_target(tau, space=self.robot.task_space)
            t_switch = on_grid(t_trig + cfg.switch_delay)
            if schedule.release_lead > 0.0 and t_switch > schedule.open_command_time - 1e-9:
                # kept, saying why
                schedule, _ = self.retarget(schedule, tau, t_switch, n, g, budget_ms, check, trigger=t_trig,
                                            previous=checked)
                break
            if t_switch > schedule.last_safe_switch(cfg.safe_switch_margin) + 1e-9:
                break
            schedule, new = self.retarget(schedule, tau, t_switch, n, g, budget_ms, check, trigger=t_trig,
                                          previous=checked)
            checked = new if new is not None else checked
            last_trigger = t_trig
        return schedule, checked
