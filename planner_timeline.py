"""The time line of a throw: its pieces (plans and transitions, back to back on the log's clock),
and their float64 states at any log time.

Part of the online planner (``planner.py`` is the one entry point; paper Sec. IV-C). A throw that
is re-targeted is a list of :class:`Piece`: a plan from some plan time on, a Ruckig transition
(``transitions.py``), the next plan, ... A :class:`Schedule` holds them with the plans in effect
and the replans, before the float64 check (``planner_check.py``) makes it an executed throw.

- :class:`PlanTrajectories`: what a robot is sent, from a float64 copy of the decoder and a float64
  basis cache on the 1 kHz grid (:meth:`~PlanTrajectories.trajectory`,
  :meth:`~PlanTrajectories.sample_pieces`);
- :func:`grid_hermite`: states between the 1 kHz samples of a plan piece, interpolated from them
  (what the release state and the release window's refinement read).

Units rad, s; states ``(L, 7)`` float64. Plan time runs from a plan's own t = 0, log time from the
executed trajectory's t = 0: inside a plan piece, plan time = log time - t0 + offset.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import math
from collections.abc import Callable

import numpy as np
import torch

import dmmp
import throw_task as tt
import trajopt
from transitions import CONTROL_RATE_HZ, Boundary, RuckigTransition

PSI_KEPT = 8  # latents whose float64 psi(z) PlanTrajectories keeps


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
class Schedule:
    """The pieces and plans of a throw, before its 1 kHz check (the planner's working record)."""

    tau: torch.Tensor  # (3,) [m] the final target
    pieces: list  # of Piece, back to back from t = 0
    release_time: float  # [s] log time of the release
    n_sampled: int  # latents drawn by the planning call that made the executed plan
    n_checked: int  # of them, those whose constraint rows were evaluated (in ranked order, or all)
    n_kept: int  # of those checked, the ones whose rows all held (rejection sampling kept them)
    plan_ms: float  # the first planning call, up to the float64 check of the executed plan (check_ms)
    plans: list  # of planner_types.ActivePlan, in time order; the last is executed
    replans: list = dataclasses.field(default_factory=list)  # of planner_types.Replan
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
        """[s] log time of the last sample (at rest)."""
        return float(self.pieces[-1].t1)

    def last_safe_switch(self, margin: float) -> float:
        """[s] the latest log time at which this throw may still switch to another plan."""
        return self.release_time - margin


def grid_hermite(pieces: list, grid: trajopt.States, t: np.ndarray,
                 rate: float = CONTROL_RATE_HZ) -> tuple[torch.Tensor, torch.Tensor] | None:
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
    if on.all():  # every time on a sample: read it (the interpolant there is the sample itself)
        a = torch.from_numpy(i0)
        return grid.q[a], grid.dq[a]
    i1 = np.minimum(i0 + 1, last)
    a, b = torch.from_numpy(i0), torch.from_numpy(i1)
    states = (grid.q, grid.dq, grid.ddq, grid.dddq)
    return dmmp.hermite_pair(torch.from_numpy(s), 1.0 / rate, tuple(x[a] for x in states),
                             tuple(x[b] for x in states))


def owned_samples(pieces: list, k: int, t: torch.Tensor) -> torch.Tensor:
    """``(L,)`` bool: which of the log times ``t: (L,)`` [s] piece ``k`` of ``pieces`` owns, from its
    start to its end, the end excluded (a piece's end sample belongs to the next piece) but for
    the last piece."""
    eps = 1e-9  # [s] piece ends are sums of floats: 0.889 + (5 - 1.919) is 3.9699999999999998
    pc = pieces[k]
    return (t >= pc.t0 - eps) & ((t <= pc.t1 + eps) if k == len(pieces) - 1 else (t < pc.t1 - eps))


class PlanTrajectories:
    """The float64 trajectories of a model's plans, and of a schedule's pieces.

    ``model``: a trained :class:`dmmp.DMMP`; ``n_dense``: samples of the 1 kHz grid over the horizon
    (``rate`` [Hz]). Holds a float64 copy of the decoder and its basis on that grid, factored
    through the basis network's last hidden layer (``dmmp.FactoredBasisCache``: about 29 MB for a
    5 s horizon, a float32 copy of the derivatives' features included), so that what a robot is
    sent carries no float32 rounding.
    """

    def __init__(self, model: dmmp.DMMP, n_dense: int, rate: float, device: torch.device):
        self.decoder64 = copy.deepcopy(model.decoder).double().eval()
        self.horizon = model.cfg.horizon
        self.rate = rate
        self.n_dense = n_dense
        self.device = device
        # What the robot is sent, in float64, on the 1 kHz grid: (4, L, width + 5).
        t64 = torch.linspace(0.0, self.horizon, n_dense, dtype=torch.float64, device=device)
        self.cache64 = dmmp.FactoredBasisCache(self.decoder64, t64)
        # psi(z), and the basis cache's weights of it, of the last few latents decoded: a re-target
        # decodes its new plan three times (the state it joins into, the executed trajectory, the
        # states the float64 pass re-decodes), and the float64 copy of the decoder is fixed, so both
        # are functions of the latent alone
        self._psi = collections.OrderedDict()

    def psi(self, z: torch.Tensor) -> torch.Tensor:
        """``decoder64.psi(z)`` of latents ``z: (B, m)`` float64, ``(B, N_b)``: kept for the last
        :data:`PSI_KEPT` latents (keyed by their bytes), so that a plan decoded again costs no MLP."""
        return self._latent(z)[0]

    def _latent(self, z: torch.Tensor) -> tuple:
        """``(psi, A)`` of latents ``z: (B, m)`` float64: ``decoder64.psi(z)`` and the basis cache's
        weights of it (``dmmp.FactoredBasisCache.weights``, ``(B, width + 5, D)``), both kept for the
        last :data:`PSI_KEPT` latents."""
        key = (tuple(z.shape), z.detach().cpu().numpy().tobytes())
        hit = self._psi.get(key)
        if hit is None:
            with torch.no_grad():
                psi = self.decoder64.psi(z)
                hit = self._psi[key] = (psi, self.cache64.weights(psi))
            while len(self._psi) > PSI_KEPT:
                self._psi.popitem(last=False)
        else:
            self._psi.move_to_end(key)
        return hit

    def trajectory(self, z: torch.Tensor, t: torch.Tensor, theta: float, order: int = 3,
                   derivatives32: bool = False, float64_spans: tuple = (),
                   eta: torch.Tensor | None = None) -> dmmp.Decoded:
        """The throw of ``z: (1, m)`` at plan times ``t: (L,) [s]``, joint 1 turned by ``theta``, in
        float64 (the decoder's float64 copy): q, dq, ddq, dddq (1, L, 7) up to ``order`` (higher
        ones None), eta (1,).

        Times on the 1 kHz grid are read from the float64 basis cache; others are evaluated.
        ``derivatives32``: consecutive times on the grid sum their derivatives in float32
        (``dmmp.FactoredBasisCache``; the positions stay float64), except at the grid's ends and at
        the times within each of ``float64_spans``, ``((lo, hi), ...)`` [s], plan time. ``eta: (1,)``
        [s]: the plan's release time when the caller knows it (else decoded), passed through.
        """
        t = t.to(dtype=torch.float64, device=self.device)
        z = z.to(torch.float64)
        k = torch.round(t * self.rate)
        on_grid_ = bool(((t * self.rate - k).abs() < 1e-6).all()) and bool(
            ((k >= 0) & (k < self.n_dense)).all())
        with torch.no_grad():
            if on_grid_:
                k = k.long()
                consecutive = k.numel() > 0 and bool((torch.diff(k) == 1).all())
                rows = slice(int(k[0]), int(k[-1]) + 1) if consecutive else k  # a slice is a view: no copy
                exact = tuple((math.ceil(lo * self.rate - 1e-6), math.floor(hi * self.rate + 1e-6) + 1)
                              for lo, hi in float64_spans)
                psi, weights = self._latent(z)
                d = self.cache64.decode(self.decoder64, z, order=order, rows=rows, psi=psi, weights=weights,
                                        derivatives32=derivatives32, float64_rows=exact,
                                        eta=None if eta is None else eta.to(torch.float64).reshape(1))
            else:
                d = self.decoder64(z, t, order=order)
        return dmmp.Decoded(d.eta, tt.rotate_joint1(d.q, theta) if theta else d.q, d.dq, d.ddq, d.dddq)

    def plan_state(self, z: torch.Tensor, t: float, theta: float,
                   eta: torch.Tensor | None = None) -> Boundary:
        """(q, dq, ddq) of plan ``z: (1, m)`` at plan time ``t`` [s], joint 1 turned by theta: each (1, 7).
        ``eta``: its release time when known (not needed here, so not decoded)."""
        st = self.plan_states(z, t, theta, eta)
        return Boundary(st.q[:, 0], st.dq[:, 0], st.ddq[:, 0])

    def plan_states(self, z: torch.Tensor, t: float, theta: float,
                    eta: torch.Tensor | None = None) -> trajopt.States:
        """q, dq, ddq, dddq of plan ``z: (1, m)`` at plan time ``t`` [s], joint 1 turned by theta: each
        (1, 1, 7), float64 (:meth:`plan_state` with the jerk)."""
        d = self.trajectory(z, torch.tensor([t], dtype=torch.float64), theta, eta=eta)
        return trajopt.States(d.q, d.dq, d.ddq, d.dddq)

    def sample_pieces(self, pieces: list, t: torch.Tensor, order: int = 3, derivatives32: bool = False,
                      float64_spans: tuple = (),
                      checked_by: Callable | None = None) -> trajopt.States:
        """The trajectory of ``pieces`` at ascending log times ``t: (L,) [s]``: each state (L, 7),
        float64, up to the derivative ``order`` (higher ones None). ``derivatives32``: the plan
        pieces' derivatives summed in float32, but in float64 at the grid's ends (plan time 0 and the
        horizon) and within each of ``float64_spans``, ``((lo, hi), ...)`` [s], log time
        (:meth:`trajectory`). ``checked_by``: a compiled report; a transition it checked gives the
        samples its check kept (``transitions.RuckigTransition.checked``). For one plan piece the states
        are the decode's own time-last views (strides (1, L)), not copies; otherwise new contiguous
        tensors. Either way they are the caller's to write into."""
        t = t.to(torch.float64)
        parts = []
        for k, pc in enumerate(pieces):
            tk = t[owned_samples(pieces, k, t)]
            if tk.numel() == 0:
                continue
            if pc.kind == "plan":
                spans = tuple((lo - pc.t0 + pc.offset, hi - pc.t0 + pc.offset) for lo, hi in float64_spans)
                # the states only: the release time is not decoded (NaN)
                d = self.trajectory(pc.z, tk - pc.t0 + pc.offset, pc.theta, order, derivatives32, spans,
                                    eta=torch.full((1,), math.nan, dtype=torch.float64))
                parts.append([x[0] for x in (d.q, d.dq, d.ddq, d.dddq)[:order + 1]])
            else:
                local = tk - pc.t0
                kept = pc.transition.checked_samples(local, checked_by)
                if kept is not None:  # as its check evaluated them
                    c = pc.transition.checked
                    parts.append([x[kept] for x in (c.q, c.dq, c.ddq, c.dddq)[:order + 1]])
                    continue
                st = pc.transition.states(local.numpy())
                parts.append([x[0] for x in (st.q, st.dq, st.ddq, st.dddq)[:order + 1]])
        # one plan piece (a plan from rest): its states as decoded (time-last views of its own fresh
        # tensors), not copied; anything else joined into new tensors
        one_plan = len(parts) == 1 and len(pieces) == 1 and pieces[0].kind == "plan"
        cat = parts[0] if one_plan else [torch.cat([p[k] for p in parts]) for k in range(order + 1)]
        return trajopt.States(*cat, *[None] * (3 - order))

    def state_at(self, schedule: Schedule, t: float) -> Boundary:
        """The scheduled trajectory's (q, dq, ddq) at log time ``t`` [s]: each (1, 7)."""
        st = self.sample_pieces(schedule.pieces, torch.tensor([t], dtype=torch.float64))
        return Boundary(st.q[:1], st.dq[:1], st.ddq[:1])
