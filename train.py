"""The offline pipeline. Step 1 (paper Sec. II-A, IV-A): collect valid throws by trajectory optimisation.

Commands:
    python train.py collect                          # all 40 seen tasks, default runs per task
    python train.py collect --runs-per-task 300      # the paper's N
    python train.py collect --shard 3/8              # one of 8 shards (any scheduler can run them)
    python train.py merge                            # join the finished shards into one dataset

Collection works task by task: all runs of one task form one Adam batch (``trajopt.adam``),
whose initialisations come from ``seed * 100003 + task`` only, so a task gives the same
throws whichever shard or machine runs it. Each finished task is written to
``<workdir>/units/task_XX.pt`` at once; a killed run resumes where it stopped. Only throws
that pass the dense check (1,001 points over [0, T], safety-margined limits, error < 1 cm)
are kept. The merged dataset is one file (``trajopt.ThrowDataset``, format version 1).

Units: rad, s, m. Tasks: ``throw_task.seen_tasks()`` (r in 1.1..2.0, h in 0..0.3).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import torch

import throw_task as tt
import trajopt

DEFAULT_DATASET = os.path.join("data", "throws.pt")
DEFAULT_WORKDIR = os.path.join("runs", "collect")


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """What a collection run does; stored in every unit and in the dataset."""

    runs_per_task: int = 128  # N optimisations per task (the paper: 300); about 5 min for all 40 tasks
    seed: int = 0  # base seed; task i uses seed * 100003 + i
    max_iters: int = 1500  # Adam iterations before a run gives up
    n_points: int = 40  # collocation points per Adam iteration
    compiled: bool = True  # torch.compile the constraint vector: 2x faster after a ~1.5 min compile
    tasks: str = "seen"  # which grid: "seen" (40 tasks) or "unseen" (27 tasks)
    first_tasks: int = 0  # only the first k tasks of the grid (0: all); for smoke tests


def _tasks(cfg: CollectConfig) -> torch.Tensor:
    grids = {"seen": tt.seen_tasks, "unseen": tt.unseen_tasks}
    if cfg.tasks not in grids:
        raise ValueError(f"unknown task grid {cfg.tasks!r}; accepted: {', '.join(grids)}")
    tasks = grids[cfg.tasks](torch.float32)
    return tasks[:cfg.first_tasks] if cfg.first_tasks > 0 else tasks


def parse_shard(text: str) -> tuple[int, int]:
    """'i/n' with 0 <= i < n -> (i, n)."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard takes i/n with integers, e.g. 0/4; got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard {text}: need 0 <= i < n")
    return i, n


def collect_task(task_index: int, tau: torch.Tensor, cfg: CollectConfig, log=print) -> trajopt.ThrowDataset:
    """Run ``cfg.runs_per_task`` optimisations of one task; keep the valid ones."""
    seed = cfg.seed * 100_003 + task_index
    n = cfg.runs_per_task
    adam_cfg = trajopt.AdamConfig(max_iters=cfg.max_iters, n_points=cfg.n_points, compiled=cfg.compiled,
                                  seed=seed)
    start = time.perf_counter()
    res = trajopt.adam(tau.expand(n, 3), trajopt.initial_params(n, seed=seed), adam_cfg)
    elapsed = time.perf_counter() - start
    ok = res.converged
    k = int(ok.sum())
    return trajopt.ThrowDataset(
        q0=res.params.q0[ok], qT=res.params.qT[ok], w=res.params.w[ok], eta=res.params.eta[ok],
        tau=tau.expand(k, 3).clone(), task_index=torch.zeros(k, dtype=torch.long),
        run_index=torch.nonzero(ok).flatten(), iterations=res.iterations[ok], seconds=res.seconds[ok],
        error=res.error[ok], tasks=tau.reshape(1, 3).clone(), attempts=torch.tensor([n]),
        valid=torch.tensor([k]), task_seconds=torch.tensor([elapsed], dtype=torch.float64),
        config={"collect": dataclasses.asdict(cfg), "adam": dataclasses.asdict(adam_cfg),
                "curve": dataclasses.asdict(trajopt.CurveConfig()), "task_index": task_index})


def _unit_path(workdir: str, i: int) -> str:
    return os.path.join(workdir, "units", f"task_{i:02d}.pt")


def _load_unit(path: str, cfg: CollectConfig) -> trajopt.ThrowDataset:
    unit = trajopt.ThrowDataset.load(path)
    made_with = unit.config.get("collect")
    if made_with != dataclasses.asdict(cfg):
        raise ValueError(f"{path} was collected with {made_with}, not {dataclasses.asdict(cfg)}. "
                         "Use the same settings to resume, or a fresh --workdir.")
    return unit


def collect(cfg: CollectConfig, workdir: str, shard: tuple[int, int] = (0, 1), log=print) -> list[int]:
    """Collect every task of this shard that is not done yet. Returns the task indices it owns."""
    tasks = _tasks(cfg)
    i_shard, n_shards = shard
    mine = [i for i in range(tasks.shape[0]) if i % n_shards == i_shard]
    os.makedirs(os.path.join(workdir, "units"), exist_ok=True)
    done = [i for i in mine if os.path.exists(_unit_path(workdir, i))]
    for i in done:
        _load_unit(_unit_path(workdir, i), cfg)  # refuse to mix settings
    todo = [i for i in mine if i not in done]
    log(f"collect: shard {i_shard}/{n_shards}, {len(mine)} tasks, {len(done)} already done, "
        f"{cfg.runs_per_task} runs each, into {workdir}")
    n_valid, start = 0, time.perf_counter()
    for k, i in enumerate(todo):
        unit = collect_task(i, tasks[i], cfg, log)
        unit.save(_unit_path(workdir, i))
        n_valid += len(unit)
        elapsed = time.perf_counter() - start
        r, h = float(tasks[i, 0]), float(tasks[i, 2])
        eta_left = elapsed / (k + 1) * (len(todo) - k - 1)
        log(f"  task {i:2d} (r={r:.2f}, h={h:.2f}): {len(unit):3d}/{cfg.runs_per_task} valid in "
            f"{float(unit.task_seconds[0]):6.1f} s | {len(done) + k + 1}/{len(mine)} tasks, {n_valid} valid "
            f"this run, {elapsed / max(n_valid, 1):.2f} s/valid, ~{eta_left / 60:.1f} min left", flush=True)
    return mine


def merge(cfg: CollectConfig, workdir: str, out: str, log=print) -> trajopt.ThrowDataset:
    """Join the finished units of every task into one dataset at ``out``."""
    tasks = _tasks(cfg)
    missing = [i for i in range(tasks.shape[0]) if not os.path.exists(_unit_path(workdir, i))]
    if missing:
        raise ValueError(f"cannot merge: tasks {missing} have no unit in {workdir}/units; "
                         "run their shards first (python train.py collect --shard i/n)")
    units = [_load_unit(_unit_path(workdir, i), cfg) for i in range(tasks.shape[0])]
    data = trajopt.ThrowDataset.concatenate(units, {
        "collect": dataclasses.asdict(cfg), "adam": units[0].config["adam"],
        "curve": units[0].config["curve"], "command": " ".join(sys.argv),
        "limits": "throw_task.solver_limits()", "dense_points": trajopt.AdamConfig().dense_points})
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    data.save(out)
    log(f"merge: {len(data)} valid throws over {tasks.shape[0]} tasks "
        f"(min {int(data.valid.min())}, max {int(data.valid.max())} per task) -> {out}")
    return data


def _add_collect_args(ap: argparse.ArgumentParser) -> None:
    d = CollectConfig()
    ap.add_argument("--runs-per-task", type=int, default=d.runs_per_task, help="N optimisations per task")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--max-iters", type=int, default=d.max_iters)
    ap.add_argument("--points", type=int, default=d.n_points, help="collocation points per iteration")
    ap.add_argument("--no-compile", action="store_true", help="run the constraints eagerly (no compile)")
    ap.add_argument("--tasks", choices=("seen", "unseen"), default=d.tasks)
    ap.add_argument("--first-tasks", type=int, default=0, help="only the first k tasks (smoke tests)")
    ap.add_argument("--workdir", default=DEFAULT_WORKDIR, help="where finished tasks are kept")
    ap.add_argument("--out", default=DEFAULT_DATASET, help="the merged dataset file")


def _collect_config(args) -> CollectConfig:
    if args.runs_per_task < 1 or args.max_iters < 1 or args.points < 2:
        raise SystemExit("train.py: --runs-per-task and --max-iters must be >= 1, --points >= 2")
    return CollectConfig(runs_per_task=args.runs_per_task, seed=args.seed, max_iters=args.max_iters,
                         n_points=args.points, compiled=not args.no_compile, tasks=args.tasks,
                         first_tasks=args.first_tasks)


def main(argv=None) -> int:
    usage = __doc__.split("Commands:")[1].split("Collection works")[0]
    ap = argparse.ArgumentParser(description="DMMP offline pipeline", epilog="commands:" + usage,
                                 formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="command")
    p_collect = sub.add_parser("collect", help="step 1: trajectory optimisation for every task")
    _add_collect_args(p_collect)
    p_collect.add_argument("--shard", type=parse_shard, default=(0, 1), help="i/n: run only this shard")
    p_merge = sub.add_parser("merge", help="join finished shards into one dataset")
    _add_collect_args(p_merge)
    args = ap.parse_args(argv)
    if args.command is None:
        ap.print_help()
        return 2
    cfg = _collect_config(args)
    try:
        if args.command == "collect":
            collect(cfg, args.workdir, args.shard)
            if args.shard[1] == 1:
                merge(cfg, args.workdir, args.out)
            else:
                print("collect: shard done; run `python train.py merge` with the same settings "
                      "once every shard is")
        else:
            merge(cfg, args.workdir, args.out)
    except ValueError as exc:
        print(f"train.py: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
