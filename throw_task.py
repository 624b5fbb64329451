"""The throwing task: task space, ballistics, the objective J and the 46-row constraint vector.

Paper Sec. II (J and C), Sec. IV (task set-up, objective, constraints); SPEC sections 2 and 5.
Pure, batched, differentiable functions; the optimisers live in ``trajopt.py`` (trajectory
optimisation) and ``train.py`` (the learning loops).

Conventions
-----------
- Units: m, s, rad. World frame = robot base, z up; gravity ``spec.GRAVITY`` = 9.81 m/s^2 along -z.
- A task is the target box centre ``tau = (x, y, z) = (r cos theta, r sin theta, h)``.
  The model is trained at theta = 0; any theta is served by turning joint 1 by theta
  (:func:`rotate_joint1`), which must still respect joint 1's limits. Rotating about the
  base axis leaves torques unchanged but moves the arm relative to the link0 capsule, so a
  rotated trajectory is checked again (the constraint vector does that).
- The ball leaves the TCP at the release time ``eta`` with the TCP's linear velocity and
  flies without drag. The task error is the distance, in the plane z = h, between the
  point where the ball comes down through z = h and the target.
- Shape legend: ``...`` any batch shape; L time samples; 7 joints; K = 46 constraint rows.

The constraint rows (``C <= 0`` is feasible), each normalised to be dimensionless:

===========  ======  ==========================================================
rows         cat.    value
===========  ======  ==========================================================
0-6          JL      (q - q_max) / half range
7-13         JL      (q_min - q) / half range
14-20        JVL     |dq| / dq_max - 1
21-27        JAL     |ddq| / ddq_max - 1
28-34        JJL     |dddq| / dddq_max - 1
35-41        JTL     |torque| / torque_max - 1, RNEA (no friction)
42           CVL     |v_point| / v_max - 1, point = wrist by default (SPEC section 2)
43           CVL     |w_hand| / w_max - 1
44           COL     (d_min - min capsule self-distance) / 0.1 m
45           FLR     (c_min - lowest capsule above the floor) / 0.1 m
===========  ======  ==========================================================

The limits passed in decide nominal vs. safety-margined: solvers pass
``robot.PandaLimits().with_margin()`` (:func:`solver_limits`), evaluation the nominal
``robot.PandaLimits()``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

import robot
import spec

N_CONSTRAINTS = 46
CATEGORIES = ("JL", "JVL", "JAL", "JJL", "CVL", "JTL", "COL", "FLR")
CATEGORY_ROWS = {
    "JL": slice(0, 14), "JVL": slice(14, 21), "JAL": slice(21, 28), "JJL": slice(28, 35),
    "JTL": slice(35, 42), "CVL": slice(42, 44), "COL": slice(44, 45), "FLR": slice(45, 46),
}
DISTANCE_SCALE = 0.1  # [m] one unit of the COL and FLR rows
SUCCESS_TOLERANCE = spec.SUCCESS_TOLERANCE  # [m] 0.04: a throw succeeds below this error (paper Sec. IV-C)
_POINT_FRAME = {"wrist": "link7", "flange": "flange", "tcp": "tcp"}


# --------------------------------------------------------------------------------------
# Task space
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskSpace:
    """The targets the model serves (paper Sec. IV): r in [r_min, r_max], h in [h_min, h_max]."""

    r_min: float = 1.1  # [m] horizontal distance of the box from the base axis
    r_max: float = 2.0  # [m]
    h_min: float = 0.0  # [m] box height
    h_max: float = 0.3  # [m]
    tolerance: float = 1e-6  # [m] slack on the bounds for rounding

    def check(self, tau: torch.Tensor) -> torch.Tensor:
        """Raise ``ValueError`` unless every target ``tau: (..., 3) [m]`` lies in the task space."""
        tau = _check_vec3(tau, "tau")
        r = torch.linalg.vector_norm(tau[..., :2], dim=-1)
        h = tau[..., 2]
        tol = self.tolerance
        bad_r = (r < self.r_min - tol) | (r > self.r_max + tol)
        bad_h = (h < self.h_min - tol) | (h > self.h_max + tol)
        if bool(bad_r.any()) or bool(bad_h.any()):
            i = int(torch.nonzero((bad_r | bad_h).reshape(-1))[0])
            raise ValueError(
                f"target outside the task space: r = {float(r.reshape(-1)[i]):.4g} m, "
                f"h = {float(h.reshape(-1)[i]):.4g} m; served: r in [{self.r_min}, {self.r_max}] m, "
                f"h in [{self.h_min}, {self.h_max}] m, any theta")
        return tau


def _check_vec3(x: torch.Tensor, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        raise ValueError(f"{name} must be a float tensor of shape (..., 3)")
    if x.dim() == 0 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3) (x, y, z in metres), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    return x


def task_from_polar(r: torch.Tensor, theta: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """``(r, theta, h)``, each (...,) [m, rad, m] -> ``tau: (..., 3)`` = (r cos theta, r sin theta, h)."""
    return torch.stack([r * torch.cos(theta), r * torch.sin(theta), h], -1)


def polar_from_task(tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``tau: (..., 3)`` -> ``(r, theta, h)``, each (...,)."""
    _check_vec3(tau, "tau")
    return (torch.linalg.vector_norm(tau[..., :2], dim=-1),
            torch.atan2(tau[..., 1], tau[..., 0]), tau[..., 2])


def seen_tasks(dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The 40 training tasks T_s (SPEC section 5): r in 1.1..2.0 (0.1) x h in 0..0.3 (0.1). (40, 3)."""
    r = torch.tensor([1.1 + 0.1 * i for i in range(10)], dtype=dtype)
    h = torch.tensor([0.1 * j for j in range(4)], dtype=dtype)
    return _grid(r, h)


def unseen_tasks(dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The 27 test tasks: r in 1.15..1.95 (0.1) x h in {0.05, 0.15, 0.25}. (27, 3)."""
    r = torch.tensor([1.15 + 0.1 * i for i in range(9)], dtype=dtype)
    h = torch.tensor([0.05, 0.15, 0.25], dtype=dtype)
    return _grid(r, h)


def _grid(r: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    rr, hh = torch.meshgrid(r, h, indexing="ij")
    return torch.stack([rr, torch.zeros_like(rr), hh], -1).reshape(-1, 3)


def rotate_joint1(q: torch.Tensor, theta: torch.Tensor | float) -> torch.Tensor:
    """Serve a target at azimuth theta with a theta = 0 trajectory: q_1 += theta.

    ``q: (..., 7) [rad]``, ``theta``: float or broadcastable to ``q[..., 0]``. Returns a new
    tensor; joint 1's limits are checked by the constraint rows of the result.
    """
    robot.check_joints(q)
    theta = torch.as_tensor(theta, dtype=q.dtype, device=q.device)
    offset = torch.zeros_like(q)
    offset[..., 0] = theta
    return q + offset


# --------------------------------------------------------------------------------------
# Ballistics and the objective
# --------------------------------------------------------------------------------------
@dataclass
class Crossing:
    """Where a ball comes down through z = h, or its continuous surrogate."""

    point: torch.Tensor  # (..., 3) [m] crossing point; surrogate point where it never crosses
    time: torch.Tensor  # (...,) [s] flight time to that point
    crosses: torch.Tensor  # (...,) bool: the ball really comes down through z = h


def ballistic_crossing(p: torch.Tensor, v: torch.Tensor, h: torch.Tensor | float,
                       gravity: float = spec.GRAVITY) -> Crossing:
    """Drag-free flight from release position ``p`` and velocity ``v``, both (..., 3).

    The ball comes down through z = h at the larger root of p_z + v_z t - g t^2 / 2 = h,
    t* = (v_z + sqrt(D)) / g with D = v_z^2 + 2 g (p_z - h), when D >= 0 and t* > 0.
    Otherwise it never does; the surrogate then takes t* = max(0, v_z / g), the apex (or
    the release point if the ball already falls below h). The surrogate point lies below
    z = h, so the task error (:func:`task_error`) keeps the height deficit and the
    optimiser is pushed to throw higher. At D = 0 both branches give the same point, so
    the error is continuous across the boundary.
    """
    _check_vec3(p, "p")
    _check_vec3(v, "v")
    h = torch.as_tensor(h, dtype=p.dtype, device=p.device)
    vz = v[..., 2]
    D = vz * vz + 2.0 * gravity * (p[..., 2] - h)
    # sqrt clamped away from 0 so that its gradient stays finite at the boundary.
    root = torch.sqrt(D.clamp_min(1e-12))
    t_cross = (vz + root) / gravity
    crosses = (D >= 0) & (t_cross > 0)
    t_star = torch.where(D >= 0, t_cross, vz / gravity).clamp_min(0.0)
    drop = torch.zeros_like(p)
    drop[..., 2] = 0.5 * gravity
    point = p + v * t_star.unsqueeze(-1) - drop * (t_star * t_star).unsqueeze(-1)
    return Crossing(point=point, time=t_star, crosses=crosses)


def release_state(q_eta: torch.Tensor, dq_eta: torch.Tensor, model: robot.PandaModel = robot.PANDA):
    """TCP position (..., 3) [m] and linear velocity (..., 3) [m/s] at release, for (..., 7) inputs."""
    robot.check_same_shape(q_eta, ("dq_eta", dq_eta))
    kin = robot.forward_kinematics(q_eta, model)
    v, _ = robot.frame_velocity(kin, dq_eta, "tcp")
    return kin.frame("tcp")[1], v


def task_error(q_eta: torch.Tensor, dq_eta: torch.Tensor, tau: torch.Tensor,
               model: robot.PandaModel = robot.PANDA, task_space: TaskSpace | None = TaskSpace(),
               gravity: float = spec.GRAVITY) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance (...,) [m] from the ball's crossing of z = h to the target, and ``crosses`` (...,).

    ``q_eta, dq_eta: (..., 7)`` release state, ``tau: (..., 3)`` target (broadcast). Where the
    ball never comes down through z = h the distance is the surrogate of
    :func:`ballistic_crossing` and ``crosses`` is False. ``task_space=None`` skips the check
    that tau is a served target.
    """
    _check_vec3(tau, "tau")
    if task_space is not None:
        task_space.check(tau)
    p, v = release_state(q_eta, dq_eta, model)
    cross = ballistic_crossing(p, v, tau[..., 2], gravity)
    err = cross.point - tau
    return torch.sqrt((err * err).sum(-1).clamp_min(1e-18)), cross.crosses


@dataclass(frozen=True)
class ObjectiveConfig:
    """Weights of the paper's objective J (Sec. IV, "Objective")."""

    # w1 of J: small enough that a 1 cm task error (1e-4 m^2) dominates the integrated
    # squared jerk of a typical throw (~1e4-1e5 rad^2/s^5). The paper gives no value.
    w_jerk: float = 1e-9
    gravity: float = spec.GRAVITY  # [m/s^2]


@dataclass
class Objective:
    """Terms of J = J_task + w1 * integral ||dddq||^2 dt."""

    total: torch.Tensor  # (...,)
    task: torch.Tensor  # (...,) [m^2] squared task error
    jerk: torch.Tensor  # (...,) [rad^2/s^5] integral of squared jerk (unweighted)
    error: torch.Tensor  # (...,) [m] task error
    crosses: torch.Tensor  # (...,) bool


def objective(q_eta: torch.Tensor, dq_eta: torch.Tensor, dddq: torch.Tensor, t: torch.Tensor,
              tau: torch.Tensor, config: ObjectiveConfig = ObjectiveConfig(),
              model: robot.PandaModel = robot.PANDA,
              task_space: TaskSpace | None = TaskSpace()) -> Objective:
    """The paper's J for a batch of throws.

    ``q_eta, dq_eta: (..., 7)`` release state; ``dddq: (..., L, 7) [rad/s^3]`` jerk on the
    time grid ``t: (L,) [s]`` (trapezoidal integral); ``tau: (..., 3)`` targets.
    """
    robot.check_joints(dddq, "dddq")
    if t.dim() != 1 or t.shape[0] != dddq.shape[-2] or t.shape[0] < 2:
        raise ValueError(f"t must be a 1-D time grid of the L = {dddq.shape[-2]} jerk samples "
                         f"(L >= 2), got shape {tuple(t.shape)}")
    err, crosses = task_error(q_eta, dq_eta, tau, model, task_space, config.gravity)
    jerk = torch.trapezoid((dddq * dddq).sum(-1), t.to(dddq), dim=-1)
    task = err * err
    return Objective(total=task + config.w_jerk * jerk, task=task, jerk=jerk, error=err,
                     crosses=crosses)


# --------------------------------------------------------------------------------------
# Constraints
# --------------------------------------------------------------------------------------
def solver_limits() -> robot.PandaLimits:
    """The safety-margined limits that TO, TMO and rejection sampling use (SPEC section 2)."""
    return robot.PandaLimits().with_margin(robot.SafetyMargin())


def _safe_norm(x: torch.Tensor) -> torch.Tensor:
    """|x| of (3, N) vectors along dim 0, with a finite gradient at x = 0 (rest)."""
    return torch.sqrt((x * x).sum(0) + 1e-18)


def constraint_vector(q: torch.Tensor, dq: torch.Tensor, ddq: torch.Tensor, dddq: torch.Tensor,
                      limits: robot.PandaLimits, model: robot.PandaModel = robot.PANDA,
                      compiled: bool = False, kernel=None) -> torch.Tensor:
    """The 46 normalised constraint rows C(q, dq, ddq, dddq) <= 0 (rows in the module docstring).

    ``q, dq, ddq, dddq: (..., 7)`` -> ``(..., 46)``. FK runs once per state and is shared
    by the Cartesian, torque, collision and floor rows (``robot.state_checks``).
    ``compiled=True`` runs the same code through ``torch.compile`` (about 5x faster on a
    CPU; the first call in a process compiles for a few seconds, longer on a cold cache).
    ``kernel``: a compiled :func:`constraint_rows` for these very limits and model (an
    AOTInductor package, ``kernels.Kernels.rows32``), used instead of both.
    """
    robot.check_same_shape(q, ("dq", dq), ("ddq", ddq), ("dddq", dddq))
    states = [x.reshape(-1, robot.N_JOINTS).T.contiguous() for x in (q, dq, ddq, dddq)]
    if kernel is not None:
        rows = kernel(*states)
    elif compiled:
        robot.build_constants(model, q.dtype, q.device)
        rows = _compiled_rows()(*states, limits, model)
    else:
        rows = constraint_rows(*states, limits, model)  # (46, N)
    return rows.T.reshape(*q.shape[:-1], N_CONSTRAINTS)


def constraint_rows(qs: torch.Tensor, dqs: torch.Tensor, ddqs: torch.Tensor, dddqs: torch.Tensor,
                    limits: robot.PandaLimits, model: robot.PandaModel = robot.PANDA) -> torch.Tensor:
    """Rows (46, N) for states in the internal layout, each (7, N) (what the kernels compile)."""
    sc = robot.state_checks(qs, dqs, ddqs, _POINT_FRAME[limits.cartesian_point], model)
    return _rows_of(qs, dqs, ddqs, dddqs, sc, limits)


def _rows_of(qs: torch.Tensor, dqs: torch.Tensor, ddqs: torch.Tensor, dddqs: torch.Tensor,
             sc: robot.StateChecks, limits: robot.PandaLimits) -> torch.Tensor:
    """Rows (46, N) from the states (each (7, N)) and their FK/RNEA/capsule quantities ``sc``."""
    def lim(name: str) -> torch.Tensor:  # (7, 1), broadcasting over the N states
        return limits.tensor(name, qs)[:, None]

    q_lo, q_hi = lim("q_min"), lim("q_max")
    half = 0.5 * (q_hi - q_lo)
    return torch.cat([
        (qs - q_hi) / half,
        (q_lo - qs) / half,
        dqs.abs() / lim("dq_max") - 1.0,
        ddqs.abs() / lim("ddq_max") - 1.0,
        dddqs.abs() / lim("dddq_max") - 1.0,
        sc.torque.abs() / lim("torque_max") - 1.0,
        torch.stack([_safe_norm(sc.v_point) / limits.v_max - 1.0,
                     _safe_norm(sc.w_hand) / limits.w_max - 1.0,
                     (limits.min_self_distance - sc.self_distance) / DISTANCE_SCALE,
                     (limits.min_floor_clearance - sc.floor_clearance) / DISTANCE_SCALE]),
    ], 0)


@dataclass
class StateReport:
    """One pass over N states: the verdict rows, the nominal margins and the torques."""

    rows: torch.Tensor  # (N, 46) normalised rows against the checked (margined) limits, <= 0 satisfied
    nominal_worst: torch.Tensor  # (8,) each category's worst row (CATEGORIES order), nominal limits
    torque: torch.Tensor  # (N, 7) [N m] rigid-body inverse dynamics (RNEA, no friction)


def state_report(q: torch.Tensor, dq: torch.Tensor, ddq: torch.Tensor, dddq: torch.Tensor,
                 limits: robot.PandaLimits, nominal: robot.PandaLimits | None = None,
                 model: robot.PandaModel = robot.PANDA, kernel=None) -> StateReport:
    """The constraint rows against ``limits``, the per-category worst against ``nominal``
    (default ``robot.PandaLimits()``) and the torques, from one pass of FK, RNEA and capsules.

    ``q, dq, ddq, dddq: (N, 7)`` [rad, rad/s, rad/s^2, rad/s^3] -> :class:`StateReport`. The
    rows equal :func:`constraint_vector` with ``limits``; the torques equal
    ``robot.inverse_dynamics``. This is the check of an executed throw: its verdict, the margins
    its log reports and the effort it logs come from the same FK and RNEA. ``kernel``: a
    compiled :func:`state_report_rows` for these limits and model (``kernels.Kernels.report64``).
    """
    robot.check_same_shape(q, ("dq", dq), ("ddq", ddq), ("dddq", dddq))
    if q.ndim != 2 or q.shape[-1] != robot.N_JOINTS:
        raise ValueError(f"q must have shape (N, 7), got {tuple(q.shape)}")
    nominal = robot.PandaLimits() if nominal is None else nominal
    if nominal.cartesian_point != limits.cartesian_point:
        raise ValueError(f"limits and nominal must limit the same Cartesian point, got "
                         f"{limits.cartesian_point!r} and {nominal.cartesian_point!r}")
    states = [x.T.contiguous() for x in (q, dq, ddq, dddq)]
    if kernel is not None:
        rows, nominal_worst, torque = kernel(*states)
    else:
        rows, nominal_worst, torque = state_report_rows(*states, limits, nominal, model)
    return StateReport(rows=rows.T, nominal_worst=nominal_worst, torque=torque.T)


def state_report_rows(qs: torch.Tensor, dqs: torch.Tensor, ddqs: torch.Tensor, dddqs: torch.Tensor,
                      limits: robot.PandaLimits, nominal: robot.PandaLimits,
                      model: robot.PandaModel = robot.PANDA) -> tuple[torch.Tensor, ...]:
    """:func:`state_report` in the internal layout (each state ``(7, N)``): rows ``(46, N)``,
    nominal worst ``(8,)``, torques ``(7, N)`` (what the kernels compile)."""
    sc = robot.state_checks(qs, dqs, ddqs, _POINT_FRAME[limits.cartesian_point], model)
    rows = _rows_of(qs, dqs, ddqs, dddqs, sc, limits)
    nominal_worst = category_worst(_rows_of(qs, dqs, ddqs, dddqs, sc, nominal).amax(1))
    return rows, nominal_worst, sc.torque


@functools.cache
def _compiled_rows():
    # Built on first use, never at import. dynamic=True: one compilation serves every N.
    return torch.compile(constraint_rows, dynamic=True)


def category_worst(C: torch.Tensor) -> torch.Tensor:
    """Worst (largest) row of each category: ``C: (..., 46) -> (..., 8)`` in ``CATEGORIES`` order."""
    if C.shape[-1] != N_CONSTRAINTS:
        raise ValueError(f"C must have {N_CONSTRAINTS} rows in its last dimension, got {C.shape[-1]}")
    return torch.stack([C[..., CATEGORY_ROWS[c]].amax(-1) for c in CATEGORIES], -1)


@dataclass
class Satisfaction:
    """Per-category satisfaction of whole trajectories (every time sample), paper Table I."""

    ok: torch.Tensor  # (..., 8) bool, columns in CATEGORIES order
    worst: torch.Tensor  # (..., 8) worst normalised row value over time (<= 0 is satisfied)

    def __getitem__(self, category: str) -> torch.Tensor:
        """``sat["JVL"]``: (...,) bool."""
        return self.ok[..., CATEGORIES.index(category)]

    @property
    def all(self) -> torch.Tensor:
        """(...,) bool: every category satisfied."""
        return self.ok.all(-1)


def satisfaction(q: torch.Tensor, dq: torch.Tensor, ddq: torch.Tensor, dddq: torch.Tensor,
                 limits: robot.PandaLimits | None = None,
                 model: robot.PandaModel = robot.PANDA) -> Satisfaction:
    """Check trajectories ``(..., L, 7)`` sampled at L times against ``limits``.

    ``limits=None`` means the nominal ``robot.PandaLimits()``, as evaluation uses. A
    category is satisfied when all its rows are <= 0 at every one of the L samples; the
    caller chooses the time grid (evaluation uses a dense one).
    """
    if q.dim() < 2:
        raise ValueError(f"q must have shape (..., L, 7) (a trajectory of L samples), got {tuple(q.shape)}")
    limits = robot.PandaLimits() if limits is None else limits
    worst = category_worst(constraint_vector(q, dq, ddq, dddq, limits, model)).amax(-2)
    return Satisfaction(ok=worst <= 0.0, worst=worst)


# --------------------------------------------------------------------------------------
# Table I metrics
# --------------------------------------------------------------------------------------
@dataclass
class ThrowMetrics:
    """The paper's Table I judgement of a batch of B throws."""

    error: torch.Tensor  # (B,) [m] landing error (the surrogate where the ball never crosses z = h)
    crosses: torch.Tensor  # (B,) bool: the ball comes down through the target height
    success: torch.Tensor  # (B,) bool: crosses and error < tolerance
    ok: torch.Tensor  # (B, 8) bool per category, CATEGORIES order, every time sample


def throw_metrics(q: torch.Tensor, dq: torch.Tensor, ddq: torch.Tensor, dddq: torch.Tensor,
                  q_eta: torch.Tensor, dq_eta: torch.Tensor, tau: torch.Tensor,
                  limits: robot.PandaLimits | None = None, tolerance: float = SUCCESS_TOLERANCE,
                  model: robot.PandaModel = robot.PANDA) -> ThrowMetrics:
    """Success, landing error and per-category satisfaction of throws (paper Sec. IV-C).

    ``q .. dddq: (B, L, 7)`` on the caller's time grid; ``q_eta, dq_eta: (B, 7)`` the
    release state; ``tau: (3,)`` or ``(B, 3)`` [m] the target. A throw succeeds when the
    ball comes down through z = h within ``tolerance`` of the target; the categories are
    judged against ``limits`` (None: nominal) at every sample.
    """
    sat = satisfaction(q, dq, ddq, dddq, limits, model)
    err, crosses = task_error(q_eta, dq_eta, tau.to(q_eta).expand(q_eta.shape[0], 3), model, task_space=None)
    return ThrowMetrics(error=err, crosses=crosses, success=crosses & (err < tolerance), ok=sat.ok)


def summarise(parts: list[ThrowMetrics]) -> dict:
    """Pool batches into one Table I row: ``n``, ``SR`` [%], ``Error`` [m, mean], each
    category [% satisfied] and ``All`` [% satisfying every category]. An empty pool gives
    ``{"n": 0}``."""
    parts = [p for p in parts if p.error.numel()]
    if not parts:
        return {"n": 0}
    success = torch.cat([p.success for p in parts]).double()
    ok = torch.cat([p.ok for p in parts])  # (N, 8) bool
    row = {"n": int(success.numel()), "SR": 100 * float(success.mean()),
           "Error": float(torch.cat([p.error for p in parts]).double().mean())}
    row.update({c: 100 * float(ok[:, i].double().mean()) for i, c in enumerate(CATEGORIES)})
    row["All"] = 100 * float(ok.all(1).double().mean())  # every category at once
    return row
