"""Where a robot's task space ends: the farthest box distance r, per height h, at which trajectory
optimisation finds a throw under every limit of the robot, beside the ballistic bound.

For each height h and distances r = r_min, r_min + step, ... it runs batched Adam (``trajopt.adam``,
eq. (2)'s curve, the robot's margined limits, the dense check of 1,001 points) from ``--seeds``
starts of each of two initialisations:

- ``paper``: the paper's (w = 0, eta = 2 s, q0 and qT uniform-ish in the joint range);
- ``reach``: a release near full reach: q0 as the paper's, qT a stretched, raised arm
  (joint 2 forward, joint 4 near straight, joint 6 opening the wrist), eta = 3 s, so the ball
  leaves late in a long swing far from the base.

The edge at h is the largest r where any start converged, after which ``--misses`` consecutive
distances found none. The ballistic bound is the farthest a ball can carry, landing at h, when
released at the robot's TCP speed cap (margined) from any TCP position the arm reaches (10,000
random configurations within its joint limits), thrown radially outwards at the best angle: it
ignores whether the arm can move that fast in that direction there, so it is an upper bound.

Run:
    python bench/reach.py --robot fr3                      # 20 seeds x 2 initialisations per (r, h)
    python bench/reach.py --robot fr3 --seeds 4 --iters 500 --heights 0.0   # a smoke run
    python bench/reach.py --robot fr3 --append --heights 0.0 --r-min 1.75 --r-max 1.75   # one more r
Writes results/reach_<robot>.md and .csv. Units: m, s. Paper Sec. IV (the task space).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench.common import load_average, publish, write_csv  # noqa: E402
import robot  # noqa: E402
import robots  # noqa: E402
import spec  # noqa: E402
import throw_task as tt  # noqa: E402
import trajopt  # noqa: E402


def reach_init(n: int, seed: int, limits: robot.Limits) -> trajopt.CurveParams:
    """The ``reach`` initialisation: the paper's q0, a stretched raised qT near full reach, eta = 3 s."""
    init = trajopt.initial_params(n, seed, limits, eta=3.0)
    g = torch.Generator().manual_seed(10_000 + seed)
    lo, hi = torch.tensor(limits.q_min), torch.tensor(limits.q_max)
    stretched = torch.tensor([0.0, 0.6, 0.0, -0.6, 0.0, 1.8, 0.8]).clamp(lo, hi)
    qT = (stretched + 0.15 * torch.randn(n, limits.dof, generator=g)).clamp(lo, hi)
    return trajopt.CurveParams(init.q0, qT.to(init.q0), init.w, init.eta)


def ballistic_bound(desc: robot.RobotDescription, h: float, n: int = 10_000, seed: int = 0) -> float:
    """Farthest horizontal distance [m] of a ball landing at height h when released at the margined TCP
    speed cap from any reachable TCP position (module docstring)."""
    limits = tt.solver_limits(desc)
    speed = limits.v_max if limits.cartesian_point == "tcp" else (desc.stock_tcp_speed or limits.v_max)
    rng = np.random.default_rng(seed)
    q = torch.tensor(rng.uniform(limits.q_min, limits.q_max, size=(n, desc.dof)))
    p = robot.forward_kinematics(q, desc.model).frame("tcp")[1].numpy()
    rho, z = np.hypot(p[:, 0], p[:, 1]), p[:, 2]
    best, g = 0.0, spec.GRAVITY
    for a in np.linspace(0.0, math.pi / 2, 91):
        vx, vz = speed * math.cos(a), speed * math.sin(a)
        disc = vz * vz + 2 * g * (z - h)
        t = np.where(disc >= 0, (vz + np.sqrt(np.maximum(disc, 0.0))) / g, 0.0)
        best = max(best, float(np.max(np.where(disc >= 0, rho + vx * t, 0.0))))
    return best


def solve(desc: robot.RobotDescription, r: float, h: float, seeds: int, iters: int,
          kind: str) -> tuple[int, float]:
    """Converged starts (of ``seeds``) and wall time [s] of one (r, h) with initialisation ``kind``."""
    limits = tt.solver_limits(desc)
    make = reach_init if kind == "reach" else (lambda n, s, lim: trajopt.initial_params(n, s, lim))
    seed0 = int(1000 * r) + int(100 * h)
    init = make(seeds, seed0, limits)
    tau = torch.tensor([[r, 0.0, h]]).expand(seeds, 3)
    t0 = time.perf_counter()
    res = trajopt.adam(tau, init, desc, trajopt.AdamConfig(max_iters=iters, seed=seed0))
    return int(res.converged.sum()), time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="fr3", choices=tuple(robots.DESCRIPTIONS))
    ap.add_argument("--seeds", type=int, default=20, help="starts per initialisation and (r, h)")
    ap.add_argument("--iters", type=int, default=3000, help="Adam iterations per problem")
    ap.add_argument("--heights", type=float, nargs="+", default=[0.0, 0.15, 0.3])
    ap.add_argument("--r-min", type=float, default=1.1)
    ap.add_argument("--r-max", type=float, default=2.2)
    ap.add_argument("--step", type=float, default=0.05, help="[m] resolution of the edge")
    ap.add_argument("--misses", type=int, default=2,
                    help="consecutive distances with no throw that end a sweep")
    ap.add_argument("--out", default=None, help="default results/reach_<robot>")
    ap.add_argument("--append", action="store_true",
                    help="keep the rows of the .csv of an earlier run and compute only the (r, h) it lacks")
    ap.add_argument("--summarise", action="store_true",
                    help="only write the .md from the .csv of an earlier (possibly interrupted) run")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.iters < 1 or args.step <= 0:
        print("reach.py: --seeds and --iters must be >= 1, --step > 0", file=sys.stderr)
        return 2
    desc = robots.get(args.robot)
    out = args.out or os.path.join("results", f"reach_{desc.name}")
    load0 = load_average()
    if args.summarise:
        import csv

        with open(out + ".csv", newline="") as f:
            publish(summary(list(csv.DictReader(f)), desc, args, load0), out + ".md")
        return 0
    rows = []
    if args.append and os.path.exists(out + ".csv"):
        import csv

        with open(out + ".csv", newline="") as f:
            rows = list(csv.DictReader(f))
    done = {(round(float(row["r"]), 3), float(row["h"]), row["init"]): int(row["converged"]) for row in rows}
    for h in args.heights:
        misses, r = 0, args.r_min
        while r <= args.r_max + 1e-9 and misses < args.misses:
            found = {}
            for kind in ("paper", "reach"):
                if (round(r, 3), h, kind) in done:
                    found[kind] = done[(round(r, 3), h, kind)]
                    continue
                n, secs = solve(desc, round(r, 3), h, args.seeds, args.iters, kind)
                found[kind] = n
                rows.append({"robot": desc.name, "r": round(r, 3), "h": h, "init": kind, "seeds": args.seeds,
                             "converged": n, "seconds": round(secs, 1)})
                print(f"r = {r:.2f} h = {h:.2f} {kind}: {n}/{args.seeds} in {secs:.0f} s", flush=True)
            if sum(found.values()):
                misses = 0
            else:
                misses += 1
            r += args.step
            write_csv(rows, out + ".csv")  # resumable by reading: every finished (r, h) is on disk
    publish(summary(rows, desc, args, load0), out + ".md")
    return 0


def edges_of(rows: list[dict]) -> dict[float, float | None]:
    """Per height: the farthest r [m] where any start converged (None where none did)."""
    out: dict[float, float | None] = {}
    for row in rows:
        h, r = float(row["h"]), float(row["r"])
        out.setdefault(h, None)
        if int(row["converged"]) and (out[h] is None or r > out[h]):
            out[h] = r
    return out


def summary(rows: list[dict], desc: robot.RobotDescription, args: argparse.Namespace, load0: float) -> str:
    """The markdown table of edges against the ballistic bound, with the converged counts per (r, h)."""
    cmd = " ".join(sys.argv[1:])
    lines = [f"Measured by `python bench/reach.py {cmd}` ({desc.name}, fingerprint {desc.fingerprint()}; "
             f"{args.seeds} starts x 2 initialisations per (r, h), {args.iters} Adam iterations, margined "
             f"limits, TCP cap {tt.solver_limits(desc).v_max:.2f} m/s at the {desc.limits.cartesian_point}).",
             "", "| h [m] | farthest r with a throw [m] | ballistic bound [m] | gap [m] | converged per r "
             "(paper + reach starts) |", "|---|---|---|---|---|"]
    for h, edge in edges_of(rows).items():
        bound = ballistic_bound(desc, h)
        counts = {}
        for row in rows:
            if float(row["h"]) == h:
                counts[float(row["r"])] = counts.get(float(row["r"]), 0) + int(row["converged"])
        per_r = ", ".join(f"{r:g}: {n}" for r, n in sorted(counts.items()))
        gap = f"{bound - edge:.2f}" if edge is not None else "-"
        lines.append(f"| {h} | {edge if edge is not None else 'none'} | {bound:.2f} | {gap} | {per_r} |")
    lines += ["", f"load average {load0:.2f} before, {load_average():.2f} after (1 min)"]
    return "\n".join(lines)

if __name__ == "__main__":
    raise SystemExit(main())
