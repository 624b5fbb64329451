"""The planner's request and result types: its config, its two errors, a checked target and start
configuration, what one sampling call keeps, and the records of the plans in a throw.

Part of the online planner (``planner.py`` is the one entry point; paper Sec. IV-C). Nothing here
computes a trajectory: these are the values the planner's parts hand each other and return.

- :class:`PlannerConfig`: everything the planner decides with, apart from the model;
- :class:`BadInput`, :class:`NoFeasiblePlan`: a request it does not accept, and one it cannot meet;
- :func:`target`, :func:`check_q_current`, :func:`on_grid`: the checked inputs of a request;
- :class:`Candidates`: the latents that passed rejection sampling (``planner_sampling.py``);
- :class:`Screened`: the latents on target, before their constraint rows are evaluated;
- :class:`ActivePlan`, :class:`Replan`, :class:`LandingPrediction`: what an executed throw says
  about each of its plans (``planner_check.py``).

Units rad, s, m; targets tau = (x, y, z) in the robot base frame (z up, the floor at z = 0).
Plan time runs from a plan's own t = 0; log time from the executed trajectory's t = 0.
"""

from __future__ import annotations

import dataclasses
import math

import torch

import ballistics
import robot
import spec
import throw_task as tt
from transitions import CONTROL_RATE_HZ, TransitionConfig


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Everything the planner decides with, apart from the model."""

    check_points: int = 100  # times per candidate of the rejection check (the paper's 100)
    release_rows: float = 0.01  # [s] the rejection check also holds each candidate's rows at the dense
    # (1 kHz) samples within this of its release, where the arm is fastest and the 100 times fall
    # far apart: there the float64 1 kHz check found every break of the candidates that had passed
    # the 100 times (docs/NOTES.md section 26). 0: only the check_points times (the paper's rule)
    dense_hz: float = CONTROL_RATE_HZ  # rate of the dense check of a chosen candidate [Hz]
    success_tol: float = spec.SUCCESS_TOLERANCE  # [m] kept candidates land at most this far off
    temperature: float = 1.0  # of the flow's x0 ~ N(0, temperature^2 I); 1 = the paper's sampler
    flow_steps: int = 5  # Euler steps of the flow's latent ODE. The paper's ds = 0.1 is 10, which TMO trains
    # the decoder on; 5 take half the time and, on bench/dmmp.py, keep as many or more throws with
    # windows as wide, drawing latents nearer the modes (11 % less spread; docs/NOTES.md section 22)
    compiled: bool = False  # torch.compile the constraint rows (a slow first call, then faster)
    max_candidates: int = 6  # (i*, t*) candidates tried per join, in the nearest rule's order
    lead: float = 0.05  # [s] a plan is joined at t* < eta - lead (before its release)
    budget_ms: float = 85.0  # [ms] bound on one re-targeting call, its float64 check included: no step
    # starts that would end past it (the call returns within it plus the step it notices in)
    check_rows32: bool = True  # the executed check's plan states through its float32 pass, float64 within
    # planner_check.REPORT32_GUARD of a limit (the same verdict); False: every state in float64
    check64_us_per_state: float = 4.0  # [us] the float64 check's cost per 1 kHz state evaluated before
    # one is measured (then: the last checks' own, planner_check.ThrowCheck.expected_ms)
    switch_delay: float = 0.1  # [s] tracking: a replan triggered at t switches at t + switch_delay
    safe_switch_margin: float = 0.15  # [s] no switch later than this before the current release:
    # the wind-up into a release is where the arm is fastest, and a transition would have to undo it
    transitions: TransitionConfig = TransitionConfig()
    # The release window (ballistics.release_window): the widest interval around the planned release
    # over which the ball lands within success_tol - window_margin at every instant. The margin
    # covers what an independent judge's flight may differ by (replay.py's is within 0.5 mm).
    window_margin: float = 0.002  # [m]
    window_cap: float = 0.05  # [s] a side is searched this far; a window reported at the cap is wider
    window_step: float = 1e-3  # [s] coarse scan of the window, then refined to window_fine
    window_fine: float = 5e-5  # [s]
    window_probes: tuple = ballistics.WINDOW_OFFSETS  # [s] release offsets of the candidates' window estimate
    prefer_wide_windows: bool = True  # rank kept candidates by their estimated window, then by error
    release_lead: float = 0.0  # [s] the gripper's latency: its open command goes out this long before
    # the release (open_command_time); once it has, no replan may change the release

    def __post_init__(self) -> None:
        if not 0.0 < self.temperature <= 1.0:
            raise ValueError(f"PlannerConfig.temperature = {self.temperature}; accepted: (0, 1]")
        if isinstance(self.flow_steps, bool) or not isinstance(self.flow_steps, int) or self.flow_steps < 1:
            raise ValueError(f"PlannerConfig.flow_steps = {self.flow_steps!r}; accepted: an integer >= 1 "
                             "(Euler steps of the latent ODE; 10 is the paper's ds = 0.1)")
        if self.budget_ms < 0:
            raise ValueError(f"PlannerConfig.budget_ms = {self.budget_ms}; accepted: >= 0")
        if not 0.0 <= self.release_rows <= 0.5:
            raise ValueError(f"PlannerConfig.release_rows = {self.release_rows}; accepted: [0, 0.5] s")
        if self.check_points < 2 or self.dense_hz < CONTROL_RATE_HZ:
            raise ValueError(f"PlannerConfig: check_points = {self.check_points} (>= 2) and dense_hz = "
                             f"{self.dense_hz} (>= {CONTROL_RATE_HZ:g}, the control rate)")

    @property
    def window_tolerance(self) -> float:
        """[m] a release inside the window lands within this of the target."""
        return self.success_tol - self.window_margin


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
    check_target(tau, what)
    return tau


def check_target(tau: torch.Tensor, what: str = "target", space: tt.TaskSpace | None = None) -> None:
    """:class:`BadInput` unless ``tau: (3,)`` [m] lies in the task space ``space`` (a robot's
    ``task_space``, which may end at its reach edge; None: the paper's)."""
    try:
        (tt.TaskSpace() if space is None else space).check(tau)
    except ValueError as exc:
        raise BadInput(f"{what}: {exc}") from None


def check_q_current(q: torch.Tensor | list, description: robot.RobotDescription,
                    what: str = "q_current") -> torch.Tensor:
    """A start configuration ``q: (dof,)`` [rad] of ``description``'s arm -> (dof,) float64, or
    :class:`BadInput` saying why not.

    It must lie inside the margined joint range (``throw_task.solver_limits``: 0.02 rad inside each
    limit): the planner's plans do, and a transition from outside it would break the check at its
    first sample."""
    values = [float(x) for x in torch.as_tensor(q, dtype=torch.float64).reshape(-1)]
    dof = description.dof
    if len(values) != dof:
        raise BadInput(f"{what}: {len(values)} numbers; accepted: {dof} joint angles [rad] of the "
                       f"{description.name}")
    if not all(math.isfinite(x) for x in values):
        raise BadInput(f"{what}: {values}; accepted: {dof} finite joint angles [rad]")
    lim, margin = description.limits, tt.solver_limits(description)
    for j, x in enumerate(values):
        if not lim.q_min[j] <= x <= lim.q_max[j]:
            raise BadInput(f"{what}: joint {j + 1} = {x} rad is outside the {description.name}'s limits "
                           f"[{lim.q_min[j]}, {lim.q_max[j]}] rad")
        if not margin.q_min[j] <= x <= margin.q_max[j]:
            inside = margin.q_min[j] - lim.q_min[j]
            raise BadInput(f"{what}: joint {j + 1} = {x} rad is within {inside:g} rad of its limit; the "
                           f"planner needs it inside [{margin.q_min[j]:.4f}, {margin.q_max[j]:.4f}] rad")
    return torch.tensor(values, dtype=torch.float64)


def generator_of(seed: int, generator: torch.Generator | None) -> torch.Generator:
    """``generator``, or a new one seeded by ``seed``; :class:`BadInput` for a seed outside [0, 2^63)."""
    if generator is not None:
        return generator
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 63:
        raise BadInput(f"seed = {seed!r}; accepted: an integer in [0, 2^63)")
    return torch.Generator().manual_seed(seed)


def check_count(n: int) -> int:
    """``n`` candidates, or :class:`BadInput` outside [1, 100000]."""
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 100000:
        raise BadInput(f"n = {n!r}; accepted: an integer number of candidates in [1, 100000]")
    return n


def check_lead(lead: float) -> float:
    """A gripper lead [s], or :class:`BadInput` unless a finite number >= 0."""
    if isinstance(lead, bool) or not isinstance(lead, (int, float)) or not 0.0 <= lead < math.inf:
        raise BadInput(f"release lead = {lead!r} s; accepted: a finite number >= 0")
    return float(lead)


# --------------------------------------------------------------------------------------
# What one sampling call keeps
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
    ms: dict  # wall time per phase [ms]: sample, screen, window, check
    window_est: torch.Tensor | None = None  # (K,) [s] estimated min(early, late) of each release window
    n_checked: int = 0  # candidates whose constraint rows were evaluated (those on target)

    def __len__(self) -> int:
        return int(self.z.shape[0])


@dataclasses.dataclass
class Screened:
    """The latents on target for one target, in sampling order (S of them): the ball released at
    eta lands within the tolerance and the Cartesian-speed rows hold at that instant; their
    constraint rows over the check grid are not yet evaluated (``RejectionSampler.rows_hold``)."""

    tau: torch.Tensor  # (3,) [m] target
    theta: float  # [rad] azimuth served by turning joint 1
    z: torch.Tensor  # (S, m)
    psi: torch.Tensor  # (S, N_b) their basis weights, ``decoder.psi(z)``
    eta: torch.Tensor  # (S,) [s] release times (plan time)
    error: torch.Tensor  # (S,) [m] predicted landing errors (the network's dtype)
    window_est: torch.Tensor | None  # (S,) [s] estimated min(early, late) of each release window
    n_sampled: int
    ms: dict  # wall time per phase [ms]: sample, screen, window
    q: torch.Tensor | None = None  # (S, L, 7) [rad] on the check grid, joint 1 turned by theta, when
    # decoded (``RejectionSampler.with_positions``: what the nearest rule ranks by)
    nearest_error: float = math.inf  # [m] the least landing error of all n samples (on target or not)
    landed_over_cap: int = 0  # how many of the n landed within the tolerance but broke a Cartesian row

    def __len__(self) -> int:
        return int(self.z.shape[0])

    def miss(self) -> str:
        """Why none is on target, for a person (``S == 0``)."""
        if not math.isfinite(self.nearest_error):
            return "none on target: no sample's ball crosses the target's height"
        capped = (f"; {self.landed_over_cap} landed but broke the Cartesian speed cap at their release"
                  if self.landed_over_cap else "")
        return f"none on target: the nearest landed {100 * self.nearest_error:.1f} cm off{capped}"


# --------------------------------------------------------------------------------------
# The plans of an executed throw
# --------------------------------------------------------------------------------------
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
        """The record as plain values (the summary's and the log's ``replans``)."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class LandingPrediction:
    """Where a plan's ball lands, from its float64 release state (drag-free flight)."""

    release_position: tuple  # (3,) [m] TCP at the release
    release_velocity: tuple  # (3,) [m/s]
    landing: tuple  # (3,) [m] where the ball comes down through the target's height
    error: float  # [m] from the landing to the target
    window: tuple = (0.0, 0.0)  # [s] (early, late): the release window, ballistics.release_window
