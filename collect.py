"""Step 1 of DMMP (paper Sec. IV-A): the dataset of throws, by trajectory optimisation per task.

Run it through the training script:
    python train.py collect                          # all 40 seen tasks, default runs per task
    python train.py collect --runs-per-task 300      # the paper's N
    python train.py collect --cluster local:2        # the same units on Dask (cluster.py)
    python train.py collect --robot fr3              # the FR3's throws (data/throws_fr3.pt)

Collection works task by task: all runs of one task form one Adam batch (``trajopt.adam``),
whose initialisations come from ``seed * 100003 + task`` only, so a task gives the same
throws whichever process or machine runs it, and the dataset is the same bit for bit
(``ThrowDataset.digest``) in this process or on a cluster. Each finished task (a *unit*) is
written to ``<workdir>/units/task_XX.pt`` at once, atomically; a killed run resumes where it
stopped. Only throws that pass the dense check (1,001 points over [0, T], the robot's
safety-margined limits ``throw_task.solver_limits(description)``, error < 1 cm) are kept.
:func:`merge` joins the units into one file (``trajopt.ThrowDataset``, format version 1).

A collection is for one robot (``CollectConfig.robot``, a name of ``robots.DESCRIPTIONS``):
every unit and the merged file record it, and units or a file of another robot (or of another
version of its description) are refused, naming both.

Units: rad, s, m. A task ``tau: (3,)`` is the target box centre (r cos theta, r sin theta, h) [m]
in the robot's base frame, z up. Tasks: ``throw_task.seen_tasks()`` (r in 1.1..2.0, h in
0..0.3) or ``throw_task.unseen_tasks()``. This module needs no Dask; ``cluster.py`` runs the
same units on a Dask cluster.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

from typing import Callable

import torch

import robots
import throw_task as tt
import trajopt
from robot import RobotDescription

Log = Callable[..., None]  # print-like: a message, and print's keywords (flush=...)


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """What a collection run does; stored in every unit and in the dataset."""

    robot: str  # the robot's name (``robots.get``): a collection is for one robot, never a default one
    runs_per_task: int = 128  # N optimisations per task (the paper: 300); about 5 min for all 40 tasks
    seed: int = 0  # base seed; task i uses seed * 100003 + i
    max_iters: int = 1500  # Adam iterations before a run gives up
    n_points: int = 40  # collocation points per Adam iteration
    compiled: bool = True  # torch.compile the constraint vector: 2x faster after a ~1.5 min compile
    tasks: str = "seen"  # which grid: "seen" (40 tasks) or "unseen" (27 tasks)
    first_tasks: int = 0  # only the first k tasks of the grid (0: all); for smoke tests
    curve: str = "eq2"  # trajopt.CurveConfig.form: "eq2" (the paper's) or "c2" (zero end acceleration)
    near_edge: float = 0.0  # [m] > 0: only the tasks this close inside the reach edge (a supplement)

    @property
    def description(self) -> RobotDescription:
        """The robot description named by :attr:`robot`."""
        return robots.get(self.robot)


def task_grid(cfg: CollectConfig) -> torch.Tensor:
    """The tasks ``tau: (K, 3)`` [m] of ``cfg``: its grid, or the grid's first ``cfg.first_tasks``."""
    grids = {"seen": tt.seen_tasks, "unseen": tt.unseen_tasks}
    if cfg.tasks not in grids:
        raise ValueError(f"unknown task grid {cfg.tasks!r}; accepted: {', '.join(grids)}")
    tasks = grids[cfg.tasks](torch.float32)
    return tasks[:cfg.first_tasks] if cfg.first_tasks > 0 else tasks


def task_indices(cfg: CollectConfig) -> list[int]:
    """Indices into :func:`task_grid` of the tasks the robot's task space holds (the FR3's ends at its
    reach edge, ``RobotDescription.task_space``). A task keeps its grid index, so its seed and its unit
    do not depend on which others are served. With ``cfg.near_edge`` > 0, only the tasks within that
    distance [m] inside the edge: a supplement of throws where trajectory optimisation converges least."""
    space, tasks = cfg.description.task_space, task_grid(cfg)
    keep = space.contains(tasks)
    if cfg.near_edge > 0:
        if not space.edge:
            raise ValueError(f"near_edge {cfg.near_edge} m: the {cfg.robot}'s task space has no reach edge; "
                             "accepted only for a robot with one (robots.py, bench/reach.py)")
        r = torch.linalg.vector_norm(tasks[:, :2].double(), dim=1)
        keep &= r >= space.r_edge(tasks[:, 2].double()) - cfg.near_edge
    return torch.nonzero(keep).flatten().tolist()


def collect_task(task_index: int, tau: torch.Tensor, cfg: CollectConfig,
                 log: Log = print) -> trajopt.ThrowDataset:
    """Run ``cfg.runs_per_task`` optimisations of task ``task_index`` (``tau: (3,)`` [m]) for the robot
    ``cfg.robot``; keep the valid ones. Deterministic: the same (cfg, task_index) gives the same
    throws anywhere."""
    seed = cfg.seed * 100_003 + task_index
    n = cfg.runs_per_task
    description = cfg.description
    adam_cfg = trajopt.AdamConfig(max_iters=cfg.max_iters, n_points=cfg.n_points, compiled=cfg.compiled,
                                  seed=seed)
    start = time.perf_counter()
    curve = trajopt.CurveConfig(form=cfg.curve)
    init = trajopt.initial_params(n, seed=seed, limits=tt.solver_limits(description), config=curve)
    res = trajopt.adam(tau.expand(n, 3), init, description, adam_cfg, curve=curve)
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
                "curve": dataclasses.asdict(curve), "task_index": task_index},
        robot=description.name, robot_fingerprint=description.fingerprint())


def unit_path(workdir: str, i: int) -> str:
    """Where the unit of task ``i`` is kept: ``<workdir>/units/task_XX.pt``."""
    return os.path.join(workdir, "units", f"task_{i:02d}.pt")


def load_unit(path: str, cfg: CollectConfig) -> trajopt.ThrowDataset:
    """The unit at ``path``; a ``ValueError`` if it was collected for another robot (naming both), for
    another version of its description, or with other settings than ``cfg``."""
    unit = trajopt.ThrowDataset.load(path)
    _same_robot(path, unit, cfg.description, "resume into it")
    # The robot is compared above; units from before it was a setting have no "robot" entry, and units
    # from before a later setting (near_edge) were made at its default.
    defaults = {f.name: f.default for f in dataclasses.fields(CollectConfig) if f.name != "robot"}
    made_with = {**defaults, **{k: v for k, v in (unit.config.get("collect") or {}).items() if k != "robot"}}
    wanted = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "robot"}
    if made_with != wanted:
        raise ValueError(f"{path} was collected with {made_with}, not {wanted}. "
                         "Use the same settings to resume, or a fresh --workdir.")
    return unit


def _same_robot(path: str, data: trajopt.ThrowDataset, description: RobotDescription, what: str) -> None:
    """Refuse ``data`` (read from ``path``) unless it holds throws of ``description``, this version."""
    if data.robot != description.name:
        raise ValueError(f"{path} holds throws of the {data.robot}; this collection is for the "
                         f"{description.name}. Use another --workdir / --out for the {description.name}.")
    if data.robot_fingerprint and data.robot_fingerprint != description.fingerprint():
        raise ValueError(f"{path} holds throws of another version of the {description.name}'s description "
                         f"(fingerprint {data.robot_fingerprint}, now {description.fingerprint()}): a limit "
                         f"changed since. Use a fresh --workdir / --out rather than {what}.")


def pending(cfg: CollectConfig, workdir: str) -> tuple[list[int], list[int]]:
    """(finished, to do) task indices of a collection in ``workdir``; refuses units made with
    other settings. Creates ``<workdir>/units``."""
    served = task_indices(cfg)
    os.makedirs(os.path.join(workdir, "units"), exist_ok=True)
    done = [i for i in served if os.path.exists(unit_path(workdir, i))]
    for i in done:
        load_unit(unit_path(workdir, i), cfg)  # refuse to mix settings
    return done, [i for i in served if i not in done]


class Progress:
    """One line per finished unit: its task, its valid throws, done / total, rate, time left."""

    def __init__(self, cfg: CollectConfig, n_done: int, n_todo: int, log: Log = print) -> None:
        self.tasks, self.cfg, self.log = task_grid(cfg), cfg, log
        self.n_done, self.n_todo, self.finished, self.valid = n_done, n_todo, 0, 0
        self.start = time.perf_counter()

    def unit(self, i: int, unit: trajopt.ThrowDataset) -> None:
        """Report that task ``i`` finished with ``unit``."""
        self.finished += 1
        self.valid += len(unit)
        elapsed = time.perf_counter() - self.start
        rate = self.finished / elapsed  # units per second, this run
        left = (self.n_todo - self.finished) / rate
        r, h = float(torch.linalg.vector_norm(self.tasks[i, :2])), float(self.tasks[i, 2])
        self.log(f"  task {i:2d} (r={r:.2f}, h={h:.2f}): {len(unit):3d}/{self.cfg.runs_per_task} valid in "
                 f"{float(unit.task_seconds[0]):6.1f} s | {self.n_done + self.finished}/"
                 f"{self.n_done + self.n_todo} tasks, {self.valid} valid this run, "
                 f"{60 * rate:.2f} tasks/min, ~{left / 60:.1f} min left", flush=True)


def collect(cfg: CollectConfig, workdir: str, log: Log = print) -> None:
    """Collect, in this process, every task of ``cfg`` that has no unit in ``workdir`` yet."""
    done, todo = pending(cfg, workdir)
    log(f"collect: {len(done) + len(todo)} tasks of the {cfg.robot}, {len(done)} already done, "
        f"{cfg.runs_per_task} runs each, in this process ({torch.get_num_threads()} torch threads), "
        f"into {workdir}")
    progress = Progress(cfg, len(done), len(todo), log)
    tasks = task_grid(cfg)
    for i in todo:
        unit = collect_task(i, tasks[i], cfg, log)
        unit.save(unit_path(workdir, i))
        progress.unit(i, unit)


def merge(cfg: CollectConfig, workdir: str, out: str, log: Log = print) -> trajopt.ThrowDataset:
    """Join the finished units of every task into one dataset at ``out``. A file already at ``out``
    that holds another robot's throws is refused (naming both), not overwritten."""
    served = task_indices(cfg)
    missing = [i for i in served if not os.path.exists(unit_path(workdir, i))]
    if missing:
        raise ValueError(f"cannot merge: tasks {missing} have no unit in {workdir}/units; "
                         "finish the collection first (python train.py collect, same settings)")
    if os.path.exists(out):
        _same_robot(out, trajopt.ThrowDataset.load(out), cfg.description, "overwriting it")
    units = [load_unit(unit_path(workdir, i), cfg) for i in served]
    data = trajopt.ThrowDataset.join(units, {
        "collect": dataclasses.asdict(cfg), "adam": units[0].config["adam"],
        "curve": units[0].config["curve"], "command": " ".join(sys.argv),
        "limits": f"throw_task.solver_limits(robots.get({cfg.robot!r}))",
        "dense_points": trajopt.AdamConfig().dense_points})
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    data.save(out)
    log(f"merge: {len(data)} valid throws of the {data.robot} over {len(served)} tasks "
        f"(min {int(data.valid.min())}, max {int(data.valid.max())} per task) -> {out}, "
        f"digest {data.digest()[:16]}")
    return data
