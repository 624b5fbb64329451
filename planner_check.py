"""The float64 check of a throw at 1 kHz, and :class:`ExecutedThrow`, which only that check makes.

Part of the online planner (``planner.py`` is the one entry point; paper Sec. IV-C). Every verb
of the planner ends here: the schedule's pieces (plans and transitions, ``planner_timeline.py``)
are evaluated in float64 on the 1 kHz control grid and checked, in one pass of FK, RNEA and
capsules (``throw_task.state_report``), against every margined constraint row of the robot at
every sample. The pass runs in float32 over those float64 states: its rows are within 2.4e-6 of
the float64 pass's (measured on shipped throws; ``tests/test_plan.py`` bounds them on extreme
states), and the states with a row within :data:`REPORT32_GUARD` of its limit go through the
float64 pass, which decides them, as do every transition's (time-optimal, at its rate limits):
the verdict is the float64 one at 55-65 % of its cost (``docs/NOTES.md`` section 20). The states the
float32 pass decides have their positions in float64 and their derivatives summed in float32
(``dmmp.FactoredBasisCache``), which moves their rows by up to 5e-6 more; the float64 pass decodes
the derivatives of the plan states it takes in float64. A schedule that
breaks a row is :class:`planner_types.NoFeasiblePlan`; one that holds becomes an
:class:`ExecutedThrow` with the float64 predicted landing and release window of each of its
plans (``planner_windows.Landings``). Only :meth:`ThrowCheck.execute` holds the key that
constructs one, so a log (``logwriter.write_plan_log``) can hold nothing else.

A re-target's schedule follows the throw it replans from until its switch: those samples are
what the robot has been sent, and that throw's check has held them. The check takes them from it
as they are, bit for bit, with their per-state results (:class:`PerState`), and evaluates only the
samples from the switch on (:meth:`ThrowCheck.shared_samples`); the verdict, margins, torques and
peak TCP speed are those of the whole trajectory (``tests/test_plan.py`` compares them with a check
of every sample).

The throw also says whether the robot's stock arm would accept it: the peak TCP speed over its
float64 1 kHz samples against ``RobotDescription.stock_tcp_speed`` (the stock Panda's controller
aborts above about 2 m/s, while the paper's limit is 3.4 m/s at the wrist).

Units rad, rad/s, rad/s^2, rad/s^3, N m, m/s; log time from the executed trajectory's t = 0.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
import types

import numpy as np
import torch

import robot
import throw_task as tt
from planner_timeline import PlanTrajectories, Schedule, owned_samples
from planner_types import NoFeasiblePlan, PlannerConfig
from planner_windows import Landings
from transitions import CONTROL_RATE_HZ, check_deadline

_CHECKED = object()  # only ThrowCheck.execute holds it: the one way to make an ExecutedThrow
CHECK_HISTORY = 20  # checks whose cost per state bounds the next one's (ThrowCheck.expected_ms)
# ... at this quantile of them: their largest doubled the estimate beside another job (40 ms expected
# for checks that took 18-22 ms), and a check that overruns its estimate overruns the budget by that
CHECK_QUANTILE = 0.9
# A state's float32 rows must lie this far below 0 (inside their limits) for the float32 pass to
# decide it; else the float64 pass does. 13x the largest float32 error measured: 2.4e-6 of the pass
# and 5e-6 of the derivatives summed in float32.
REPORT32_GUARD = 1e-4


@dataclasses.dataclass(frozen=True)
class PerState:
    """What the 1 kHz check found at each of a throw's L samples, float64: ``worst (L,)`` its worst
    margined row, ``nominal (L, n_cat)`` its worst nominal row per category, ``tcp_speed (L,)``
    [m/s]. A re-target from the throw takes these for the samples it shares with it."""

    worst: torch.Tensor
    nominal: torch.Tensor
    tcp_speed: torch.Tensor

    def head(self, n: int) -> "PerState":
        """The first ``n`` samples'."""
        return PerState(self.worst[:n], self.nominal[:n], self.tcp_speed[:n])

    @staticmethod
    def cat(parts: list) -> "PerState":
        """``parts`` one after the other in time."""
        fields = ("worst", "nominal", "tcp_speed")
        return PerState(*(torch.cat([getattr(p, f) for p in parts]) for f in fields))


class ExecutedThrow:
    """A throw as the robot executes it, checked at 1 kHz in float64. Made only by the planner's check.

    - ``robot``: the :class:`robot.RobotDescription` it was planned and checked for;
    - ``t: (L,) [s]`` the 1 kHz grid from 0 to the end (at rest at both ends);
    - ``q, dq, ddq, dddq: (L, 7)`` [rad, rad/s, rad/s^2, rad/s^3] float64 numpy arrays, read-only
      (``q``, what the robot is sent, summed in float64; a plan's derivatives where the float32 pass
      decided, summed in float32: within 5e-6 of each one's largest value);
    - ``schedule``: its pieces, plans and replans; ``predictions``: one
      :class:`planner_types.LandingPrediction` per plan of ``schedule.plans``, float64;
    - ``effort: (L, 7)`` [N m] the rigid-body torques (RNEA, no friction) of every sample, and
      ``margins``: category -> its worst row against the nominal limits, both from the same
      pass as the verdict (``throw_task.state_report``; float32 over the float64 states, float64
      on transitions and where a row comes within ``REPORT32_GUARD`` of its limit);
    - ``worst_row``: the largest of the robot's margined constraint rows over every sample (<= 0);
    - ``check_ms``: the wall time of the float64 trajectory and its check; ``seeds``: the seed of
      each call that made it, in order (None for a call given a generator); ``window_margin``:
      the margin [m] of the release windows in ``predictions``; ``per_state``: the check's
      :class:`PerState` (always given by the check).
    """

    __slots__ = ("robot", "schedule", "t", "q", "dq", "ddq", "dddq", "effort", "margins", "predictions",
                 "worst_row", "check_ms", "seeds", "window_margin", "_per_state")

    def __init__(self, description: robot.RobotDescription, schedule: Schedule, t: np.ndarray, states: tuple,
                 effort: np.ndarray, margins: dict, predictions: tuple, worst_row: float, check_ms: float,
                 seeds: tuple, window_margin: float, *, key: object = None,
                 per_state: PerState | None = None):
        if key is not _CHECKED:
            raise TypeError("an ExecutedThrow is made only by the planner's 1 kHz check "
                            "(Planner.plan, .retarget or .track)")
        self.robot = description
        self.schedule = schedule
        # C order whatever the states' layout (a plan from rest's are time-last views), copied only
        # where needed: the check hands over arrays nothing else holds, and an adopted throw's are
        # already read-only
        arrays = [np.array(x, dtype=np.float64, order="C", copy=None) for x in (t, *states, effort)]
        for a in arrays:
            a.flags.writeable = False
        self.t, self.q, self.dq, self.ddq, self.dddq, self.effort = arrays
        self.margins = types.MappingProxyType({str(k): float(v) for k, v in margins.items()})
        self.predictions = tuple(predictions)
        self.worst_row = float(worst_row)
        self.check_ms = float(check_ms)
        self.seeds = tuple(seeds)
        self.window_margin = float(window_margin)  # [m] the release windows' margin
        # the check's own per-state results (the peak TCP speed's among them), so that a re-target
        # from this throw checks only its new part
        self._per_state = per_state

    # the schedule's facts, read through
    @property
    def tau(self) -> torch.Tensor:
        """(3,) [m] the target of the executed plan."""
        return self.schedule.tau

    @property
    def release_time(self) -> float:
        """[s] log time of the executed plan's release."""
        return self.schedule.release_time

    @property
    def replans(self) -> list:
        """The :class:`planner_types.Replan` records, in time order."""
        return self.schedule.replans

    @property
    def switch_times(self) -> tuple:
        """[s] log times where one piece hands over to the next."""
        return self.schedule.switch_times

    @property
    def predicted_error(self) -> float:
        """[m] the executed plan's float64 predicted landing error."""
        return self.predictions[-1].error

    @property
    def release_window(self) -> tuple:
        """[s] (early, late) of the executed plan's release window (``ballistics.release_window``)."""
        return self.predictions[-1].window

    @property
    def open_command_time(self) -> float:
        """[s] log time to command the gripper open (``release_time`` - the release lead)."""
        return self.schedule.open_command_time

    @property
    def peak_tcp_speed(self) -> float:
        """[m/s] the largest linear TCP speed over the float64 1 kHz samples (the robot's FK, from the
        check's own pass)."""
        return float(self._per_state.tcp_speed.amax())

    def stock_arm(self) -> dict:
        """Whether the robot's stock arm would accept this throw: ``{"accepts": bool (None where the
        stock bound is unknown), "peak_tcp_speed": m/s, "bound": m/s, "source": str}``."""
        bound = self.robot.stock_tcp_speed
        peak = self.peak_tcp_speed
        return {"accepts": None if bound is None else bool(peak <= bound), "peak_tcp_speed": peak,
                "bound": bound, "source": self.robot.stock_tcp_speed_source}

    def summary(self) -> dict:
        """The JSON fields of ``plan.py --json`` and of a ``--serve`` answer (the log path aside)."""
        s = self.schedule
        out = {"robot": self.robot.name, "robot_fingerprint": self.robot.fingerprint(),
               "target": [float(x) for x in s.tau], "release_time": s.release_time,
               "predicted_error_m": self.predicted_error, "n_sampled": s.n_sampled, "n_checked": s.n_checked,
               "n_kept": s.n_kept, "plan_ms": s.plan_ms, "check_ms": self.check_ms,
               "release_window_ms": [1e3 * w for w in self.release_window],
               "release_window_margin_m": self.window_margin,
               "phases_ms": dict(s.phases),
               "open_command_time": s.open_command_time, "release_lead_ms": 1e3 * s.release_lead,
               "q_start": [float(x) for x in self.q[0]], "duration": float(self.t[-1]),
               "stock_arm": self.stock_arm()}
        if s.replans:
            out.update(switch_times=list(s.switch_times), replan_ms=[r.ms for r in s.replans],
                       replans=[r.to_json() for r in s.replans])
        return out


class ThrowCheck:
    """The 1 kHz float64 check of a robot's schedules.

    ``description``: the robot; ``limits``: the margined limits of the verdict; ``nominal``: the
    limits the margins are reported against (``description.limits``); ``plans``: the float64
    trajectories; ``kernels``: the robot's AOTInductor kernels (``report32``, ``report64``, and
    ``release64`` for the landings and window of each plan), or None (eager).
    """

    def __init__(self, description: robot.RobotDescription, limits: robot.Limits, nominal: robot.Limits,
                 plans: PlanTrajectories, config: PlannerConfig, kernels: object | None = None):
        self.robot = description
        self.limits = limits
        self.nominal = nominal
        self.plans = plans
        self.config = config
        self.kernels = kernels
        self.landings = Landings(plans, description.model, config, limits, kernels)
        # [us] the cost per 1 kHz state of the last checks that ran to the end (the worst of them
        # bounds the next one's start against a deadline)
        self._us_per_state = collections.deque([config.check64_us_per_state], maxlen=CHECK_HISTORY)
        # [ms] and the part of each that does not grow with the states evaluated (the landing and window)
        self._fixed_ms = collections.deque([0.0], maxlen=CHECK_HISTORY)
        self._warm = False

    def _predictions(self, schedule: Schedule, st: object, previous: ExecutedThrow | None) -> tuple:
        """One :class:`planner_types.LandingPrediction` per plan record of ``schedule``. The executed
        plan's is on the executed trajectory ``st`` (its 1 kHz states); a record of the same plan
        (the transition into it) shares it. A record ``previous`` already held keeps the prediction
        it had there (a superseded plan: where its ball would have landed when it was executed);
        any other superseded plan is predicted on its own trajectory."""
        plans = schedule.plans
        last = plans[-1]
        executed = self.landings.predict(last, schedule.pieces, st)
        held = {} if previous is None else {
            id(pl): pr for pl, pr in zip(previous.schedule.plans, previous.predictions)}

        def same_plan(pl: object) -> bool:
            return (pl.z is last.z or torch.equal(pl.z, last.z)) and pl.release_time == last.release_time \
                and pl.theta == last.theta and torch.equal(pl.tau, last.tau)

        out = []
        for pl in plans[:-1]:
            if id(pl) in held:
                out.append(held[id(pl)])
            elif same_plan(pl):
                out.append(executed)
            else:
                out.append(self.landings.predict(pl))
        return (*out, executed)

    def adopt(self, schedule: Schedule, checked: ExecutedThrow, seeds: tuple) -> ExecutedThrow:
        """``checked``'s arrays, verdict and predictions under ``schedule``, whose pieces and plans must
        be ``checked``'s own (a kept plan, or a replan's records updated after its check); no work."""
        if schedule.pieces is not checked.schedule.pieces:
            raise ValueError("adopt: the schedule's pieces are not the checked throw's")
        arrays = (checked.q, checked.dq, checked.ddq, checked.dddq)
        return ExecutedThrow(checked.robot, schedule, checked.t, arrays, checked.effort, checked.margins,
                             checked.predictions, checked.worst_row, checked.check_ms, tuple(seeds),
                             checked.window_margin, key=_CHECKED, per_state=checked._per_state)

    def expected_ms(self, schedule: Schedule, states: int | None = None) -> float:
        """[ms] what the float64 check of ``schedule`` is expected to cost: the 1 kHz states it
        evaluates (``states``; default all of them) at the :data:`CHECK_QUANTILE` of the cost per
        evaluated state of the last :data:`CHECK_HISTORY` checks (``PlannerConfig.check64_us_per_state``
        until one has been measured), plus that quantile of their landing and window part, which
        does not grow with the states evaluated (a planner's first check, which warms its caches,
        is not counted)."""
        def quantile(xs):
            xs = sorted(xs)
            return xs[int(CHECK_QUANTILE * (len(xs) - 1))]

        n = self._states(schedule) if states is None else states
        return 1e-3 * n * quantile(self._us_per_state) + quantile(self._fixed_ms)

    @staticmethod
    def _states(schedule: Schedule) -> int:
        return int(math.floor(schedule.end_time * CONTROL_RATE_HZ + 1e-9)) + 1

    def _report(self, st: object, t: torch.Tensor, schedule: Schedule) -> tuple:
        """(:class:`PerState` of the float64 states ``st`` at the times ``t: (N,)`` [s] of ``schedule``,
        their torques ``(N, 7)`` [N m], ms of the float32 pass, ms of the float64 pass). The states of
        its plan pieces go through the float32 pass; those of a float32 row within
        :data:`REPORT32_GUARD` of its limit, and every state of a transition (time-optimal, so at its
        rate limits), go through the float64 pass, which decides them and gives their torques. Each
        state's rows depend on that state alone. ``PlannerConfig.check_rows32`` False: every state in
        float64. A transition's states that its own check evaluated through the same compiled float64
        report (``transitions.RuckigTransition.checked``) are taken as it found them, and so is the
        plan state it hands over to when that check reported it too (``CheckedSamples.handover``: the
        plan's state at the switch, decoded in float64 once, when the transition was joined); that
        state is written into ``st``, where it differs from the check's own decode of it by rounding
        (about 5e-16 rad) at most.

        With ``check_rows32``, the plan pieces' derivatives in ``st`` were summed in float32
        (``PlanTrajectories.sample_pieces(derivatives32=True)``): the float64 pass first decodes the
        derivatives of the plan states it takes in float64 (the state a transition hands over to
        included, unless its transition's report took it, above), and writes them into ``st``."""
        k = self.kernels
        report64 = None if k is None else k.report64
        states = (st.q, st.dq, st.ddq, st.dddq)
        n_states = t.shape[0]
        exact_mask = torch.full((n_states,), not self.config.check_rows32, dtype=torch.bool)
        # every state a transition owns and the plan state it hands over to (decoded in float64:
        # :meth:`_handovers`) go through the float64 pass, but for those the transition's own report
        # took
        owned = torch.zeros(n_states, dtype=torch.bool)
        handover = torch.zeros(n_states, dtype=torch.bool)
        handovers = self._handovers(schedule, report64)
        for at, h in handovers:
            if h is None:
                handover |= (t - at).abs() < 1e-9
        # a transition's samples that its own check evaluated through this very float64 report
        # (``transitions.transition_ok``; ``st`` holds its states there): taken as it found them
        kept, kept_parts = torch.zeros(n_states, dtype=torch.bool), []
        for j, pc in enumerate(schedule.pieces):
            if pc.kind != "plan":
                mine = owned_samples(schedule.pieces, j, t)
                owned |= mine
                own = torch.nonzero(mine).flatten()
                rows = pc.transition.checked_samples(t[own] - pc.t0, report64)
                if own.numel() and rows is not None:
                    kept[own] = True
                    kept_parts.append((own, rows, pc.transition.checked))
        # a plan state handed over to that the transition's report took: as it found it, that state
        # written into ``st`` (the plan's own state at the switch, decoded once, in float64)
        for at, h in handovers:
            if h is None:
                continue
            i = torch.nonzero((t - at).abs() < 1e-9).flatten()
            if i.numel():
                kept[i] = True
                kept_parts.append((i, torch.zeros(i.numel(), dtype=torch.long), h))
                for x, e in zip(states, (h.q, h.dq, h.ddq, h.dddq)):
                    x[i] = e
        exact_mask = (exact_mask | owned | handover) & ~kept
        t0 = time.perf_counter()
        fast = torch.nonzero(~exact_mask & ~kept).flatten()
        if fast.numel() < 2:  # the compiled kernels take 2 or more states: all of them in float64
            fast = fast[:0]
            exact_mask = ~kept
        every = fast.numel() == n_states  # a plan from rest: no transition, nothing to gather or scatter
        if not every:
            n_cat = len(tt.row_layout(self.nominal).categories)
            torque = torch.empty(n_states, self.robot.dof, dtype=torch.float64)
            # torch's amax keeps a NaN, so a NaN row is infeasible
            worst = torch.empty(n_states, dtype=torch.float64)
            nominal = torch.empty(n_states, n_cat, dtype=torch.float64)
            speed = torch.empty(n_states, dtype=torch.float64)
        for own, rows, c in kept_parts:
            worst[own], nominal[own], speed[own], torque[own] = (
                c.worst[rows], c.nominal[rows], c.tcp_speed[rows], c.torque[rows])
        if fast.numel():
            r32 = tt.state_report(*((x if every else x[fast]).float() for x in states), self.limits,
                                  self.nominal, self.robot.model, kernel=None if k is None else k.report32)
            per_state = r32.rows.amax(1)
            near = ~(per_state <= -REPORT32_GUARD)  # a NaN goes to float64 too
            exact_mask[fast[near]] = True
            found = (per_state.double(), r32.nominal.double(), r32.tcp_speed.double(), r32.torque.double())
            if every:
                worst, nominal, speed, torque = found
            else:
                worst[fast], nominal[fast], speed[fast], torque[fast] = found
        t1 = time.perf_counter()
        idx = torch.nonzero(exact_mask).flatten()
        redo = torch.nonzero(exact_mask & ~owned & ~handover).flatten()  # plan states, not decoded so
        if self.config.check_rows32 and redo.numel():  # their derivatives, summed in float64
            exact = self.plans.sample_pieces(schedule.pieces, t[redo])
            for x, e in zip(states[1:], (exact.dq, exact.ddq, exact.dddq)):
                x[redo] = e
        if idx.numel() == 1:  # the compiled kernels take 2 or more states
            idx = torch.cat([idx, idx])
        if idx.numel():
            r64 = tt.state_report(*(x[idx] for x in states), self.limits, self.nominal, self.robot.model,
                                  kernel=None if k is None else k.report64)
            worst[idx], nominal[idx], speed[idx] = r64.rows.amax(1), r64.nominal, r64.tcp_speed
            torque[idx] = r64.torque
        ms32 = 1e3 * (t1 - t0) if fast.numel() else 0.0
        ms64 = 1e3 * (time.perf_counter() - t1) if idx.numel() else 0.0
        return PerState(worst, nominal, speed), torque, ms32, ms64

    @staticmethod
    def _handovers(schedule: Schedule, report: object | None) -> list:
        """``[(t, handover), ...]``: the log time [s] of each plan piece's first sample after a
        transition (the state it hands over to), with what that transition's check found there when
        it reported the state through ``report`` in the same call as its own samples
        (``transitions.CheckedSamples.handover``: the plan's state at the switch, decoded in float64
        when the transition was joined), else None: the float64 pass decides it."""
        pieces = schedule.pieces
        out = []
        for prev, pc in zip(pieces, pieces[1:]):
            if pc.kind != "plan" or prev.kind == "plan":
                continue
            c = prev.transition.checked
            kept = c is not None and report is not None and c.report is report and c.handover is not None
            out.append((pc.t0, c.handover if kept else None))
        return out

    def shared_samples(self, schedule: Schedule, previous: ExecutedThrow | None) -> int:
        """How many leading 1 kHz samples of ``schedule`` are ``previous``'s own: its pieces up to a
        switch are those of ``previous``, the last of them possibly cut short there (a re-target
        follows the current throw until it switches). Those samples are what the robot has been
        sent, and ``previous``'s check has held them: the check takes them as they are. 0 when the
        first piece differs or ``previous`` was checked for another robot description."""
        if previous is None or not (
                previous.robot is self.robot or previous.robot.fingerprint() == self.robot.fingerprint()):
            return 0  # nothing to share, or checked against another robot's limits
        end = 0.0
        for new, old in zip(schedule.pieces, previous.schedule.pieces):
            same = (new.kind == old.kind and abs(new.t0 - old.t0) < 1e-9 and new.theta == old.theta
                    and new.offset == old.offset and new.transition is old.transition
                    and (new.z is old.z or (new.z is not None and old.z is not None
                                            and torch.equal(new.z, old.z))))
            if not same or new.t1 > old.t1 + 1e-9:
                break
            end = new.t1
            if new.t1 < old.t1 - 1e-9:  # cut short at the switch: the pieces after it are new
                break
        # the samples strictly before ``end`` (a piece's end sample belongs to the next piece)
        n = int(math.floor(end * CONTROL_RATE_HZ - 1e-6)) + 1 if end > 0 else 0
        return max(0, min(n, previous.t.shape[0] - 1))

    def execute(self, schedule: Schedule, seed: int | None, previous: ExecutedThrow | None = None,
                deadline: float | None = None) -> ExecutedThrow:
        """The 1 kHz float64 check of ``schedule``: an :class:`ExecutedThrow`, or
        :class:`planner_types.NoFeasiblePlan` when a sample breaks a margined row. A schedule whose
        pieces are those of ``previous`` (a kept plan) reuses its checked arrays. With ``deadline``
        (a ``time.perf_counter()`` time), a check expected to end past it (:meth:`expected_ms`) is not
        started: :class:`transitions.OutOfTime`."""
        t0 = time.perf_counter()
        seeds = (*(previous.seeds if previous is not None else ()), seed)
        if previous is not None and schedule.pieces is previous.schedule.pieces:
            return self.adopt(schedule, previous, seeds)
        n = self._states(schedule)
        # already sent and checked: taken as they are (the last sample is always evaluated)
        shared = min(self.shared_samples(schedule, previous), n - 1)
        if deadline is not None:
            check_deadline(deadline - 1e-3 * self.expected_ms(schedule, n - shared),
                           "the float64 1 kHz check")
        t = torch.arange(n, dtype=torch.float64) / CONTROL_RATE_HZ
        new_t = t[shared:]
        # the derivatives summed in float32 where the float32 pass decides (:meth:`_report`), but in
        # float64 at rest at the plans' ends, and within the window search (and a sample more on each
        # side) of the executed plan's release, where the landing and its window are read
        release, reach = schedule.plans[-1].release_time, self.config.window_cap + 2.0 / CONTROL_RATE_HZ
        report64 = None if self.kernels is None else self.kernels.report64
        decided = [(at, at) for at, h in self._handovers(schedule, report64) if h is None]  # float64 pass
        st_new = self.plans.sample_pieces(schedule.pieces, new_t, derivatives32=self.config.check_rows32,
                                          float64_spans=((release - reach, release + reach), *decided),
                                          checked_by=report64)
        t1 = time.perf_counter()
        # The verdict (margined rows), the nominal margins and the effort for the log, per state from
        # the float32 or the float64 pass (:meth:`_report`), of the samples not shared with ``previous``.
        found, torque_new, ms32, ms64 = self._report(st_new, new_t, schedule)
        worst = float(found.worst.amax())
        t2 = time.perf_counter()
        if not worst <= 0:  # never hand out an infeasible throw as feasible
            raise NoFeasiblePlan(f"the executed trajectory breaks a margined limit by {worst:.3g}")
        if shared:
            sent = (previous.q, previous.dq, previous.ddq, previous.dddq)
            new = (st_new.q, st_new.dq, st_new.ddq, st_new.dddq)
            st = type(st_new)(*(torch.cat([torch.tensor(a[:shared]), b]) for a, b in zip(sent, new)))
            torque = torch.cat([torch.tensor(previous.effort[:shared]), torque_new])
            found = PerState.cat([previous._per_state.head(shared), found])
            worst = float(found.worst.amax())
        else:
            st, torque = st_new, torque_new
        predictions = self._predictions(schedule, st, previous)
        t3 = time.perf_counter()
        ms = 1e3 * (t3 - t0)
        if self._warm:  # the first check of a planner warms its caches: not a cost to plan by
            self._us_per_state.append(1e6 * (t2 - t0) / (n - shared))
            self._fixed_ms.append(1e3 * (t3 - t2))
        self._warm = True
        schedule = dataclasses.replace(schedule, phases={
            **schedule.phases, "trajectory64": 1e3 * (t1 - t0), "rows32": ms32,
            "rows64": ms64, "landing_window": 1e3 * (t3 - t2)})
        states = tuple(x.detach().cpu().numpy() for x in (st.q, st.dq, st.ddq, st.dddq))
        margins = dict(zip(tt.row_layout(self.nominal).categories, found.nominal.amax(0).tolist()))
        return ExecutedThrow(self.robot, schedule, t.numpy(), states, torque.detach().cpu().numpy(),
                             margins, predictions, worst, ms, seeds, self.config.window_margin, key=_CHECKED,
                             per_state=found)
