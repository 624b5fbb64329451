"""Scaling of data collection: in-process against Dask clusters of 1 and 2 workers, in one run.

Each mode runs ``python train.py collect`` as its own process, from an empty workdir, and is
timed from start to merged dataset (interpreter start, cluster start, compiles included):
- ``in-process, 1 thread``: the sequential path with ``OMP_NUM_THREADS=1``;
- ``in-process``: the sequential path with torch's default threads (optional, ``--default-threads``);
- ``local:1``, ``local:2``: ``--cluster local:N``.
Every mode must give the same dataset (``ThrowDataset.digest``); the shipped dataset's digest
is compared too when the settings are the shipped ones. Throughput is valid throws per minute of
wall time; "steady" leaves out each process's first unit (the constraint compile).

From the measured per-unit cost it estimates the paper's 12,000 runs (40 tasks x 300) on 2, 16
and 64 cores: the work, scaled from this run's runs per task to 300 in proportion, spread over
the cores, but never shorter than the longest unit (a unit is one task and is not split).

Run (with nothing else on the CPU):
    python bench/cluster.py                                   # 40 seen tasks x 128 runs, ~15 min
    python bench/cluster.py --runs-per-task 16 --first-tasks 8 --no-compile   # a minute
Writes results/cluster_scaling.{md,csv}.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench.common import publish, write_csv  # noqa: E402
import trajopt  # noqa: E402

PAPER_RUNS, PAPER_TASKS = 300, 40


def run_mode(name: str, cluster: str | None, threads: int | None, settings: list[str], work: str,
             cache: str) -> dict:
    """One timed ``train.py collect`` process; its dataset and wall time."""
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    out = os.path.join(work, "throws.pt")
    cmd = [sys.executable, os.path.join(ROOT, "train.py"), "collect", *settings, "--workdir", work,
           "--out", out]
    if cluster:
        cmd += ["--cluster", cluster]
    print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{name} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    print(proc.stdout.strip().splitlines()[-1], flush=True)
    data = trajopt.ThrowDataset.load(out)
    units = data.task_seconds.tolist()
    return {"mode": name, "wall_s": wall, "valid": len(data), "units": len(units), "unit_s": units,
            "unit_valid": data.valid.tolist(),
            "digest": data.digest(), "finish_order": re.findall(r"task +(\d+) \(", proc.stdout)}


def steady_throughput(unit_s: list, unit_valid: list, workers: int) -> float:
    """Valid throws per minute of the units left after each worker's first (taken as the
    ``workers`` longest: the first unit of a process pays the compile), spread over the workers."""
    if len(unit_s) <= workers:
        return float("nan")
    order = sorted(range(len(unit_s)), key=lambda k: unit_s[k])[:len(unit_s) - workers]
    return 60 * sum(unit_valid[k] for k in order) / (sum(unit_s[k] for k in order) / workers)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs-per-task", type=int, default=128)
    ap.add_argument("--first-tasks", type=int, default=0, help="only the first k seen tasks (0: all 40)")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--default-threads", action="store_true", help="also time the in-process default")
    ap.add_argument("--warm", action="store_true",
                    help="share one compile cache across modes, warmed first (default: each mode cold)")
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "cluster_scaling"))
    args = ap.parse_args(argv)
    settings = ["--runs-per-task", str(args.runs_per_task), "--first-tasks", str(args.first_tasks)]
    if args.no_compile:
        settings.append("--no-compile")
    modes = [("in-process, 1 thread", None, 1)]
    if args.default_threads:
        modes.append((f"in-process, {torch.get_num_threads()} threads", None, None))
    modes += [("local:1", "local:1", None), ("local:2", "local:2", None)]
    rows, scratch = [], tempfile.mkdtemp(prefix="dmmp_cluster_")
    try:
        shared = os.path.join(scratch, "cache_shared")
        if args.warm:
            run_mode("warm-up", None, 1, settings[:2] + ["--first-tasks", "1"] + settings[4:],
                     os.path.join(scratch, "warm"), shared)
        for k, (name, address, threads) in enumerate(modes):
            cache = shared if args.warm else os.path.join(scratch, f"cache_{k}")
            rows.append(run_mode(name, address, threads, settings, os.path.join(scratch, f"work_{k}"), cache))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    base = rows[0]
    shipped = trajopt.ThrowDataset.load(os.path.join(ROOT, "data", "throws.pt"))
    same_as_shipped = shipped.config["collect"]["runs_per_task"] == args.runs_per_task and \
        args.first_tasks in (0, 40) and not args.no_compile
    lines = [f"Measured by `python bench/cluster.py {' '.join(argv if argv is not None else sys.argv[1:])}` "
             f"on {os.cpu_count()} cores; {base['units']} tasks x {args.runs_per_task} runs, "
             f"{'eager' if args.no_compile else 'compiled'} constraints, "
             f"{'one warm compile cache' if args.warm else 'a cold compile cache per mode'}.", "",
             "| mode | wall [s] | valid throws | throws / min | speed-up | steady throws / min | "
             "steady speed-up | digest |", "|" + "---|" * 8]
    for r in rows:
        r["workers"] = 1 if r["mode"].startswith("in-process") else int(r["mode"].split(":")[1])
        r["throughput"] = 60 * r["valid"] / r["wall_s"]
        r["steady"] = steady_throughput(r["unit_s"], r["unit_valid"], r["workers"])
    for r in rows:
        r["speedup"] = r["throughput"] / base["throughput"]
        r["steady_speedup"] = r["steady"] / base["steady"]
        lines.append(f"| {r['mode']} | {r['wall_s']:.0f} | {r['valid']} | {r['throughput']:.0f} | "
                     f"{r['speedup']:.2f}x | {r['steady']:.0f} | {r['steady_speedup']:.2f}x | "
                     f"`{r['digest'][:16]}` |")
    same = len({r["digest"] for r in rows}) == 1
    verdict = f"Every mode gave the same dataset: **{'yes' if same else 'NO'}**."
    if same_as_shipped:
        verdict += (f" The shipped `data/throws.pt` has digest `{shipped.digest()[:16]}`: "
                    f"**{'identical' if shipped.digest() == base['digest'] else 'different'}**.")
    lines += ["", verdict]
    lines.append(f"Order in which `local:2` finished its tasks: {' '.join(rows[-1]['finish_order'])}.")
    # the paper's 12,000 runs, from the one-thread units (in task order: the first paid the compile)
    later = base["unit_s"][1:] or base["unit_s"]
    mean_unit, longest = sum(later) / len(later), max(later)
    compile_s = max(0.0, base["unit_s"][0] - sorted(later)[len(later) // 2])
    scale = PAPER_RUNS / args.runs_per_task
    lines += ["", f"Estimate for the paper's {PAPER_TASKS * PAPER_RUNS:,} runs ({PAPER_TASKS} tasks x "
              f"{PAPER_RUNS}) from this run's one-thread units: mean {mean_unit:.1f} s, longest "
              f"{longest:.1f} s at {args.runs_per_task} runs, scaled x{scale:.2f} to {PAPER_RUNS} runs (in "
              f"proportion; a larger Adam batch costs less per run, so this errs long), plus "
              f"{compile_s:.0f} s of compile per "
              "worker. "
              "A unit is one task and is not split, so no run is shorter than its longest unit.", "",
              "| cores (one worker each) | estimated wall time |", "|---|---|"]
    for cores in (2, 16, 64):
        t = compile_s + max(PAPER_TASKS * mean_unit * scale / cores, longest * scale)
        note = f" ({cores - PAPER_TASKS} cores idle: {PAPER_TASKS} units)" if cores > PAPER_TASKS else ""
        lines.append(f"| {cores} | {t / 60:.1f} min{note} |")
    publish("\n".join(lines), f"{args.out}.md")
    lists = ("unit_s", "unit_valid", "finish_order")
    write_csv([{k: v for k, v in r.items() if k not in lists} for r in rows], f"{args.out}.csv")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
