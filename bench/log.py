"""The cost of a plan log: its assembly in the answer's path, and its writing, per log.

- assembly: ``logwriter.log_contents`` (what an answer pays before it hands the log to the
  writer process). Target: <= 2 ms.
- writer CPU: ``planlog.write_log`` of the same contents, as the writer process runs it (one
  torch thread; the process's CPU time, not the wall time). Target: <= 25 ms per 5 s throw at
  1 kHz (5,001 ``/joint_states`` messages, 251 ``/tf``, one ``/plan`` and ``/scene``).
- size: the file on disk.

The first write of a process (imports, the schemas, the Foxglove channels) is reported apart.
Every later one is a log as a long-running ``plan.py --serve`` writes it.

Run:
    python bench/log.py               # 50 logs of one throw to a temporary folder
Writes results/log_cost.md (and prints it).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import checkpoint_io  # noqa: E402
import logwriter  # noqa: E402
import planlog  # noqa: E402
from planner import Planner, PlannerConfig, target  # noqa: E402

from bench.common import load_average, load_note, pct, publish  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=os.path.join("checkpoints", "dmmp.pt"))
    ap.add_argument("--logs", type=int, default=50)
    ap.add_argument("--out", default=os.path.join("results", "log_cost.md"))
    args = ap.parse_args(argv)
    if args.logs < 2:
        raise SystemExit(f"bench/log.py: --logs {args.logs}; accepted: >= 2")
    load0 = load_average()
    print(f"bench/log.py: load average {load0:.2f} at the start", flush=True)
    torch.set_num_threads(1)  # as the writer process runs
    model, blob = checkpoint_io.load_checkpoint(args.checkpoint)
    throw = Planner(model, PlannerConfig()).plan(target(1.7, 0.2, 0.3), seed=0)
    source = logwriter.LogSource.of_checkpoint(args.checkpoint, blob, ("--target", "1.7", "0.2"))
    assembly, cpu, wall, size = [], [], [], 0
    with tempfile.TemporaryDirectory() as folder:
        for k in range(args.logs):
            t0 = time.perf_counter()
            contents = logwriter.log_contents(throw, source)
            assembly.append(1e3 * (time.perf_counter() - t0))
            path = os.path.join(folder, f"{k}.mcap")
            c0, w0 = time.process_time(), time.perf_counter()
            planlog.write_log(path, **contents)
            cpu.append(1e3 * (time.process_time() - c0))
            wall.append(1e3 * (time.perf_counter() - w0))
            size = os.path.getsize(path)
        back = planlog.read_log(path)
    assert back.q.shape == throw.q.shape and (back.q == throw.q).all(), "the log does not read back"
    first_cpu, first_wall = cpu.pop(0), wall.pop(0)
    assembly.pop(0)

    def cells(xs):
        return f"{statistics.median(xs):.1f} | {pct(xs, 0.99):.1f} | {max(xs):.1f}"

    lines = [f"Measured by `python bench/log.py {' '.join(argv if argv is not None else sys.argv[1:])}` "
             f"({args.logs} logs of one throw, {throw.t.shape[0]} samples at 1 kHz, planlog format "
             f"{planlog.FORMAT}). Times in ms.", "",
             "| | p50 | p99 | max | target |", "|---|---|---|---|---|",
             f"| assembly in the answer's path (`log_contents`) | {cells(assembly)} | <= 2 |",
             f"| writer CPU per log (`write_log`) | {cells(cpu)} | <= 25 |",
             f"| writer wall time per log | {cells(wall)} | - |", "",
             f"The first log of the process: {first_cpu:.1f} ms CPU, {first_wall:.1f} ms wall (imports, "
             f"schemas and channels). File size {size / 1e6:.2f} MB.",
             load_note(load0, load_average())]
    publish("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
