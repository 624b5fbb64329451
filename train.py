"""The offline pipeline of DMMP (paper Sec. II, IV): data, manifold, latent flow, TMO.

Commands:
    python train.py                                  # steps 2-4b from the shipped dataset (~50 min, 2 cores)
    python train.py --quick                          # tiny models, seconds (what the tests run)
    python train.py --paper                          # the paper's 1024-wide networks (hours on a CPU)
    python train.py --model mmp                      # Table I baseline: discrete AE + mixture prior
    python train.py --model mmfp                     # Table I baseline: discrete AE + latent flow
    python train.py --robot fr3 --quick              # the FR3 (collects a handful of throws first)
    python train.py collect                          # step 1: all 40 seen tasks, default runs per task
    python train.py collect --runs-per-task 300      # the paper's N
    python train.py collect --robot fr3              # the FR3's throws, into data/throws_fr3.pt
    python train.py collect --cluster local:2        # the same on Dask: 2 worker processes here
    python train.py collect --cluster tcp://HOST:8786  # ... or on a running scheduler (cluster.py)
    python train.py collect --robot fr3 --near-edge 0.08 --seed 1 --runs-per-task 256 --max-iters 3000 \
        --workdir runs/collect_fr3_edge --out data/throws_fr3_edge.pt   # more throws at the reach edge
    python train.py join data/throws_fr3.pt data/throws_fr3_edge.pt --out data/throws_fr3_joined.pt
    python train.py continue runs/dmmp_fr3_edge.pt --data data/throws_fr3_joined.pt --steps 12000 \
        --tail-weight 10 --eta-weight 300 --seed 7 --out-dir runs/fr3_tail   # then again, --seed 8: the
                                                     # shipped FR3 model (README "The FR3")

Collection works task by task (``collect.py``; ``cluster.py`` with ``--cluster``): each task is
one unit, written to ``<workdir>/units/task_XX.pt`` as it finishes, so a killed run resumes
where it stopped, and the merged dataset (``trajopt.ThrowDataset``) is the same bit for bit
(``ThrowDataset.digest``) in this process or on a cluster. ``--near-edge M`` collects only the tasks
within M [m] inside the robot's reach edge, where trajectory optimisation converges least; ``join``
adds such a supplement (another ``--seed``) to a dataset (``ThrowDataset.join``: a task in both keeps
one row, its attempts and throws summed).

``continue`` runs the last TMO stage of a finished model once more, from its weights and with its
recorded settings, for ``--steps`` steps, with the tail term's or the release-time term's weight
changed (an experiment on a shipped model, ``docs/NOTES.md`` sections 37-38): the stage
``continued``, writes ``<out-dir>/continued.pt`` and its curve; it resumes from its partial checkpoint
only with the settings it started with (``continued.json``), and never overwrites a finished one. The
model it started from is named in the new checkpoint's record (``extra["continued_from"]``) and not
changed.

Steps 2-4b write ``<out-dir>/{fit,flow,tmo,window}.pt`` (``checkpoint_io.save_checkpoint``; 4b is TMO
continued with the release-window term, ``train_config.window_continuation``; a robot whose task
space ends at a reach edge, the FR3, adds ``edge.pt``, step 4c, ``train_config.edge_continuation``,
and, with ``--tail-steps``, ``tail.pt``, step 4d, ``train_config.tail_continuation``)
and a training curve per stage (``curve_<stage>.csv`` and ``.png``). The latest finished stage is
loaded (its record holds every earlier stage's settings, compared with this run's), the stages
before it are not needed, and a stage in progress resumes from its last partial checkpoint
(every 500 steps). Copying a final model into an empty ``--out-dir`` under its stage's name
(``window.pt``) therefore continues it with the stages after. The
final model is copied to ``checkpoints/dmmp.pt`` (``dmmp_<preset>.pt`` for other presets).
The baselines (``--model mmp|mmfp``) share ``runs/baselines_<preset>``: one ``fit.pt`` (the
discrete autoencoder, trained by whichever runs first) and ``mmp.pt`` / ``mmfp.pt``; they end in
``checkpoints/<model>.pt``.

The robot (``--robot``, ``robots.py``) is the Panda's unless named: it is the one robot default
of the pipeline, here on the command line. Everything below takes the description: a dataset,
a stage checkpoint or the final model of another robot is refused, naming both. The Panda's
files keep their names (``data/throws.pt``, ``runs/dmmp_<preset>``, ``checkpoints/dmmp.pt``); another
robot's carry its name (``data/throws_fr3.pt``, ``runs/dmmp_fr3_<preset>``,
``checkpoints/dmmp_fr3.pt``, ``checkpoints/dmmp_fr3_quick.pt``). ``--quick`` without ``--data`` for a
robot with no dataset collects a handful of its throws first (``train_config.quick_collection``,
into ``runs/collect_<robot>_quick``).

Modules: the stage settings and presets are ``train_config.py``, the shared Adam loop and the
dataset's states ``train_loop.py``, TMO ``tmo.py``; this script holds the fit, the flow, the
baselines' stages, the resumable pipeline and its command line.

Units: rad, s, m. Tasks: ``throw_task.seen_tasks()`` (r in 1.1..2.0, h in 0..0.3).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time
from typing import Callable

import torch

import ballistics
import baselines
import checkpoint_io
import collect
import dmmp
import robots
import throw_task as tt
import trajopt
from robot import RobotDescription
from tmo import trajectory_manifold_optimisation
from train_config import (GMM_COMPONENTS, GMM_REGS, STAGES, FitConfig, FlowConfig, Preset, TMOConfig,
                          at_final_weights, presets, quick_collection, tail_continuation)
from train_loop import DatasetStates, Log, dataset_states, reconstruction, recon_terms, run_loop

DEFAULT_ROBOT = "panda"  # the command line's robot when none is named (the one robot default)
Model = dmmp.DMMP | baselines.DiscreteMMP


# --------------------------------------------------------------------------------------
# Steps 2-3: fit the manifold, learn the latent flow (step 4, TMO: tmo.py)
# --------------------------------------------------------------------------------------
def task_coordinates(tau: torch.Tensor, space: tt.TaskSpace = tt.TaskSpace()) -> torch.Tensor:
    """(r, h) of ``tau: (N, 3)`` scaled to [-1, 1] over the task space: (N, 2)."""
    r = torch.linalg.vector_norm(tau[:, :2], dim=-1)
    lo = torch.tensor([space.r_min, space.h_min]).to(tau)
    hi = torch.tensor([space.r_max, space.h_max]).to(tau)
    return 2 * (torch.stack([r, tau[:, 2]], -1) - lo) / (hi - lo) - 1


def _fit_autoencoder(model: Model, data: trajopt.ThrowDataset, cfg: FitConfig, out_dir: str, log: Log,
                     seed: int, device: str | torch.device, recon: Callable) -> None:
    """The fit loop shared by DMMP and the baselines: encoder input standardisation, then
    ``recon(z, idx, states)`` plus ``cfg.task_latent_weight`` |z[:, :2] - task coordinates|^2."""
    ds = dataset_states(data, model.cfg.encoder_points, device)
    q, eta = ds.q, ds.eta
    x = torch.cat([q.flatten(1), eta[:, None]], 1)
    model.encoder.in_mean.copy_(x.mean(0))
    model.encoder.in_std.copy_(x.std(0).clamp_min(1e-3))
    M = q.shape[0]
    coords = task_coordinates(ds.tau)

    def step(g: torch.Generator, k: int) -> dict:
        idx = torch.randint(0, M, (cfg.batch,), generator=g).to(device)
        z = model.encoder(q[idx], eta[idx])
        loss = recon(z, idx, ds)
        if cfg.task_latent_weight > 0:
            task = ((z[:, :2] - coords[idx]) ** 2).sum(-1).mean()
            return {"loss": loss + cfg.task_latent_weight * task, "recon": loss.detach(),
                    "task": task.detach()}
        return {"loss": loss}

    params = list(model.encoder.parameters()) + list(model.decoder.parameters())
    run_loop("fit", cfg.steps, model, params, cfg.lr, step, out_dir, log, seed, grad_clip=cfg.grad_clip)


def fit_manifold(model: dmmp.DMMP, data: trajopt.ThrowDataset, cfg: FitConfig, out_dir: str, log: Log = print,
                 seed: int = 0, device: str | torch.device = "cpu") -> None:
    """Step 2: encoder and decoder on eq. (3), c(t) = exp(-4 (t - eta)^2) (with the floor and
    derivative terms of ``cfg``), plus ``cfg.release_weight`` x the reconstructed throws' landing
    error^2 (:func:`reconstruction_objective`), plus ``cfg.task_latent_weight`` |z[:, :2] - task
    coordinates|^2."""
    _fit_autoencoder(model, data, cfg, out_dir, log, seed, device, reconstruction_objective(model, cfg))


def landing_error(model: Model, z: torch.Tensor, tau: torch.Tensor,
                  decoded: dmmp.Decoded | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(error [m], crosses) (B,) each: where the ball released by the decoded ``z: (B, m)`` comes
    down against ``tau: (B, 3)``, and whether it comes down through the target height at all, for
    the model's robot arm (``model.robot.model``; the flight is ``ballistics``'). DMMP: the
    decoder's exact q(eta), dq(eta). MMP / MMFP: their grid, linearly interpolated
    (``baselines.DiscreteDecoder.release``; ``decoded``, if given, is ``model.decoder(z)``)."""
    arm = model.robot.model
    if isinstance(model, dmmp.DMMP):
        return model.decoder.landing_error(z, model.decoder.release_time(z), tau, arm)
    q_eta, dq_eta = model.decoder.release(model.decoder(z) if decoded is None else decoded)
    p, v = tt.release_state(q_eta, dq_eta, arm)
    return ballistics.landing_error(p, v, tau)


LatentLoss = Callable[[torch.Tensor, torch.Tensor, DatasetStates], torch.Tensor]  # (z, idx, states) -> scalar


def reconstruction_objective(model: Model, cfg: FitConfig) -> LatentLoss:
    """The fit's loss on latents, as a function ``(z: (B, m), idx: (B,), states) -> scalar``:
    eq. (3) of the decoded ``z`` against dataset rows ``idx`` of ``states`` (a
    :class:`DatasetStates`), plus ``cfg.release_weight`` x the mean landing error^2 [m^2] of the
    decoded throws released at their decoded eta (:func:`landing_error`). ``model``: a
    :class:`dmmp.DMMP`, or a ``baselines.DiscreteMMP`` (its dq, ddq finite differences on the
    L-point grid). Each throw's term depends on its own latent only, so minimising it over ``z``
    projects every throw onto the manifold at once."""
    continuous = isinstance(model, dmmp.DMMP)

    def objective(z: torch.Tensor, idx: torch.Tensor, ds: DatasetStates) -> torch.Tensor:
        d = None
        if continuous:
            loss = reconstruction(model, z, idx, ds, cfg.recon_floor, cfg.recon_derivatives,
                                  cfg.recon_time_scale, cfg.eta_weight)
        else:
            d = model.decoder(z)
            loss = dmmp.reconstruction_loss(d.q, d.eta, ds.q[idx], ds.eta[idx], ds.t, floor=cfg.recon_floor,
                                            time_scale=cfg.recon_time_scale, eta_weight=cfg.eta_weight,
                                            **recon_terms(d, ds, idx, cfg.recon_derivatives))
        if cfg.release_weight > 0:
            err, _ = landing_error(model, z, ds.tau[idx], decoded=d)
            loss = loss + cfg.release_weight * (err ** 2).mean()
        return loss
    return objective


def fit_flow(model: Model, data: trajopt.ThrowDataset, cfg: FlowConfig, out_dir: str, log: Log = print,
             seed: int = 0, device: str | torch.device = "cpu") -> None:
    """Step 3: p(z | tau) by flow matching on the frozen encoder's latents."""
    ds = dataset_states(data, model.cfg.encoder_points, device)
    with torch.no_grad():
        z = model.encoder(ds.q, ds.eta)
    cond = dmmp.DMMP.condition(ds.tau)
    model.flow.fit_normalisation(z, cond)
    M = z.shape[0]

    def step(g: torch.Generator, k: int) -> dict:
        idx = torch.randint(0, M, (cfg.batch,), generator=g).to(device)
        return {"loss": model.flow.loss(z[idx], cond[idx], generator=g)}

    run_loop("flow", cfg.steps, model, list(model.flow.parameters()), cfg.lr, step, out_dir, log, seed)


def _sizes(cfg: dmmp.DMMPConfig | baselines.MMPConfig) -> dict:
    """A model config without the baselines' ``prior`` (MMP and MMFP share one autoencoder)."""
    d = dataclasses.asdict(cfg)
    d.pop("prior", None)
    return d


def _stage(name: str, path: str, model: Model, preset_name: str, kinds: tuple,
           train: Callable[[], dict | None], extra: dict, log: Log, same: tuple = ()) -> None:
    """Load stage ``name``'s checkpoint at ``path`` into ``model`` if it exists (it must be of
    ``model.robot`` and its description's version, belong to ``preset_name``, have ``model``'s
    sizes and the same ``extra[k]`` for every k in ``same``), or run ``train() -> dict | None`` and
    save the model there with ``extra``, the stage's time and whatever ``train`` returned."""
    if os.path.exists(path):
        loaded, blob = checkpoint_io.load_checkpoint(path, model.robot, kinds=kinds)
        made = blob.get("extra", {})
        if blob.get("stage", name) != name:  # e.g. a final model copied in under an earlier stage's name
            raise ValueError(f"{path} holds the model after stage {blob['stage']!r}, not {name!r}: its "
                             f"record would be overwritten by this run's {name!r} and later stages; copy it "
                             f"in as {blob['stage']}.pt, or use another --out-dir")
        if made.get("preset") != preset_name:
            raise ValueError(f"{path} belongs to preset {made.get('preset')!r}, not {preset_name!r}; "
                             "use another --out-dir")
        # A checkpoint older than a setting has no record of it: a missing key is not compared,
        # a missing field of a stage config is taken at its default (what the code did then).
        defaults = {"fit": FitConfig(), "flow": FlowConfig(), "tmo": TMOConfig(), "window": TMOConfig(),
                    "edge": TMOConfig(), "tail": TMOConfig()}
        differ = []
        for k in same:
            if k not in made:
                log(f"stage {name}: {path} predates the record of {k!r}; not compared")
                continue
            old = made[k]
            new = extra.get(k)
            if k in defaults and isinstance(old, dict):
                # how a stage ran (eager or compiled) is not a setting of what it learns
                old = {**dataclasses.asdict(defaults[k]), **old, "compiled": None}
                new = {**new, "compiled": None} if isinstance(new, dict) else new
            if old != new:
                differ.append(k)
        if _sizes(loaded.cfg) != _sizes(model.cfg):
            differ.insert(0, "model sizes")
        if "robot_note" in blob:  # trained before a limit of the robot's description changed
            differ.insert(0, f"the {model.robot.name}'s description")
        if differ:
            raise ValueError(f"{path} was trained with other settings ({', '.join(differ)} differ from this "
                             "run's); use another --out-dir, or remove it to retrain that stage")
        model.load_state_dict(loaded.state_dict())
        log(f"stage {name}: done before, loaded {path}")
        return
    log(f"stage {name}:")
    t0 = time.perf_counter()
    model.train()
    more = train() or {}
    seconds = time.perf_counter() - t0
    extra = {**extra, **more, f"{name}_seconds": seconds}
    checkpoint_io.save_checkpoint(path, model, stage=name, extra=extra)
    log(f"stage {name}: {seconds:.0f} s, checkpoint {path}")


def _load_dataset(data_path: str, description: RobotDescription, log: Log) -> trajopt.ThrowDataset:
    """The dataset at ``data_path``, refused (naming both) unless it holds ``description``'s throws."""
    data = trajopt.ThrowDataset.load(data_path, description)
    if data.robot_note:
        log(f"train: note: {data.robot_note}")
    return data


def run_pipeline(preset: Preset, data_path: str, out_dir: str, description: RobotDescription,
                 log: Log = print, seed: int = 0, device: str | torch.device = "cpu") -> dmmp.DMMP:
    """Steps 2-4b for the robot ``description`` with a checkpoint after each; a finished stage is loaded
    instead of rerun."""
    data = _load_dataset(data_path, description, log)
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(seed)
    model = dmmp.DMMP(preset.model, description).to(device)
    log(f"train: preset {preset.name}, {len(data)} throws of the {description.name} from {data_path}, "
        f"into {out_dir}, device {device}")
    stages = (("fit", fit_manifold, preset.fit), ("flow", fit_flow, preset.flow),
              ("tmo", trajectory_manifold_optimisation, preset.tmo))
    for name in STAGES[3:]:  # the TMO continuations the preset has (window, edge, tail)
        if getattr(preset, name) is not None:
            continued = functools.partial(trajectory_manifold_optimisation, stage=name)
            stages += ((name, continued, getattr(preset, name)),)
    extra = {"preset": preset.name, "data": data_path, "n_throws": len(data), "data_digest": data.digest(),
             "seed": seed, **{name: dataclasses.asdict(cfg) for name, _, cfg in stages}}
    # the latest finished stage holds the model: the ones before it are not loaded (nor needed)
    done = [k for k, s in enumerate(stages) if os.path.exists(os.path.join(out_dir, f"{s[0]}.pt"))]
    first = done[-1] if done else 0
    for k, (name, run, cfg) in enumerate(stages):
        if k < first:
            log(f"stage {name}: superseded by the finished stage {stages[first][0]}")
            continue
        same = ("data_digest", "seed") + tuple(s[0] for s in stages[:k + 1])  # this stage and the earlier
        _stage(name, os.path.join(out_dir, f"{name}.pt"), model, preset.name, ("dmmp",),
               lambda: run(model, data, cfg, out_dir, log, seed + k, device), extra, log, same)
    return model


# The baselines of Table I: MMP and MMFP on a discrete-time autoencoder
# --------------------------------------------------------------------------------------


def baseline_config(preset: Preset, kind: str) -> baselines.MMPConfig:
    """The MMP / MMFP config of a preset: DMMP's latent size, widths, depths and L."""
    m = preset.model
    return baselines.MMPConfig(prior=kind, latent_dim=m.latent_dim, encoder_points=m.encoder_points,
                               width=m.width, depth=m.depth, horizon=m.horizon, flow_width=m.flow_width,
                               flow_depth=m.flow_depth)


def fit_discrete_manifold(model: baselines.DiscreteMMP, data: trajopt.ThrowDataset, cfg: FitConfig,
                          out_dir: str, log: Log = print, seed: int = 0,
                          device: str | torch.device = "cpu") -> None:
    """The baselines' autoencoder on the same loss as DMMP's step 2 (eq. (3) with the same floor
    and derivative terms, the same landing loss and the same task coordinates in the latent),
    its dq and ddq from finite differences on the L-point grid (:func:`reconstruction_objective`)."""
    _fit_autoencoder(model, data, cfg, out_dir, log, seed, device, reconstruction_objective(model, cfg))


def gmm_key(k: int, reg: float) -> str:
    """The key of one (components, regularisation) candidate in a checkpoint's ``gmm_selection``."""
    return f"k={k} reg={reg:g}"


def fit_mixtures(model: baselines.DiscreteMMP, data: trajopt.ThrowDataset, out_dir: str, log: Log = print,
                 seed: int = 0, device: str | torch.device = "cpu", candidates: tuple = GMM_COMPONENTS,
                 regs: tuple = GMM_REGS, held_out: float = 0.2) -> dict:
    """MMP's prior: one full-covariance Gaussian mixture per seen task over its standardised latents.

    The number of components k and the covariance regularisation are the pair of candidates
    with the largest held-out log-likelihood summed over tasks (a random ``held_out`` share of
    each task's latents); the mixtures are then refitted on all latents with that pair. Writes
    ``gmm_selection.csv``; returns ``{(k, reg): held-out log-likelihood per latent}``.
    """
    import csv

    ds = dataset_states(data, model.cfg.encoder_points, device)
    with torch.no_grad():
        z = model.encoder(ds.q, ds.eta)
    cond = dmmp.DMMP.condition(ds.tau)
    model.flow.fit_normalisation(z, cond)
    x = ((z - model.flow.z_mean) / model.flow.z_std).double()
    g = torch.Generator().manual_seed(seed)
    tasks = sorted(set(data.task_index.tolist()))
    groups = [x[(data.task_index == i).to(x.device)] for i in tasks]
    splits = []
    for xs in groups:
        perm = torch.randperm(xs.shape[0], generator=g).to(x.device)
        n_test = max(1, int(round(held_out * xs.shape[0])))
        splits.append((xs[perm[n_test:]], xs[perm[:n_test]]))
    smallest = min(train.shape[0] for train, _ in splits)
    scores = {}
    for k in [k for k in candidates if k <= smallest]:
        for reg in regs:
            ll = [baselines.gmm_log_prob(test, *baselines.fit_gmm(fit, k, g, reg=reg))
                  for fit, test in splits]
            scores[(k, reg)] = float(torch.cat(ll).mean())
            log(f"  mmp: k = {k}, reg = {reg:g}: held-out log-likelihood {scores[(k, reg)]:.2f} per latent",
                flush=True)
    best = max(scores, key=scores.get)
    fits = [baselines.fit_gmm(xs, best[0], g, reg=best[1]) for xs in groups]
    cond_t = torch.stack([cond[(data.task_index == i).to(cond.device)][0] for i in tasks])
    model.set_mixtures(cond_t, *(torch.stack([f[j] for f in fits]).float() for j in range(3)))
    log(f"  mmp: {best[0]} component(s) per task, regularisation {best[1]:g}, {len(tasks)} tasks")
    with open(os.path.join(out_dir, "gmm_selection.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["components", "regularisation", "held_out_log_likelihood_per_latent", "chosen"])
        for (k, reg), v in scores.items():
            w.writerow([k, reg, f"{v:.4f}", int((k, reg) == best)])
    return scores


def run_baseline(preset: Preset, kind: str, data_path: str, out_dir: str, description: RobotDescription,
                 log: Log = print, seed: int = 0,
                 device: str | torch.device = "cpu") -> baselines.DiscreteMMP:
    """MMP or MMFP for the robot ``description``: the discrete autoencoder (``fit.pt``), then its prior
    (``<kind>.pt``): mixtures for ``mmp``, the flow of step 3 (same config) for ``mmfp``. Resumable
    as :func:`run_pipeline`. Both baselines share one ``out_dir`` by default, so the second
    one reuses the first one's autoencoder (the same discrete-time autoencoder for both)."""
    data = _load_dataset(data_path, description, log)
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(seed)
    model = baselines.DiscreteMMP(baseline_config(preset, kind), description).to(device)
    extra = {"preset": preset.name, "model": kind, "data": data_path, "n_throws": len(data),
             "data_digest": data.digest(), "seed": seed, "fit": dataclasses.asdict(preset.fit),
             "flow": dataclasses.asdict(preset.flow)}
    log(f"train: {kind.upper()} baseline, preset {preset.name}, {len(data)} throws, into {out_dir}")
    _stage("fit", os.path.join(out_dir, "fit.pt"), model, preset.name, ("mmp", "mmfp"),
           lambda: fit_discrete_manifold(model, data, preset.fit, out_dir, log, seed, device), extra, log,
           ("data_digest", "seed", "fit"))

    def prior() -> dict | None:
        if kind == "mmp":
            scores = fit_mixtures(model, data, out_dir, log, seed + 1, device, preset.gmm_components,
                                  preset.gmm_regs)
            return {"gmm_selection": {gmm_key(k, reg): v for (k, reg), v in scores.items()}}
        fit_flow(model, data, preset.flow, out_dir, log, seed + 1, device)
        return None

    _stage("prior", os.path.join(out_dir, f"{kind}.pt"), model, preset.name, (kind,), prior, extra, log,
           ("data_digest", "seed", "fit", "flow"))
    return model


# --------------------------------------------------------------------------------------
# The command line: the one place a robot is chosen by default
# --------------------------------------------------------------------------------------
def _suffix(robot_name: str) -> str:
    """The Panda's files keep their names from before robots were named; another robot's carry its name."""
    return "" if robot_name == DEFAULT_ROBOT else f"_{robot_name}"


def dataset_path(robot_name: str) -> str:
    """The robot's dataset: ``data/throws.pt`` (the Panda's, shipped), else ``data/throws_<robot>.pt``."""
    return os.path.join("data", f"throws{_suffix(robot_name)}.pt")


def collect_workdir(robot_name: str) -> str:
    """Where ``train.py collect`` keeps a robot's finished tasks: ``runs/collect[_<robot>]``."""
    return os.path.join("runs", f"collect{_suffix(robot_name)}")


def _add_collect_args(ap: argparse.ArgumentParser) -> None:
    d = collect.CollectConfig(robot=DEFAULT_ROBOT)
    ap.add_argument("--robot", choices=tuple(robots.DESCRIPTIONS), default=argparse.SUPPRESS,
                    help=f"the robot whose throws to collect (default {DEFAULT_ROBOT})")
    ap.add_argument("--runs-per-task", type=int, default=d.runs_per_task, help="N optimisations per task")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--max-iters", type=int, default=d.max_iters)
    ap.add_argument("--points", type=int, default=d.n_points, help="collocation points per iteration")
    ap.add_argument("--no-compile", action="store_true", help="run the constraints eagerly (no compile)")
    ap.add_argument("--tasks", choices=("seen", "unseen"), default=d.tasks)
    ap.add_argument("--near-edge", type=float, default=d.near_edge, metavar="M",
                    help="[m] only the tasks within M inside the robot's reach edge (0: all it holds)")
    ap.add_argument("--first-tasks", type=int, default=0, help="only the first k tasks (smoke tests)")
    ap.add_argument("--curve", choices=trajopt.CURVE_FORMS, default=d.curve,
                    help="throw curve: eq2 (the paper's eq. (2), default) or c2 (zero end acceleration too)")
    ap.add_argument("--workdir", default=None,
                    help="where finished tasks are kept (default runs/collect[_<robot>])")
    ap.add_argument("--out", default=None,
                    help="the merged dataset file (default data/throws[_<robot>].pt)")


def _collect_config(args: argparse.Namespace) -> collect.CollectConfig:
    if args.runs_per_task < 1 or args.max_iters < 1 or args.points < 2 or args.near_edge < 0:
        raise SystemExit("train.py: --runs-per-task and --max-iters must be >= 1, --points >= 2, "
                         "--near-edge >= 0")
    return collect.CollectConfig(robot=args.robot, runs_per_task=args.runs_per_task, seed=args.seed,
                                 max_iters=args.max_iters, n_points=args.points, compiled=not args.no_compile,
                                 tasks=args.tasks, first_tasks=args.first_tasks, curve=args.curve,
                                 near_edge=args.near_edge)


def main(argv: list[str] | None = None) -> int:
    """``python train.py [options] [collect ...]``; returns the exit code (0, or 2 with a message)."""
    usage = __doc__.split("Commands:")[1].split("Collection works")[0]
    ap = argparse.ArgumentParser(description="DMMP offline pipeline", epilog="commands:" + usage,
                                 formatter_class=argparse.RawTextHelpFormatter)
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="tiny models, seconds (what the tests run)")
    size.add_argument("--paper", action="store_true", help="the paper's sizes (1024 wide); hours on a CPU")
    ap.add_argument("--robot", choices=tuple(robots.DESCRIPTIONS), default=DEFAULT_ROBOT,
                    help=f"the robot description to train for (robots.py; default {DEFAULT_ROBOT})")
    ap.add_argument("--data", default=None,
                    help="the throw dataset (default: the robot's, data/throws[_<robot>].pt; with --quick "
                         "and none there, a handful of throws collected for it)")
    ap.add_argument("--out-dir", default=None,
                    help="stage checkpoints, curves (default runs/dmmp[_<robot>]_<preset>)")
    ap.add_argument("--checkpoint", default=None,
                    help="where the final model goes (default checkpoints/dmmp[_<robot>][_<preset>].pt)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    ap.add_argument("--model", choices=("dmmp", "mmp", "mmfp"), default="dmmp",
                    help="dmmp (steps 2-4), or a Table I baseline: mmp (mixture prior) / mmfp (flow)")
    for stage in STAGES:
        ap.add_argument(f"--{stage}-steps", type=int, default=None,
                        help="add step 4d (TMO continued with the misses' tail term) of this many steps to a "
                        "preset with step 4c" if stage == "tail" else f"override the {stage} steps")
    ap.add_argument("--release-weight", type=float, default=None,
                    help="override FitConfig.release_weight: the weight of the reconstructed throws' "
                         "landing error^2 [m^2] in the fit")
    ap.add_argument("--eta-weight", type=float, default=None,
                    help="override the weight [1/s^2] of eq. (3)'s release-time term (eta_hat - eta)^2 in "
                         "the fit and in every TMO stage's reconstruction (FitConfig.eta_weight and "
                         "TMOConfig.eta_weight)")
    ap.add_argument("--fit-grad-clip", type=float, default=None,
                    help="override FitConfig.grad_clip: the fit's global gradient-norm clip (0: off)")
    sub = ap.add_subparsers(dest="command")
    p_collect = sub.add_parser("collect", help="step 1: trajectory optimisation for every task")
    _add_collect_args(p_collect)
    p_collect.add_argument("--cluster", default=None, metavar="ADDRESS",
                           help="run the units on Dask: local:N (N worker processes here) or "
                                "tcp://HOST:PORT (a running scheduler); default: in this process")
    p_collect.add_argument("--connect-timeout", type=float, default=5.0,
                           help="[s] how long to try reaching a tcp:// scheduler")
    p_join = sub.add_parser("join", help="join datasets of one robot (a collection and its supplements)")
    p_join.add_argument("datasets", nargs="+", help="dataset files (train.py collect's --out)")
    p_join.add_argument("--out", required=True, help="the joined dataset file (never one of the inputs)")
    p_cont = sub.add_parser("continue", help="run a finished model's last TMO stage once more, with changed "
                            "weights (an experiment)")
    p_cont.add_argument("model_path", metavar="CHECKPOINT",
                        help="a DMMP checkpoint whose last stage is TMO (tmo, window, edge, tail, continued)")
    p_cont.add_argument("--data", required=True, help="the dataset it was trained on (its digest is checked)")
    p_cont.add_argument("--steps", type=int, required=True, help="TMO steps to run")
    p_cont.add_argument("--out-dir", required=True, help="its partial checkpoints, curve and continued.pt")
    p_cont.add_argument("--tail-weight", type=float, default=None,
                        help="TMOConfig.tail_weight: the misses' tail term (default: the stage's own)")
    p_cont.add_argument("--tail-from", type=float, default=None,
                        help="TMOConfig.tail_from [m] (default: the stage's own)")
    # SUPPRESS: the same options given before ``continue`` are not overwritten by these defaults
    p_cont.add_argument("--eta-weight", type=float, default=argparse.SUPPRESS,
                        help="TMOConfig.eta_weight [1/s^2]: the release-time term of the reconstruction "
                        "(default: the stage's own)")
    p_cont.add_argument("--seed", type=int, default=argparse.SUPPRESS, help="(default 0)")
    p_cont.add_argument("--device", default=argparse.SUPPRESS,
                        help="torch device, e.g. cpu or cuda (default cpu)")
    args = ap.parse_args(argv)
    try:
        if args.command is None:
            return _train(args)
        if args.command == "join":
            return _join(args.datasets, args.out)
        if args.command == "continue":
            return _continue(args)
        cfg = _collect_config(args)
        workdir = args.workdir or collect_workdir(cfg.robot)
        out = args.out or dataset_path(cfg.robot)
        if args.cluster is None:
            collect.collect(cfg, workdir)
        else:
            import cluster  # Dask is needed only here

            cluster.collect(cfg, workdir, cluster.parse_address(args.cluster), timeout=args.connect_timeout)
        collect.merge(cfg, workdir, out)
    except (ValueError, FileNotFoundError) as exc:
        print(f"train.py: {exc}", file=sys.stderr)
        return 2
    return 0


def _as_tuples(value: object) -> object:
    """A checkpoint's recorded setting with its lists back as the tuples of the config dataclasses."""
    return tuple(_as_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


def _continue(args: argparse.Namespace, log: Log = print) -> int:
    """``train.py continue``: the last TMO stage of ``args.model_path``, from its weights and its recorded
    :class:`TMOConfig`, run for ``args.steps`` steps (a warm-up of a tenth of them, at most 100) with the
    weights given on the command line, as the stage ``continued`` in ``args.out_dir``. A stage whose
    weights grew (step 4, ``weight_growth`` > 1) goes on at its final weights with no further growth and
    lr 1e-4, as step 4b does (``train_config.window_continuation``). Its settings and source are written
    to ``continued.json`` at the start; a rerun into the same directory resumes from the partial
    checkpoint only with the same ones, and a finished ``continued.pt`` there is never overwritten."""
    seed = getattr(args, "seed", 0)
    device = getattr(args, "device", "cpu")
    out = os.path.join(args.out_dir, "continued.pt")
    if os.path.abspath(out) == os.path.abspath(args.model_path):
        raise ValueError(f"--out-dir {args.out_dir} would overwrite the model it continues; use another one")
    if os.path.exists(out):
        raise ValueError(f"{out} exists (a finished continuation); use another --out-dir, or remove it")
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    model, blob = checkpoint_io.load_checkpoint(args.model_path, map_location="cpu")
    model.to(device)
    source_sha = checkpoint_io.identity(args.model_path, blob)["sha256"]  # before hours of training
    if "robot_note" in blob:  # as a pipeline stage, not continued under limits it was not trained for
        raise ValueError(blob["robot_note"].replace("; using the current one", "; retrain it with train.py"))
    stage, extra = blob.get("stage"), dict(blob.get("extra", {}))
    tmo_stages = (*STAGES[2:], "continued")
    if stage not in tmo_stages or not isinstance(extra.get(stage), dict):
        raise ValueError(f"{args.model_path}: its last stage is {stage!r}, with no TMO settings recorded; "
                         f"continue takes a DMMP model whose last stage is one of {', '.join(tmo_stages)}")
    try:
        cfg = TMOConfig(**{k: _as_tuples(v) for k, v in extra[stage].items()})
    except TypeError as exc:
        raise ValueError(f"{args.model_path}: its {stage} settings do not fit this code's TMOConfig "
                         f"({exc}); retrain it with train.py") from None
    if cfg.weight_growth != 1.0:  # go on at the final weights (the stage's own end), not its start
        cfg = dataclasses.replace(at_final_weights(cfg), lr=1e-4)
    changes = {"steps": args.steps, "warmup": min(100, max(1, args.steps // 10))}
    for name in ("tail_weight", "tail_from", "eta_weight"):
        value = getattr(args, name, None)
        if value is not None:
            if not value >= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {value}")
            changes[name] = value
    cfg = dataclasses.replace(cfg, **changes)
    data = _load_dataset(args.data, model.robot, log)
    trained_on = extra.get("data_digest")
    if not trained_on:
        log(f"continue: note: {args.model_path} records no dataset digest; --data {args.data} is taken "
            "as its own")
    elif trained_on != data.digest():
        raise ValueError(f"{args.model_path} was trained on the dataset with digest {trained_on[:16]} "
                         f"({extra.get('data')}); --data {args.data} has {data.digest()[:16]}")
    settings = {"source": str(args.model_path), "source_sha256": source_sha, "stage": stage, "seed": seed,
                "config": json.loads(json.dumps(dataclasses.asdict(cfg)))}
    record = os.path.join(args.out_dir, "continued.json")
    if os.path.exists(record):
        with open(record) as f:
            before = json.load(f)
        if before != settings:
            differ = sorted(k for k in settings if before.get(k) != settings[k])
            raise ValueError(f"{args.out_dir} holds a continuation with other settings ({', '.join(differ)} "
                             "differ); use another --out-dir, or remove it")
    os.makedirs(args.out_dir, exist_ok=True)
    with open(record, "w") as f:
        json.dump(settings, f, indent=1)
    told = [f"{k} {v:g}" for k, v in changes.items() if k not in ("steps", "warmup")]
    log(f"continue: {args.model_path} (stage {stage}) for {args.steps} TMO steps, seed {seed}"
        + "".join(f", {t}" for t in told) + f" -> {out}")
    t0 = time.perf_counter()
    trajectory_manifold_optimisation(model, data, cfg, args.out_dir, log, seed=seed, device=device,
                                     stage="continued")
    before = extra.get("continued_from", [])
    before = [{"path": before}] if isinstance(before, str) else list(before)  # an older record: one path
    origin = {"path": str(args.model_path), "sha256": source_sha, "stage": stage, "seed": seed,
              "config": dataclasses.asdict(cfg), "seconds": time.perf_counter() - t0}
    extra.update(continued=dataclasses.asdict(cfg), continued_from=[*before, origin])
    checkpoint_io.save_checkpoint(out, model.cpu(), "continued", extra)
    log(f"continue: model -> {out}")
    return 0


def _join(paths: list[str], out: str, log: Log = print) -> int:
    """``train.py join``: the datasets at ``paths`` joined into ``out`` (``ThrowDataset.join``)."""
    if any(os.path.abspath(p) == os.path.abspath(out) for p in paths):
        raise ValueError(f"--out {out} is one of the inputs; write the joined dataset to a new file")
    parts = [trajopt.ThrowDataset.load(p) for p in paths]
    config = dict(parts[0].config)
    config["joined"] = [{"path": p, "digest": d.digest(), "throws": len(d),
                         "collect": d.config.get("collect")} for p, d in zip(paths, parts)]
    config["command"] = " ".join(["train.py", "join", *paths, "--out", out])
    data = trajopt.ThrowDataset.join(parts, config)
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    data.save(out)
    log(f"join: {len(data)} throws of the {data.robot} over {data.tasks.shape[0]} tasks from "
        f"{', '.join(f'{p} ({len(d)})' for p, d in zip(paths, parts))} -> {out}, digest {data.digest()[:16]}")
    return 0


def _quick_dataset(description: RobotDescription, log: Log = print) -> str:
    """A handful of ``description``'s throws for ``--quick`` (``train_config.quick_collection``), collected
    into ``runs/collect_<robot>_quick`` unless already there (it resumes); returns the merged file."""
    cfg = quick_collection(description)
    workdir = os.path.join("runs", f"collect{_suffix(description.name)}_quick")
    out = os.path.join(workdir, "throws.pt")
    if not os.path.exists(out):
        log(f"train: no dataset of the {description.name} at {dataset_path(description.name)}: collecting a "
            f"handful of throws for --quick into {workdir}")
        collect.collect(cfg, workdir, log)
        collect.merge(cfg, workdir, out, log)
    return out


def _train(args: argparse.Namespace) -> int:
    """Steps 2-4 from the dataset, then copy the final model to --checkpoint."""
    import shutil

    description = robots.get(args.robot)
    name = "quick" if args.quick else "paper" if args.paper else "default"
    preset = presets(description)[name]
    for stage in STAGES:
        steps = getattr(args, f"{stage}_steps")
        if steps is not None:
            if steps < 1:
                raise ValueError(f"--{stage}-steps must be >= 1, got {steps}")
            if stage == "tail" and preset.tail is None and preset.edge is not None:  # step 4d, opt-in
                preset = dataclasses.replace(preset, tail=tail_continuation(preset.edge, steps))
            if getattr(preset, stage) is None:
                needs = " (step 4d continues step 4c, which only a robot with a reach edge has)" \
                    if stage == "tail" else ""
                raise ValueError(f"--{stage}-steps: the {name} preset has no {stage} stage{needs}")
            stage_cfg = dataclasses.replace(getattr(preset, stage), steps=steps)
            preset = dataclasses.replace(preset, **{stage: stage_cfg})
    for flag, field in (("release_weight", "release_weight"), ("fit_grad_clip", "grad_clip")):
        value = getattr(args, flag)
        if value is not None:
            if value < 0:
                raise ValueError(f"--{flag.replace('_', '-')} must be >= 0, got {value}")
            preset = dataclasses.replace(preset, fit=dataclasses.replace(preset.fit, **{field: value}))
    if args.eta_weight is not None:
        if args.eta_weight < 0:
            raise ValueError(f"--eta-weight must be >= 0, got {args.eta_weight}")
        preset = dataclasses.replace(preset, **{stage: dataclasses.replace(getattr(preset, stage),
                                                                           eta_weight=args.eta_weight)
                                                for stage in STAGES
                                                if stage != "flow" and getattr(preset, stage) is not None})
    if args.model != "dmmp" and args.tmo_steps is not None:
        raise ValueError(f"--tmo-steps: the {args.model.upper()} baseline has no TMO stage")
    suffix = _suffix(description.name)
    prefix = "dmmp" if args.model == "dmmp" else args.model
    stages = "dmmp" if prefix == "dmmp" else "baselines"
    out_dir = args.out_dir or os.path.join("runs", f"{stages}{suffix}_{name}")
    default_name = f"{prefix}{suffix}.pt" if name == "default" else f"{prefix}{suffix}_{name}.pt"
    final = args.checkpoint or os.path.join("checkpoints", default_name)
    data = args.data or dataset_path(description.name)
    if args.data is None and args.quick and not os.path.exists(data):
        data = _quick_dataset(description)
    if not os.path.exists(data):
        named = "" if description.name == DEFAULT_ROBOT else f" --robot {description.name}"
        raise FileNotFoundError(f"no dataset at {data}; make one with `python train.py collect{named}`")
    if args.model == "dmmp":
        run_pipeline(preset, data, out_dir, description, seed=args.seed, device=args.device)
        last = next(f"{stage}.pt" for stage in reversed(STAGES) if getattr(preset, stage) is not None)
    else:
        run_baseline(preset, args.model, data, out_dir, description, seed=args.seed, device=args.device)
        last = f"{args.model}.pt"
    os.makedirs(os.path.dirname(final) or ".", exist_ok=True)
    shutil.copyfile(os.path.join(out_dir, last), final)
    print(f"train: final model of the {description.name} -> {final}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
