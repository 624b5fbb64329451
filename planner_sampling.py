"""Sampling and rejection: n latents from the flow p(z | r, h), decoded on a cached grid, kept when
every constraint row of the robot holds and the predicted landing is within the tolerance.

Part of the online planner (``planner.py`` is the one entry point). This is the paper's RS step
(Sec. IV-C, DMMFP + TMO + RS): the flow samples, the decoder decodes on ``check_points`` times
(a cached basis), and a candidate is kept when its constraint rows (``throw_task.row_layout``
of the robot's safety-margined limits: 46 for the Panda, 52 for the FR3) hold at every one of
those times and at the 1 kHz samples within ``release_rows`` of its release (where the arm is
fastest and the check points fall 50 ms apart: the float64 1 kHz check found every break of the
candidates that held at the check points there), its Cartesian-speed rows hold at its own release
instant (where the TCP is fastest; ``throw_task.release_cartesian_rows``), and the ball released
at its eta lands within ``success_tol``. An azimuth theta is
served by turning joint 1 (the task is symmetric about the base axis).

In two steps, so that a caller can check only what it needs: :meth:`RejectionSampler.screen`
keeps the candidates on target (the landing and the release-instant rows, from each release
state read between the 1 kHz cache's samples) and estimates their release windows
(``planner_windows.estimate``) so that they can be ranked; :meth:`RejectionSampler.rows_hold`
checks the rows of any of them on the check grid. :meth:`RejectionSampler.candidates` does both
for every candidate (the benchmarks' statistics); the planner checks lazily, in ranked order
(:meth:`RejectionSampler.in_order`): one candidate at a time, each alone, until
:data:`SCREEN_AFTER` have failed; then the next ones are screened in batches, and those whose rows it
finds broken by more than :data:`BROKEN_GUARD` are passed over without their own check (they would
fail it: the batch's rounding is far below the guard), so that a target every candidate fails
(joint 1 turned beyond its range, say) costs a few batches instead of a check per candidate.

The network runs in its own dtype (float32). The rows run eager, through ``torch.compile``
(``PlannerConfig.compiled``), or as the robot's AOTInductor package (``kernels.Kernels.rows32``);
the landings and Cartesian rows of the screen and the window estimate as its ``release32``
(``throw_task.release_report``), else eager.

Units rad, s, m; ``q: (K, L, 7)`` on the check grid ``RejectionSampler.t``.
"""

from __future__ import annotations

import dataclasses
import math
import time

import torch

import dmmp
import planner_windows
import robot
import throw_task as tt
from planner_types import Candidates, PlannerConfig, Screened
from transitions import check_deadline

# Checked one by one, this many candidates fail before the next ones are screened in batches: of
# SCREEN_CHUNK candidates, then twice as many each time (a batch of 8 took 1.8 ms, of 100 12.6 ms;
# one candidate's own check 1.0 ms).
SCREEN_AFTER = 2
SCREEN_CHUNK = 8
SCREEN_CHUNK_MAX = 32  # the largest batch (about 4.5 ms), so that one screen stays short
# A candidate whose positions on the check grid (already decoded for the nearest rule) leave the
# margined joint range by more than this [rad] is passed over: its position rows break (the rows'
# decode of the same positions differs by float32 rounding, about 1e-7 rad)
POSITION_GUARD = 1e-4
# A candidate whose rows, decoded and evaluated in a batch, break by more than this (normalised) is
# passed over: alone, its rows differ from the batch's by float32 rounding (3e-7 at most, measured on
# 270 Panda candidates), so they break.
BROKEN_GUARD = 1e-3


def screen_ms(batch: int) -> float:
    """[ms] what screening ``batch`` candidates is expected to cost: twice the 1.0 + 0.12 ms a
    candidate measured here (1.8 ms for 8, 4.5 ms for 32, 12.6 ms for 100)."""
    return 2.0 * (1.0 + 0.12 * batch)


class RejectionSampler:
    """Rejection sampling over a trained DMMP for one robot.

    ``model``: a trained :class:`dmmp.DMMP`; ``description``: its robot; ``limits``: the margined
    limits the rows hold to (``throw_task.solver_limits(description)``); ``kernels``: loaded
    AOTInductor kernels of that robot, or None. Construction caches the time basis on the check
    grid and on the 1 kHz grid (network dtype).
    """

    def __init__(self, model: dmmp.DMMP, description: robot.RobotDescription, limits: robot.Limits,
                 config: PlannerConfig, kernels: object | None = None):
        self.model = model
        self.robot = description
        self.limits = limits
        self.config = config
        self.kernels = kernels
        T = model.cfg.horizon
        dtype, device = next(model.parameters()).dtype, next(model.parameters()).device
        self.t = torch.linspace(0.0, T, config.check_points, dtype=dtype, device=device)
        self.dense_hz = config.dense_hz
        self.t_dense = torch.linspace(0.0, T, int(math.ceil(config.dense_hz * T)) + 1, dtype=dtype,
                                      device=device)
        self.cache = dmmp.BasisCache(model.decoder, self.t)
        self.dense_cache = dmmp.BasisCache(model.decoder, self.t_dense)
        # the dense samples on each side of a release whose rows are checked too (release_rows)
        self._release_k = int(math.floor(config.release_rows * self.dense_hz + 1e-9))

    def rows(self, d: dmmp.Decoded, theta: float) -> torch.Tensor:
        """The margined constraint rows ``(B, L, K)`` of decoded trajectories ``d`` (each (B, L, 7)),
        joint 1 turned by ``theta``."""
        q = tt.rotate_joint1(d.q, theta) if theta else d.q
        kernel = self.kernels.rows32 if self.kernels is not None and q.dtype == torch.float32 else None
        return tt.constraint_vector(q, d.dq, d.ddq, d.dddq, self.limits, self.robot.model,
                                    compiled=self.config.compiled, kernel=kernel)

    def sample(self, tau: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n latents ``(n, m)`` from p(z | tau) for the canonical (theta = 0) target of ``tau: (3,)``.
        Without gradients, whatever the caller's mode: the flow's layers then run as the planner's
        verbs run them (``dmmp.GeluMLP``), so these are the latents a plan draws, bit for bit."""
        cond = dmmp.DMMP.condition(tau.reshape(1, 3)).expand(n, 2).to(self.t.dtype)
        with torch.no_grad():
            return self.model.flow.sample(cond, generator=generator, d_nu=1.0 / self.config.flow_steps,
                                          temperature=self.config.temperature)

    def screen(self, tau: torch.Tensor, n: int = 100, generator: torch.Generator | None = None,
               deadline: float | None = None, windows: bool = True) -> Screened:
        """Sample n latents for ``tau: (3,)`` [m] (any azimuth) and keep those on target: the ball
        released at eta crosses the target height within ``success_tol`` and the Cartesian-speed
        rows hold at that instant. Their constraint rows on the check grid are not evaluated
        (:meth:`rows_hold`); their release windows are estimated, so that they can be ranked
        (``windows``; without, ``window_est`` is None).

        ``deadline`` (a ``time.perf_counter()`` time) is checked before each phase; past it,
        :class:`transitions.OutOfTime` is raised.
        """
        self.robot.task_space.check(tau)
        tau = tau.to(dtype=self.t.dtype, device=self.t.device)
        _, theta_t, _ = tt.polar_from_task(tau)
        theta = float(theta_t)
        arm = self.robot.model
        decoder = self.model.decoder
        with torch.no_grad():
            check_deadline(deadline, "sampling")
            t0 = time.perf_counter()
            z = self.sample(tau, n, generator)
            check_deadline(deadline, "the landing screen")
            t1 = time.perf_counter()
            psi = decoder.psi(z)  # (n, N_b): shared by every decoding below
            eta = decoder.release_time(z)
            # the release state between the dense cache's 1 kHz samples (no basis network)
            q_eta, dq_eta = dmmp.decode_between_rows(self.dense_cache, decoder, z, eta, psi)
            q_eta = tt.rotate_joint1(q_eta, theta) if theta else q_eta
            # the landing, and the Cartesian speed at the release instant, which the check grid falls
            # between, from one FK
            err, crosses, cart = tt.release_screen(q_eta, dq_eta, tau.expand(z.shape[0], 3), self.limits, arm,
                                                   kernel=None if self.kernels is None
                                                   else self.kernels.release(q_eta.dtype))
            ok_release = cart.amax(-1) <= 0
            landed = crosses & (err < self.config.success_tol)
            on = ok_release & landed
            check_deadline(deadline, "the window estimate")
            t2 = time.perf_counter()
            window = (self.window_estimate(z[on], eta[on], err[on], tau, theta, psi=psi[on]) if windows
                      else None)
            t3 = time.perf_counter()
        return Screened(tau=tau, theta=theta, z=z[on], psi=psi[on], eta=eta[on], error=err[on],
                        window_est=window, n_sampled=n,
                        ms={"sample": 1e3 * (t1 - t0), "screen": 1e3 * (t2 - t1), "window": 1e3 * (t3 - t2)},
                        nearest_error=float(err[crosses].min()) if bool(crosses.any()) else math.inf,
                        landed_over_cap=int((landed & ~ok_release).sum()))

    def release_rows(self, eta: torch.Tensor) -> torch.Tensor | None:
        """``(B, 2 k + 1)`` long: the dense grid's consecutive samples about each release ``eta: (B,)``
        [s], centred on the one nearest it (shifted inside the grid at its ends), k =
        floor(``release_rows`` x ``dense_hz``); None when ``PlannerConfig.release_rows`` is 0."""
        k = self._release_k
        if k <= 0:
            return None
        start = torch.round(eta.double() * self.dense_hz).long() - k
        start = start.clamp(0, self.t_dense.shape[0] - (2 * k + 1))
        return start[:, None] + torch.arange(2 * k + 1, device=eta.device)

    def _checked_states(self, z: torch.Tensor, psi: torch.Tensor, eta: torch.Tensor,
                        about_release: bool = True) -> tuple:
        """The states ``(B, L + 2 k + 1, 7)`` the rows of ``z`` are checked at: the check grid, then
        :meth:`release_rows` of each release ``eta`` (B,) [s] (``about_release``); and the positions
        on the check grid ``(B, L, 7)``. One latent (the planner's lazy check): both in one product
        per order."""
        decoder, L = self.model.decoder, self.t.shape[0]
        k = self._release_k if about_release else 0
        if z.shape[0] == 1 and k > 0:
            a = min(max(round(float(eta[0]) * self.dense_hz) - k, 0), self.t_dense.shape[0] - (2 * k + 1))
            d = self.cache.decode_joined(self.dense_cache, decoder, z, slice(a, a + 2 * k + 1), psi=psi,
                                         eta=eta)
            return d, d.q[:, :L]
        d = self.cache.decode(decoder, z, psi=psi, eta=eta)
        near = self.release_rows(eta) if k > 0 else None
        if near is None or d.q.shape[0] == 0:
            return d, d.q
        e = dmmp.decode_at_rows(self.dense_cache, decoder, z, near, order=3, eta=eta, psi=psi)
        both = dmmp.Decoded(d.eta, *(torch.cat([a, b], 1) for a, b in
                                     zip((d.q, d.dq, d.ddq, d.dddq), (e.q, e.dq, e.ddq, e.dddq))))
        return both, d.q

    def _worst(self, s: Screened, rows: torch.Tensor | slice,
               about_release: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """The worst constraint row ``(B,)`` (NaN where a row is NaN) of the candidates ``rows`` of
        ``s``, decoded and evaluated as one batch, over the check grid and (``about_release``) the
        dense samples about each one's release (:meth:`release_rows`), and their positions on the
        check grid ``(B, L, 7)`` [rad] (joint 1 not turned)."""
        with torch.no_grad():
            states, q = self._checked_states(s.z[rows], s.psi[rows], s.eta[rows], about_release)
            if q.shape[0] == 0:  # nothing on target: no states to check
                return torch.zeros(0, dtype=q.dtype, device=q.device), q
            return self.rows(states, s.theta).amax((1, 2)), q  # one evaluation over every time

    def rows_hold(self, s: Screened, rows: torch.Tensor | slice) -> tuple[torch.Tensor, torch.Tensor]:
        """Whether every constraint row holds at every check-grid time and about each release
        (:meth:`release_rows`), for the candidates ``rows`` of ``s`` (an index tensor or a slice): (B,)
        bool, and their positions (B, L, 7) [rad] on the check grid, joint 1 turned by theta."""
        worst, q = self._worst(s, rows)
        return worst <= 0, tt.rotate_joint1(q, s.theta) if s.theta else q

    def broken(self, s: Screened, rows: torch.Tensor) -> torch.Tensor:
        """(B,) bool: whether the candidates ``rows`` (an index tensor) of ``s``, decoded and checked
        on the check grid as one batch, break a row by more than :data:`BROKEN_GUARD`. For passing
        candidates over, never for keeping one (:meth:`holds` decides that, each alone, about its
        release too: so a batch need not look there)."""
        return ~(self._worst(s, rows, about_release=False)[0] <= BROKEN_GUARD)  # a NaN is broken

    def in_order(self, s: Screened, order: list, deadline: float | None = None):
        """``(i, holds)`` for each candidate ``i`` of ``order`` (rows of ``s``), in that order, lazily:
        those whose decoded positions leave the joint range (:meth:`out_of_range`) as not holding, the
        others by :meth:`holds` of each alone, until :data:`SCREEN_AFTER` have failed; from then on the next
        :data:`SCREEN_CHUNK` of ``order`` are screened in one batch (:meth:`broken`), then twice as
        many, up to :data:`SCREEN_CHUNK_MAX`, as the order reaches them; those a batch finds broken
        are yielded as not holding without a check of their own. The same verdicts as :meth:`holds`
        of every one. ``deadline``: checked before each candidate's own check, and before each batch less its
        expected cost (:func:`screen_ms`)."""
        failed, passed_over, screened_to, chunk = 0, self.out_of_range(s), 0, SCREEN_CHUNK
        for k, i in enumerate(order):
            if failed >= SCREEN_AFTER and k >= screened_to:  # the next chunk, twice as long each time
                screened_to, chunk = k + chunk, min(2 * chunk, SCREEN_CHUNK_MAX)
                rest = torch.tensor(order[k:screened_to], dtype=torch.long)
                # not started when its expected cost would end past the deadline
                check_deadline(None if deadline is None else deadline - 1e-3 * screen_ms(rest.numel()),
                               "screening the next candidates' rows")
                passed_over |= set(rest[self.broken(s, rest)].tolist())
            if i in passed_over:
                yield i, False
                continue
            check_deadline(deadline, "checking a candidate's rows")
            held = self.holds(s, i)
            failed += not held
            yield i, held

    def out_of_range(self, s: Screened) -> set:
        """The rows of ``s`` whose positions on the check grid (``s.q``, joint 1 turned; empty when
        not decoded) leave the margined joint range by more than :data:`POSITION_GUARD` somewhere:
        their rows break, so they are passed over without a check of their own (at an azimuth joint
        1 can hardly turn to, most of them)."""
        if s.q is None or len(s) == 0:
            return set()
        lo = torch.tensor(self.limits.q_min, dtype=s.q.dtype, device=s.q.device)
        hi = torch.tensor(self.limits.q_max, dtype=s.q.dtype, device=s.q.device)
        beyond = torch.maximum(s.q - hi, lo - s.q).amax((1, 2))
        return set(torch.nonzero(~(beyond <= POSITION_GUARD)).flatten().tolist())  # a NaN is out

    def holds(self, s: Screened, i: int) -> bool:
        """Whether every constraint row of candidate ``i`` of ``s`` holds on the check grid and about
        its release (one candidate alone, as every selection checks it: no batch rounding differs
        between them)."""
        return bool(self.rows_hold(s, slice(i, i + 1))[0][0])

    def with_positions(self, s: Screened) -> Screened:
        """``s`` with the positions ``q: (S, L, 7)`` [rad] of its candidates on the check grid, joint 1
        turned by theta (one product, no derivatives; no constraint row evaluated)."""
        with torch.no_grad():
            q = self.cache.decode(self.model.decoder, s.z, order=0, psi=s.psi, eta=s.eta).q
        return dataclasses.replace(s, q=tt.rotate_joint1(q, s.theta) if s.theta else q)

    def candidates(self, tau: torch.Tensor, n: int = 100, generator: torch.Generator | None = None,
                   deadline: float | None = None) -> Candidates:
        """Sample n latents for ``tau: (3,)`` [m] (any azimuth) and keep the feasible ones: those on
        target (:meth:`screen`) whose constraint rows all hold (:meth:`rows_hold`), every one checked.

        ``deadline`` (a ``time.perf_counter()`` time) is checked before each phase; past it,
        :class:`transitions.OutOfTime` is raised.
        """
        s = self.screen(tau, n, generator, deadline)
        check_deadline(deadline, "the rejection check")
        t0 = time.perf_counter()
        keep, q = self.rows_hold(s, slice(None))
        t1 = time.perf_counter()
        return Candidates(tau=s.tau, theta=s.theta, z=s.z[keep], eta=s.eta[keep], error=s.error[keep],
                          q=q[keep], n_sampled=n, ms={**s.ms, "check": 1e3 * (t1 - t0)},
                          window_est=s.window_est[keep], n_checked=len(s))

    def window_estimate(self, z: torch.Tensor, eta: torch.Tensor, error: torch.Tensor, tau: torch.Tensor,
                        theta: float, psi: torch.Tensor | None = None) -> torch.Tensor:
        """min(early, late) [s] of the release windows of ``z: (K, m)`` released at ``eta: (K,)``
        (errors ``error: (K,)`` there) for ``tau: (3,)``: (K,); ``planner_windows.estimate`` on the
        1 kHz basis cache."""
        return planner_windows.estimate(self.dense_cache, self.model.decoder, z, eta, error, tau, theta,
                                        self.robot.model, self.config, self.dense_hz, psi=psi,
                                        limits=self.limits, kernels=self.kernels)


def ranking(c: Candidates | Screened, prefer_wide_windows: bool) -> torch.Tensor:
    """Rows of ``c`` in the order they are tried: the widest estimated window first
    (``prefer_wide_windows``), ties (and without it, all) by predicted error."""
    order = torch.argsort(c.error)
    if prefer_wide_windows and c.window_est is not None:
        order = order[torch.argsort(-c.window_est[order], stable=True)]
    return order
