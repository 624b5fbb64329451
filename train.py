"""The offline pipeline of DMMP (paper Sec. II, IV): data, manifold, latent flow, TMO.

Commands:
    python train.py                                  # steps 2-4b from the shipped dataset (~66 min, 2 cores)
    python train.py --quick                          # tiny models, seconds (what the tests run)
    python train.py --paper                          # the paper's 1024-wide networks (hours on a CPU)
    python train.py --model mmp                      # Table I baseline: discrete AE + mixture prior
    python train.py --model mmfp                     # Table I baseline: discrete AE + latent flow
    python train.py collect                          # step 1: all 40 seen tasks, default runs per task
    python train.py collect --runs-per-task 300      # the paper's N
    python train.py collect --cluster local:2        # the same on Dask: 2 worker processes here
    python train.py collect --cluster tcp://HOST:8786  # ... or on a running scheduler (cluster.py)

Collection works task by task (``collect.py``; ``cluster.py`` with ``--cluster``): each task is
one unit, written to ``<workdir>/units/task_XX.pt`` as it finishes, so a killed run resumes
where it stopped, and the merged dataset (``trajopt.ThrowDataset``) is the same bit for bit
(``ThrowDataset.digest``) in this process or on a cluster. This script only parses its
command line.

Steps 2-4b write ``<out-dir>/{fit,flow,tmo,window}.pt`` (``checkpoint_io.save_checkpoint``; 4b is TMO
continued with the release-window term, ``window_continuation``) and a training
curve per stage (``curve_<stage>.csv`` and ``.png``); a finished stage is loaded, not rerun,
and a stage in progress resumes from its last partial checkpoint (every 500 steps). The
final model is copied to ``checkpoints/dmmp.pt`` (``dmmp_<preset>.pt`` for other presets).
The baselines (``--model mmp|mmfp``) share ``runs/baselines_<preset>``: one ``fit.pt`` (the
discrete autoencoder, trained by whichever runs first) and ``mmp.pt`` / ``mmfp.pt``; they end in
``checkpoints/<model>.pt``.

Units: rad, s, m. Tasks: ``throw_task.seen_tasks()`` (r in 1.1..2.0, h in 0..0.3).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import sys
import time

import torch

import baselines
import collect
import checkpoint_io
import dmmp
import throw_task as tt
import trajopt

DEFAULT_DATASET = os.path.join("data", "throws.pt")
DEFAULT_WORKDIR = os.path.join("runs", "collect")


# --------------------------------------------------------------------------------------
# Steps 2-4: fit the manifold, learn the latent flow, Trajectory Manifold Optimisation
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Step 2: the autoencoder on eq. (3)."""

    steps: int = 30000  # 992 s in one whole default run on 2 idle cores (about 31 steps/s)
    batch: int = 128
    lr: float = 1e-3  # cosine-decayed to zero
    recon_floor: float = 0.1  # added to c(t) of eq. (3); 0 is the paper's weight
    recon_derivatives: int = 2  # also fit dq (1) and ddq (2); 0 is the paper's loss
    recon_time_scale: float = 0.25  # [s] converts dq, ddq errors to radians
    # Weight of |z[:, :2] - (r, h) scaled to [-1, 1]|^2: two latent coordinates made to carry
    # the task (this project's extension; 0 is the paper's unsupervised autoencoder). Without
    # it the tasks' latents overlap in ways no decoder of z alone can undo (README "Task
    # coordinates in the latent"): TMO stalled at 0.085 m mean error, with it 0.034 m (before
    # the growing TMO weights of TMOConfig.weight_growth, which took it to 0.015 m).
    task_latent_weight: float = 1.0
    # Weight of the landing error^2 [m^2] of each reconstructed throw, released at its decoded
    # eta (dmmp.Decoder.landing_error): the release state is what success depends on, and eq. (3)
    # weighs it no more than the rest of the motion (this project's extension; 0 is the paper's
    # eq. (3) alone). At 100, autoencoded training throws land 0.23 cm from their targets instead
    # of 3.2 cm, and flow samples before TMO 1.1 cm instead of 17 cm (docs/NOTES.md, section 11).
    release_weight: float = 100.0
    # Global gradient-norm clip (0: off). The landing loss has rare huge gradients (a ball that
    # barely reaches the target height): at release_weight 100 over 30,000 steps the fit blew up
    # three times without a clip, and the task coordinates of the latent were lost each time.
    grad_clip: float = 1.0


def task_coordinates(tau: torch.Tensor, space: tt.TaskSpace = tt.TaskSpace()) -> torch.Tensor:
    """(r, h) of ``tau: (N, 3)`` scaled to [-1, 1] over the task space: (N, 2)."""
    r = torch.linalg.vector_norm(tau[:, :2], dim=-1)
    lo = torch.tensor([space.r_min, space.h_min]).to(tau)
    hi = torch.tensor([space.r_max, space.h_max]).to(tau)
    return 2 * (torch.stack([r, tau[:, 2]], -1) - lo) / (hi - lo) - 1


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    """Step 3: flow matching of p(z | tau) on the encoded dataset."""

    steps: int = 30000  # about 2 min; 8,000 left flow samples 0.23 m off (median), 30,000 0.18 m
    batch: int = 256
    lr: float = 1e-3  # cosine-decayed to zero


@dataclasses.dataclass(frozen=True)
class TMOConfig:
    """Step 4: fine-tune the decoder on w_recon L_recon + E[J + W^T ReLU(C)^2] (eq. (6), (7))."""

    steps: int = 19000  # 2,614 s in one whole default run on 2 idle cores (about 7 steps/s)
    batch: int = 64  # tasks tau ~ U(T), one z ~ p(z | tau) each, per step
    times: int = 32  # t ~ U[0, T] per trajectory per step (stratified)
    lr: float = 3e-4  # after a linear warm-up; 1e-3 without one wrecked the manifold in its first steps
    warmup: int = 500  # steps of linear learning-rate warm-up
    grad_clip: float = 1.0  # global gradient-norm clip (0: off); the ReLU^2 penalty has rare huge gradients
    w_recon: float = 1.0  # weight of the reconstruction loss on a data batch
    recon_batch: int = 64
    recon_floor: float = 0.1  # as FitConfig
    recon_derivatives: int = 2
    recon_time_scale: float = 0.25
    task_weight: float = 100.0  # J_task is error^2 [m^2]; x100 makes 4 cm cost as much as 0.4 rad^2 s
    constraint_weight: float = 10000.0  # W, the same for every (normalised) row: a 3 % excess costs 9
    # Both weights grow geometrically over the run, by this factor at its end (1: constant, the
    # paper's). As the landing error shrinks, its gradient (~ weight x error) shrinks with it and
    # the reconstruction and jerk terms take over; growing weights keep pulling the error down,
    # and the constraint weight grows with the task's so that precision is not bought with limits.
    # SR seen / unseen: 12,000 steps at 1: 76 / 79 %; 16,000 at 100: 94 / 96 %; 19,000 at 300: 95.5 / 97.2 %
    weight_growth: float = 300.0
    constraint_offset: float = 0.02  # penalise C + offset: a 2 % buffer inside the margined limits
    # The rate limits peak at the release, an instant that 32 random times rarely hit: also
    # check each trajectory at eta + k * release_spread / release_points for |k| <= points // 2.
    release_points: int = 5
    release_spread: float = 0.1  # [s] total width of those extra times around eta
    # Release tolerance: the landing errors of each throw released at eta -+ each of
    # window_offsets also enter the task loss, weighted window_weight x the task weight, so that
    # a gripper that opens a few ms early or late still lands (0: off). See docs/NOTES.md.
    window_weight: float = 0.0
    window_offsets: tuple = (0.005, 0.010)  # [s]
    # The physical limit W*(r, h) [s] on a full (r, h) grid, as (r [m], h [m], W* [s]) triples
    # (bench/window_limit.py): an offset enters the term only where it is at most window_reach x
    # W* at the task, so that no throw is pulled towards a window the limits cannot give (at the
    # far, high corner W* is 4.5 ms). Empty: every offset, everywhere.
    window_limit: tuple = ()
    window_reach: float = 0.9

    def weights(self, step: int) -> tuple[float, float]:
        """(task weight, constraint weight W) at ``step`` of ``steps``."""
        grow = self.weight_growth ** (min(max(step, 0), self.steps) / self.steps)
        return self.task_weight * grow, self.constraint_weight * grow


@dataclasses.dataclass(frozen=True)
class Preset:
    """Sizes and budgets of one pipeline run."""

    name: str
    model: dmmp.DMMPConfig
    fit: FitConfig
    flow: FlowConfig
    tmo: TMOConfig
    window: TMOConfig | None = None  # step 4b: TMO continued with the release-tolerance term (None: none)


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


def window_continuation(tmo: TMOConfig, steps: int, weight: float, limit: tuple = ()) -> TMOConfig:
    """Step 4b: TMO continued from ``tmo``'s end for ``steps`` steps at its final weights (no further
    growth), lr 1e-4 after 100 warm-up steps, with the release-tolerance term at ``weight``
    (``TMOConfig.window_weight``). A short continuation, because the full TMO run already holds
    the limits and lands; the term then widens the release windows (docs/NOTES.md section 13)."""
    grow = tmo.weight_growth
    return dataclasses.replace(tmo, steps=steps, task_weight=tmo.task_weight * grow,
                               constraint_weight=tmo.constraint_weight * grow, weight_growth=1.0, lr=1e-4,
                               warmup=min(100, max(1, steps // 10)), window_weight=weight, window_limit=limit)


DEFAULT_WINDOW_STEPS = 1500  # step 4b of the default preset
DEFAULT_WINDOW_WEIGHT = 1.0  # chosen on bench/window_levers.py (docs/NOTES.md section 13)
DEFAULT_WINDOW_LIMIT = (  # (r [m], h [m], W* [s]): results/window_limit_map.csv of bench/window_limit.py
    (1.1, 0.0, 0.05), (1.1, 0.15, 0.05), (1.1, 0.3, 0.05), (1.4, 0.0, 0.05),
    (1.4, 0.15, 0.05), (1.4, 0.3, 0.04875), (1.7, 0.0, 0.0365), (1.7, 0.15, 0.02925),
    (1.7, 0.3, 0.02725), (2.0, 0.0, 0.01), (2.0, 0.15, 0.00525), (2.0, 0.3, 0.0045),
)


def presets() -> dict:
    """quick (<= 3 min, for tests), default (<= 60 min on 2 cores), paper (the paper's sizes)."""
    small = dmmp.DMMPConfig(width=64, depth=2, time_width=32, n_bases=32, flow_width=64, flow_depth=2,
                            encoder_points=50)
    return {
        "quick": Preset("quick", small, FitConfig(steps=300, batch=64), FlowConfig(steps=400, batch=128),
                        TMOConfig(steps=60, batch=16, times=16, recon_batch=16, warmup=10),
                        window_continuation(TMOConfig(steps=60, batch=16, times=16, recon_batch=16), 20,
                                            DEFAULT_WINDOW_WEIGHT, DEFAULT_WINDOW_LIMIT)),
        "default": Preset("default", dmmp.DMMPConfig(), FitConfig(), FlowConfig(), TMOConfig(),
                          window_continuation(TMOConfig(), DEFAULT_WINDOW_STEPS, DEFAULT_WINDOW_WEIGHT,
                                              DEFAULT_WINDOW_LIMIT)),
        "paper": Preset("paper", dmmp.DMMPConfig(width=1024, depth=5, time_width=512, flow_width=1024,
                                                 flow_depth=5),
                        FitConfig(steps=20000), FlowConfig(steps=20000), TMOConfig(steps=10000)),
    }


def _cosine(opt, steps: int, warmup: int = 0):
    """Learning rate: linear warm-up over ``warmup`` steps, then half a cosine to zero at ``steps``."""
    def factor(k: int) -> float:
        if k < warmup:
            return (k + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * min(k - warmup, steps - warmup) / max(steps - warmup, 1)))

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


@dataclasses.dataclass
class DatasetStates:
    """The dataset's throws on L uniform times, with their exact derivatives (float32)."""

    q: torch.Tensor  # (M, L, 7) [rad]
    dq: torch.Tensor  # (M, L, 7) [rad/s]
    ddq: torch.Tensor  # (M, L, 7) [rad/s^2]
    eta: torch.Tensor  # (M,) [s]
    tau: torch.Tensor  # (M, 3) [m] targets
    t: torch.Tensor  # (L,) [s]


def dataset_states(data: trajopt.ThrowDataset, points: int, device) -> DatasetStates:
    """The dataset's trajectories on ``points`` uniform times (its own curve form)."""
    t = trajopt.dense_times(points, dtype=torch.float32)
    with torch.no_grad():
        st = trajopt.evaluate(data.params, t, data.curve)
    return DatasetStates(st.q.to(device), st.dq.to(device), st.ddq.to(device), data.eta.to(device),
                         data.tau.to(device), t.to(device))


def _recon_terms(d: dmmp.Decoded, ds: DatasetStates, idx: torch.Tensor, derivatives: int) -> dict:
    """The derivative terms of dmmp.reconstruction_loss for decoded ``d`` against rows ``idx``."""
    extra = {}
    if derivatives >= 1:
        extra.update(dq_hat=d.dq, dq=ds.dq[idx])
    if derivatives >= 2:
        extra.update(ddq_hat=d.ddq, ddq=ds.ddq[idx])
    return extra


def _recon(model, z, idx, ds: DatasetStates, floor: float, derivatives: int, time_scale: float):
    """Reconstruction loss of latents ``z`` against dataset rows ``idx`` (dmmp.reconstruction_loss)."""
    d = model.decoder(z, ds.t, order=derivatives)
    return dmmp.reconstruction_loss(d.q, d.eta, ds.q[idx], ds.eta[idx], ds.t, floor=floor,
                                    time_scale=time_scale, **_recon_terms(d, ds, idx, derivatives))


class _Curve:
    """Training curve of one stage: printed every `every` steps, saved as CSV and PNG."""

    def __init__(self, stage: str, total: int, out_dir: str, log, every: int = 100):
        self.stage, self.total, self.out_dir, self.log, self.every = stage, total, out_dir, log, every
        self.rows: list[dict] = []
        self.start = time.perf_counter()

    def add(self, step: int, **values: float) -> None:
        if step % max(1, self.total // 2000) == 0 or step == self.total:  # at most ~2,000 rows
            self.rows.append({"step": step, **values})
        if step % self.every == 0 or step == self.total:
            rate = step / max(time.perf_counter() - self.start, 1e-9)
            left = (self.total - step) / max(rate, 1e-9)
            parts = " ".join(f"{k}={v:.4g}" for k, v in values.items())
            self.log(f"  {self.stage} {step:6d}/{self.total} {parts} | {rate:.1f} steps/s, "
                     f"~{left / 60:.1f} min left", flush=True)

    def save(self) -> None:
        import csv

        if not self.rows:
            return
        path = os.path.join(self.out_dir, f"curve_{self.stage}.csv")
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(self.rows[0]))
            w.writeheader()
            w.writerows(self.rows)
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:  # plots are optional
            return
        keys = [k for k in self.rows[0] if k != "step"]
        fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3), squeeze=False)
        steps = [r["step"] for r in self.rows]
        for ax, k in zip(axes[0], keys):
            ax.plot(steps, [r[k] for r in self.rows])
            ax.set(title=f"{self.stage}: {k}", xlabel="step", yscale="log" if min(r[k] for r in self.rows) > 0
                   else "linear")
        fig.tight_layout()
        fig.savefig(os.path.join(self.out_dir, f"curve_{self.stage}.png"), dpi=100)
        plt.close(fig)


def _save_partial(path: str, step: int, model, opt, sched, curve: _Curve) -> None:
    blob = {"step": step, "model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
            "rows": curve.rows}
    torch.save(blob, f"{path}.tmp")
    os.replace(f"{path}.tmp", path)


def _resume_partial(path: str, model, opt, sched, curve: _Curve, log) -> int:
    if not os.path.exists(path):
        return 0
    blob = torch.load(path, map_location="cpu", weights_only=True)
    model.load_state_dict(blob["model"])
    opt.load_state_dict(blob["opt"])
    sched.load_state_dict(blob["sched"])
    curve.rows = blob["rows"]
    log(f"  resuming {curve.stage} at step {blob['step']} from {path}")
    return int(blob["step"])


def _loop(stage: str, steps: int, model, params, lr: float, step_fn, out_dir: str, log, seed: int,
          save_every: int = 500, warmup: int = 0, grad_clip: float = 0.0) -> None:
    """Run ``step_fn(generator, step) -> dict of losses`` for step = 1..``steps`` with Adam + cosine
    decay, resumably.

    ``grad_clip > 0`` clips the global gradient norm (the curve then logs it as ``grad``).
    """
    params = list(params)
    opt = torch.optim.Adam(params, lr=lr)
    sched = _cosine(opt, steps, warmup)
    curve = _Curve(stage, steps, out_dir, log)
    partial = os.path.join(out_dir, f"{stage}.partial.pt")
    start = _resume_partial(partial, model, opt, sched, curve, log)
    g = torch.Generator().manual_seed(seed + start)
    for step in range(start + 1, steps + 1):
        losses = step_fn(g, step)
        opt.zero_grad()
        losses["loss"].backward()
        if grad_clip > 0:
            losses["grad"] = torch.nn.utils.clip_grad_norm_(params, grad_clip)
        opt.step()
        sched.step()
        curve.add(step, **{k: float(v.detach()) for k, v in losses.items()})
        if step % save_every == 0:
            _save_partial(partial, step, model, opt, sched, curve)
    curve.save()
    if os.path.exists(partial):
        os.remove(partial)


def _fit_autoencoder(model, data, cfg: FitConfig, out_dir: str, log, seed: int, device, recon) -> None:
    """The fit loop shared by DMMP and the baselines: encoder input standardisation, then
    ``recon(z, idx, states)`` plus ``cfg.task_latent_weight`` |z[:, :2] - task coordinates|^2."""
    ds = dataset_states(data, model.cfg.encoder_points, device)
    q, eta = ds.q, ds.eta
    x = torch.cat([q.flatten(1), eta[:, None]], 1)
    model.encoder.in_mean.copy_(x.mean(0))
    model.encoder.in_std.copy_(x.std(0).clamp_min(1e-3))
    M = q.shape[0]
    coords = task_coordinates(ds.tau)

    def step(g, k):
        idx = torch.randint(0, M, (cfg.batch,), generator=g).to(device)
        z = model.encoder(q[idx], eta[idx])
        loss = recon(z, idx, ds)
        if cfg.task_latent_weight > 0:
            task = ((z[:, :2] - coords[idx]) ** 2).sum(-1).mean()
            return {"loss": loss + cfg.task_latent_weight * task, "recon": loss.detach(),
                    "task": task.detach()}
        return {"loss": loss}

    params = list(model.encoder.parameters()) + list(model.decoder.parameters())
    _loop("fit", cfg.steps, model, params, cfg.lr, step, out_dir, log, seed, grad_clip=cfg.grad_clip)


def fit_manifold(model, data, cfg: FitConfig, out_dir: str, log=print, seed: int = 0, device="cpu") -> None:
    """Step 2: encoder and decoder on eq. (3), c(t) = exp(-4 (t - eta)^2) (with the floor and
    derivative terms of ``cfg``), plus ``cfg.release_weight`` x the reconstructed throws' landing
    error^2 (:func:`reconstruction_objective`), plus ``cfg.task_latent_weight`` |z[:, :2] - task
    coordinates|^2."""
    _fit_autoencoder(model, data, cfg, out_dir, log, seed, device, reconstruction_objective(model, cfg))


def landing_error(model, z: torch.Tensor, tau: torch.Tensor,
                  decoded=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(error [m], crosses) (B,) each: where the ball released by the decoded ``z: (B, m)`` comes
    down against ``tau: (B, 3)``, and whether it comes down through the target height at all.
    DMMP: the decoder's exact q(eta), dq(eta). MMP / MMFP: their grid, linearly interpolated
    (``baselines.DiscreteDecoder.release``; ``decoded``, if given, is ``model.decoder(z)``)."""
    if isinstance(model, dmmp.DMMP):
        return model.decoder.landing_error(z, model.decoder.release_time(z), tau)
    q_eta, dq_eta = model.decoder.release(model.decoder(z) if decoded is None else decoded)
    return tt.task_error(q_eta, dq_eta, tau, task_space=None)


def reconstruction_objective(model, cfg: FitConfig):
    """The fit's loss on latents, as a function ``(z: (B, m), idx: (B,), states) -> scalar``:
    eq. (3) of the decoded ``z`` against dataset rows ``idx`` of ``states`` (a
    :class:`DatasetStates`), plus ``cfg.release_weight`` x the mean landing error^2 [m^2] of the
    decoded throws released at their decoded eta (:func:`landing_error`). ``model``: a
    :class:`dmmp.DMMP`, or a ``baselines.DiscreteMMP`` (its dq, ddq finite differences on the
    L-point grid). Each throw's term depends on its own latent only, so minimising it over ``z``
    projects every throw onto the manifold at once."""
    continuous = isinstance(model, dmmp.DMMP)

    def objective(z, idx, ds):
        d = None
        if continuous:
            loss = _recon(model, z, idx, ds, cfg.recon_floor, cfg.recon_derivatives, cfg.recon_time_scale)
        else:
            d = model.decoder(z)
            loss = dmmp.reconstruction_loss(d.q, d.eta, ds.q[idx], ds.eta[idx], ds.t, floor=cfg.recon_floor,
                                            time_scale=cfg.recon_time_scale,
                                            **_recon_terms(d, ds, idx, cfg.recon_derivatives))
        if cfg.release_weight > 0:
            err, _ = landing_error(model, z, ds.tau[idx], decoded=d)
            loss = loss + cfg.release_weight * (err ** 2).mean()
        return loss
    return objective


def fit_flow(model, data, cfg: FlowConfig, out_dir: str, log=print, seed: int = 0, device="cpu") -> None:
    """Step 3: p(z | tau) by flow matching on the frozen encoder's latents."""
    ds = dataset_states(data, model.cfg.encoder_points, device)
    with torch.no_grad():
        z = model.encoder(ds.q, ds.eta)
    cond = dmmp.DMMP.condition(ds.tau)
    model.flow.fit_normalisation(z, cond)
    M = z.shape[0]

    def step(g, k):
        idx = torch.randint(0, M, (cfg.batch,), generator=g).to(device)
        return {"loss": model.flow.loss(z[idx], cond[idx], generator=g)}

    _loop("flow", cfg.steps, model, list(model.flow.parameters()), cfg.lr, step, out_dir, log, seed)


def sample_tasks(n: int, generator: torch.Generator, space: tt.TaskSpace = tt.TaskSpace()) -> torch.Tensor:
    """tau ~ U(T) at theta = 0: (n, 3)."""
    u = torch.rand(n, 2, generator=generator)
    r = space.r_min + (space.r_max - space.r_min) * u[:, 0]
    h = space.h_min + (space.h_max - space.h_min) * u[:, 1]
    return torch.stack([r, torch.zeros_like(r), h], 1)


def trajectory_manifold_optimisation(model, data, cfg: TMOConfig, out_dir: str, log=print, seed: int = 0,
                                     device="cpu", stage: str = "tmo") -> None:
    """Step 4 (TMO): only the decoder learns; encoder and flow stay frozen. ``stage`` names its curve
    and partial checkpoint (``window`` for step 4b, the continuation)."""
    ds = dataset_states(data, model.cfg.encoder_points, device)
    with torch.no_grad():
        z_data = model.encoder(ds.q, ds.eta)
    M, T = ds.q.shape[0], model.cfg.horizon
    limits = tt.solver_limits()
    for p in list(model.encoder.parameters()) + list(model.flow.parameters()):
        p.requires_grad_(False)
    w1 = tt.ObjectiveConfig().w_jerk

    def step(g, k):
        w_task, w_constraint = cfg.weights(k)
        tau = sample_tasks(cfg.batch, g).to(device)
        with torch.no_grad():
            z = model.flow.sample(dmmp.DMMP.condition(tau), generator=g)
        k = cfg.times
        t = (torch.arange(k) + torch.rand(cfg.batch, k, generator=g)).to(device) * (T / k)
        if cfg.release_points > 0:
            with torch.no_grad():
                eta_z = model.decoder.release_time(z)
            n = cfg.release_points
            offsets = (torch.arange(n, device=device) - (n - 1) / 2) * (cfg.release_spread / max(n - 1, 1))
            t = torch.cat([t, (eta_z[:, None] + offsets).clamp(0.0, T)], 1)
        d = model.decoder.at_times(z, t)
        C = tt.constraint_vector(d.q, d.dq, d.ddq, d.dddq, limits)  # (B, K, 46)
        penalty = (torch.relu(C + cfg.constraint_offset) ** 2).sum(-1).mean()
        err, _ = model.decoder.landing_error(z, d.eta, tau)
        jerk = T * (d.dddq ** 2).sum(-1).mean()  # Monte Carlo estimate of the jerk integral
        task = (w_task * err ** 2).mean() + w1 * jerk
        if cfg.window_weight > 0 and cfg.window_offsets:
            off = torch.tensor(cfg.window_offsets, dtype=d.eta.dtype, device=device)
            off = torch.cat([-off, off])  # (2P,)
            w = model.decoder.at_times(z, (d.eta[:, None] + off).clamp(0.0, T))  # (B, 2P, 7)
            err_w, _ = tt.task_error(w.q, w.dq, tau[:, None, :].expand(-1, off.numel(), 3), task_space=None)
            if cfg.window_limit:  # only the offsets the limits can give at each task
                reach = cfg.window_reach * window_limit_at(tau, cfg.window_limit)  # (B,) [s]
                err_w = err_w * (off.abs()[None, :] <= reach[:, None])
            task = task + cfg.window_weight * (w_task * err_w ** 2).mean()
        idx = torch.randint(0, M, (cfg.recon_batch,), generator=g).to(device)
        recon = _recon(model, z_data[idx], idx, ds, cfg.recon_floor, cfg.recon_derivatives,
                       cfg.recon_time_scale)
        loss = cfg.w_recon * recon + task + w_constraint * penalty
        return {"loss": loss, "recon": recon.detach(), "error_m": err.detach().mean(),
                "violation": penalty.detach()}

    _loop(stage, cfg.steps, model, list(model.decoder.parameters()), cfg.lr, step, out_dir, log, seed,
          warmup=cfg.warmup, grad_clip=cfg.grad_clip)
    for p in model.parameters():
        p.requires_grad_(True)


def _sizes(cfg) -> dict:
    """A model config without the baselines' ``prior`` (MMP and MMFP share one autoencoder)."""
    d = dataclasses.asdict(cfg)
    d.pop("prior", None)
    return d


def _stage(name: str, path: str, model, preset_name: str, kinds: tuple, train, extra: dict, log,
           same: tuple = ()) -> None:
    """Load stage ``name``'s checkpoint at ``path`` into ``model`` if it exists (it must belong to
    ``preset_name``, have ``model``'s sizes and the same ``extra[k]`` for every k in ``same``),
    or run ``train() -> dict | None`` and save the model there with ``extra``, the stage's time
    and whatever ``train`` returned."""
    if os.path.exists(path):
        loaded, blob = checkpoint_io.load_checkpoint(path, kinds=kinds)
        made = blob.get("extra", {})
        if made.get("preset") != preset_name:
            raise ValueError(f"{path} belongs to preset {made.get('preset')!r}, not {preset_name!r}; "
                             "use another --out-dir")
        # A checkpoint older than a setting has no record of it: a missing key is not compared,
        # a missing field of a stage config is taken at its default (what the code did then).
        defaults = {"fit": FitConfig(), "flow": FlowConfig(), "tmo": TMOConfig(), "window": TMOConfig()}
        differ = []
        for k in same:
            if k not in made:
                log(f"stage {name}: {path} predates the record of {k!r}; not compared")
                continue
            old = made[k]
            if k in defaults and isinstance(old, dict):
                old = {**dataclasses.asdict(defaults[k]), **old}
            if old != extra.get(k):
                differ.append(k)
        if _sizes(loaded.cfg) != _sizes(model.cfg):
            differ.insert(0, "model sizes")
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


def run_pipeline(preset: Preset, data_path: str, out_dir: str, log=print, seed: int = 0, device="cpu"):
    """Steps 2-4 with a checkpoint after each; a finished stage is loaded instead of rerun."""
    data = trajopt.ThrowDataset.load(data_path)
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(seed)
    model = dmmp.DMMP(preset.model).to(device)
    extra = {"preset": preset.name, "data": data_path, "n_throws": len(data), "data_digest": data.digest(),
             "seed": seed, "fit": dataclasses.asdict(preset.fit), "flow": dataclasses.asdict(preset.flow),
             "tmo": dataclasses.asdict(preset.tmo)}
    if preset.window is not None:
        extra["window"] = dataclasses.asdict(preset.window)
    log(f"train: preset {preset.name}, {len(data)} throws from {data_path}, into {out_dir}, device {device}")
    stages = (("fit", fit_manifold, preset.fit), ("flow", fit_flow, preset.flow),
              ("tmo", trajectory_manifold_optimisation, preset.tmo))
    if preset.window is not None:
        continued = functools.partial(trajectory_manifold_optimisation, stage="window")
        stages += (("window", continued, preset.window),)
    for k, (name, run, cfg) in enumerate(stages):
        same = ("data_digest", "seed") + tuple(s[0] for s in stages[:k + 1])  # this stage and the earlier
        _stage(name, os.path.join(out_dir, f"{name}.pt"), model, preset.name, ("dmmp",),
               lambda: run(model, data, cfg, out_dir, log, seed + k, device), extra, log, same)
    return model


# --------------------------------------------------------------------------------------
# The baselines of Table I: MMP and MMFP on a discrete-time autoencoder
# --------------------------------------------------------------------------------------
GMM_COMPONENTS = (1, 2, 3, 4, 6, 8)  # candidates for the MMP mixtures, chosen on held-out latents
# ... with the covariance regularisation (added to each diagonal of the standardised latents'
# covariances): ~100 latents per task in 32 dimensions leave a full covariance poorly estimated.
GMM_REGS = (1e-3, 1e-2, 1e-1, 3e-1)


def baseline_config(preset: Preset, kind: str):
    """The MMP / MMFP config of a preset: DMMP's latent size, widths, depths and L."""
    m = preset.model
    return baselines.MMPConfig(prior=kind, latent_dim=m.latent_dim, encoder_points=m.encoder_points,
                               width=m.width, depth=m.depth, horizon=m.horizon, flow_width=m.flow_width,
                               flow_depth=m.flow_depth)


def fit_discrete_manifold(model, data, cfg: FitConfig, out_dir: str, log=print, seed: int = 0,
                          device="cpu") -> None:
    """The baselines' autoencoder on the same loss as DMMP's step 2 (eq. (3) with the same floor
    and derivative terms, the same landing loss and the same task coordinates in the latent),
    its dq and ddq from finite differences on the L-point grid (:func:`reconstruction_objective`)."""
    _fit_autoencoder(model, data, cfg, out_dir, log, seed, device, reconstruction_objective(model, cfg))


def gmm_key(k: int, reg: float) -> str:
    """The key of one (components, regularisation) candidate in a checkpoint's ``gmm_selection``."""
    return f"k={k} reg={reg:g}"


def fit_mixtures(model, data, out_dir: str, log=print, seed: int = 0, device="cpu",
                 candidates: tuple = GMM_COMPONENTS, regs: tuple = GMM_REGS, held_out: float = 0.2) -> dict:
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


def run_baseline(preset: Preset, kind: str, data_path: str, out_dir: str, log=print, seed: int = 0,
                 device="cpu"):
    """MMP or MMFP: the discrete autoencoder (``fit.pt``), then its prior (``<kind>.pt``):
    mixtures for ``mmp``, the flow of step 3 (same config) for ``mmfp``. Resumable as
    :func:`run_pipeline`. Both baselines share one ``out_dir`` by default, so the second
    one reuses the first one's autoencoder (the same discrete-time autoencoder for both)."""
    data = trajopt.ThrowDataset.load(data_path)
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(seed)
    model = baselines.DiscreteMMP(baseline_config(preset, kind)).to(device)
    extra = {"preset": preset.name, "model": kind, "data": data_path, "n_throws": len(data),
             "data_digest": data.digest(), "seed": seed, "fit": dataclasses.asdict(preset.fit),
             "flow": dataclasses.asdict(preset.flow)}
    log(f"train: {kind.upper()} baseline, preset {preset.name}, {len(data)} throws, into {out_dir}")
    _stage("fit", os.path.join(out_dir, "fit.pt"), model, preset.name, ("mmp", "mmfp"),
           lambda: fit_discrete_manifold(model, data, preset.fit, out_dir, log, seed, device), extra, log,
           ("data_digest", "seed", "fit"))

    def prior():
        if kind == "mmp":
            scores = fit_mixtures(model, data, out_dir, log, seed + 1, device)
            return {"gmm_selection": {gmm_key(k, reg): v for (k, reg), v in scores.items()}}
        fit_flow(model, data, preset.flow, out_dir, log, seed + 1, device)
        return None

    _stage("prior", os.path.join(out_dir, f"{kind}.pt"), model, preset.name, (kind,), prior, extra, log,
           ("data_digest", "seed", "fit", "flow"))
    return model


def _add_collect_args(ap: argparse.ArgumentParser) -> None:
    d = collect.CollectConfig()
    ap.add_argument("--runs-per-task", type=int, default=d.runs_per_task, help="N optimisations per task")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--max-iters", type=int, default=d.max_iters)
    ap.add_argument("--points", type=int, default=d.n_points, help="collocation points per iteration")
    ap.add_argument("--no-compile", action="store_true", help="run the constraints eagerly (no compile)")
    ap.add_argument("--tasks", choices=("seen", "unseen"), default=d.tasks)
    ap.add_argument("--first-tasks", type=int, default=0, help="only the first k tasks (smoke tests)")
    ap.add_argument("--curve", choices=trajopt.CURVE_FORMS, default=d.curve,
                    help="throw curve: eq2 (the paper's eq. (2), default) or c2 (zero end acceleration too)")
    ap.add_argument("--workdir", default=DEFAULT_WORKDIR, help="where finished tasks are kept")
    ap.add_argument("--out", default=DEFAULT_DATASET, help="the merged dataset file")


def _collect_config(args) -> collect.CollectConfig:
    if args.runs_per_task < 1 or args.max_iters < 1 or args.points < 2:
        raise SystemExit("train.py: --runs-per-task and --max-iters must be >= 1, --points >= 2")
    return collect.CollectConfig(runs_per_task=args.runs_per_task, seed=args.seed, max_iters=args.max_iters,
                                 n_points=args.points, compiled=not args.no_compile, tasks=args.tasks,
                                 first_tasks=args.first_tasks, curve=args.curve)


def main(argv=None) -> int:
    usage = __doc__.split("Commands:")[1].split("Collection works")[0]
    ap = argparse.ArgumentParser(description="DMMP offline pipeline", epilog="commands:" + usage,
                                 formatter_class=argparse.RawTextHelpFormatter)
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="tiny models, seconds (what the tests run)")
    size.add_argument("--paper", action="store_true", help="the paper's sizes (1024 wide); hours on a CPU")
    ap.add_argument("--data", default=DEFAULT_DATASET, help="the throw dataset (default: the shipped one)")
    ap.add_argument("--out-dir", default=None, help="stage checkpoints, curves (default runs/dmmp_<preset>)")
    ap.add_argument("--checkpoint", default=None,
                    help="where the final model goes (default checkpoints/dmmp.pt, or dmmp_<preset>.pt)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    ap.add_argument("--model", choices=("dmmp", "mmp", "mmfp"), default="dmmp",
                    help="dmmp (steps 2-4), or a Table I baseline: mmp (mixture prior) / mmfp (flow)")
    for stage in ("fit", "flow", "tmo", "window"):
        ap.add_argument(f"--{stage}-steps", type=int, default=None, help=f"override the {stage} steps")
    ap.add_argument("--release-weight", type=float, default=None,
                    help="override FitConfig.release_weight: the weight of the reconstructed throws' "
                         "landing error^2 [m^2] in the fit")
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
    args = ap.parse_args(argv)
    try:
        if args.command is None:
            return _train(args)
        cfg = _collect_config(args)
        if args.cluster is None:
            collect.collect(cfg, args.workdir)
        else:
            import cluster  # Dask is needed only here

            cluster.collect(cfg, args.workdir, cluster.parse_address(args.cluster),
                            timeout=args.connect_timeout)
        collect.merge(cfg, args.workdir, args.out)
    except (ValueError, FileNotFoundError) as exc:
        print(f"train.py: {exc}", file=sys.stderr)
        return 2
    return 0


def _train(args) -> int:
    """Steps 2-4 from the dataset, then copy the final model to --checkpoint."""
    import shutil

    name = "quick" if args.quick else "paper" if args.paper else "default"
    preset = presets()[name]
    for stage in ("fit", "flow", "tmo", "window"):
        steps = getattr(args, f"{stage}_steps")
        if steps is not None:
            if steps < 1:
                raise ValueError(f"--{stage}-steps must be >= 1, got {steps}")
            if getattr(preset, stage) is None:
                raise ValueError(f"--{stage}-steps: the {name} preset has no {stage} stage")
            stage_cfg = dataclasses.replace(getattr(preset, stage), steps=steps)
            preset = dataclasses.replace(preset, **{stage: stage_cfg})
    for flag, field in (("release_weight", "release_weight"), ("fit_grad_clip", "grad_clip")):
        value = getattr(args, flag)
        if value is not None:
            if value < 0:
                raise ValueError(f"--{flag.replace('_', '-')} must be >= 0, got {value}")
            preset = dataclasses.replace(preset, fit=dataclasses.replace(preset.fit, **{field: value}))
    prefix = "dmmp" if args.model == "dmmp" else args.model
    out_dir = args.out_dir or os.path.join("runs", f"{'dmmp' if prefix == 'dmmp' else 'baselines'}_{name}")
    default_name = f"{prefix}.pt" if name == "default" else f"{prefix}_{name}.pt"
    final = args.checkpoint or os.path.join("checkpoints", default_name)
    if not os.path.exists(args.data):
        raise FileNotFoundError(f"no dataset at {args.data}; make one with `python train.py collect`")
    if args.model == "dmmp":
        run_pipeline(preset, args.data, out_dir, seed=args.seed, device=args.device)
        last = "window.pt" if preset.window is not None else "tmo.pt"
    else:
        if args.tmo_steps is not None:
            raise ValueError(f"--tmo-steps: the {args.model.upper()} baseline has no TMO stage")
        run_baseline(preset, args.model, args.data, out_dir, seed=args.seed, device=args.device)
        last = f"{args.model}.pt"
    os.makedirs(os.path.dirname(final) or ".", exist_ok=True)
    shutil.copyfile(os.path.join(out_dir, last), final)
    print(f"train: final model -> {final}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
