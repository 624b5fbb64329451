"""The ball: its drag-free flight, where it comes down through the box height, the landing
error, and the release window of a throw. The one place this physics is written.

Used by the task objective (``throw_task.task_error``), trajectory optimisation, TMO, the
planner's rejection check and release windows, the log's scene, the judge (``replay.py``) and
the benchmarks. Imports nothing of the project but ``spec``, so the judge can use it without
reaching the planner's side.

Paper Sec. IV ("the ball flies ballistically from the TCP at eta"); SPEC sections 5 and 8.

Conventions
-----------
- Units: m, s. World frame = robot base, z up; gravity ``spec.GRAVITY`` along -z.
- The ball leaves the TCP at the release with the TCP's linear velocity and flies without
  drag. It "comes down through z = h" at the larger root of p_z + v_z t - g t^2 / 2 = h.
- The landing error is the distance in the plane z = h from that crossing to the target.
- The release window of a throw is the widest [eta - early, eta + late] whose every release
  instant lands within the tolerance (SPEC section 8). :data:`WINDOW_OFFSETS` are the release
  offsets at which TMO's window term and the planner's window estimate look.
- Shape legend: ``...`` any batch shape.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

import spec

# [s] release offsets (both signs) of TMO's window term and of the planner's window estimate
WINDOW_OFFSETS = (0.005, 0.010)


def check_vec3(x: torch.Tensor, name: str) -> torch.Tensor:
    """Raise a clear ``ValueError`` unless ``x`` is a finite float tensor of shape (..., 3) [m]."""
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        raise ValueError(f"{name} must be a float tensor of shape (..., 3)")
    if x.dim() == 0 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3) (x, y, z in metres), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    return x


# --------------------------------------------------------------------------------------
# Flight (torch: batched, differentiable)
# --------------------------------------------------------------------------------------
@dataclass
class Crossing:
    """Where a ball comes down through z = h, or its continuous surrogate."""

    point: torch.Tensor  # (..., 3) [m] crossing point; surrogate point where it never crosses
    time: torch.Tensor  # (...,) [s] flight time to that point
    crosses: torch.Tensor  # (...,) bool: the ball really comes down through z = h


def crossing(p: torch.Tensor, v: torch.Tensor, h: torch.Tensor | float,
             gravity: float = spec.GRAVITY) -> Crossing:
    """Drag-free flight from release position ``p`` and velocity ``v``, both (..., 3).

    The ball comes down through z = h at the larger root of p_z + v_z t - g t^2 / 2 = h,
    t* = (v_z + sqrt(D)) / g with D = v_z^2 + 2 g (p_z - h), when D >= 0 and t* > 0.
    Otherwise it never does; the surrogate then takes t* = max(0, v_z / g), the apex (or
    the release point if the ball already falls below h). The surrogate point lies below
    z = h, so the task error (:func:`landing_error`) keeps the height deficit and the
    optimiser is pushed to throw higher. At D = 0 both branches give the same point, so
    the error is continuous across the boundary.
    """
    check_vec3(p, "p")
    check_vec3(v, "v")
    return _crossing(p, v, torch.as_tensor(h, dtype=p.dtype, device=p.device), gravity)


def _crossing(p: torch.Tensor, v: torch.Tensor, h: torch.Tensor, gravity: float) -> Crossing:
    """:func:`crossing` without its input checks (no data-dependent branch: the compiled kernels
    trace it); ``h`` a tensor broadcasting with ``p[..., 2]``."""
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


def landing_error(p: torch.Tensor, v: torch.Tensor, tau: torch.Tensor,
                  gravity: float = spec.GRAVITY, check: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance (...,) [m] from where a ball released at ``p`` with ``v`` (both (..., 3)) comes
    down through the height of ``tau: (..., 3)`` to ``tau``, and ``crosses`` (...,) bool. Where
    it never comes down the distance is :func:`crossing`'s surrogate and ``crosses`` is False.
    ``check=False`` skips the input checks (shapes, finite values), which branch on the data: for
    code that is traced and compiled (``throw_task.release_report_rows``)."""
    if check:
        check_vec3(p, "p")
        check_vec3(v, "v")
        check_vec3(tau, "tau")
    cross = _crossing(p, v, tau[..., 2], gravity)
    err = cross.point - tau
    return torch.sqrt((err * err).sum(-1).clamp_min(1e-18)), cross.crosses


def path(p: torch.Tensor, v: torch.Tensor, s: torch.Tensor, gravity: float = spec.GRAVITY) -> torch.Tensor:
    """Ball positions ``(..., S, 3)`` [m] at ``s: (S,)`` [s] after leaving ``p, v: (..., 3)``."""
    drop = torch.zeros(3, dtype=p.dtype, device=p.device)
    drop[2] = 0.5 * gravity
    s = s.to(p)[:, None]
    return p[..., None, :] + v[..., None, :] * s - drop * s * s


# --------------------------------------------------------------------------------------
# Flight (numpy, one ball: the log's scene and the judge)
# --------------------------------------------------------------------------------------
def flight_time(p0: np.ndarray, v0: np.ndarray, h: float, gravity: float = spec.GRAVITY) -> float | None:
    """Drag-free flight time [s] until the ball from ``p0, v0: (3,)`` comes down through z = h, or None."""
    vz, D = float(v0[2]), float(v0[2]) ** 2 + 2 * gravity * (float(p0[2]) - h)
    if D < 0:
        return None
    t = (vz + math.sqrt(D)) / gravity
    return t if t > 0 else None


def ball_point(p0: np.ndarray, v0: np.ndarray, s: float, gravity: float = spec.GRAVITY) -> np.ndarray:
    """Drag-free position (3,) [m] at ``s`` seconds after leaving ``p0`` with ``v0``."""
    return np.asarray(p0) + np.asarray(v0) * s - np.array([0.0, 0.0, 0.5 * gravity * s * s])


# --------------------------------------------------------------------------------------
# Release windows
# --------------------------------------------------------------------------------------
def window_scan(release_time: float, cap: float, step: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """The instants [s] :func:`release_window` scans first: the multiples of ``step`` within ``cap``
    of ``release_time``, ``(early, late)``, each ordered outwards."""
    n = int(math.floor(cap / step + 1e-9)) + 1
    k = np.arange(1, n + 1)
    grid = [(math.ceil(release_time / step - 1e-9) - k) * step,
            (math.floor(release_time / step + 1e-9) + k) * step]
    early, late = (g[np.abs(g - release_time) <= cap + 1e-12] for g in grid)
    return early, late


def release_window(lands: Callable[[np.ndarray], np.ndarray], release_time: float, cap: float,
                   step: float = 1e-3, fine: float = 5e-5,
                   lands_at_release: bool | None = None,
                   scanned: np.ndarray | None = None) -> tuple[float, float]:
    """The release window [release_time - early, release_time + late] of a throw: ``(early, late)`` [s].

    ``lands(t: (N,) float64 numpy [s]) -> (N,) bool``: whether a ball released at each log time t
    lands within the tolerance (the caller's, margin included). The window is the widest
    interval around ``release_time`` whose every instant lands: each side is scanned outwards at
    the multiples of ``step`` (the 1 kHz control grid, where an executed trajectory is already
    evaluated) up to ``cap``, and the interval between the last instant that landed and the first
    that missed is refined every ``fine``, so a side is exact to ``fine`` (given that no miss
    hides between two fine samples). A side that lands all the way to ``cap`` is reported as
    ``cap``. ``(0, 0)`` when the planned instant itself misses (``lands_at_release``, when the
    caller knows it; else asked of ``lands``). ``scanned``: ``lands`` at the instants of
    :func:`window_scan` (early then late), when the caller has evaluated them with the release.
    """
    if lands_at_release is None:
        lands_at_release = bool(lands(np.array([release_time]))[0])
    if not lands_at_release:
        return 0.0, 0.0
    grid = window_scan(release_time, cap, step)  # (early, late) instants, outwards
    ok = lands(np.concatenate(grid)) if scanned is None else np.asarray(scanned, dtype=bool)
    ok = (ok[:grid[0].size], ok[grid[0].size:])
    sides, refine = [cap, cap], []
    for side in (0, 1):
        miss = np.flatnonzero(~ok[side])
        if miss.size:
            m = miss[0]
            last = release_time if m == 0 else float(grid[side][m - 1])  # the last instant that landed
            refine.append((side, last, float(grid[side][m])))
    if refine:  # between the last instant that landed and the first that missed, every ``fine``
        times, spans = [], []
        for side, last, first_miss in refine:
            j = np.arange(1, int(math.ceil(abs(first_miss - last) / fine - 1e-9)) + 1) * fine
            spans.append(j)
            times.append(last + np.sign(first_miss - last) * np.minimum(j, abs(first_miss - last)))
        ok = lands(np.concatenate(times))
        start = 0
        for (side, last, first_miss), j in zip(refine, spans):
            part = ok[start:start + j.size]
            start += j.size
            miss = np.flatnonzero(~part)
            d = abs(last - release_time) + (j[miss[0] - 1] if miss.size and miss[0] > 0 else 0.0)
            if not miss.size:  # the coarse miss landed when re-tested: count up to it
                d = abs(first_miss - release_time)
            sides[side] = min(d, cap)
    return float(sides[0]), float(sides[1])


def grid_window(ok: torch.Tensor, step: float) -> torch.Tensor:
    """(early, late) [s] of releases on a grid: ``ok: (K, 2n + 1)`` bool, whether a release at
    eta + (k - n) step lands, k = 0..2n -> (K, 2): per side the largest multiple of ``step``
    whose every instant from eta on lands (0 where eta itself misses)."""
    n = (ok.shape[1] - 1) // 2
    late = torch.cumprod(ok[:, n:].long(), 1).sum(1) - 1  # steps after eta that all land
    early = torch.cumprod(ok[:, :n + 1].flip(1).long(), 1).sum(1) - 1
    return torch.stack([early, late], 1).clamp_min(0).double() * step


def window_limit_at(tau: torch.Tensor, table: tuple) -> torch.Tensor:
    """W*(r, h) [s] at targets ``tau: (B, 3)`` [m], bilinear on the full grid of ``table`` ((r, h, W*)
    triples), clamped to its edges: (B,)."""
    rs = sorted({float(r) for r, _, _ in table})
    hs = sorted({float(h) for _, h, _ in table})
    grid = torch.zeros(len(rs), len(hs), dtype=tau.dtype, device=tau.device)
    for r, h, w in table:
        grid[rs.index(float(r)), hs.index(float(h))] = float(w)
    r_t = torch.linalg.vector_norm(tau[:, :2], dim=-1)
    out = []
    for axis, (vals, x) in enumerate(((rs, r_t), (hs, tau[:, 2]))):
        v = torch.tensor(vals, dtype=tau.dtype, device=tau.device)
        x = x.clamp(v[0], v[-1])
        i = torch.searchsorted(v, x.contiguous()).clamp(1, len(vals) - 1)
        frac = (x - v[i - 1]) / (v[i] - v[i - 1])
        out.append((i, frac))
    (i, a), (j, b) = out
    w00, w01 = grid[i - 1, j - 1], grid[i - 1, j]
    w10, w11 = grid[i, j - 1], grid[i, j]
    return (1 - a) * ((1 - b) * w00 + b * w01) + a * ((1 - b) * w10 + b * w11)


def window_limit_map(path: str) -> tuple:
    """The W* map of ``bench/window_limit.py`` from its CSV (columns ``r, h, w_star_ms``): a tuple of
    ``(r [m], h [m], W* [s])`` triples on a full (r, h) grid, as :func:`window_limit_at` reads."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or not {"r", "h", "w_star_ms"} <= set(rows[0]):
        raise ValueError(f"{path}: a W* map needs the columns r, h, w_star_ms "
                         "(bench/window_limit.py writes it)")
    return tuple((float(row["r"]), float(row["h"]), float(row["w_star_ms"]) / 1000.0) for row in rows)
