"""Planning and re-targeting times of plan.py on this machine (issue: plan.py targets).

- planning: ``dmmp.Planner.plan`` for n = 100 (sample, decode, 100-point rejection check,
  dense 1 kHz verification of the chosen plan) plus selection; no process start-up, no file
  writing. Target: <= 25 ms median.
- re-targeting: ``plan.retarget`` (state at the switch, sample and check 100 candidates for
  the new target, the nearest rule, the transition search and its 1 kHz check). Target:
  <= 100 ms median.

Targets are drawn uniformly from the task space (r, h) with theta in [-0.5, 0.5] rad; the
switch time is uniform in [0.3, 0.8] x the first plan's release time.

Run:
    python bench/plan.py                  # eager
    python bench/plan.py --compile        # torch.compile'd constraint checks
Writes results/plan_timing.md (and prints it).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import dmmp  # noqa: E402
import plan  # noqa: E402
import throw_task as tt  # noqa: E402


def random_target(g: torch.Generator) -> torch.Tensor:
    u = torch.rand(3, generator=g)
    sp = tt.TaskSpace()
    r = sp.r_min + (sp.r_max - sp.r_min) * u[0]
    h = sp.h_min + (sp.h_max - sp.h_min) * u[1]
    return tt.task_from_polar(r, (u[2] - 0.5), h).float()


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=os.path.join("checkpoints", "dmmp.pt"))
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--out", default=os.path.join("results", "plan_timing.md"))
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model, _ = dmmp.load_checkpoint(args.checkpoint)
    planner = dmmp.Planner(model, compiled=args.compile)
    g = torch.Generator().manual_seed(args.seed)
    for _ in range(3):  # warm-up (and compile)
        th = plan.plan_throw(planner, random_target(g), args.n, g)
        plan.retarget(planner, th, random_target(g), 0.5 * th.release_time, args.n, g)
    plan_ms, replan_ms, phases, durations = [], [], [], []
    failures = {"plan": 0, "retarget": 0}
    for _ in range(args.trials):
        tau1, tau2 = random_target(g), random_target(g)
        try:
            th = plan.plan_throw(planner, tau1, args.n, g)
        except plan.NoFeasiblePlan:
            failures["plan"] += 1
            continue
        plan_ms.append(th.plan_ms)
        at = round(float(0.3 + 0.5 * torch.rand(1, generator=g)) * th.release_time, 3)
        try:
            moved = plan.retarget(planner, th, tau2, at, args.n, g)
        except plan.NoFeasiblePlan:
            failures["retarget"] += 1
            continue
        replan_ms.append(moved.replan_ms)
        durations.append(moved.pieces[-2].t1 - moved.pieces[-2].t0 if len(moved.pieces) > 2 else 0.0)
    # phase split of the planner alone
    for _ in range(20):
        p = planner.plan(random_target(g), args.n, g)
        phases.append(p.ms)
    split = {k: statistics.median(x[k] for x in phases) for k in phases[0]}
    lines = [
        f"Measured by `python bench/plan.py{' --compile' if args.compile else ''}` "
        f"({args.trials} trials, n = {args.n}, {torch.get_num_threads()} threads, "
        f"checkpoint {args.checkpoint})",
        "",
        "| | median [ms] | p90 [ms] | max [ms] | target | calls | failed |",
        "|---|---|---|---|---|---|---|",
        f"| planning (plan_throw) | {statistics.median(plan_ms):.1f} | {pct(plan_ms, 0.9):.1f} | "
        f"{max(plan_ms):.1f} | 25 | {len(plan_ms)} | {failures['plan']} |",
        f"| re-targeting (retarget) | {statistics.median(replan_ms):.1f} | {pct(replan_ms, 0.9):.1f} | "
        f"{max(replan_ms):.1f} | 100 | {len(replan_ms)} | {failures['retarget']} |",
        "",
        "planner phases (median ms): " + ", ".join(f"{k} {v:.1f}" for k, v in split.items()),
        f"transition durations [s]: median {statistics.median(durations):.2f}, "
        f"max {max(durations):.2f}" if durations else "",
    ]
    text = "\n".join(lines)
    print(text)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
