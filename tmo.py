"""Step 4 of DMMP: Trajectory Manifold Optimisation (paper Sec. II-D, eq. (6)-(7)), and steps 4b-4d.

Only the decoder learns; the encoder and the latent flow stay frozen. Each step draws targets
tau ~ U(T), one latent z ~ p(z | tau) each from the flow, decodes the throws at random times and
around their release, and minimises

    w_recon L_recon + E[ w_task |landing error|^2 + w1 jerk + W sum ReLU(C + offset)^2 ]

with C the robot's margined constraint rows (``throw_task.constraint_vector`` against
``throw_task.solver_limits(model.robot)``) and the landing error that of ``ballistics``. Step 4b
(``stage="window"``, ``train_config.window_continuation``) adds the landing errors of the throw
released at eta -+ ``TMOConfig.window_offsets``, where the robot's W* map allows them. Step 4c
(``stage="edge"``, ``train_config.edge_continuation``, robots whose task space ends at a reach
edge) continues 4b with half of each batch drawn near that edge, where every throw needs nearly
the robot's whole Cartesian speed, and a smaller buffer inside the limits. Step 4d (``stage="tail"``,
``train_config.tail_continuation``, the same robots) continues 4c with the misses' tail term:
``tail_weight x w_task x ReLU(error - tail_from)^2`` (``throw_task.tail_loss``), for the throws that
land just outside the success tolerance.

Run by ``python train.py`` (``train.run_pipeline``). Units: rad, s, m.
"""

from __future__ import annotations

import torch

import ballistics
import dmmp
import throw_task as tt
import trajopt
from train_config import TMOConfig
from train_loop import Log, dataset_states, reconstruction, run_loop


def sample_tasks(n: int, generator: torch.Generator, space: tt.TaskSpace = tt.TaskSpace(),
                 edge_share: float = 0.0, edge_strip: float = 0.15) -> torch.Tensor:
    """tau ~ U(T) at theta = 0: (n, 3) [m]. Where ``space`` ends at a reach edge, r is uniform up to the
    edge at each sampled h (the same draws as the paper's box where there is no edge).

    ``edge_share`` > 0 draws the first ``round(edge_share * n)`` targets from the far strip instead:
    r uniform over the last ``edge_strip`` of [r_min, edge] at their h (the same random numbers,
    so ``edge_share = 0`` gives the draws above)."""
    u = torch.rand(n, 2, generator=generator)
    k = int(round(edge_share * n))
    if k:
        u[:k, 0] = 1.0 - edge_strip * u[:k, 0]
    r, h = space.from_unit(u[:, 0], u[:, 1])
    return torch.stack([r, torch.zeros_like(r), h], 1)


def trajectory_manifold_optimisation(model: dmmp.DMMP, data: trajopt.ThrowDataset, cfg: TMOConfig,
                                     out_dir: str, log: Log = print, seed: int = 0,
                                     device: str | torch.device = "cpu", stage: str = "tmo") -> None:
    """Step 4 (TMO) of ``model`` (for its robot ``model.robot``) on ``data``: only the decoder learns;
    encoder and flow stay frozen. ``stage`` names its curve and partial checkpoint (``window`` for
    step 4b, the continuation)."""
    ds = dataset_states(data, model.cfg.encoder_points, device)
    with torch.no_grad():
        z_data = model.encoder(ds.q, ds.eta)
    M, T = ds.q.shape[0], model.cfg.horizon
    limits, arm = tt.solver_limits(model.robot), model.robot.model
    for p in list(model.encoder.parameters()) + list(model.flow.parameters()):
        p.requires_grad_(False)
    w1 = tt.ObjectiveConfig().w_jerk

    def step(g: torch.Generator, k: int) -> dict:
        w_task, w_constraint = cfg.weights(k)
        tau = sample_tasks(cfg.batch, g, model.robot.task_space, cfg.edge_share, cfg.edge_strip).to(device)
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
        C = tt.constraint_vector(d.q, d.dq, d.ddq, d.dddq, limits, arm,
                                 compiled=cfg.compiled)  # (B, times, K)
        penalty = (torch.relu(C + cfg.constraint_offset) ** 2).sum(-1).mean()
        if cfg.release_penalty > 0 and cfg.release_points > 0:  # the rows around the release, once more
            near = C[:, -cfg.release_points:]  # (B, release_points, K)
            near = (torch.relu(near + cfg.constraint_offset) ** 2).sum(-1).mean()
            penalty = penalty + cfg.release_penalty * near
        err, _ = model.decoder.landing_error(z, d.eta, tau, arm)
        jerk = T * (d.dddq ** 2).sum(-1).mean()  # Monte Carlo estimate of the jerk integral
        task = (w_task * err ** 2).mean() + w1 * jerk
        if cfg.tail_weight > 0:  # the throws that land just outside the success tolerance, once more
            task = task + cfg.tail_weight * (w_task * tt.tail_loss(err, cfg.tail_from)).mean()
        if cfg.window_weight > 0 and cfg.window_offsets:
            off = torch.tensor(cfg.window_offsets, dtype=d.eta.dtype, device=device)
            off = torch.cat([-off, off])  # (2P,)
            w = model.decoder.at_times(z, (d.eta[:, None] + off).clamp(0.0, T))  # (B, 2P, D)
            p_w, v_w = tt.release_state(w.q, w.dq, arm)  # each (B, 2P, 3)
            err_w, _ = ballistics.landing_error(p_w, v_w, tau[:, None, :].expand(-1, off.numel(), 3))
            if cfg.window_limit:  # only the offsets the limits can give at each task
                reach = cfg.window_reach * ballistics.window_limit_at(tau, cfg.window_limit)  # (B,) [s]
                err_w = err_w * (off.abs()[None, :] <= reach[:, None])
            task = task + cfg.window_weight * (w_task * err_w ** 2).mean()
        idx = torch.randint(0, M, (cfg.recon_batch,), generator=g).to(device)
        recon = reconstruction(model, z_data[idx], idx, ds, cfg.recon_floor, cfg.recon_derivatives,
                               cfg.recon_time_scale, cfg.eta_weight)
        loss = cfg.w_recon * recon + task + w_constraint * penalty
        return {"loss": loss, "recon": recon.detach(), "error_m": err.detach().mean(),
                "violation": penalty.detach()}

    run_loop(stage, cfg.steps, model, list(model.decoder.parameters()), cfg.lr, step, out_dir, log, seed,
             warmup=cfg.warmup, grad_clip=cfg.grad_clip)
    for p in model.parameters():
        p.requires_grad_(True)
