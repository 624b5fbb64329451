"""The paper's SciPy baselines of trajectory optimisation: SLSQP and COBYLA on one throw (Table I).

The same problem as ``trajopt.adam``: the eq. (2) curve (``trajopt.CurveConfig``), the paper's
objective J (``throw_task.objective``), the K constraint rows of the robot's margined limits
(``throw_task.row_layout``: 46 for the Panda, 52 for the FR3) at a fixed collocation grid, and
the same dense check (``trajopt.dense_check``) to decide whether the result is a valid throw.
SLSQP gets exact Jacobians from torch (forward-mode AD); COBYLA is derivative-free. Run by
``bench/table1.py`` and ``bench/trajopt.py``.

Conventions as ``trajopt``: rad, s, m; one problem (P = 1), D joints.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

import robot
import throw_task as tt
from robot import RobotDescription
from trajopt import CurveConfig, CurveParams, dense_check, evaluate, release, release_bounds


@dataclass(frozen=True)
class ScipyConfig:
    """The paper's SLSQP / COBYLA baselines on the same curve, objective and constraints."""

    method: str = "SLSQP"  # "SLSQP" or "COBYLA"
    n_points: int = 40  # fixed collocation grid for the constraints
    max_iters: int = 300
    error_tol: float = 0.01  # [m]
    dense_points: int = 1001
    time_limit: float = 120.0  # [s] wall-clock cap per problem


@dataclass
class ScipyResult:
    """Outcome of one SciPy problem."""

    params: CurveParams  # (1, ...)
    converged: bool  # passed the dense check
    seconds: float
    iterations: int
    error: float  # [m]
    message: str


def scipy_solve(tau: torch.Tensor, init: CurveParams, description: RobotDescription,
                cfg: ScipyConfig = ScipyConfig(), limits: robot.Limits | None = None,
                curve: CurveConfig = CurveConfig()) -> ScipyResult:
    """One problem ``tau: (3,)`` [m] from ``init`` (batch of 1) with ``scipy.optimize.minimize``,
    for the robot ``description`` (``limits``: by default ``tt.solver_limits(description)``).

    Objective: the paper's J. Constraints: the K rows of ``tt.row_layout(limits)`` at every
    collocation point as inequalities (SciPy's convention c(x) >= 0, so -C), and the error bound
    as one more. SLSQP gets exact Jacobians from torch; COBYLA is derivative-free.
    """
    from scipy.optimize import minimize

    if cfg.method not in ("SLSQP", "COBYLA"):
        raise ValueError(f"ScipyConfig.method={cfg.method!r}; accepted: SLSQP, COBYLA")
    limits = tt.solver_limits(description) if limits is None else limits
    model = description.model
    n_rows = tt.row_layout(limits).n
    t = torch.linspace(0.0, curve.horizon, cfg.n_points, dtype=torch.float64)
    tau64 = tau.reshape(1, 3).to(torch.float64)
    lo, hi = release_bounds(curve)

    def values(x: torch.Tensor) -> torch.Tensor:
        """x: (D,) -> [J, error, C rows...]: everything SciPy asks for, in one vector."""
        p = CurveParams.unpack(x.reshape(1, -1), curve.n_bases)
        st = evaluate(p, t, curve)
        C = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, limits, model).reshape(-1)
        q_eta, dq_eta = release(p, curve)
        J = tt.objective(q_eta, dq_eta, st.dddq, t, tau64, model, task_space=None)
        return torch.cat([J.total, J.error, C])

    cache: dict = {}
    grad = cfg.method == "SLSQP"

    def at(xv: np.ndarray) -> dict:
        """Values (and, for SLSQP, their Jacobian by forward-mode AD) at xv, cached for the last x."""
        key = xv.tobytes()
        if key not in cache:
            x = torch.as_tensor(xv, dtype=torch.float64)
            with torch.no_grad():
                out = {"f": values(x).numpy()}
            if grad:
                out["df"] = torch.autograd.functional.jacobian(values, x, vectorize=True,
                                                               strategy="forward-mode").numpy()
            cache.clear()
            cache[key] = out
        return cache[key]

    # SciPy's inequality convention is c(x) >= 0: -C for the rows, tol - error for the task.
    sign = np.concatenate([[-1.0], -np.ones(n_rows * cfg.n_points)])
    offset = np.concatenate([[cfg.error_tol], np.zeros(n_rows * cfg.n_points)])
    cons = [{"type": "ineq", "fun": lambda xv: offset + sign * at(xv)["f"][1:]}]
    kwargs = {}
    if grad:
        cons[0]["jac"] = lambda xv: sign[:, None] * at(xv)["df"][1:]
        kwargs["jac"] = lambda xv: at(xv)["df"][0]
    x0 = init.pack().detach().to(torch.float64).numpy().ravel()
    deadline = time.perf_counter() + cfg.time_limit
    iterations = [0]

    def callback(*_):
        iterations[0] += 1
        if time.perf_counter() > deadline:
            raise StopIteration  # SciPy >= 1.11 stops cleanly on StopIteration in callbacks

    bounds = [(None, None)] * (x0.size - 1) + [(lo, hi)]
    if cfg.method == "COBYLA":  # eta's bounds as constraints, the form COBYLA takes everywhere
        cons.append({"type": "ineq", "fun": lambda xv: np.array([xv[-1] - lo, hi - xv[-1]])})
        bounds = None
    start = time.perf_counter()
    res = minimize(lambda xv: at(xv)["f"][0], x0, method=cfg.method, constraints=cons, bounds=bounds,
                   options={"maxiter": cfg.max_iters}, callback=callback, **kwargs)
    seconds = time.perf_counter() - start
    params = CurveParams.unpack(torch.as_tensor(res.x, dtype=torch.float64).reshape(1, -1), curve.n_bases)
    check = dense_check(params, tau64, limits, model, curve, cfg.dense_points, cfg.error_tol)
    return ScipyResult(params=params, converged=bool(check.valid[0]), seconds=seconds,
                       iterations=int(getattr(res, "nit", iterations[0]) or iterations[0]),
                       error=float(check.error[0]), message=str(res.message))
