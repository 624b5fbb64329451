"""The optimisation loop every training stage of ``train.py`` shares, and the dataset it reads.

- :func:`run_loop`: Adam with a linear warm-up and a cosine decay (:func:`cosine_schedule`) over
  a stage's steps, a global gradient-norm clip, a training curve (:class:`TrainingCurve`: printed,
  saved as CSV and PNG) and a partial checkpoint every 500 steps, from which a killed stage
  resumes where it stopped.
- :func:`dataset_states`: the dataset's throws (``trajopt.ThrowDataset``) on a uniform time grid
  with their exact derivatives, what the reconstruction loss of eq. (3) compares against
  (:func:`reconstruction`).

The stages themselves (fit, flow, TMO) are in ``train.py`` and ``tmo.py``; their settings in
``train_config.py``. Units: rad, s, m; ``q: (M, L, D)``, D the robot's joints.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Callable, Iterable

import torch

import dmmp
import trajopt

Log = Callable[..., None]  # print-like: a message, and print's keywords (flush=...)
Step = Callable[[torch.Generator, int], dict]  # (generator, step) -> {"loss": tensor, other curves...}


def cosine_schedule(opt: torch.optim.Optimizer, steps: int,
                    warmup: int = 0) -> torch.optim.lr_scheduler.LambdaLR:
    """Learning rate: linear warm-up over ``warmup`` steps, then half a cosine to zero at ``steps``."""
    def factor(k: int) -> float:
        if k < warmup:
            return (k + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * min(k - warmup, steps - warmup) / max(steps - warmup, 1)))

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


@dataclasses.dataclass
class DatasetStates:
    """The dataset's throws on L uniform times, with their exact derivatives (float32)."""

    q: torch.Tensor  # (M, L, D) [rad]
    dq: torch.Tensor  # (M, L, D) [rad/s]
    ddq: torch.Tensor  # (M, L, D) [rad/s^2]
    eta: torch.Tensor  # (M,) [s]
    tau: torch.Tensor  # (M, 3) [m] targets
    t: torch.Tensor  # (L,) [s]


def dataset_states(data: trajopt.ThrowDataset, points: int, device: str | torch.device) -> DatasetStates:
    """The dataset's M trajectories on ``points`` uniform times over [0, T] (its own curve form)."""
    t = trajopt.dense_times(points, dtype=torch.float32)
    with torch.no_grad():
        st = trajopt.evaluate(data.params, t, data.curve)
    return DatasetStates(st.q.to(device), st.dq.to(device), st.ddq.to(device), data.eta.to(device),
                         data.tau.to(device), t.to(device))


def recon_terms(d: dmmp.Decoded, ds: DatasetStates, idx: torch.Tensor, derivatives: int) -> dict:
    """The derivative terms of ``dmmp.reconstruction_loss`` for decoded ``d`` against rows ``idx: (B,)``
    of ``ds``: dq with ``derivatives >= 1``, ddq too with ``>= 2``."""
    extra = {}
    if derivatives >= 1:
        extra.update(dq_hat=d.dq, dq=ds.dq[idx])
    if derivatives >= 2:
        extra.update(ddq_hat=d.ddq, ddq=ds.ddq[idx])
    return extra


def reconstruction(model: dmmp.DMMP, z: torch.Tensor, idx: torch.Tensor, ds: DatasetStates, floor: float,
                   derivatives: int, time_scale: float, eta_weight: float = 1.0) -> torch.Tensor:
    """Reconstruction loss (scalar) of DMMP latents ``z: (B, m)`` decoded on ``ds.t`` against dataset
    rows ``idx: (B,)`` (``dmmp.reconstruction_loss`` with its floor and derivative terms)."""
    d = model.decoder(z, ds.t, order=derivatives)
    return dmmp.reconstruction_loss(d.q, d.eta, ds.q[idx], ds.eta[idx], ds.t, floor=floor,
                                    time_scale=time_scale, eta_weight=eta_weight,
                                    **recon_terms(d, ds, idx, derivatives))


class TrainingCurve:
    """Training curve of one stage: printed every `every` steps, saved as CSV and PNG."""

    def __init__(self, stage: str, total: int, out_dir: str, log: Log, every: int = 100) -> None:
        self.stage, self.total, self.out_dir, self.log, self.every = stage, total, out_dir, log, every
        self.rows: list[dict] = []
        self.start = time.perf_counter()

    def add(self, step: int, **values: float) -> None:
        """Record (at most ~2,000 rows per stage) and print (every ``every`` steps) one step's values."""
        if step % max(1, self.total // 2000) == 0 or step == self.total:  # at most ~2,000 rows
            self.rows.append({"step": step, **values})
        if step % self.every == 0 or step == self.total:
            rate = step / max(time.perf_counter() - self.start, 1e-9)
            left = (self.total - step) / max(rate, 1e-9)
            parts = " ".join(f"{k}={v:.4g}" for k, v in values.items())
            self.log(f"  {self.stage} {step:6d}/{self.total} {parts} | {rate:.1f} steps/s, "
                     f"~{left / 60:.1f} min left", flush=True)

    def save(self) -> None:
        """Write ``curve_<stage>.csv`` and (with matplotlib) ``curve_<stage>.png`` into the out dir."""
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


def _save_partial(path: str, step: int, model: torch.nn.Module, opt: torch.optim.Optimizer,
                  sched: torch.optim.lr_scheduler.LambdaLR, curve: TrainingCurve) -> None:
    blob = {"step": step, "model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
            "rows": curve.rows}
    torch.save(blob, f"{path}.tmp")
    os.replace(f"{path}.tmp", path)


def _resume_partial(path: str, model: torch.nn.Module, opt: torch.optim.Optimizer,
                    sched: torch.optim.lr_scheduler.LambdaLR, curve: TrainingCurve, log: Log) -> int:
    if not os.path.exists(path):
        return 0
    blob = torch.load(path, map_location="cpu", weights_only=True)
    model.load_state_dict(blob["model"])
    opt.load_state_dict(blob["opt"])
    sched.load_state_dict(blob["sched"])
    curve.rows = blob["rows"]
    log(f"  resuming {curve.stage} at step {blob['step']} from {path}")
    return int(blob["step"])


def run_loop(stage: str, steps: int, model: torch.nn.Module, params: Iterable[torch.nn.Parameter], lr: float,
             step_fn: Step, out_dir: str, log: Log, seed: int, save_every: int = 500, warmup: int = 0,
             grad_clip: float = 0.0) -> None:
    """Run ``step_fn(generator, step) -> dict of losses`` for step = 1..``steps`` with Adam + cosine
    decay on ``params`` of ``model``, resumably (``<out_dir>/<stage>.partial.pt`` every
    ``save_every`` steps; the generator is seeded ``seed + start step``).

    ``grad_clip > 0`` clips the global gradient norm (the curve then logs it as ``grad``).
    """
    params = list(params)
    opt = torch.optim.Adam(params, lr=lr)
    sched = cosine_schedule(opt, steps, warmup)
    curve = TrainingCurve(stage, steps, out_dir, log)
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
