"""Trajectory optimisation of one throw: the eq. (2) curve, batched Adam, the dataset file.

Step 1 of the paper's pipeline (Sec. II-A and IV-A). A throw is the curve

    q(t) = q0 + (qT - q0)(3 - 2s)s^2 + s^2 (s - 1)^2 Phi(s) w,   s = t / T,

with B Gaussian bases phi_i(s) = exp(-B^2 (s - (i-1)/(B-1))^2), w: (B, D), plus the
release time eta in (0, T). It starts and ends with zero velocity by construction (its
acceleration steps there). ``CurveConfig(form="c2")`` is the C2 variant, quintic blend
10s^3 - 15s^4 + 6s^5 and residual s^3 (s - 1)^3 Phi(s) w, whose acceleration is zero at
both ends too. Its time derivatives up to the third come from the closed form
(:func:`curve_basis`).

- :func:`adam` solves many problems at once with a ReLU penalty on the K constraint
  rows of the robot (``throw_task.row_layout``: 46 for the Panda, 52 for the FR3). Each
  problem has its own Adam state and stops on its own; a converged problem
  leaves the batch. Collocation times are re-drawn (stratified) every iteration, so no
  instant of [0, T] goes unseen, and every candidate is confirmed on a dense grid.
- ``trajopt_scipy.scipy_solve`` runs the paper's SLSQP and COBYLA baselines on one problem
  (the same curve, objective, rows and dense check).
- :func:`dense_check` is the validity filter of the dataset: at least 1,000 points over
  [0, T] against the safety-margined limits.
- :class:`ThrowDataset` is the file of valid throws that step 1 writes (``collect.py``), with the
  name and fingerprint of the robot it was collected for.

Conventions: rad, s, m. ``P`` problems, ``L`` time samples, ``B`` bases, ``D`` joints (the
robot's ``dof``, 7). Every solver takes the robot's description and judges against its
``throw_task.solver_limits(description)``; success is an error below 0.01 m with the ball
coming down through the target height. A dataset records the robot it was made for.

Usage:
>>> import robots, trajopt, throw_task, torch
>>> tau = torch.tensor([[1.5, 0.0, 0.1]]).expand(64, 3)
>>> init = trajopt.initial_params(64, seed=0, limits=throw_task.solver_limits(robots.PANDA))
>>> res = trajopt.adam(tau, init, robots.PANDA)
>>> res.converged.float().mean()
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import torch

import robot
import spec
import throw_task as tt
from robot import RobotDescription


# --------------------------------------------------------------------------------------
# The eq. (2) curve
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CurveConfig:
    """Shape of the parametric throw curve (paper Sec. IV-A)."""

    n_bases: int = 20  # B, Gaussian bases of the residual
    horizon: float = 5.0  # T [s]; at rest at t = 0 and t = T
    # "eq2": the paper's eq. (2), cubic blend and s^2 (s - 1)^2 residual: zero velocity at both
    # ends, but an acceleration step there (6 (qT - q0) / T^2 plus the residual's curvature).
    # "c2": quintic blend 10s^3 - 15s^4 + 6s^5 and s^3 (s - 1)^3 residual: zero velocity and
    # acceleration at both ends, so a controller standing still can step into it.
    form: str = "eq2"

    def __post_init__(self):
        if self.form not in CURVE_FORMS:
            raise ValueError(f"CurveConfig.form = {self.form!r}; accepted: {', '.join(CURVE_FORMS)}")


CURVE_FORMS = ("eq2", "c2")


def curve_basis(s: torch.Tensor, n_bases: int, form: str = "eq2") -> tuple[torch.Tensor, ...]:
    """The boundary-respecting parts of the throw curve and their s-derivatives of order 0-3.

    ``s: (...)`` phase in [0, 1] -> ``(h, beta)``, each a tuple of 4 tensors:
    ``h[k]: (...)`` is d^k/ds^k of the blend h(s); ``beta[k]: (..., B)`` of
    beta_i(s) = g(s) phi_i(s), phi_i(s) = exp(-B^2 (s - c_i)^2). ``form`` "eq2" (the paper's):
    h = (3 - 2s)s^2, g = s^2 (s - 1)^2; "c2": h = 10s^3 - 15s^4 + 6s^5, g = s^3 (s - 1)^3.
    """
    k = float(n_bases) ** 2
    c = torch.linspace(0.0, 1.0, n_bases, dtype=s.dtype, device=s.device)
    if form == "eq2":
        h = (s * s * (3 - 2 * s), 6 * s * (1 - s), 6 - 12 * s, torch.full_like(s, -12.0))
        g = (s * s * (s - 1) ** 2, 2 * s * (s - 1) * (2 * s - 1), 12 * s * s - 12 * s + 2, 24 * s - 12)
    elif form == "c2":
        s2 = s * s
        h = (s ** 3 * (10 - 15 * s + 6 * s2), 30 * s2 * (1 - s) ** 2, 60 * s * (1 - s) * (1 - 2 * s),
             60 * (1 - 6 * s + 6 * s2))
        u, du = s2 - s, 2 * s - 1  # g = u^3
        g = (u ** 3, 3 * u * u * du, 6 * u * du * du + 6 * u * u, 6 * du ** 3 + 36 * u * du)
    else:
        raise ValueError(f"curve form {form!r}; accepted: {', '.join(CURVE_FORMS)}")
    u = s.unsqueeze(-1) - c  # (..., B)
    phi = torch.exp(-k * u * u)
    dphi = (phi, -2 * k * u * phi, (4 * k * k * u * u - 2 * k) * phi,
            (12 * k * k * u - 8 * k ** 3 * u ** 3) * phi)
    g = tuple(x.unsqueeze(-1) for x in g)
    beta = (g[0] * dphi[0],
            g[1] * dphi[0] + g[0] * dphi[1],
            g[2] * dphi[0] + 2 * g[1] * dphi[1] + g[0] * dphi[2],
            g[3] * dphi[0] + 3 * g[2] * dphi[1] + 3 * g[1] * dphi[2] + g[0] * dphi[3])
    return h, beta


@dataclass
class CurveParams:
    """A batch of eq. (2) throws."""

    q0: torch.Tensor  # (P, D) [rad] start configuration
    qT: torch.Tensor  # (P, D) [rad] end configuration
    w: torch.Tensor  # (P, B, D) [rad] residual weights
    eta: torch.Tensor  # (P,) [s] release time

    def pack(self) -> torch.Tensor:
        """(P, 2D + BD + 1): the optimisation vector."""
        return torch.cat([self.q0, self.qT, self.w.flatten(1), self.eta[:, None]], 1)

    @staticmethod
    def unpack(x: torch.Tensor, n_bases: int) -> CurveParams:
        """The inverse of :meth:`pack`: ``x: (P, 2D + BD + 1)`` -> params of D joints (D from the width)."""
        P, width = x.shape
        D, rest = divmod(width - 1, n_bases + 2)
        if rest or D < 1:
            raise ValueError(f"a packed curve of {n_bases} bases has (B + 2) D + 1 columns, got {width}")
        return CurveParams(x[:, :D], x[:, D:2 * D], x[:, 2 * D:2 * D + D * n_bases].reshape(P, n_bases, D),
                           x[:, -1])

    def __getitem__(self, idx: int | slice | torch.Tensor) -> CurveParams:
        """The problems ``idx`` (an index, a slice, a long index or a bool mask over P)."""
        return CurveParams(self.q0[idx], self.qT[idx], self.w[idx], self.eta[idx])


@dataclass
class States:
    """Joint trajectory samples and their exact time derivatives, each (P, L, D)."""

    q: torch.Tensor  # [rad]
    dq: torch.Tensor  # [rad/s]
    ddq: torch.Tensor  # [rad/s^2]
    dddq: torch.Tensor  # [rad/s^3]


def evaluate(params: CurveParams, t: torch.Tensor, config: CurveConfig = CurveConfig()) -> States:
    """Evaluate the curves at times ``t``: (L,) shared, or (P, L) per problem [s] -> (P, L, D) each."""
    T = config.horizon
    h, beta = curve_basis(t / T, config.n_bases, config.form)
    delta = (params.qT - params.q0)[:, None, :]  # (P, 1, D)
    out = []
    for k in range(4):
        hk = h[k].unsqueeze(-1) if t.dim() == 2 else h[k][None, :, None]  # (P or 1, L, 1)
        x = delta * hk + beta[k] @ params.w  # (P, L, D)
        if k == 0:
            x = x + params.q0[:, None, :]
        out.append(x / T ** k)
    return States(*out)


def release(params: CurveParams, config: CurveConfig = CurveConfig()) -> tuple[torch.Tensor, torch.Tensor]:
    """q(eta), dq(eta): each (P, D)."""
    st = evaluate(params, params.eta[:, None], config)
    return st.q[:, 0], st.dq[:, 0]


def initial_params(n: int, seed: int, limits: robot.Limits, config: CurveConfig = CurveConfig(),
                   eta: float = 2.0, dtype: torch.dtype = torch.float32) -> CurveParams:
    """The paper's initialisation of n problems: w = 0, eta = 2, q0, qT = q_min + (q_max - q_min)
    sigmoid(v), v ~ N(0, I) (D = ``limits.dof`` joints; solvers pass ``tt.solver_limits(description)``).

    Drawn from ``torch.Generator().manual_seed(seed)``, so a seed gives the same n problems.
    """
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(limits.q_min, dtype=dtype), torch.tensor(limits.q_max, dtype=dtype)
    v = torch.randn(2, n, limits.dof, generator=g, dtype=dtype)
    q = lo + (hi - lo) * torch.sigmoid(v)
    return CurveParams(q[0], q[1], torch.zeros(n, config.n_bases, limits.dof, dtype=dtype),
                       torch.full((n,), eta, dtype=dtype))


def release_bounds(curve: CurveConfig = CurveConfig()) -> tuple[float, float]:
    """Bounds on eta [s] shared by every solver: 4 % of T from either end, inside (0, T)
    (``spec.release_bounds`` of the curve's horizon)."""
    return spec.release_bounds(curve.horizon)


# --------------------------------------------------------------------------------------
# Objective, penalty, validity
# --------------------------------------------------------------------------------------
def dense_times(n_points: int, config: CurveConfig = CurveConfig(),
                dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(n_points,) uniform grid over [0, T], both ends included."""
    return torch.linspace(0.0, config.horizon, n_points, dtype=dtype)


@dataclass
class Check:
    """Dense validity of a batch of throws."""

    valid: torch.Tensor  # (P,) bool: every row <= 0 everywhere, error < tolerance, ball crosses h
    error: torch.Tensor  # (P,) [m]
    crosses: torch.Tensor  # (P,) bool
    worst: torch.Tensor  # (P, n_cat) worst row per category over the grid (``row_layout(limits).categories``)


def dense_check(params: CurveParams, tau: torch.Tensor, limits: robot.Limits, model: robot.ArmModel,
                config: CurveConfig = CurveConfig(), n_points: int = 1001, error_tol: float = 0.01,
                chunk: int = 20_000, compiled: bool = False) -> Check:
    """Judge P throws ``params`` for targets ``tau: (P, 3)`` [m] on ``n_points`` (>= 1,000) times over
    [0, T] against ``limits`` of the arm ``model``.

    The dataset filter passes the safety-margined ``tt.solver_limits(description)``; a nominal
    check passes ``description.limits``.
    """
    if n_points < 1000:
        raise ValueError(f"the dense check needs at least 1,000 points over [0, T], got {n_points}")
    with torch.no_grad():
        t = dense_times(n_points, config, params.q0.dtype)
        worst = []
        per = max(1, chunk // n_points)
        for i in range(0, params.q0.shape[0], per):
            st = evaluate(params[i:i + per], t, config)
            C = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, limits, model, compiled=compiled)
            worst.append(tt.category_worst(C, limits).amax(1))
        worst = torch.cat(worst)
        q_eta, dq_eta = release(params, config)
        err, crosses = tt.task_error(q_eta, dq_eta, tau, model, task_space=None)
        inside = (params.eta > 0) & (params.eta < config.horizon)
        valid = (worst <= 0).all(1) & (err < error_tol) & crosses & inside
    return Check(valid=valid, error=err, crosses=crosses, worst=worst)


# --------------------------------------------------------------------------------------
# Batched Adam
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AdamConfig:
    """Batched Adam with a ReLU penalty (paper Sec. IV-A; the improvements are noted)."""

    max_iters: int = 3000  # per problem; the paper used 10,000
    n_points: int = 40  # collocation times per iteration, stratified and re-drawn each time
    lr: float = 0.05  # Adam step for q0, qT [rad] and w
    lr_eta: float = 0.02  # Adam step for eta [s]
    betas: tuple = (0.9, 0.999)
    # Weight of sum_rows mean_t ReLU(C) against J (error^2 in m^2 + w1 jerk). It must beat
    # the task's pull at the limits: a heavier task term (e.g. (error / 5 cm)^2) parks far
    # throws at a violating compromise (0/50 converged at (2.0, 0, 0.3) in 800 iterations,
    # against 50/50 with this balance).
    penalty: float = 10.0
    error_tol: float = 0.01  # [m] convergence: error below this and every row satisfied
    dense_points: int = 1001  # validity grid of a candidate
    compiled: bool = False  # torch.compile the constraint vector (faster for long runs)
    seed: int = 0  # seed of the collocation jitter
    # Release tolerance (bench/window_limit.py): add window_weight x the mean squared landing
    # error of the throw released at eta -+ each of window_offsets [s] to J. With
    # stop_when_valid False every problem runs max_iters and is checked at the end, so the
    # window keeps improving after the throw first becomes valid.
    window_offsets: tuple = ()
    window_weight: float = 0.0
    stop_when_valid: bool = True


@dataclass
class AdamResult:
    """Outcome per problem."""

    params: CurveParams  # (P, ...) final (converged or last) parameters
    converged: torch.Tensor  # (P,) bool: passed the dense check
    iterations: torch.Tensor  # (P,) long
    seconds: torch.Tensor  # (P,) wall time until the problem left the batch [s]
    error: torch.Tensor  # (P,) [m] at the end
    history: list = field(default_factory=list)  # (iteration, active, converged so far) every 100 iterations


def penalised_loss(params: CurveParams, tau: torch.Tensor, t: torch.Tensor, limits: robot.Limits,
                   model: robot.ArmModel, cfg: AdamConfig,
                   curve: CurveConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-problem loss (P,), max constraint row over t (P,), and task error (P,) [m] of P throws
    for ``tau: (P, 3)`` [m] at collocation times ``t: (L,)`` or ``(P, L)`` [s], against ``limits``
    of the arm ``model``."""
    st = evaluate(params, t, curve)
    C = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, limits, model, compiled=cfg.compiled)  # (P, L, K)
    q_eta, dq_eta = release(params, curve)
    J = tt.objective(q_eta, dq_eta, st.dddq, t if t.dim() == 1 else t[0], tau, model, task_space=None)
    viol = torch.relu(C).mean(1).sum(-1)
    loss = J.total + cfg.penalty * viol
    if cfg.window_weight > 0 and cfg.window_offsets:
        off = torch.tensor(cfg.window_offsets, dtype=params.eta.dtype)
        off = torch.cat([-off, off])
        w = evaluate(params, params.eta[:, None] + off, curve)  # (P, 2 n_off, D)
        tau_w = tau[:, None, :].expand(-1, off.numel(), 3)
        err_w, _ = tt.task_error(w.q, w.dq, tau_w, model, task_space=None)
        loss = loss + cfg.window_weight * (err_w ** 2).mean(1)
    return loss, C.amax((1, 2)), J.error


def adam(tau: torch.Tensor, init: CurveParams, description: RobotDescription, cfg: AdamConfig = AdamConfig(),
         limits: robot.Limits | None = None, curve: CurveConfig = CurveConfig(),
         progress: Callable[[int, int, int], None] | None = None) -> AdamResult:
    """Solve P throw problems ``tau: (P, 3)`` [m] from ``init`` at once for the robot ``description``;
    each stops on its own.

    The limits are ``limits``, or by default the robot's safety-margined
    ``tt.solver_limits(description)``. A problem is a candidate when every row is satisfied at
    this iteration's collocation points and its error is below ``cfg.error_tol``; it converges
    when the candidate also passes :func:`dense_check`, and then leaves the batch.
    ``progress(it, n_active, n_converged)`` is called every 100 iterations when given.
    """
    limits = tt.solver_limits(description) if limits is None else limits
    model = description.model
    P = tau.shape[0]
    dtype = init.q0.dtype
    x = init.pack().detach().clone()
    m, v = torch.zeros_like(x), torch.zeros_like(x)
    steps = torch.zeros(P, dtype=dtype)
    lr = torch.full_like(x[0], cfg.lr)
    lr[-1] = cfg.lr_eta
    b1, b2 = cfg.betas
    converged = torch.zeros(P, dtype=torch.bool)
    iters = torch.zeros(P, dtype=torch.long)
    seconds = torch.zeros(P, dtype=torch.float64)
    error = torch.full((P,), float("inf"), dtype=dtype)
    active = torch.arange(P)
    gen = torch.Generator().manual_seed(cfg.seed)
    L, T = cfg.n_points, curve.horizon
    eta_bounds = release_bounds(curve)
    start = time.perf_counter()
    history = []
    for it in range(cfg.max_iters):
        if active.numel() == 0:
            break
        t = (torch.arange(L, dtype=dtype) + torch.rand(L, generator=gen, dtype=dtype)) * (T / L)
        xa = x[active].requires_grad_(True)
        pa = CurveParams.unpack(xa, curve.n_bases)
        loss, cmax, err = penalised_loss(pa, tau[active], t, limits, model, cfg, curve)
        (grad,) = torch.autograd.grad(loss.sum(), xa)
        with torch.no_grad():
            error[active] = err.detach()
            iters[active] = it + 1
            candidate = (cmax <= 0) & (err < cfg.error_tol)
            if not cfg.stop_when_valid:  # check only after the last iteration
                candidate = candidate & (it == cfg.max_iters - 1)
            if bool(candidate.any()):
                idx = active[candidate]
                ok = dense_check(CurveParams.unpack(x[idx], curve.n_bases), tau[idx], limits, model, curve,
                                 cfg.dense_points, cfg.error_tol, compiled=cfg.compiled).valid
                done = idx[ok]
                converged[done] = True
                seconds[done] = time.perf_counter() - start
            # Adam, per problem (its own step count), only on the problems still active.
            keep = ~converged[active]
            a, g = active[keep], grad[keep]
            steps[a] += 1
            m[a] = b1 * m[a] + (1 - b1) * g
            v[a] = b2 * v[a] + (1 - b2) * g * g
            mh = m[a] / (1 - b1 ** steps[a])[:, None]
            vh = v[a] / (1 - b2 ** steps[a])[:, None]
            x[a] = x[a] - lr * mh / (vh.sqrt() + 1e-8)
            x[a, -1] = x[a, -1].clamp(*eta_bounds)
            active = a
        if it % 100 == 0 or active.numel() == 0:
            history.append((it, int(active.numel()), int(converged.sum())))
            if progress is not None:
                progress(it, int(active.numel()), int(converged.sum()))
    seconds[~converged] = time.perf_counter() - start
    return AdamResult(params=CurveParams.unpack(x, curve.n_bases), converged=converged, iterations=iters,
                      seconds=seconds, error=error, history=history)


# --------------------------------------------------------------------------------------
# The throwing dataset
# --------------------------------------------------------------------------------------
DATASET_FORMAT = "dmmp-throw-dataset"
DATASET_VERSION = 1
_PER_THROW = ("q0", "qT", "w", "eta", "tau", "task_index", "run_index", "iterations", "seconds", "error")
_PER_TASK = ("tasks", "attempts", "valid", "task_seconds")
_TIMINGS = ("seconds", "task_seconds")  # wall-clock, the only fields that differ between equal runs
# A dataset file that records no robot was collected before robots were recorded: it holds the
# Panda's throws (the compatibility rule for old files, not a default), its fingerprint unknown.
_UNRECORDED_ROBOT = {"name": "panda", "fingerprint": ""}


@dataclass
class ThrowDataset:
    """Valid throws (M of them) for K tasks of one robot, with solver statistics; one file on disk."""

    q0: torch.Tensor  # (M, D) [rad]
    qT: torch.Tensor  # (M, D) [rad]
    w: torch.Tensor  # (M, B, D)
    eta: torch.Tensor  # (M,) [s]
    tau: torch.Tensor  # (M, 3) [m] target of each throw
    task_index: torch.Tensor  # (M,) long, row of `tasks`
    run_index: torch.Tensor  # (M,) long, which of the task's runs (its initialisation)
    iterations: torch.Tensor  # (M,) long, Adam iterations to converge
    seconds: torch.Tensor  # (M,) float64, wall time until it left its batch [s]
    error: torch.Tensor  # (M,) [m] landing error
    tasks: torch.Tensor  # (K, 3) [m]
    attempts: torch.Tensor  # (K,) long, optimisations run per task
    valid: torch.Tensor  # (K,) long, of which valid
    task_seconds: torch.Tensor  # (K,) float64, wall time per task [s]
    config: dict  # how it was made: curve, adam, seeds, command
    robot: str  # the name of the robot description the throws were optimised for ("panda", "fr3")
    robot_fingerprint: str  # its ``fingerprint()`` then ("" for files that predate the record)
    robot_note: str = ""  # set by :meth:`load` when the description changed since the collection

    @property
    def params(self) -> CurveParams:
        """The throws as curve parameters (M problems)."""
        return CurveParams(self.q0, self.qT, self.w, self.eta)

    @property
    def curve(self) -> CurveConfig:
        """The curve the throws were optimised on (datasets without a form are eq. (2)'s)."""
        return CurveConfig(**self.config.get("curve", {}))

    def __len__(self) -> int:
        return int(self.q0.shape[0])

    def rows(self, idx: torch.Tensor) -> ThrowDataset:
        """The throws ``idx: (n,)`` (long indices) of this dataset; the per-task fields are kept whole."""
        per_throw = {k: getattr(self, k)[idx] for k in _PER_THROW}
        return ThrowDataset(config=self.config, **per_throw, **{k: getattr(self, k) for k in _PER_TASK},
                            robot=self.robot, robot_fingerprint=self.robot_fingerprint,
                            robot_note=self.robot_note)

    def digest(self) -> str:
        """SHA-256 (hex) of every array but the wall-clock timings (``seconds``, ``task_seconds``):
        two collections with equal digests hold the same throws bit for bit. (The robot is
        recorded beside the arrays, :attr:`robot`, and checked by name where it matters.)"""
        import hashlib

        h = hashlib.sha256()
        for k in _PER_THROW + _PER_TASK:
            if k in _TIMINGS:
                continue
            x = getattr(self, k).detach().cpu().contiguous()
            h.update(f"{k}:{x.dtype}:{tuple(x.shape)};".encode())
            h.update(x.numpy().tobytes())
        return h.hexdigest()

    def save(self, path: str) -> None:
        """Write atomically (a temporary file, then a rename), so a crash never leaves half a file."""
        import os

        blob = {"format": DATASET_FORMAT, "format_version": DATASET_VERSION, "config": self.config,
                "robot": {"name": self.robot, "fingerprint": self.robot_fingerprint}}
        blob.update({k: getattr(self, k) for k in _PER_THROW + _PER_TASK})
        tmp = f"{path}.{os.getpid()}.tmp"  # one per writer: two processes never share a half-written file
        with open(tmp, "wb") as f:
            torch.save(blob, f)
            f.flush()
            os.fsync(f.fileno())  # on disk before the rename, so a power cut never leaves an empty file
        os.replace(tmp, path)

    @staticmethod
    def load(path: str, robot: RobotDescription | None = None) -> ThrowDataset:
        """Read a dataset written by :meth:`save`; a clear ``ValueError`` for anything else.

        With ``robot``: a dataset of another robot is refused naming both; one collected for an
        earlier version of the same description (another fingerprint) loads with a
        :attr:`robot_note` saying so.
        """
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as exc:  # truncated, not a torch file, or holding code
            raise ValueError(f"{path}: not a readable DMMP throw dataset ({type(exc).__name__}: {exc}). "
                             "Recreate it with `python train.py collect`.") from exc
        if not isinstance(blob, dict) or blob.get("format") != DATASET_FORMAT:
            raise ValueError(f"{path}: not a DMMP throw dataset (no '{DATASET_FORMAT}' header)")
        version = blob.get("format_version")
        if version != DATASET_VERSION:
            raise ValueError(f"{path}: dataset format version {version}, this code reads version "
                             f"{DATASET_VERSION}. Recreate it with `python train.py collect`.")
        missing = [k for k in _PER_THROW + _PER_TASK if k not in blob]
        if missing:
            raise ValueError(f"{path}: dataset lacks {', '.join(missing)}")
        m = blob["q0"].shape[0]
        bad = [k for k in _PER_THROW if blob[k].shape[0] != m]
        if bad:
            raise ValueError(f"{path}: fields {', '.join(bad)} do not have one row per throw ({m})")
        recorded = blob.get("robot", _UNRECORDED_ROBOT)
        note = ""
        if robot is not None:
            if recorded["name"] != robot.name:
                raise ValueError(f"{path} holds throws of the {recorded['name']}; asked for the "
                                 f"{robot.name}. Collect the {robot.name}'s with "
                                 f"`python train.py collect --robot {robot.name}`.")
            if recorded["fingerprint"] and recorded["fingerprint"] != robot.fingerprint():
                note = (f"{path} was collected for another version of the {robot.name}'s description "
                        f"(fingerprint {recorded['fingerprint']}, now {robot.fingerprint()}): its throws "
                        "hold the limits of then")
        return ThrowDataset(config=blob["config"], **{k: blob[k] for k in _PER_THROW + _PER_TASK},
                            robot=recorded["name"], robot_fingerprint=recorded["fingerprint"],
                            robot_note=note)

    @staticmethod
    def join(datasets: list[ThrowDataset], config: dict, tol: float = 1e-6) -> ThrowDataset:
        """Join datasets of one robot, version and curve into one: the units of a collection (one task
        each), or a collection and its supplements. A task held by several (equal within ``tol`` [m])
        becomes one task: its attempts, valid throws and seconds are summed, and its throws'
        ``run_index`` counts on past the earlier datasets' attempts, so each run keeps a distinct
        index. A ``ValueError`` names what differs."""
        if not datasets:
            raise ValueError("nothing to join: no dataset given")
        first = datasets[0]
        robots_seen = sorted({d.robot for d in datasets})
        if len(robots_seen) != 1:
            raise ValueError(f"cannot join throws of {' and '.join(robots_seen)} into one dataset")
        for d in datasets[1:]:
            if d.robot_fingerprint != first.robot_fingerprint:
                raise ValueError(f"cannot join throws of two versions of the {d.robot}'s description "
                                 f"(fingerprints {first.robot_fingerprint} and {d.robot_fingerprint})")
            if d.curve != first.curve:
                raise ValueError(f"cannot join throws on another curve: {d.curve} against {first.curve}")
        tasks: list[torch.Tensor] = []
        attempts: list[int] = []
        valid: list[int] = []
        seconds: list[float] = []
        per_throw = {k: [] for k in _PER_THROW}
        for d in datasets:
            index = []
            for k in range(d.tasks.shape[0]):
                match = [i for i, t in enumerate(tasks) if float((t - d.tasks[k]).abs().max()) <= tol]
                if match:
                    i = match[0]
                else:
                    i = len(tasks)
                    tasks.append(d.tasks[k])
                    attempts.append(0)
                    valid.append(0)
                    seconds.append(0.0)
                index.append((i, attempts[i]))
                attempts[i] += int(d.attempts[k])
                valid[i] += int(d.valid[k])
                seconds[i] += float(d.task_seconds[k])
            new_task = torch.tensor([index[int(k)][0] for k in d.task_index], dtype=torch.long)
            run_offset = torch.tensor([index[int(k)][1] for k in d.task_index], dtype=torch.long)
            for k in _PER_THROW:
                value = getattr(d, k)
                per_throw[k].append(new_task if k == "task_index" else
                                    value + run_offset if k == "run_index" else value)
        return ThrowDataset(config=config, **{k: torch.cat(v) for k, v in per_throw.items()},
                            tasks=torch.stack(tasks), attempts=torch.tensor(attempts),
                            valid=torch.tensor(valid),
                            task_seconds=torch.tensor(seconds, dtype=torch.float64),
                            robot=first.robot, robot_fingerprint=first.robot_fingerprint)
