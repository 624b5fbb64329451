"""The paper's Fig. 5 on this machine: convergence rate and time to converge of the TO solvers.

For tau = (r, 0, 0), r = 1.1 ... 2.0, and the far corner (2.0, 0, 0.3), it runs a fixed number
of attempts per solver from the paper's initialisation and reports, per solver and r:
the convergence rate, the quartiles of the time to converge (converged runs only), and for
the batched Adam the amortised time per valid trajectory (batch wall time / valid throws).
A run converges when it passes ``trajopt.dense_check`` (1,001 points, margined limits, error
< 1 cm). SLSQP and COBYLA run one problem at a time under a wall-clock cap.

Run:
    python bench/trajopt.py             # about 30 min on 2 cores: writes results/trajopt.{csv,png}
    python bench/trajopt.py --quick     # a few minutes: fewer attempts, fewer r, short caps
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import robot  # noqa: E402
import robots  # noqa: E402
import throw_task as tt  # noqa: E402
import trajopt  # noqa: E402
import trajopt_scipy  # noqa: E402


def quartiles(xs: list[float]) -> tuple[float, float, float]:
    if not xs:
        return (float("nan"),) * 3
    q = np.percentile(xs, [25, 50, 75])
    return float(q[0]), float(q[1]), float(q[2])


def run_adam(r: float, h: float, attempts: int, max_iters: int, seed: int, compiled: bool,
             desc: robot.RobotDescription) -> dict:
    """Batched Adam on ``attempts`` copies of (r, 0, h) for ``desc``: converged count and times."""
    tau = torch.tensor([[r, 0.0, h]]).expand(attempts, 3)
    cfg = trajopt.AdamConfig(max_iters=max_iters, compiled=compiled, seed=seed)
    start = time.perf_counter()
    res = trajopt.adam(tau, trajopt.initial_params(attempts, seed, tt.solver_limits(desc)), desc, cfg)
    wall = time.perf_counter() - start
    ok = res.converged
    n = int(ok.sum())
    return {"solver": "Adam (batched)", "r": r, "h": h, "attempts": attempts, "converged": n,
            "times": res.seconds[ok].tolist(), "amortised_s": wall / n if n else float("inf"), "wall_s": wall}


def run_scipy(method: str, r: float, h: float, attempts: int, time_limit: float, max_iters: int,
              seed: int, desc: robot.RobotDescription) -> dict:
    """``attempts`` SLSQP / COBYLA problems at (r, 0, h) for ``desc``, one after the other."""
    tau = torch.tensor([r, 0.0, h], dtype=torch.float64)
    times, n, wall = [], 0, 0.0
    for k in range(attempts):
        init = trajopt.initial_params(1, seed + k, tt.solver_limits(desc), dtype=torch.float64)
        cfg = trajopt_scipy.ScipyConfig(method=method, max_iters=max_iters, time_limit=time_limit)
        out = trajopt_scipy.scipy_solve(tau, init, desc, cfg)
        wall += out.seconds
        if out.converged:
            n += 1
            times.append(out.seconds)
    return {"solver": method, "r": r, "h": h, "attempts": attempts, "converged": n, "times": times,
            "amortised_s": wall / n if n else float("inf"), "wall_s": wall}


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rate, ax_time) = plt.subplots(1, 2, figsize=(11, 4))
    for solver in dict.fromkeys(row["solver"] for row in rows):
        sel = [row for row in rows if row["solver"] == solver and row["h"] == 0.0]
        r = [row["r"] for row in sel]
        ax_rate.plot(r, [100 * row["converged"] / row["attempts"] for row in sel], "o-", label=solver)
        q = np.array([quartiles(row["times"]) for row in sel])
        line = ax_time.plot(r, q[:, 1], "o-", label=f"{solver} median")[0]
        ax_time.fill_between(r, q[:, 0], q[:, 2], alpha=0.2, color=line.get_color())
        if solver.startswith("Adam"):
            ax_time.plot(r, [row["amortised_s"] for row in sel], "k--", label="Adam amortised per valid")
    ax_rate.set(xlabel="r [m] (tau = (r, 0, 0))", ylabel="converged [%]", ylim=(-5, 105),
                title="convergence rate")
    ax_time.set(xlabel="r [m]", ylabel="time to converge [s]", yscale="log",
                title="quartiles of time to converge (converged runs)")
    ax_rate.legend()
    ax_time.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small setting for a smoke run")
    ap.add_argument("--adam-attempts", type=int, default=None)
    ap.add_argument("--scipy-attempts", type=int, default=None)
    ap.add_argument("--scipy-time-limit", type=float, default=None, help="[s] per SLSQP/COBYLA problem")
    ap.add_argument("--compile", action="store_true", help="torch.compile the constraint vector for Adam")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results", help="directory for trajopt.csv and trajopt.png")
    ap.add_argument("--robot", default="panda", choices=tuple(robots.DESCRIPTIONS))
    args = ap.parse_args(argv)
    desc = robots.get(args.robot)
    quick = args.quick
    adam_attempts = args.adam_attempts or (8 if quick else 64)
    scipy_attempts = args.scipy_attempts or 1
    time_limit = args.scipy_time_limit or (10.0 if quick else 150.0)
    r_all = [1.1, 1.5, 2.0] if quick else [round(1.1 + 0.1 * i, 1) for i in range(10)]
    r_scipy = [1.1, 2.0] if quick else [1.1, 1.4, 1.7, 2.0]
    os.makedirs(args.out, exist_ok=True)
    print(f"trajopt bench: Adam {adam_attempts} attempts per r; SLSQP/COBYLA {scipy_attempts} per r at "
          f"r = {r_scipy}, {time_limit:.0f} s cap; {torch.get_num_threads()} threads")

    if args.compile:  # compile every shape kind (full, shrinking, single) before anything is timed
        warm = torch.tensor([[1.1, 0.0, 0.0]]).expand(adam_attempts, 3)
        init = trajopt.initial_params(adam_attempts, args.seed + 999, tt.solver_limits(desc))
        trajopt.adam(warm, init, desc, trajopt.AdamConfig(max_iters=400, compiled=True))
    rows = []
    tasks = [(r, 0.0) for r in r_all] + [(2.0, 0.3)]
    for r, h in tasks:
        rows.append(run_adam(r, h, adam_attempts, 200 if quick else 3000, args.seed, args.compile, desc))
        _print(rows[-1])
    for method in ("SLSQP", "COBYLA"):
        for r in r_scipy:
            max_iters = 100_000 if method == "COBYLA" else 10_000
            rows.append(run_scipy(method, r, 0.0, scipy_attempts, time_limit, max_iters, args.seed, desc))
            _print(rows[-1])

    csv_path, png_path = os.path.join(args.out, "trajopt.csv"), os.path.join(args.out, "trajopt.png")
    with open(csv_path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["solver", "r", "h", "attempts", "converged", "rate", "t25_s", "t50_s", "t75_s",
                      "amortised_s_per_valid", "wall_s"])
        for row in rows:
            q = [round(x, 3) for x in quartiles(row["times"])]
            out.writerow([row["solver"], row["r"], row["h"], row["attempts"], row["converged"],
                          round(row["converged"] / row["attempts"], 4), *q,
                          round(row["amortised_s"], 3), round(row["wall_s"], 2)])
    plot(rows, png_path)
    adam = [row for row in rows if row["solver"].startswith("Adam")]
    total = sum(row["wall_s"] for row in adam) / max(1, sum(row["converged"] for row in adam))
    print(f"Adam overall: {sum(row['converged'] for row in adam)}/{sum(row['attempts'] for row in adam)} "
          f"converged, {total:.2f} s per valid throw amortised (target <= 1 s); "
          f"median per-r amortised {statistics.median(row['amortised_s'] for row in adam):.2f} s")
    print(f"wrote {csv_path} and {png_path}")
    return 0


def _print(row: dict) -> None:
    q = quartiles(row["times"])
    print(f"  {row['solver']:15s} r={row['r']:.1f} h={row['h']:.1f}: "
          f"{row['converged']:3d}/{row['attempts']:<3d} converged, "
          f"time to converge q25/q50/q75 = {q[0]:.1f}/{q[1]:.1f}/{q[2]:.1f} s, "
          f"amortised {row['amortised_s']:.2f} s/valid", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
