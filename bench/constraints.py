"""Time a robot's constraint vector (46 rows for the Panda, 52 for the FR3) on 100 x 100 states.

This is the rejection-sampling check of the paper (Sec. IV-C: "about 0.2 s to verify 100
trajectories across 100 time points" on an RTX 3090, decoding included). It times
``throw_task.constraint_vector`` forward, and forward + backward (the TO/TMO inner loop),
eager and through ``torch.compile``, and prints medians over repeated runs.

Run:
    python bench/constraints.py                 # float32, 10,000 states, CPU
    python bench/constraints.py --profile       # plus the eager operator profile
    python bench/constraints.py --dtype float64 --repeats 50 --device cpu
    python bench/constraints.py --robot fr3
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from typing import Callable

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import robot  # noqa: E402
import robots  # noqa: E402
import throw_task as tt  # noqa: E402


def random_states(n: int, dtype: torch.dtype, device: str, seed: int,
                  lim: robot.Limits) -> tuple[torch.Tensor, ...]:
    """n states inside the joint limits ``lim`` with rates of the order of the limits: (q, dq, ddq,
    dddq), each (n, 7)."""
    g = torch.Generator().manual_seed(seed)

    def uniform(lo, hi):
        lo, hi = torch.tensor(lo, dtype=dtype), torch.tensor(hi, dtype=dtype)
        return (lo + (hi - lo) * torch.rand(n, 7, generator=g, dtype=dtype)).to(device)

    def rate(name):
        m = torch.tensor(getattr(lim, name), dtype=dtype)
        return ((2 * torch.rand(n, 7, generator=g, dtype=dtype) - 1) * m).to(device)

    return uniform(lim.q_min, lim.q_max), rate("dq_max"), rate("ddq_max"), rate("dddq_max")


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 3) -> float:
    """Median wall time [ms] of ``fn()`` over ``repeats`` calls after ``warmup``."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=100)
    ap.add_argument("--points", type=int, default=100, help="time points per trajectory")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile rows")
    ap.add_argument("--profile", action="store_true", help="print the eager operator profile")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robot", default="panda", choices=tuple(robots.DESCRIPTIONS))
    args = ap.parse_args(argv)
    desc = robots.get(args.robot)

    dtype = getattr(torch, args.dtype)
    n = args.trajectories * args.points
    q, dq, ddq, dddq = (x.reshape(args.trajectories, args.points, 7)
                        for x in random_states(n, dtype, args.device, args.seed, desc.limits))
    lim = tt.solver_limits(desc)
    print(f"constraint vector: {args.trajectories} x {args.points} = {n} states, {args.dtype}, "
          f"{args.device}, {torch.get_num_threads()} threads, median of {args.repeats}")

    def forward(compiled):
        with torch.no_grad():
            return tt.constraint_vector(q, dq, ddq, dddq, lim, desc.model, compiled=compiled)

    qg, dqg, ddqg, dddqg = (x.clone().requires_grad_(True) for x in (q, dq, ddq, dddq))

    def forward_backward(compiled):
        C = tt.constraint_vector(qg, dqg, ddqg, dddqg, lim, desc.model, compiled=compiled)
        torch.relu(C).square().sum().backward()

    rows = [("eager", False)] + ([] if args.no_compile else [("torch.compile", True)])
    for name, compiled in rows:
        if compiled:
            t0 = time.perf_counter()
            forward(True)
            forward_backward(True)
            print(f"  ({name}: first calls, compiling, took {time.perf_counter() - t0:.1f} s)")
        f = median_ms(lambda: forward(compiled), args.repeats)
        fb = median_ms(lambda: forward_backward(compiled), args.repeats)
        print(f"  {name:14s} forward {f:7.2f} ms ({1e3 * f / n:6.3f} us/state)   "
              f"forward+backward {fb:7.2f} ms ({1e3 * fb / n:6.3f} us/state)")
    print("  target: forward <= 10 ms for 10,000 states on 2 cores (paper: ~200 ms on an RTX 3090, "
          "decoding included)")

    if args.profile:
        with torch.profiler.profile() as prof:
            forward(False)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
