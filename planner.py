"""Online planning: one object that plans a throw, re-targets it and tracks a moving box (paper Sec. IV-C).

Usage (``plan.py`` is the command line over this; ``logwriter.py`` writes what it returns)::

    import checkpoint_io, kernels, planner
    model, blob = checkpoint_io.load_checkpoint("checkpoints/dmmp.pt")   # model.robot: its robot
    p = planner.Planner(model, planner.PlannerConfig(), kernels.load(model.robot)[0])  # once, ask many
    p.warm_up()                                                           # and out of the GC's walk
    throw = p.plan(planner.target(1.6, 0.1, theta=0.3), seed=0)
    throw = p.retarget(throw, planner.target(1.8, 0.2, theta=-0.2), at=0.8, seed=1)

The planner plans for the robot its model was trained for (``model.robot``, a
``robot.RobotDescription``): it holds its throws to that robot's safety-margined limits
(``throw_task.solver_limits``), reports margins against its nominal ones, and refuses kernels
built for another robot. What it does, in the paper's terms (DMMFP + TMO + RS), and where:

- sampling and rejection (``planner_sampling.py``): n latents from the flow p(z | r, h), kept when
  every constraint row holds at ``check_points`` times and at the 1 kHz samples about its release
  (``release_rows``) and the predicted landing is within the success tolerance; an azimuth theta is
  served by turning joint 1;
- :meth:`Planner.select` (what :meth:`Planner.plan` and the benchmarks both run): the candidates
  on target ranked by their estimated release window (``planner_windows.py``), widest first, then
  by predicted error; in that order each one's rows are checked and, where they hold, its
  executed trajectory goes through the float64 check, until one passes (lazily: the same choice
  as checking every candidate first, which ``exhaustive=True`` does for the benchmarks' counts);
- the float64 check (``planner_check.py``): the trajectory a robot is sent, on the 1 kHz control
  grid in float64, checked against every margined row at every sample (its rows in float32, in
  float64 where one comes within ``planner_check.REPORT32_GUARD`` of its limit), with the float64
  landing and the release window of each of its plans; the only maker of an :class:`ExecutedThrow`;
- re-planning (``planner_replan.py``): with ``q_current`` (the robot at rest there) the paper's
  nearest rule, (i*, t*) = argmin_{i, t < eta_i} |q_c - q_i(t)|, joined by a Ruckig transition;
  :meth:`Planner.retarget` switches to a plan for a new target under a time budget that covers
  its float64 check (the current plan is kept when it runs out, and the result says why);
  :meth:`Planner.track` re-targets at each report of a moving box;
- the time line of pieces (``planner_timeline.py``), the request and result types
  (``planner_types.py``).

The release window is the widest interval around the planned release over which the ball still
lands within the success tolerance minus ``window_margin``, so that a gripper opening a few ms
early or late still scores. ``release_lead`` is the gripper's latency: the throw's
``open_command_time`` is its release minus the lead, and once that has passed no replan may
change the release. This module does no file I/O, argument parsing or log writing.

Random numbers: every call takes its own ``seed`` (or ``generator``), so a re-target's samples
do not depend on what an earlier call drew.

Units rad, s, m; targets tau = (x, y, z) in the robot base frame (z up, the floor at z = 0).
Plan time runs from a plan's own t = 0; log time from the executed trajectory's t = 0.
"""

from __future__ import annotations

import dataclasses
import gc
import time

import torch

import dmmp
import planner_windows
import throw_task as tt
import trajopt
from planner_check import ExecutedThrow, ThrowCheck
from planner_replan import Replanner, nearest_rule, nearest_switch
from planner_sampling import RejectionSampler, ranking
from planner_timeline import Piece, PlanTrajectories, Schedule, grid_hermite
from planner_types import (ActivePlan, BadInput, Candidates, LandingPrediction, NoFeasiblePlan, PlannerConfig,
                           Replan, check_count, check_lead, check_q_current, check_target, generator_of,
                           on_grid, target)

# The names outside scripts use from here (the planner's one entry point), wherever they are defined.
__all__ = ["ActivePlan", "BadInput", "Candidates", "ExecutedThrow", "LandingPrediction", "NoFeasiblePlan",
           "Piece", "Planner", "PlannerConfig", "Replan", "Schedule", "Selection", "check_q_current",
           "grid_hermite", "nearest_rule", "nearest_switch", "on_grid", "target"]


def _inference(verb):
    """Run a planner verb under ``torch.inference_mode``: no autograd and no version counting on any
    tensor it makes, the same numbers bit for bit, and about 5 % less time per call (0.8 ms of a
    re-target, measured alternating call by call; ``docs/NOTES.md`` section 40). The tensors it
    returns (a throw's latent and target among them) are inference tensors: read them, or
    ``.clone()`` one to take gradients through it."""
    return torch.inference_mode()(verb)  # functools.wraps'd by torch: ``__wrapped__`` is the verb


@dataclasses.dataclass
class Selection:
    """The outcome of one planning call from rest: the kept candidates found, in the order they
    were tried, and the first whose executed trajectory passed the float64 1 kHz check (``chosen``,
    ``throw``).

    The words mean one thing each: ``n_sampled`` latents are drawn; ``n_on_target`` of them land
    within the tolerance with the Cartesian-speed rows holding at the release; ``n_checked`` of
    those have their constraint rows evaluated on the check grid (all of them when the selection
    is ``exhaustive``, else in ranked order until a candidate passes every check); ``n_kept`` of
    the checked hold every row (the rows of ``z``); ``n_tried`` of the kept went through the
    float64 check."""

    tau: torch.Tensor  # (3,) [m] target
    theta: float  # [rad] azimuth served by turning joint 1
    z: torch.Tensor  # (K, m) latents of the K candidates kept, in the order they are tried
    eta: torch.Tensor  # (K,) [s] their release times
    error: torch.Tensor  # (K,) [m] their predicted landing errors
    n_sampled: int  # n drawn
    n_on_target: int
    n_checked: int
    n_tried: int
    exhaustive: bool  # every candidate on target checked (the benchmarks' statistics), or lazily
    chosen: int | None  # row of z whose executed throw passed the check; None: no feasible plan
    ms: dict  # wall time per phase [ms]: sample, screen, window, rank, check (the check-grid rows),
    # verify (the float64 checks until one passed), total
    throw: ExecutedThrow | None = None  # the chosen candidate's executed throw
    reason: str = ""  # why no plan is feasible, when none is

    @property
    def feasible(self) -> bool:
        """Whether a candidate passed every check."""
        return self.chosen is not None

    @property
    def n_kept(self) -> int:
        """How many of the checked candidates held every constraint row."""
        return int(self.z.shape[0])


class Planner:
    """Rejection-sampling planner over a trained DMMP for its robot (the paper's DMMFP + TMO + RS).

    ``model``: a trained :class:`dmmp.DMMP` (``model.robot``: the robot it was trained for);
    ``config``: a :class:`PlannerConfig`; ``kernels``: loaded AOTInductor kernels of the same robot
    (``kernels.load(model.robot)``) for the float32 rejection rows and the float64 one-pass check,
    or None to run them eager (or, with ``config.compiled``, the rows through ``torch.compile``);
    kernels of another robot, or of another version of its description, are a ``ValueError``.
    The network runs in its own dtype (float32) to sample and check candidates; what a robot is
    sent (:meth:`trajectory`) runs a float64 copy of the decoder, so the positions carry no float32
    rounding. Construction caches the time basis on the check grid and on the 1 kHz grid (about
    80 MB); keep one planner per process, and call :meth:`warm_up` once after building it.
    """

    def __init__(self, model: dmmp.DMMP, config: PlannerConfig = PlannerConfig(),
                 kernels: object | None = None):
        self.robot = model.robot
        if kernels is not None and (kernels.robot != self.robot.name
                                    or kernels.robot_fingerprint != self.robot.fingerprint()):
            raise ValueError(f"the compiled kernels in {getattr(kernels, 'folder', '?')} were built for the "
                             f"{kernels.robot} (description {kernels.robot_fingerprint}); this planner plans "
                             f"for the {self.robot.name} (description {self.robot.fingerprint()}): build its "
                             f"kernels (`python plan.py --warm-up`) or plan without them")
        self.config = config
        self.kernels = kernels
        self.model = model.eval()
        self.horizon = model.cfg.horizon
        self.limits = tt.solver_limits(self.robot)
        self.nominal = self.robot.limits
        self.sampler = RejectionSampler(self.model, self.robot, self.limits, config, kernels)
        self.t, self.t_dense, self.dense_hz = self.sampler.t, self.sampler.t_dense, self.sampler.dense_hz
        self.cache, self.dense_cache = self.sampler.cache, self.sampler.dense_cache
        self.plans = PlanTrajectories(self.model, self.t_dense.shape[0], self.dense_hz, self.t.device)
        self.decoder64 = self.plans.decoder64
        self.check = ThrowCheck(self.robot, self.limits, self.nominal, self.plans, config, kernels)
        self.replanner = Replanner(self.sampler, self.plans, self.limits, self.robot, config)

    # ---- the parts, read through (benchmarks and tests call these) ------------------
    def sample(self, tau: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n latents ``(n, m)`` from p(z | tau) for the canonical (theta = 0) target of ``tau: (3,)``."""
        return self.sampler.sample(tau, n, generator)

    def candidates(self, tau: torch.Tensor, n: int = 100, generator: torch.Generator | None = None,
                   deadline: float | None = None) -> Candidates:
        """The kept candidates of n samples for ``tau: (3,)`` (``RejectionSampler.candidates``)."""
        return self.sampler.candidates(tau, n, generator, deadline)

    def window_estimate(self, z: torch.Tensor, eta: torch.Tensor, error: torch.Tensor, tau: torch.Tensor,
                        theta: float, psi: torch.Tensor | None = None) -> torch.Tensor:
        """min(early, late) [s] of the estimated release windows of ``z: (K, m)``: (K,)."""
        return self.sampler.window_estimate(z, eta, error, tau, theta, psi)

    def measure_windows(self, z: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor, theta: float,
                        cap: float = 0.025, step: float = 5e-4, chunk: int = 16) -> torch.Tensor:
        """Release windows (K, 2) [s] of ``z: (K, m)`` released at ``eta: (K,)`` on their own float64
        trajectories, to ``step`` (``planner_windows.measure``; for statistics over candidates)."""
        return planner_windows.measure(self.plans, z, eta, tau, theta, self.robot.model, self.config, cap,
                                       step, chunk)

    def trajectory(self, z: torch.Tensor, t: torch.Tensor, theta: float, order: int = 3) -> dmmp.Decoded:
        """The float64 throw of ``z: (1, m)`` at plan times ``t: (L,)`` [s], joint 1 turned by ``theta``:
        each (1, L, 7) (``PlanTrajectories.trajectory``)."""
        return self.plans.trajectory(z, t, theta, order)

    def sample_pieces(self, pieces: list, t: torch.Tensor, order: int = 3) -> trajopt.States:
        """The float64 states (L, 7) of ``pieces`` at ascending log times ``t: (L,)`` [s] (for one plan
        piece, time-last views: strides (1, L); ``.contiguous()`` where a layout matters)."""
        return self.plans.sample_pieces(pieces, t, order)

    def predict_landing(self, plan: ActivePlan, pieces: list | None = None,
                        grid: trajopt.States | None = None) -> LandingPrediction:
        """The float64 landing and release window of ``plan`` (``planner_windows.Landings.predict``)."""
        return self.check.landings.predict(plan, pieces, grid)

    # ---- the user's verbs -----------------------------------------------------------
    @_inference
    def select(self, tau: torch.Tensor, n: int = 100, generator: torch.Generator | None = None, *,
               seed: int | None = None, release_lead: float = 0.0, exhaustive: bool = False) -> Selection:
        """Plan from rest for ``tau: (3,)`` [m] from n candidates drawn from ``generator``: the
        candidates on target ranked by estimated release window (widest first;
        ``prefer_wide_windows``), then by predicted error; in that order, each one's constraint rows
        are checked on the check grid and, where they hold, its executed trajectory goes through the
        float64 1 kHz check, until one passes (``chosen``, ``throw``). The one selection path:
        :meth:`plan` returns its ``throw``, and the benchmarks measure it.

        ``exhaustive``: evaluate the rows of every candidate on target first (each as the lazy path
        does, so that no rounding differs), so that ``z`` holds every kept candidate (the
        benchmarks' kept counts and windows); the throw chosen is the same either way. ``seed``:
        what the throw records as its seed; ``release_lead`` [s]: the gripper's latency
        (:class:`BadInput` when longer than a release)."""
        t0 = time.perf_counter()
        s = self.sampler.screen(tau, n, generator)
        order = ranking(s, self.config.prefer_wide_windows).tolist()
        t1 = time.perf_counter()
        phases = {**s.ms, "rank": 1e3 * (t1 - t0) - sum(s.ms.values())}
        hold = [self.sampler.holds(s, i) for i in range(len(s))] if exhaustive else None
        check_s, verify_s = time.perf_counter() - t1, 0.0
        kept, chosen, throw, checked, tried = [], None, None, 0, 0
        lazy = None if exhaustive else self.sampler.in_order(s, order)
        for i in order:
            tc = time.perf_counter()
            held = hold[i] if exhaustive else next(lazy)[1]
            check_s += time.perf_counter() - tc
            checked += 1
            if not held:
                continue
            kept.append(i)
            if chosen is not None:  # exhaustive: the kept after the chosen one are listed, not tried
                continue
            tv = time.perf_counter()
            # From rest at the plan's own start: the executed trajectory is the candidate itself, so
            # its float64 1 kHz check is the dense check, one pass; a candidate that fails it gives
            # way to the next in the ranking.
            z, release = s.z[i:i + 1], float(s.eta[i])
            whole = Piece("plan", 0.0, self.horizon, z=z, theta=s.theta)
            active = ActivePlan(0.0, tau, z, s.theta, release, release)
            ms = 1e3 * (tv - t0)  # to this candidate
            tried += 1
            counts = (len(s), sum(hold)) if exhaustive else (checked, len(kept))  # checked, kept
            try:
                throw = self.check.execute(self._with_lead(
                    Schedule(tau, [whole], release, n, *counts, ms, plans=[active],
                             phases={**phases, "check": 1e3 * check_s}), release_lead), seed)
                chosen = len(kept) - 1
            except NoFeasiblePlan:
                pass
            verify_s += time.perf_counter() - tv
            if chosen is not None and not exhaustive:
                break
        t2 = time.perf_counter()
        reason = "" if chosen is not None else (
            f"none of {n} candidates passed rejection sampling ({s.miss()})" if not len(s) else
            f"none of {n} candidates passed rejection sampling ({len(s)} on target, the rows of each "
            f"broken at the {self.config.check_points} check points or about its release)" if not kept else
            f"{len(kept)} of {n} candidates passed the {self.config.check_points}-point check, "
            "none the 1 kHz one")
        idx = torch.tensor(kept, dtype=torch.long)
        return Selection(tau=s.tau, theta=s.theta, z=s.z[idx], eta=s.eta[idx], error=s.error[idx],
                         n_sampled=n, n_on_target=len(s), n_checked=checked, n_tried=tried,
                         exhaustive=exhaustive, chosen=chosen,
                         ms={**phases, "check": 1e3 * check_s, "verify": 1e3 * verify_s,
                             "total": 1e3 * (t2 - t0)},
                         throw=throw, reason=reason)

    @_inference
    def plan(self, tau: torch.Tensor, n: int = 100, seed: int = 0, q_current: torch.Tensor | None = None,
             generator: torch.Generator | None = None, release_lead: float | None = None) -> ExecutedThrow:
        """Plan a throw at ``tau: (3,)`` [m] from n candidates (``seed`` or ``generator``).

        Without ``q_current``: :meth:`select`'s throw, the kept candidate with the widest estimated
        release window (ties: the smallest predicted error) that passes the float64 check, from its
        t = 0 (the robot must first be moved, at rest, to its first configuration,
        ``ExecutedThrow.q[0]``). With ``q_current: (7,)`` [rad] (the robot at rest there): the
        nearest rule, joined by a transition, so the throw starts exactly at q_current.
        ``release_lead`` [s] (default ``PlannerConfig.release_lead``): the gripper's latency; the
        throw's ``open_command_time`` is its release time minus it.
        Raises :class:`BadInput` and :class:`NoFeasiblePlan`.
        """
        g = generator_of(seed, generator)
        n = check_count(n)
        check_target(tau, space=self.robot.task_space)
        lead = check_lead(self.config.release_lead if release_lead is None else release_lead)
        seed_ = None if generator is not None else seed
        if q_current is not None:
            def check(schedule: Schedule) -> ExecutedThrow:
                return self.check.execute(self._with_lead(schedule, lead), seed_)
            return self.replanner.from_rest(tau, n, g, check_q_current(q_current, self.robot), check)
        chosen = self.select(tau, n, g, seed=seed_, release_lead=lead)
        if chosen.throw is None:
            raise NoFeasiblePlan(chosen.reason, n)
        return chosen.throw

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

    @_inference
    def retarget(self, throw: ExecutedThrow, tau2: torch.Tensor, at: float, n: int = 100, seed: int = 0,
                 generator: torch.Generator | None = None, budget_ms: float | None = None) -> ExecutedThrow:
        """Follow ``throw`` until log time ``at`` [s] (rounded to 1 ms), then switch to a plan for
        ``tau2: (3,)`` [m], drawing n candidates from ``seed`` (or ``generator``).

        The whole call, the float64 1 kHz check of the new executed throw included, is bounded by
        ``budget_ms`` (default ``PlannerConfig.budget_ms``): no step starts that would end past it,
        and a joined candidate that fails the check gives way to the next. When the budget runs
        out, when nothing is feasible, or when ``at`` is past the last safe switch point, the
        returned throw executes ``throw``'s trajectory, with one more :class:`Replan` saying why
        (``ok`` False). Its ``ms`` is the whole call. ``at`` outside (0, release) is :class:`BadInput`.
        """
        start = time.perf_counter()
        self._require_executed(throw)
        g = generator_of(seed, generator)
        n = check_count(n)
        check_target(tau2, space=self.robot.task_space)
        if not (isinstance(at, (int, float)) and 0.0 < at < throw.release_time):
            raise BadInput(f"at must lie in (0, {throw.release_time:.3f}) s, before the current plan's "
                           f"release; got {at}")
        budget = self.config.budget_ms if budget_ms is None else budget_ms
        seed_ = None if generator is not None else seed
        schedule, checked = self.replanner.retarget(throw.schedule, tau2, on_grid(at), n, g, budget,
                                                    self._checker(seed_, throw), start=start)
        return self._finish(schedule, checked, throw, seed_)

    @_inference
    def track(self, throw: ExecutedThrow, reports: list, n: int = 100, seed: int = 0,
              generator: torch.Generator | None = None, budget_ms: float | None = None) -> ExecutedThrow:
        """Follow a moving box: ``reports`` is a list of (t [s], tau (3,) [m]) in time order.

        A report known at trigger time t_r (at most one trigger per ``switch_delay``; the latest
        report known then wins) re-targets with a switch at t_r + ``switch_delay`` from the state
        the executed trajectory has then. Each replan, the float64 check of what it would execute
        included, is bounded by ``budget_ms`` (default: the smaller of ``PlannerConfig.budget_ms``
        and ``switch_delay``, so a checked plan is ready by its switch). Reports that leave the
        target unchanged trigger nothing. Once the next switch
        would fall after the last safe switch point, later reports are ignored. The replans
        draw from one generator, seeded by ``seed``.
        """
        self._require_executed(throw)
        g = generator_of(seed, generator)
        n = check_count(n)
        cfg = self.config
        budget = min(cfg.budget_ms, 1e3 * cfg.switch_delay) if budget_ms is None else budget_ms
        seed_ = None if generator is not None else seed
        schedule, checked = self.replanner.track(throw.schedule, reports, n, g, budget,
                                                 self._checker(seed_, throw))
        return self._finish(schedule, checked, throw, seed_)

    def _finish(self, schedule: Schedule, checked: ExecutedThrow | None, throw: ExecutedThrow,
                seed: int | None) -> ExecutedThrow:
        """The throw a replanning call returns: ``checked`` (the last checked new plan; None: ``throw``'s
        own) under ``schedule``'s replan records, with the phases its check measured."""
        base = throw if checked is None else checked
        schedule = dataclasses.replace(schedule, phases=base.schedule.phases)
        return self.check.adopt(schedule, base, (*throw.seeds, seed))

    def _checker(self, seed: int | None, throw: ExecutedThrow):
        """The float64 check a replan runs on its new schedule before its deadline, reusing what the
        throw it replans from (``throw``, or the last checked replan of a track) already holds."""
        def check(schedule: Schedule, deadline: float, previous: ExecutedThrow | None) -> ExecutedThrow:
            return self.check.execute(schedule, seed, previous=throw if previous is None else previous,
                                      deadline=deadline)
        return check

    def kernel_names(self) -> dict:
        """Which kernels this planner runs: ``{"rejection_check": "aot" | "compiled" | "eager",
        "executed_check": "aot" | "eager"}`` (what every answer reports)."""
        aot = self.kernels is not None
        return {"rejection_check": "aot" if aot else "compiled" if self.config.compiled else "eager",
                "executed_check": "aot" if aot else "eager"}

    def warm_up(self, freeze_gc: bool = True) -> None:
        """One planning and one re-targeting call on a fixed target, so that the first answer is not
        the slowest; then (``freeze_gc``) a full garbage collection, and every object alive moved out
        of the collector's reach (``gc.freeze``: torch's, the model's, the planner's).

        Why the freeze: a process that holds a planner holds about 170,000 Python objects, and a
        full (generation 2) collection walks them all: 85-100 ms on this machine, falling inside
        whichever call allocates when it comes due. It did, once per 200 re-targets of
        ``bench/plan.py`` (a 125 ms re-target against its 85 ms budget). Frozen, a full collection
        walks only what was made since: about 0.04 ms. Objects frozen are never freed by the
        cycle collector (reference counting still frees them); call it once per process, after
        the planner is built. Every program of this project that keeps a planner (``plan.py
        --serve``, its one-shot re-targets, the benchmarks) calls it."""
        tau = target(1.5, 0.1)
        try:
            throw = self.plan(tau, 100, seed=12345)
            self.retarget(throw, tau, on_grid(0.5 * throw.release_time), 100, seed=12346)
        except NoFeasiblePlan:
            pass
        if freeze_gc:
            gc.collect()
            gc.freeze()

    @staticmethod
    def _require_executed(throw: object) -> None:
        if not isinstance(throw, ExecutedThrow):
            raise TypeError(f"expected the ExecutedThrow of an earlier plan, got {type(throw).__name__}")

