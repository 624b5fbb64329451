"""Release windows and landings of the planner's throws: a cheap estimate that ranks candidates, a
grid measurement for benchmarks, and the exact window and float64 landing of an executed plan.

Part of the online planner (``planner.py`` is the one entry point; paper Sec. IV-C, SPEC section
8). The release window of a throw is the widest [eta - early, eta + late] whose every release
instant lands within ``PlannerConfig.success_tol - window_margin``; the search itself is
``ballistics.release_window`` (over a ``lands(t)`` predicate) and ``ballistics.grid_window``, and
every landing is the robot's arm model and ``ballistics``: ``throw_task.release_report`` (compiled
where the robot's kernels are given), ``throw_task.task_error`` in the benchmarks' measurement.

- :func:`estimate`: min(early, late) of K candidates from their landings at the release offsets
  ``PlannerConfig.window_probes`` (default ``ballistics.WINDOW_OFFSETS``), network dtype;
- :func:`measure`: (early, late) of K plans on their own float64 trajectories, to a grid step;
- :class:`Landings`: the float64 :class:`planner_types.LandingPrediction` of a plan, with its
  release window exact to ``window_fine``.

Units s, m, rad; log time from the executed trajectory's t = 0.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch

import ballistics
import dmmp
import robot
import throw_task as tt
import trajopt
from planner_timeline import PlanTrajectories, grid_hermite
from planner_types import ActivePlan, LandingPrediction, PlannerConfig


def estimate(cache: dmmp.BasisCache, decoder: dmmp.Decoder, z: torch.Tensor, eta: torch.Tensor,
             error: torch.Tensor, tau: torch.Tensor, theta: float, arm: robot.ArmModel,
             config: PlannerConfig, rate: float, psi: torch.Tensor | None = None,
             *, limits: robot.Limits, kernels: object | None = None) -> torch.Tensor:
    """min(early, late) [s] of the release windows of ``z: (K, m)`` released at ``eta: (K,)``
    with landing errors ``error: (K,)`` there, for ``tau: (3,)``: (K,).

    From the landings at the grid instants (``rate`` [Hz], the basis ``cache`` of ``decoder``)
    nearest eta -+ each of ``config.window_probes``, each side where the error, linear between
    probes, first reaches ``success_tol - window_margin``; a side that lands at every probe counts
    as the largest probe. A ranking device, cheap enough for every candidate; the executed plan's
    window is measured exactly (:class:`Landings`). ``psi: (K, N_b)``: ``decoder.psi(z)`` when
    already computed; ``limits``: the robot's solver limits; ``kernels``: its ``kernels.Kernels``,
    whose landings (``throw_task.release_report``) run in the states' precision, or None (eager)."""
    K = z.shape[0]
    probes = torch.tensor(config.window_probes, dtype=eta.dtype, device=eta.device)
    if K == 0 or probes.numel() == 0:
        return torch.zeros(K, dtype=eta.dtype, device=eta.device)
    offsets = torch.cat([-probes.flip(0), probes])  # (2P,) ascending
    # each probe at the nearest instant of the 1 kHz grid, read from the dense basis cache
    last = cache.t.shape[0] - 1
    rows = torch.round((eta[:, None] + offsets) * rate).long().clamp(0, last)  # (K, 2P)
    d = dmmp.decode_at_rows(cache, decoder, z, rows, order=1, eta=eta, psi=psi)  # (K, 2P, 7)
    q = tt.rotate_joint1(d.q, theta) if theta else d.q
    landed = _landings(q, d.dq, tau, arm, limits, kernels)
    e, crosses = landed.error, landed.crosses
    probes = (rows[:, offsets.numel() // 2:] / rate - eta[:, None]).abs()  # (K, P) as read
    probes_early = (eta[:, None] - rows[:, :offsets.numel() // 2].flip(1) / rate).abs()
    tol = config.window_tolerance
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


def _landings(q: torch.Tensor, dq: torch.Tensor, tau: torch.Tensor, arm: robot.ArmModel,
              limits: robot.Limits, kernels: object | None) -> tt.ReleaseReport:
    """``throw_task.release_report`` of release states ``q, dq: (..., 7)`` for ``tau: (3,)``: through
    the robot's compiled landings in the states' precision (``kernels.release``) when ``kernels`` is
    given, else eager."""
    kernel = None if kernels is None else kernels.release(q.dtype)
    return tt.release_report(q, dq, tau, limits, arm, kernel=kernel)


def measure(plans: PlanTrajectories, z: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor, theta: float,
            arm: robot.ArmModel, config: PlannerConfig, cap: float = 0.025, step: float = 5e-4,
            chunk: int = 16) -> torch.Tensor:
    """Release windows of many plans on their own trajectories, float64, to ``step``: (K, 2) [s].

    ``z: (K, m)`` released at ``eta: (K,)`` [s], for ``tau: (3,)`` at azimuth ``theta``. Each
    side is the largest multiple of ``step`` up to ``cap`` whose every release instant from eta
    lands within ``success_tol - window_margin`` (``ballistics.release_window``'s definition on a
    grid, ``ballistics.grid_window``; a side at ``cap`` may be wider). For statistics over
    candidates (benchmarks); the executed plan's window is :class:`Landings`', exact to
    ``window_fine``."""
    n = int(round(cap / step))
    off = torch.arange(-n, n + 1, dtype=torch.float64) * step  # (2n + 1,), 0 at index n
    tol = config.window_tolerance
    out = []
    with torch.no_grad():
        for k in range(0, z.shape[0], chunk):
            zk, ek = z[k:k + chunk].double(), eta[k:k + chunk].double()
            d = plans.decoder64.at_times(zk, (ek[:, None] + off).clamp(0.0, plans.horizon), order=1)
            q = tt.rotate_joint1(d.q, theta) if theta else d.q
            err, crosses = tt.task_error(q, d.dq, tau.double().expand(zk.shape[0], off.numel(), 3), arm,
                                         task_space=None)
            out.append(ballistics.grid_window(crosses & (err < tol), step))
    return torch.cat(out) if out else torch.zeros(0, 2, dtype=torch.float64)


class Landings:
    """The float64 landing and release window of a plan, on the executed trajectory or its own.

    ``plans``: the float64 trajectories; ``arm``: the robot's arm model (release state by its FK);
    ``config``: the tolerance, margin and window search; ``limits``: the robot's solver limits;
    ``kernels``: its ``kernels.Kernels`` (its landings in the states' precision), or None (eager).
    """

    def __init__(self, plans: PlanTrajectories, arm: robot.ArmModel, config: PlannerConfig,
                 limits: robot.Limits, kernels: object | None = None):
        self.plans = plans
        self.arm = arm
        self.config = config
        self.limits = limits
        self.kernels = kernels

    def predict(self, plan: ActivePlan, pieces: list | None = None,
                grid: trajopt.States | None = None) -> LandingPrediction:
        """The float64 landing of ``plan`` released at its eta (drag-free flight to its target
        height), and its release window (``ballistics.release_window``, margined by
        ``PlannerConfig.window_margin``): on the executed trajectory ``pieces`` when given (the
        plan that is executed; ``grid``: its states on the 1 kHz grid from t = 0, read instead of
        evaluated there), else on the plan's own trajectory (a superseded plan)."""
        cfg = self.config
        at, scanned = None, None
        if grid is not None and pieces is not None:
            # the release and the window's first scan, read from the 1 kHz samples in one pass
            scan = np.concatenate(ballistics.window_scan(plan.release_time, cfg.window_cap, cfg.window_step))
            inside = bool(((scan >= float(pieces[0].t0)) & (scan <= float(pieces[-1].t1))).all())
            at = grid_hermite(pieces, grid, np.concatenate([[plan.release_time], scan])) if inside else None
            if at is None:
                at = grid_hermite(pieces, grid, np.array([plan.release_time]))
        if at is not None:  # the executed plan's release, from its 1 kHz samples
            # and the scan's landings, as ``lands`` computes them, in one call
            r = _landings(*at, plan.tau.double(), self.arm, self.limits, self.kernels)
            p, v = r.p[:1], r.v[:1]
            if r.p.shape[0] > 1:
                scanned = (r.crosses[1:] & (r.error[1:] < cfg.window_tolerance)).numpy()
        else:
            rel = self.plans.plan_state(plan.z, plan.eta, plan.theta)
            p, v = tt.release_state(rel.q, rel.dq, self.arm)
        cross = ballistics.crossing(p, v, float(plan.tau[2]))
        err = float(torch.linalg.vector_norm(cross.point[0] - plan.tau.double()))
        at_release = bool(cross.crosses[0]) and err < cfg.window_tolerance
        window = ballistics.release_window(self.lands(plan, pieces, grid), plan.release_time, cfg.window_cap,
                                           cfg.window_step, cfg.window_fine, lands_at_release=at_release,
                                           scanned=scanned)
        return LandingPrediction(tuple(float(x) for x in p[0]), tuple(float(x) for x in v[0]),
                                 tuple(float(x) for x in cross.point[0]), err, window)

    def lands(self, plan: ActivePlan, pieces: list | None,
              grid: trajopt.States | None = None) -> Callable[[np.ndarray], np.ndarray]:
        """``lands(t)`` for ``ballistics.release_window``: a ball released at log times ``t: (N,)``
        [s] lands within ``success_tol - window_margin`` of ``plan``'s target (float64, drag-free)."""
        tol = self.config.window_tolerance
        tau = plan.tau.double()
        if pieces is not None:
            lo, hi = float(pieces[0].t0), float(pieces[-1].t1)
        else:
            lo = plan.release_time - plan.eta
            hi = lo + self.plans.horizon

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
                st = self.plans.sample_pieces(pieces, tk, order=1)
                q, dq = st.q, st.dq
            else:
                d = self.plans.trajectory(plan.z, tk - plan.release_time + plan.eta, plan.theta, order=1)
                q, dq = d.q[0], d.dq[0]
            landed = _landings(q, dq, tau, self.arm, self.limits, self.kernels)
            err, crosses = landed.error, landed.crosses
            ok = np.empty(order.shape, dtype=bool)
            ok[order] = (crosses & (err < tol)).numpy()
            out[inside] = ok
            return out

        return lands
