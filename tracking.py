"""A joint-position controller's tracking error, identified from executed throws; the command cancelling it.

A Franka arm under joint position control follows the stream it is sent through its own joint
impedance servo. That servo leaves an error that the plan knows in advance: franka-sim's (and, in
kind, the arm's) is ``tau = K (q_c - q) + D (dq_c - dq)`` with gravity compensated, so the joint
torque the motion needs, ``tau_req = M(q) ddq + C(q, dq) dq + friction``, is paid for by an error
``e = q_c - q`` with ``K e + D de/dt = tau_req``: a first-order low-pass, time constant ``D / K``,
of ``tau_req / K``. Near the release the heavy joints decelerate hard, the low-pass lags, and
``de/dt`` moves the measured release velocity off the planned one (0.06 m/s at the TCP, about
2.5 %, on franka-sim: 4 cm at 1.5 m).

The model, per joint ``j`` (``J`` joints, ``N`` cycles at 1 kHz; the plan's own dynamics model
gives ``tau_j``, with gravity removed, as the robot compensates it)::

    e_j = LP_{T_j}( a_j tau_j + c_j tanh(dq_j / eps) ) + b_j dq_j       # LP: y' = (x - y) / T

``a`` [rad / N m] is the servo's compliance (1 / K where the plan's inertias are the robot's),
``b`` [s] a lag (the command arrives a cycle late and its velocity is a backward difference),
``c`` [rad] the dry friction's share. :func:`identify` fits them by least squares from execution
logs (``execute.py``'s record: the commanded and the measured positions at every cycle of the
throw), with ``T_j`` from a grid. :func:`compensate` returns the command ``q_c = q_p + e(q_p)``: to first
order the servo then leaves ``q = q_p``, the plan.

Usage::

    python tracking.py identify runs/x/*.exec.mcap --out checkpoints/tracking_fr3_franka_sim.json
    python execute.py LOG --robot-ip 127.0.0.1 --feedforward checkpoints/tracking_fr3_franka_sim.json
    python tracking.py plot before.exec.mcap after.exec.mcap --out tracking.png   # the error, looked at

A model is the controller's, not the plan's: identify it on the arm (or simulator) it will run
on, from throws run without it. Units rad, rad/s, N m, s; 1 kHz throughout.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from dataclasses import asdict, dataclass, field

import numpy as np

RATE = 1000.0  # [Hz] the controller's rate
FRICTION_EPS = 0.01  # [rad/s] the width of the dry-friction sign, tanh(dq / eps)
TIME_CONSTANTS = (0.01, 0.02, 0.03, 0.04, 0.06, 0.08, 0.1, 0.12, 0.15, 0.2)  # [s] the grid T is fit on
FORMAT = 1  # the JSON file's format version


@dataclass(frozen=True)
class TrackingModel:
    """The tracking error model of one robot's joint-position controller (``J`` joints)."""

    robot: str  # the robot description's name (robots.py)
    compliance: tuple  # a: (J,) [rad / N m], the error per unit of the motion's torque
    lag: tuple  # b: (J,) [s], the error per unit of velocity
    friction: tuple  # c: (J,) [rad], the error per unit of the friction sign
    time_constant: tuple  # T: (J,) [s], the low-pass the error follows
    r2: tuple = ()  # (J,) the fit's share of the error variance explained, per joint
    source: str = ""  # what it was identified from (logs, cycles)
    cycles: int = 0  # how many 1 kHz cycles the fit saw

    def __post_init__(self) -> None:
        J = len(self.compliance)
        for name in ("lag", "friction", "time_constant"):
            if len(getattr(self, name)) != J:
                raise ValueError(f"TrackingModel.{name}: {len(getattr(self, name))} joints, compliance {J}")
        if any(not (x > 0 and math.isfinite(x)) for x in self.time_constant):
            raise ValueError(f"TrackingModel.time_constant must be positive, finite: {self.time_constant}")


def motion_torque(q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, model: object) -> np.ndarray:
    """The joint torque ``(N, J)`` [N m] the motion ``q, dq, ddq: (N, J)`` needs, gravity removed."""
    import torch

    import robot

    qt, dqt, ddqt = (torch.as_tensor(x, dtype=torch.float64) for x in (q, dq, ddq))
    with torch.no_grad():  # the robot compensates gravity: the arm's RNEA without it (as robot.mass_matrix)
        return robot.inverse_dynamics(qt, dqt, ddqt, dataclasses.replace(model, gravity=0.0)).numpy()


def derivatives(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration ``(N, J)`` of positions ``q: (N, J)`` at 1 kHz, by central differences."""
    if q.ndim != 2 or q.shape[0] < 3:
        raise ValueError(f"q must be (N >= 3, J) positions at {RATE:g} Hz, got shape {q.shape}")
    dq = np.gradient(q, 1.0 / RATE, axis=0)
    return dq, np.gradient(dq, 1.0 / RATE, axis=0)


def low_pass(x: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``y' = (x - y) / T`` from ``y = 0``, backward Euler at 1 kHz; ``x: (N, J)``, ``T: (J,)`` [s]."""
    from scipy.signal import lfilter

    alpha = (1.0 / RATE) / (np.asarray(T, dtype=np.float64) + 1.0 / RATE)
    out = np.empty_like(x, dtype=np.float64)
    for j in range(x.shape[1]):
        out[:, j] = lfilter([alpha[j]], [1.0, alpha[j] - 1.0], x[:, j])
    return out


def _features(tau: np.ndarray, dq: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``(N, J, 3)``: the torque and the friction sign low-passed at ``T: (J,)``, and the velocity."""
    J = tau.shape[1]
    filtered = low_pass(np.concatenate([tau, np.tanh(dq / FRICTION_EPS)], axis=1), np.concatenate([T, T]))
    return np.stack([filtered[:, :J], dq, filtered[:, J:]], axis=-1)


def predicted_error(tm: TrackingModel, q: np.ndarray, model: object) -> np.ndarray:
    """The error ``e = q_c - q: (N, J)`` [rad] the controller leaves sent ``q: (N, J)`` at 1 kHz from rest."""
    dq, ddq = derivatives(q)
    tau = motion_torque(q, dq, ddq, model)
    w = np.stack([tm.compliance, tm.lag, tm.friction], axis=-1)  # (J, 3)
    return np.einsum("njk,jk->nj", _features(tau, dq, np.asarray(tm.time_constant, dtype=np.float64)), w)


def compensate(tm: TrackingModel, q: np.ndarray, model: object, taper: int = 0) -> np.ndarray:
    """The command ``(N, J)`` [rad] under which the controller follows ``q: (N, J)`` (1 kHz, from rest
    to rest): ``q + e(q)``. The first and the last ``taper`` rows (stands, or a slow approach) blend
    the correction in from 0 and out to 0 along a quintic smoothstep, so that the command starts
    and ends exactly where ``q`` does, at rest."""
    N, J = q.shape
    if len(tm.compliance) != J:
        raise ValueError(f"the tracking model is for {len(tm.compliance)} joints, the command has {J}")
    e = predicted_error(tm, q, model)
    if taper > 0:
        if not 1 < taper <= N // 2:
            raise ValueError(f"taper must be in (1, {N // 2}] rows (half of the {N}), got {taper}")
        s = np.linspace(0.0, 1.0, taper)
        ramp = s**3 * (10 - 15 * s + 6 * s**2)  # 0 -> 1, its first two derivatives 0 at both ends
        w = np.ones(N)
        w[:taper], w[N - taper:] = ramp, ramp[::-1]
        e = e * w[:, None]
    return q + e


@dataclass
class Identification:
    """One fit of :func:`identify`: the model, and the data it saw (``N`` cycles, ``J`` joints)."""

    model: TrackingModel
    error: np.ndarray = field(repr=False)  # (N, J) [rad] the measured e = q_c - q
    predicted: np.ndarray = field(repr=False)  # (N, J) [rad] the model's


def _huber_fit(X: np.ndarray, y: np.ndarray, iterations: int = 6) -> np.ndarray:
    """Least squares ``X w ~ y`` (``X: (N, P)``, ``y: (N,)``) with Huber weights, iteratively reweighted:
    a cycle the controller did not serve (a lost or late state, the servo's catch-up after it)
    weighs as an outlier, not as a square."""
    w, *_ = np.linalg.lstsq(X, y, rcond=None)
    for _ in range(iterations):
        r = y - X @ w
        # Huber's tuning for 95 % efficiency on Gaussian noise, on the residuals' robust scale (MAD);
        # floored, so that an exact fit does not weigh every residual as an outlier
        scale = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        k = 1.345 * max(scale, 1e-9 * float(np.std(y)), 1e-15)
        wt = np.minimum(1.0, k / np.maximum(np.abs(r), 1e-300))
        sw = np.sqrt(wt)
        w, *_ = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)
    return w


def identify(runs: list, description: object, source: str = "") -> Identification:
    """Fit a :class:`TrackingModel` to ``runs``: a list of ``(q_c, q)`` pairs, each ``(N_i, J)`` [rad] at
    1 kHz, the positions commanded and measured over one run that starts at rest. Per joint, for each
    ``T`` of :data:`TIME_CONSTANTS`, Huber-weighted least squares for ``(a, b, c)``; the ``T`` whose fit
    explains most of the error's variance (``r2``, outliers included) wins. The features are the
    command's: without a feedforward, the plan's, which is what :func:`compensate` evaluates them at
    (the measured motion differs from it by the error, a second-order difference)."""
    if not runs:
        raise ValueError("identify needs at least one run (commanded, measured)")
    J = description.dof
    feats, errs = [], []
    for k, (q_c, q) in enumerate(runs):
        q_c, q = np.asarray(q_c, dtype=np.float64), np.asarray(q, dtype=np.float64)
        if q_c.shape != q.shape or q_c.ndim != 2 or q_c.shape[1] != J:
            raise ValueError(f"run {k}: commanded {q_c.shape} and measured {q.shape} must both be (N, {J})")
        dq, ddq = derivatives(q_c)
        feats.append((motion_torque(q_c, dq, ddq, description.model), dq))
        errs.append(q_c - q)
    a, b, c, T, r2 = (np.zeros(J) for _ in range(5))
    pred_best = [None] * J
    for j in range(J):
        y = np.concatenate([e[:, j] for e in errs])
        var = float(((y - y.mean()) ** 2).sum())
        best = None
        for tc in TIME_CONSTANTS:
            X = np.concatenate([_features(tau[:, j:j + 1], dq[:, j:j + 1], np.array([tc]))[:, 0]
                                for tau, dq in feats])  # (N, 3)
            w = _huber_fit(X, y)
            r = y - X @ w
            # T by the plain share explained. Chosen by the Huber loss instead, T came out at franka-sim's
            # own 0.1 s on joints 1-5, but the model predicted the release speed of 45 held-out runs
            # worse (median error -0.009 against 0.001 m/s; docs/NOTES.md section 19).
            score = 1.0 - float(r @ r) / var if var > 0 else 0.0
            if best is None or score > best[0]:
                best = (score, tc, w, X @ w)
        r2[j], T[j], (a[j], b[j], c[j]), pred_best[j] = best[0], best[1], best[2], best[3]
    tm = TrackingModel(robot=description.name, compliance=tuple(a), lag=tuple(b), friction=tuple(c),
                       time_constant=tuple(T), r2=tuple(r2), source=source,
                       cycles=int(sum(e.shape[0] for e in errs)))
    error = np.concatenate(errs)
    return Identification(model=tm, error=error, predicted=np.stack(pred_best, axis=1))


def save(tm: TrackingModel, path: str | os.PathLike) -> None:
    """Write ``tm`` as JSON (with its format version)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump({"format": FORMAT, **asdict(tm)}, f, indent=1)
        f.write("\n")


def load(path: str | os.PathLike, robot_name: str | None = None) -> TrackingModel:
    """Read a model written by :func:`save`; ``robot_name``: refuse one identified on another robot."""
    try:
        with open(path) as f:
            raw = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a tracking model ({type(exc).__name__}: {exc})") from None
    if raw.pop("format", None) != FORMAT:
        raise ValueError(f"{path}: not a tracking model of format {FORMAT} (python tracking.py identify)")
    try:
        tm = TrackingModel(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
    except TypeError as exc:
        raise ValueError(f"{path}: not a tracking model: {exc}") from None
    if robot_name is not None and tm.robot != robot_name:
        raise ValueError(f"{path} is the {tm.robot}'s tracking model; the robot here is the {robot_name}")
    return tm


def runs_of(paths: list, max_lost: int = 5) -> tuple[list, str]:
    """The ``(q_c, q)`` pairs of execution logs (``execute.py``'s ``.exec.mcap``) that ran to their end,
    over the throw on the 1 kHz grid, and the robot they were run on; a log that is not one is
    refused, naming it. A run that lost more than ``max_lost`` cycles is left out: the host, not the
    controller, made its error (the servo's catch-up after a starved cycle)."""
    import execlog
    from planlog import LogError, read_log

    runs, robot_name = [], None
    for p in paths:
        try:
            log = read_log(p)
            ex = execlog.read_execution(p)
        except (OSError, LogError) as exc:
            raise ValueError(f"{p}: {exc}") from None
        if ex is None:
            raise ValueError(f"{p} is a plan log, not an execution log (execute.py writes those)")
        if robot_name not in (None, log.robot):
            raise ValueError(f"{p} ran on the {log.robot}, the logs before on the {robot_name}")
        robot_name = log.robot
        if ex.info.get("feedforward"):
            raise ValueError(f"{p} ran with a feedforward already; identify from runs without one")
        # lost_cycles counts the whole stream (approach, stands, throw): a strict rule
        if ex.info.get("outcome") != "completed" or int(ex.info.get("lost_cycles", 0) or 0) > max_lost:
            continue
        if ex.t.shape[0] < 3:
            raise ValueError(f"{p}: {ex.t.shape[0]} measured cycles, too few to fit")
        # On the robot's clock a lost cycle is a gap in the stamps: back onto the 1 kHz grid.
        t = np.arange(int(round(ex.t[-1] * RATE)) + 1) / RATE
        t = t[t >= ex.t[0]]
        runs.append((execlog.columns_at(ex.t, ex.q_c, t), execlog.columns_at(ex.t, ex.q, t)))
    return runs, robot_name


def plot(paths: list, out: str, labels: list | None = None) -> str:
    """A figure of executed throws against their plans: per log, the measured error q_plan - q of
    each joint [mrad] and the TCP speed measured minus planned [m/s], around the release. Returns ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    import execlog
    import robot
    import robots
    from planlog import read_log

    fig, axes = plt.subplots(2, len(paths), figsize=(5.5 * len(paths), 6.5), squeeze=False, sharey="row")
    for k, p in enumerate(paths):
        log, ex = read_log(p), execlog.read_execution(p)
        if ex is None:
            raise ValueError(f"{p} is a plan log, not an execution log")
        model = robots.get(log.robot).model
        q_plan, dq_plan = execlog.columns_at(log.t, log.q, ex.t), execlog.columns_at(log.t, log.dq, ex.t)

        def speed(q: np.ndarray, dq: np.ndarray) -> np.ndarray:
            v, _ = robot.tcp_velocity(torch.as_tensor(q), torch.as_tensor(dq), model)
            return torch.linalg.vector_norm(v, dim=-1).numpy()

        release = log.plans[-1].release_time
        ax = axes[0, k]
        for j in range(q_plan.shape[1]):
            ax.plot(ex.t - release, 1e3 * (q_plan[:, j] - ex.q[:, j]), lw=1, label=f"joint {j + 1}")
        ff = "with the feedforward" if ex.info.get("feedforward") else "without a feedforward"
        ax.set_title(f"{labels[k] if labels else os.path.basename(p)}\n{ff}", fontsize=9)
        ax.set_ylabel("q_plan - q measured [mrad]")
        ax.axvline(0.0, color="k", lw=0.8)
        ax = axes[1, k]
        ax.plot(ex.t - release, speed(ex.q, ex.dq) - speed(q_plan, dq_plan), color="tab:red", lw=1)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_ylabel("TCP speed, measured - planned [m/s]")
        ax.set_xlabel("time from the planned release [s]")
        for ax in axes[:, k]:
            ax.set_xlim(-1.0, 0.3)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    """``python tracking.py identify LOGS --out FILE`` or ``plot LOGS --out PNG``; the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    pp = sub.add_parser("plot", help="executed throws against their plans: tracking and TCP speed error")
    pp.add_argument("logs", nargs="+", help="execution logs (.exec.mcap), one column each")
    pp.add_argument("--out", required=True, help="the PNG")
    pp.add_argument("--labels", nargs="*", default=None, help="a title per log")
    idp = sub.add_parser("identify", help="fit a tracking model to execution logs (.exec.mcap)")
    idp.add_argument("logs", nargs="+", help="execution logs of throws run without a feedforward")
    idp.add_argument("--out", required=True, help="the model's JSON file")
    idp.add_argument("--max-lost", type=int, default=5, help="leave out runs that lost more cycles (5)")
    args = ap.parse_args(argv)
    if args.command == "plot":
        if args.labels and len(args.labels) != len(args.logs):
            print(f"tracking.py: {len(args.labels)} labels for {len(args.logs)} logs", file=sys.stderr)
            return 2
        try:
            print(f"tracking.py: {plot(args.logs, args.out, args.labels)}")
        except (OSError, ValueError) as exc:
            print(f"tracking.py: {exc}", file=sys.stderr)
            return 2
        return 0
    import robots

    try:
        runs, robot_name = runs_of(args.logs, args.max_lost)
    except ValueError as exc:
        print(f"tracking.py: {exc}", file=sys.stderr)
        return 2
    if not runs:
        print(f"tracking.py: none of the {len(args.logs)} logs ran to its end within {args.max_lost} lost "
              "cycles: nothing to fit",
              file=sys.stderr)
        return 2
    description = robots.get(robot_name)
    fit = identify(runs, description, source=f"{len(runs)} of {len(args.logs)} execution logs (completed, "
                   f"<= {args.max_lost} lost cycles)")
    save(fit.model, args.out)
    tm = fit.model
    print(f"tracking.py: the {tm.robot}'s tracking model from {len(runs)} runs"
          f" ({tm.cycles} cycles): {args.out}")
    for j in range(description.dof):
        print(f"  joint {j + 1}: 1/a {1 / tm.compliance[j]:8.0f} N m/rad, b {tm.lag[j] * 1e3:6.2f} ms, "
              f"c {tm.friction[j] * 1e3:6.3f} mrad, T {tm.time_constant[j]:.2f} s, R^2 {tm.r2[j]:.3f}, "
              f"error rms {np.sqrt(np.mean(fit.error[:, j] ** 2)) * 1e3:.2f} -> "
              f"{np.sqrt(np.mean((fit.error[:, j] - fit.predicted[:, j]) ** 2)) * 1e3:.2f} mrad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
