"""Plan a throw in milliseconds, re-target it mid-motion, and log the plan to MCAP (paper Sec. IV-C).

What a user runs:

    python plan.py --target 1.5 0.1                       # r = 1.5 m, h = 0.1 m, theta = 0
    python plan.py --target 1.5 0.1 --theta 0.4 --json    # one JSON object on stdout
    python plan.py --target 1.3 0.0 --retarget 1.9 0.3 --theta2 -0.3 --at 1.2
    python replay.py plans/<the printed log>.mcap         # check it in PyBullet

The planner (``dmmp.Planner``, DMMFP + TMO + RS) samples n candidates for
tau = (R cos TH, R sin TH, H) and keeps the feasible ones. Which one is executed:

- without ``--q-current``: the one with the smallest predicted landing error, from its t = 0
  (the robot is assumed to stand at that plan's start);
- with ``--q-current q1..q7`` (the robot at rest there): the paper's nearest rule,
  (i*, t*) = argmin_{i, t < eta_i} |q_c - q_i(t)|, reached by a transition trajectory.

Re-targeting (``--retarget R2 H2 [--theta2 TH2] --at T1``): the robot follows the first plan
until T1, the box moves, the planner samples for the new target, picks (i*, t*) by the
nearest rule (t* < eta_i*), and joins it with a transition from the current (q, dq, ddq) to
(q, dq, ddq) of the new plan at t*. The transition is the paper's eq. (8) extended to match
accelerations as well: a quintic Hermite base plus s^3 (s - 1)^3 Phi(s) w, so q, dq and ddq
are continuous at both switches (an acceleration jump is an infinite jerk). Its weights w
come from random Gaussian draws over a few durations; where all fail, a short Adam run on
the ReLU penalty of the constraint rows. The executed trajectory (first plan, transition,
new plan through its release and on to its end) is checked at 1 kHz against the
safety-margined limits before anything is logged.

Exit codes: 0 a feasible plan was found and logged; 2 bad input (the message says what is
accepted); 3 no feasible candidate (nothing is logged); 4 no usable checkpoint (train one
with ``python train.py``).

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

import torch

import throw_task as tt
import trajopt

DEFAULT_CHECKPOINT = os.path.join("checkpoints", "dmmp.pt")
LOG_RATE_HZ = 1000.0  # /joint_states rate, also the rate of the feasibility check of the executed trajectory


# --------------------------------------------------------------------------------------
# Transition trajectories (eq. (8) with matched accelerations)
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TransitionConfig:
    """How transitions are searched (sizes chosen for <= 100 ms re-targeting on 2 cores)."""

    durations: tuple = (0.5, 0.7, 1.0, 1.4, 2.0)  # [s] tried, shortest feasible preferred
    n_bases: int = 10  # Gaussian bases of the residual
    draws: int = 24  # random w per duration (the first is w = 0, the plain quintic)
    w_std: float = 2.0  # [rad] std of the random w (the s^3 (s-1)^3 factor is <= 1/64)
    check_points: int = 60  # coarse check per candidate, before the dense (1 kHz) one
    opt_iters: int = 80  # Adam iterations of the fallback optimisation
    opt_lr: float = 0.2
    seed: int = 0


@dataclasses.dataclass
class Boundary:
    """Joint state at one end of a transition: each (P, 7)."""

    q: torch.Tensor  # [rad]
    dq: torch.Tensor  # [rad/s]
    ddq: torch.Tensor  # [rad/s^2]


def transition_basis(s: torch.Tensor, n_bases: int) -> tuple[list, list]:
    """The quintic Hermite functions and the residual bases, with s-derivatives of order 0-3.

    ``s: (...)`` phase in [0, 1] -> ``(H, beta)``. ``H[k]`` is a list of six tensors (...,):
    the k-th s-derivative of h_q0, h_q1, h_v0, h_v1, h_a0, h_a1 (value, slope and curvature
    at s = 0 and s = 1). ``beta[k]: (..., B)`` is the k-th s-derivative of
    s^3 (s - 1)^3 phi_i(s), phi_i(s) = exp(-B^2 (s - c_i)^2), whose value, slope and
    curvature vanish at both ends.
    """
    one = torch.ones_like(s)
    s2, s3, s4, s5 = s * s, s ** 3, s ** 4, s ** 5
    h = [  # value, then d/ds, d2/ds2, d3/ds3 of each Hermite function
        [1 - 10 * s3 + 15 * s4 - 6 * s5, -30 * s2 + 60 * s3 - 30 * s4, -60 * s + 180 * s2 - 120 * s3,
         -60 * one + 360 * s - 360 * s2],
        [10 * s3 - 15 * s4 + 6 * s5, 30 * s2 - 60 * s3 + 30 * s4, 60 * s - 180 * s2 + 120 * s3,
         60 * one - 360 * s + 360 * s2],
        [s - 6 * s3 + 8 * s4 - 3 * s5, one - 18 * s2 + 32 * s3 - 15 * s4, -36 * s + 96 * s2 - 60 * s3,
         -36 * one + 192 * s - 180 * s2],
        [-4 * s3 + 7 * s4 - 3 * s5, -12 * s2 + 28 * s3 - 15 * s4, -24 * s + 84 * s2 - 60 * s3,
         -24 * one + 168 * s - 180 * s2],
        [0.5 * s2 - 1.5 * s3 + 1.5 * s4 - 0.5 * s5, s - 4.5 * s2 + 6 * s3 - 2.5 * s4,
         one - 9 * s + 18 * s2 - 10 * s3, -9 * one + 36 * s - 30 * s2],
        [0.5 * s3 - s4 + 0.5 * s5, 1.5 * s2 - 4 * s3 + 2.5 * s4, 3 * s - 12 * s2 + 10 * s3,
         3 * one - 24 * s + 30 * s2],
    ]
    H = [[f[k] for f in h] for k in range(4)]
    u = s * s - s  # s (s - 1); g = u^3
    du = 2 * s - 1
    g = [u ** 3, 3 * u * u * du, 6 * u * du * du + 6 * u * u, 6 * du ** 3 + 36 * u * du]
    k2 = float(n_bases) ** 2
    c = torch.linspace(0.0, 1.0, n_bases, dtype=s.dtype, device=s.device)
    a = s.unsqueeze(-1) - c
    phi = torch.exp(-k2 * a * a)
    b = -2 * k2 * a  # phi' = b phi
    dphi = [phi, b * phi, (b * b - 2 * k2) * phi, (b ** 3 - 6 * k2 * b) * phi]
    g = [x.unsqueeze(-1) for x in g]
    beta = [g[0] * dphi[0],
            g[1] * dphi[0] + g[0] * dphi[1],
            g[2] * dphi[0] + 2 * g[1] * dphi[1] + g[0] * dphi[2],
            g[3] * dphi[0] + 3 * g[2] * dphi[1] + 3 * g[1] * dphi[2] + g[0] * dphi[3]]
    return H, beta


def transition(start: Boundary, end: Boundary, duration: torch.Tensor, w: torch.Tensor,
               t: torch.Tensor) -> trajopt.States:
    """Transitions from ``start`` to ``end`` (each (P, 7)) over ``duration: (P,) [s]``.

    ``w: (P, B, 7)`` residual weights; ``t: (P, L) [s]`` times in [0, duration] per
    transition. Returns q, dq, ddq, dddq, each (P, L, 7), exact derivatives in t. At t = 0
    the state equals ``start``, at t = duration ``end``, up to the second derivative.
    """
    D = duration[:, None]  # (P, 1)
    H, beta = transition_basis(t / D, w.shape[1])
    out = []
    for k in range(4):
        hk = [x.unsqueeze(-1) for x in H[k]]  # each (P, L, 1)
        x = (hk[0] * start.q[:, None] + hk[1] * end.q[:, None]
             + D[..., None] * (hk[2] * start.dq[:, None] + hk[3] * end.dq[:, None])
             + D[..., None] ** 2 * (hk[4] * start.ddq[:, None] + hk[5] * end.ddq[:, None])
             + beta[k] @ w)
        out.append(x / D[..., None] ** k)
    return trajopt.States(*out)


@dataclasses.dataclass
class Transition:
    """A feasible transition: its duration [s], weights (B, 7), and how it was found."""

    duration: float
    w: torch.Tensor
    method: str  # "random" or "optimised"
    tried: int  # candidates evaluated


def _rows_max(st: trajopt.States, limits, compiled: bool) -> torch.Tensor:
    return tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, limits, compiled=compiled).amax(-1)


def find_transition(start: Boundary, end: Boundary, cfg: TransitionConfig = TransitionConfig(),
                    limits=None, compiled: bool = False) -> Transition | None:
    """A transition between two single states (``start``, ``end``: each (1, 7)) that satisfies
    every constraint row at 1 kHz against ``limits`` (default: the safety-margined ones).

    Random draws first (all durations, ``cfg.draws`` each), judged at ``cfg.check_points``
    points; the feasible one of shortest duration and smallest mean-square jerk is then
    checked densely. If none passes, a short Adam optimisation of w per duration. None
    when nothing is feasible.
    """
    limits = tt.solver_limits() if limits is None else limits
    dtype = start.q.dtype
    g = torch.Generator().manual_seed(cfg.seed)
    nd, nw, B = len(cfg.durations), cfg.draws, cfg.n_bases
    P = nd * nw
    D = torch.tensor(cfg.durations, dtype=dtype).repeat_interleave(nw)
    w = cfg.w_std * torch.randn(P, B, 7, generator=g, dtype=dtype)
    w[::nw] = 0.0  # the plain quintic of each duration
    ex = [Boundary(b.q.expand(P, 7), b.dq.expand(P, 7), b.ddq.expand(P, 7)) for b in (start, end)]
    u = torch.linspace(0.0, 1.0, cfg.check_points, dtype=dtype)
    with torch.no_grad():
        st = transition(ex[0], ex[1], D, w, u[None] * D[:, None])
        worst = _rows_max(st, limits, compiled).amax(-1)  # (P,)
        jerk = (st.dddq ** 2).mean((1, 2))
    order = torch.argsort(D * 1e6 + jerk.clamp_max(1e5))  # shortest first, then the smoothest
    tried = P
    for i in order.tolist():
        if worst[i] > 0:
            continue
        if dense_ok(start, end, float(D[i]), w[i], limits, compiled):
            return Transition(float(D[i]), w[i].clone(), "random", tried)
    for k, dur in enumerate(cfg.durations):  # fallback: optimise w for each duration
        best = w[k * nw:(k + 1) * nw][torch.argmin(worst[k * nw:(k + 1) * nw])].clone()
        x = best.clone().requires_grad_(True)
        opt = torch.optim.Adam([x], lr=cfg.opt_lr)
        Dk = torch.full((1,), dur, dtype=dtype)
        for _ in range(cfg.opt_iters):
            tk = (torch.arange(cfg.check_points, dtype=dtype) + torch.rand(cfg.check_points, generator=g,
                                                                           dtype=dtype)) / cfg.check_points
            st = transition(start, end, Dk, x[None], (tk * dur)[None])
            C = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, limits)
            loss = (torch.relu(C + 0.01) ** 2).sum(-1).mean()
            tried += 1
            if float(loss.detach()) == 0.0:
                break
            opt.zero_grad()
            loss.backward()
            opt.step()
        if dense_ok(start, end, dur, x.detach(), limits, compiled):
            return Transition(dur, x.detach().clone(), "optimised", tried)
    return None


def dense_ok(start: Boundary, end: Boundary, duration: float, w: torch.Tensor, limits,
             compiled: bool = False) -> bool:
    """All 46 rows <= 0 at 1 kHz (and both ends) over one transition; ``w: (B, 7)``."""
    n = int(math.ceil(duration * LOG_RATE_HZ)) + 1
    t = torch.linspace(0.0, duration, n, dtype=w.dtype)
    with torch.no_grad():
        st = transition(start, end, torch.tensor([duration], dtype=w.dtype), w[None], t[None])
        return bool(_rows_max(st, limits, compiled).amax() <= 0)


def nearest_switch(q_c: torch.Tensor, q: torch.Tensor, t: torch.Tensor, eta: torch.Tensor,
                   min_lead: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's (i*, t*) = argmin_{i, t < eta_i} |q_c - q_i(t)|, for every candidate.

    ``q_c: (7,)`` current configuration, ``q: (K, L, 7)`` candidates on the grid ``t: (L,)``,
    ``eta: (K,)``. Only t < eta_i - ``min_lead`` counts. Returns the per-candidate distance
    (K,) [rad] (inf if no admissible t) and the grid index of its t* (K,); the caller takes
    the argmin over candidates (or tries them in order of distance).
    """
    dist = torch.linalg.vector_norm(q - q_c, dim=-1)  # (K, L)
    dist = torch.where(t[None, :] < (eta[:, None] - min_lead), dist, torch.full_like(dist, math.inf))
    d, j = dist.min(-1)
    return d, j


# --------------------------------------------------------------------------------------
# The executed trajectory
# --------------------------------------------------------------------------------------
@dataclasses.dataclass
class Piece:
    """One part of the executed trajectory, on the log's timeline [t0, t1] [s]."""

    kind: str  # "plan" or "transition"
    t0: float
    t1: float
    # plan: the latent (1, m), its azimuth and the plan time at t0; transition: boundaries and weights
    z: torch.Tensor | None = None
    theta: float = 0.0
    offset: float = 0.0  # plan time = log time - t0 + offset
    start: Boundary | None = None
    end: Boundary | None = None
    w: torch.Tensor | None = None


def sample_pieces(planner, pieces: list[Piece], t: torch.Tensor) -> trajopt.States:
    """Evaluate the executed trajectory at log times ``t: (L,)``: each state (L, 7)."""
    parts = []
    for k, pc in enumerate(pieces):
        last = k == len(pieces) - 1
        m = (t >= pc.t0) & ((t <= pc.t1) if last else (t < pc.t1))
        tk = t[m]
        if tk.numel() == 0:
            continue
        if pc.kind == "plan":
            d = planner.trajectory(pc.z, tk - pc.t0 + pc.offset, pc.theta)
            parts.append(trajopt.States(d.q[0], d.dq[0], d.ddq[0], d.dddq[0]))
        else:
            dur = pc.t1 - pc.t0
            st = transition(pc.start, pc.end, torch.tensor([dur], dtype=pc.w.dtype), pc.w[None],
                            (tk - pc.t0)[None].to(pc.w.dtype))
            parts.append(trajopt.States(st.q[0], st.dq[0], st.ddq[0], st.dddq[0]))
    return trajopt.States(*[torch.cat([getattr(p, f) for p in parts]) for f in ("q", "dq", "ddq", "dddq")])


def plan_state(planner, z: torch.Tensor, t: float, theta: float) -> Boundary:
    """(q, dq, ddq) of plan ``z: (1, m)`` at plan time ``t`` [s], joint 1 turned by theta: each (1, 7)."""
    d = planner.trajectory(z, torch.tensor([t]), theta)
    return Boundary(d.q[:, 0], d.dq[:, 0], d.ddq[:, 0])


@dataclasses.dataclass
class Throw:
    """Everything the log and the summary need about the executed throw."""

    tau: torch.Tensor  # (3,) [m] the final target
    pieces: list
    release_time: float  # [s] log time of the release
    error: float  # [m] predicted landing error of the executed throw
    n_candidates: int
    n_feasible: int
    plan_ms: float  # the first planning call
    replan_ms: float | None = None  # re-targeting: sampling, selection and transition
    switch_times: tuple = ()
    # per plan: (stamp [s], tau (3,), z (1, m), theta [rad], release log time [s], release plan time [s])
    plans: list = dataclasses.field(default_factory=list)


class NoFeasiblePlan(RuntimeError):
    """No candidate (or no transition) passed every check."""


class NearestRule:
    """The paper's nearest rule as the planner's ranking (``dmmp.Planner.plan(prefer=...)``).

    Ranks the candidates that passed rejection sampling by min_{t < eta - lead} |q_c - q(t)|
    on the planner's grid, from the decoded trajectories the planner already has, and keeps
    each one's distance and t* (in the ranked order) for :func:`_join`.
    """

    def __init__(self, planner, q_c: torch.Tensor, theta: float, lead: float = 0.05):
        self.planner, self.q_c, self.theta, self.lead = planner, q_c, theta, lead
        self.dist = self.t_star = None

    def __call__(self, z: torch.Tensor, d) -> torch.Tensor:
        q = tt.rotate_joint1(d.q, self.theta) if self.theta else d.q
        dist, j = nearest_switch(self.q_c, q, self.planner.t, d.eta, self.lead)
        order = torch.argsort(dist)
        self.dist, self.t_star = dist[order], self.planner.t[j[order]]
        return order


def _plan_nearest(planner, tau: torch.Tensor, n: int, generator: torch.Generator, q_c: torch.Tensor):
    """``planner.plan`` ranked by the nearest rule from configuration ``q_c: (7,)``."""
    _, theta, _ = tt.polar_from_task(tau)
    rule = NearestRule(planner, q_c, float(theta))
    return planner.plan(tau, n, generator, prefer=rule), rule


def plan_throw(planner, tau: torch.Tensor, n: int, generator: torch.Generator,
               q_current: torch.Tensor | None = None,
               transition_cfg: TransitionConfig = TransitionConfig()) -> Throw:
    """Plan (and, with ``q_current: (7,)`` at rest, join) a throw at ``tau: (3,)`` [m]."""
    t0 = time.perf_counter()
    if q_current is None:
        plan = planner.plan(tau, n, generator)
    else:
        plan, rule = _plan_nearest(planner, tau, n, generator, q_current)
    theta = plan.theta
    if plan.n_feasible == 0:
        raise NoFeasiblePlan(f"none of {n} candidates passed rejection sampling", n)
    if q_current is None:
        if not plan.feasible:
            raise NoFeasiblePlan(f"{plan.n_feasible} of {n} candidates passed the 100-point check, "
                                 "none the dense one")
        i = plan.chosen
        pieces = [Piece("plan", 0.0, planner.model.cfg.horizon, z=plan.z[i:i + 1], theta=theta)]
        ms = 1e3 * (time.perf_counter() - t0)
        release = float(plan.eta[i])
        return Throw(tau, pieces, release, float(plan.error[i]), n, plan.n_feasible, ms,
                     plans=[(0.0, tau, plan.z[i:i + 1], theta, release, release)])
    rest = Boundary(q_current[None], torch.zeros(1, 7, dtype=q_current.dtype),
                    torch.zeros(1, 7, dtype=q_current.dtype))
    pieces, release, i = _join(planner, plan, rule, rest, 0.0, transition_cfg)
    ms = 1e3 * (time.perf_counter() - t0)
    stamps = [0.0] + [pc.t0 for pc in pieces[1:]]  # and one at the end of the transition, if any
    return Throw(tau, pieces, release, float(plan.error[i]), n, plan.n_feasible, ms,
                 switch_times=tuple(stamps[1:]),
                 plans=[(st, tau, plan.z[i:i + 1], theta, release, float(plan.eta[i])) for st in stamps])


def _join(planner, plan, rule: NearestRule, current: Boundary, t_now: float, cfg: TransitionConfig):
    """Pieces from state ``current`` at log time ``t_now`` into the nearest feasible candidate.

    ``plan`` was ranked by ``rule``; its ``chosen`` row is the nearest one that passed the
    dense check, and the rows before it failed it. Later rows are checked only if no
    feasible transition into the chosen one exists.
    """
    T = planner.model.cfg.horizon
    theta = plan.theta
    if plan.chosen is None:
        raise NoFeasiblePlan(f"{plan.n_feasible} candidates passed the 100-point check, none the dense one")
    for i in range(plan.chosen, plan.n_feasible):
        dist, t_star = float(rule.dist[i]), float(rule.t_star[i])
        if not math.isfinite(dist):
            break  # ranked last: no time before its release (minus the lead) to join it
        if i != plan.chosen and not planner.verify(plan.z[i:i + 1], theta):
            continue
        end = plan_state(planner, plan.z[i:i + 1], t_star, theta)
        if dist < 1e-9 and float(current.dq.abs().max()) < 1e-9 and t_star == 0.0:
            return ([Piece("plan", t_now, t_now + T, z=plan.z[i:i + 1], theta=theta)],
                    t_now + float(plan.eta[i]), i)
        tr = find_transition(current, end, cfg, compiled=planner.compiled)
        if tr is None:
            continue
        t1 = t_now + tr.duration
        pieces = [Piece("transition", t_now, t1, start=current, end=end, w=tr.w),
                  Piece("plan", t1, t1 + (T - t_star), z=plan.z[i:i + 1], theta=theta, offset=t_star)]
        return pieces, t1 + (float(plan.eta[i]) - t_star), i
    raise NoFeasiblePlan(f"{plan.n_feasible} candidates passed rejection sampling, but no feasible "
                         "transition into any of them was found")


def retarget(planner, throw: Throw, tau2: torch.Tensor, at: float, n: int, generator: torch.Generator,
             transition_cfg: TransitionConfig = TransitionConfig()) -> Throw:
    """Follow ``throw`` until log time ``at`` [s], then switch to a plan for ``tau2: (3,)``."""
    if not 0.0 < at < throw.release_time:
        raise ValueError(f"--at must lie in (0, {throw.release_time:.3f}) s, before the first plan's "
                         f"release; got {at}")
    t0 = time.perf_counter()
    current = _state_at(planner, throw.pieces, at)
    plan, rule = _plan_nearest(planner, tau2, n, generator, current.q[0])
    if plan.n_feasible == 0:
        raise NoFeasiblePlan(f"none of {n} candidates for the new target passed rejection sampling", n)
    new, release, i = _join(planner, plan, rule, current, at, transition_cfg)
    ms = 1e3 * (time.perf_counter() - t0)
    kept = []
    for pc in throw.pieces:  # cut the old pieces at the switch
        if pc.t0 < at:
            kept.append(dataclasses.replace(pc, t1=min(pc.t1, at)))
    pieces = kept + new
    switches = tuple(float(p.t0) for p in new)
    new_plans = [(sw, tau2, plan.z[i:i + 1], plan.theta, release, float(plan.eta[i]))
                 for sw in switches]  # one /plan message at each switch
    return Throw(tau2, pieces, release, float(plan.error[i]), n, plan.n_feasible, throw.plan_ms, ms,
                 switch_times=tuple(s for s in throw.switch_times if s < at) + switches,
                 plans=[pl for pl in throw.plans if pl[0] < at] + new_plans)


def _state_at(planner, pieces: list[Piece], t: float) -> Boundary:
    st = sample_pieces(planner, pieces, torch.tensor([t], dtype=planner.t.dtype))
    return Boundary(st.q[:1], st.dq[:1], st.ddq[:1])


def executed_trajectory(planner, throw: Throw, rate_hz: float = LOG_RATE_HZ) -> tuple:
    """The executed trajectory at ``rate_hz`` over the whole throw: t (L,), States (L, 7 each)."""
    end = throw.pieces[-1].t1
    n = int(math.floor(end * rate_hz + 1e-9)) + 1
    t = torch.arange(n, dtype=torch.float64) / rate_hz
    return t, sample_pieces(planner, throw.pieces, t.to(planner.t.dtype))


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
class BadInput(ValueError):
    """Bad command-line input (exit 2)."""


def _finite(name: str, values) -> list[float]:
    out = []
    for v in values:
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


def _q_current(values) -> torch.Tensor:
    import robot

    lim = robot.PandaLimits()
    q = _finite("--q-current", values)
    bad = [i for i in range(7) if not lim.q_min[i] <= q[i] <= lim.q_max[i]]
    if bad:
        j = bad[0]
        raise BadInput(f"--q-current: joint {j + 1} = {q[j]} rad is outside its limits "
                       f"[{lim.q_min[j]}, {lim.q_max[j]}] rad")
    margin = tt.solver_limits()
    if any(not margin.q_min[i] <= q[i] <= margin.q_max[i] for i in range(7)):
        j = next(i for i in range(7) if not margin.q_min[i] <= q[i] <= margin.q_max[i])
        raise BadInput(f"--q-current: joint {j + 1} = {q[j]} rad is within 0.02 rad of its limit; the "
                       f"planner needs it inside [{margin.q_min[j]:.4f}, {margin.q_max[j]:.4f}] rad")
    return torch.tensor(q, dtype=torch.float32)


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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="Plan a throw with DMMP and log it to MCAP.",
                                 epilog="exit codes: 0 planned and logged, 2 bad input, "
                                        "3 no feasible candidate, 4 no usable checkpoint")
    ap.add_argument("--target", nargs=2, metavar=("R", "H"), required=True,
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
    ap.add_argument("--temperature", default="1", help="flow sampling temperature in (0, 1] (default 1, the "
                    "paper's sampler; 0.5 keeps about 1.6x as many candidates, less diverse)")
    ap.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    ap.add_argument("--out", default=None, help="MCAP path (default: a timestamped file under plans/)")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    ap.add_argument("--compile", action="store_true", help="torch.compile the checks (slow first call)")
    ap.add_argument("--device", default="cpu", help="torch device (default cpu; only the CPU is tested)")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:  # argparse prints its own message
        return 2 if exc.code else 0
    try:
        return _run(args, argv if argv is not None else sys.argv[1:])
    except BadInput as exc:
        print(f"plan.py: {exc}", file=sys.stderr)
        return 2
    except NoFeasiblePlan as exc:
        more = 3 * int(exc.args[1]) if len(exc.args) > 1 else 300
        print(f"plan.py: no feasible plan: {exc.args[0]}. Try more samples (--n {more}) or a nearer target; "
              "nothing was logged.", file=sys.stderr)
        return 3


def _run(args, argv: list) -> int:
    import dmmp

    r, h = _finite("--target", args.target)
    (theta,) = _finite("--theta", [args.theta])
    tau = _target(r, h, theta, "--target")
    n_f, seed_f = _finite("--n", [args.n])[0], _finite("--seed", [args.seed])[0]
    if n_f != int(n_f) or not 1 <= n_f <= 100000:
        raise BadInput(f"--n: {args.n!r}; accepted: an integer in [1, 100000]")
    if seed_f != int(seed_f) or seed_f < 0:
        raise BadInput(f"--seed: {args.seed!r}; accepted: a non-negative integer")
    n, seed = int(n_f), int(seed_f)
    (temperature,) = _finite("--temperature", [args.temperature])
    if not 0.0 < temperature <= 1.0:
        raise BadInput(f"--temperature: {args.temperature!r}; accepted: a number in (0, 1]")
    q_c = _q_current(args.q_current) if args.q_current is not None else None
    tau2 = at = None
    if args.retarget is not None:
        r2, h2 = _finite("--retarget", args.retarget)
        (theta2,) = _finite("--theta2", [args.theta2])
        tau2 = _target(r2, h2, theta2, "--retarget")
        if args.at is None:
            raise BadInput("--retarget needs --at T1 (the log time [s] when the box moves)")
        (at,) = _finite("--at", [args.at])
        at = round(at * LOG_RATE_HZ) / LOG_RATE_HZ  # on the log's 1 kHz grid
    elif args.at is not None:
        raise BadInput("--at is only meaningful with --retarget R2 H2")
    try:
        model, blob = dmmp.load_checkpoint(args.checkpoint)
    except (FileNotFoundError, ValueError) as exc:
        print(f"plan.py: {exc}\n  (the shipped model is checkpoints/dmmp.pt; train one with "
              "`python train.py`)", file=sys.stderr)
        return 4
    identity = checkpoint_identity(args.checkpoint, blob)
    planner = dmmp.Planner(model.to(args.device), compiled=args.compile, temperature=temperature)
    g = torch.Generator().manual_seed(seed)
    if args.compile:  # compile outside the timed call
        planner.plan(tau, n, torch.Generator().manual_seed(seed + 1))
    throw = plan_throw(planner, tau, n, g, q_c)
    if tau2 is not None:
        try:
            throw = retarget(planner, throw, tau2, at, n, g)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
    t, st = executed_trajectory(planner, throw)
    rows = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, tt.solver_limits())
    if float(rows.amax()) > 0:  # never log an infeasible plan as feasible
        raise NoFeasiblePlan(f"the executed trajectory breaks a margined limit by {float(rows.amax()):.3g}")
    path = args.out or default_log_path()
    write_plan_log(path, planner, throw, t, st, identity, blob, argv, seed)
    summary = {"target": [float(x) for x in throw.tau], "release_time": throw.release_time,
               "predicted_error_m": throw.error, "n_candidates": throw.n_candidates,
               "n_feasible": throw.n_feasible, "plan_ms": throw.plan_ms, "log": path}
    if tau2 is not None:
        summary.update(switch_times=list(throw.switch_times), replan_ms=throw.replan_ms)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        x, y, z = summary["target"]
        print(f"target ({x:.3f}, {y:.3f}, {z:.3f}) m: release at {throw.release_time:.3f} s, predicted error "
              f"{1e3 * throw.error:.1f} mm, {throw.n_feasible}/{throw.n_candidates} feasible, planned in "
              f"{throw.plan_ms:.1f} ms")
        if tau2 is not None:
            switches = ", ".join(f"{s:.3f}" for s in throw.switch_times)
            print(f"re-targeted at {at:.3f} s: switches at {switches} s, "
                  f"replanned in {throw.replan_ms:.1f} ms")
        print(f"log: {path}  (check it: python replay.py {path})")
    return 0


def write_plan_log(path: str, planner, throw: Throw, t: torch.Tensor, st: trajopt.States, identity: dict,
                   blob: dict, argv: list, seed: int) -> str:
    """Write the executed throw through :func:`replay.write_log`."""
    import numpy as np

    import replay
    import robot

    margins = tt.category_worst(tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, robot.PandaLimits()))
    margins = margins.amax(0)
    messages = []
    for stamp, tau, z, theta, release, eta in throw.plans:  # a superseded plan: its release had it run
        rel = plan_state(planner, z, eta, theta)
        p, v = tt.release_state(rel.q.double(), rel.dq.double())
        cross = tt.ballistic_crossing(p, v, float(tau[2]))
        err = float(torch.linalg.vector_norm(cross.point[0] - tau.double()))
        messages.append(replay.PlanMessage(
            stamp=float(stamp), target=tuple(float(x) for x in tau), release_time=float(release),
            release_position=tuple(float(x) for x in p[0]), release_velocity=tuple(float(x) for x in v[0]),
            predicted_landing=tuple(float(x) for x in cross.point[0]), predicted_error_m=err,
            constraint_margins={c: float(margins[i]) for i, c in enumerate(tt.CATEGORIES)}, model=identity))
    from importlib import metadata

    versions = {"python": sys.version.split()[0], "torch": torch.__version__, "numpy": np.__version__}
    for dist in ("mcap", "pybullet", "scipy"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = "missing"
    meta = {"command": {"argv": json.dumps(["plan.py", *argv])},
            "run": {"seed": str(seed), "switch_times": json.dumps(list(throw.switch_times)),
                    "plan_ms": f"{throw.plan_ms:.3f}"},
            "versions": versions}
    attachments = {"model_config.json": {"config": blob.get("config", {}), "extra": blob.get("extra", {})}}
    arr = [x.detach().double().cpu().numpy() for x in (st.q, st.dq, st.ddq, st.dddq)]
    return replay.write_log(path, t.numpy(), *arr, plans=messages, metadata=meta, attachments=attachments)


if __name__ == "__main__":
    raise SystemExit(main())
