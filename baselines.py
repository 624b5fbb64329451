"""The Table I baselines: MMP and MMFP on a discrete-time motion manifold (paper Sec. V).

- :class:`DiscreteMMP`: DMMP's encoder, a discrete-time decoder (:class:`DiscreteDecoder`: z ->
  q at the L grid times, squashed into the joint range as DMMP's, plus eta; velocities and above
  by :func:`finite_differences`), and a prior p(z | tau): one Gaussian mixture per seen task
  (MMP; :func:`fit_gmm`, full-covariance EM) or DMMP's latent flow (MMFP).
- Trained by ``python train.py --model mmp`` / ``--model mmfp`` (same data, latent size,
  widths and fit loss as DMMP); judged by ``bench/table1.py``. They cannot plan: ``plan.py``
  refuses their checkpoints.

Built for one robot like DMMP (``DiscreteMMP(cfg, robot)``; ``model.robot`` travels with it).
Conventions as ``dmmp.py``: rad, s, m; ``z: (B, m)``, ``q: (B, L, D)``, D the robot's joints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

import spec
import throw_task as tt
from dmmp import DMMP, Decoded, Encoder, LatentFlow, joint_range, mlp
from robot import RobotDescription


@dataclass(frozen=True)
class MMPConfig:
    """Sizes of a discrete-time motion manifold baseline (the same widths as DMMPConfig)."""

    prior: str = "mmfp"  # "mmp": a Gaussian mixture per seen task; "mmfp": the task-conditioned flow
    latent_dim: int = 32
    encoder_points: int = 100  # L: the encoder reads, and the decoder writes, q at L uniform times
    width: int = 256
    depth: int = 4
    horizon: float = 5.0  # T [s]
    flow_width: int = 256
    flow_depth: int = 4
    n_tasks: int = 0  # MMP: seen tasks with a mixture (set when the prior is fitted)
    components: int = 1  # MMP: mixture components per task (chosen on held-out latents)


def finite_differences(q: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """dq, ddq, dddq of ``q: (B, L, D)`` sampled every ``dt`` [s]: repeated second-order
    differences (central inside, one-sided at both ends; ``torch.gradient``), each (B, L, D)."""
    if q.shape[1] < 3:
        raise ValueError(f"finite differences need at least 3 time samples, got {q.shape[1]}")
    out, x = [], q
    for _ in range(3):
        x = torch.gradient(x, spacing=dt, dim=1, edge_order=2)[0]
        out.append(x)
    return out[0], out[1], out[2]


def fit_gmm(x: torch.Tensor, k: int, generator: torch.Generator, iters: int = 100,
            reg: float = 1e-2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Full-covariance Gaussian mixture by EM: ``x: (N, m)`` -> log weights (k,), means (k, m),
    Cholesky factors (k, m, m). ``reg`` is added to every covariance diagonal (x is assumed
    standardised); means start at k distinct random points (k-means++ seeding)."""
    N, m = x.shape
    if N < k:
        raise ValueError(f"a {k}-component mixture needs at least {k} points, got {N}")
    centres = [x[torch.randint(0, N, (1,), generator=generator)].squeeze(0)]
    for _ in range(1, k):
        d2 = torch.cdist(x, torch.stack(centres)).amin(1) ** 2
        centres.append(x[torch.multinomial(d2 + 1e-12, 1, generator=generator)].squeeze(0))
    mu = torch.stack(centres)
    eye = torch.eye(m, dtype=x.dtype, device=x.device)
    cov = (torch.cov(x.T) + reg * eye).expand(k, m, m).clone()
    logw = torch.full((k,), -math.log(k), dtype=x.dtype, device=x.device)
    for _ in range(iters):
        L = torch.linalg.cholesky(cov)
        resp = torch.softmax(_gmm_component_log_prob(x, mu, L) + logw, dim=1)  # (N, k)
        nk = resp.sum(0) + 1e-10
        logw = torch.log(nk / N)
        mu = (resp.T @ x) / nk[:, None]
        diff = x[None] - mu[:, None]  # (k, N, m)
        cov = torch.einsum("kn,kni,knj->kij", resp.T, diff, diff) / nk[:, None, None] + reg * eye
    return logw, mu, torch.linalg.cholesky(cov)


def _gmm_component_log_prob(x: torch.Tensor, mu: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """log N(x | mu_k, L_k L_k^T): ``x: (N, m)`` -> (N, k)."""
    m = x.shape[1]
    diff = (x[None] - mu[:, None]).transpose(1, 2)  # (k, m, N)
    sol = torch.linalg.solve_triangular(L, diff, upper=False)
    maha = (sol * sol).sum(1).T  # (N, k)
    logdet = torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(1)
    return -0.5 * maha - logdet - 0.5 * m * math.log(2 * math.pi)


def gmm_log_prob(x: torch.Tensor, logw: torch.Tensor, mu: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """log p(x) of the mixture for ``x: (N, m)`` -> (N,)."""
    return torch.logsumexp(_gmm_component_log_prob(x, mu, L) + logw, dim=1)


class DiscreteDecoder(nn.Module):
    """z -> q at the L grid times (squashed into the joint range, as DMMP's) and eta(z).

    The decoder outputs the vectorised trajectory: it has no time input and no time
    derivatives; velocities and above come from finite differences on the grid.
    """

    def __init__(self, cfg: MMPConfig, q_min: torch.Tensor, q_max: torch.Tensor) -> None:
        """``q_min, q_max: (D,)`` [rad]: the squash range, one entry per joint."""
        super().__init__()
        self.cfg = cfg
        self.dof = int(q_min.numel())  # D
        self.net = mlp(cfg.latent_dim, cfg.encoder_points * self.dof + 1, cfg.width, cfg.depth)
        self.register_buffer("q_mid", 0.5 * (q_max + q_min))
        self.register_buffer("q_half", 0.5 * (q_max - q_min))
        self.register_buffer("t", torch.linspace(0.0, cfg.horizon, cfg.encoder_points))

    def forward(self, z: torch.Tensor) -> Decoded:
        """``z: (B, m)`` -> :class:`Decoded` on the grid ``self.t: (L,)`` with finite-difference
        dq, ddq, dddq."""
        out = self.net(z)
        L = self.cfg.encoder_points
        q = self.q_mid + self.q_half * torch.tanh(out[:, :-1].reshape(-1, L, self.dof))
        lo, hi = spec.release_bounds(self.cfg.horizon)
        eta = lo + (hi - lo) * torch.sigmoid(out[:, -1])
        return Decoded(eta, q, *finite_differences(q, self.cfg.horizon / (L - 1)))

    def release(self, d: Decoded) -> tuple[torch.Tensor, torch.Tensor]:
        """q(eta), dq(eta): (B, D) each, linearly interpolated between the grid samples of ``d``."""
        L = self.cfg.encoder_points
        s = (d.eta / self.cfg.horizon * (L - 1)).clamp(0, L - 1 - 1e-6)
        i = s.floor().long()
        a = (s - i)[:, None]
        rows = torch.arange(d.q.shape[0], device=d.q.device)

        def at(x: torch.Tensor) -> torch.Tensor:
            return (1 - a) * x[rows, i] + a * x[rows, i + 1]

        return at(d.q), at(d.dq)


class DiscreteMMP(nn.Module):
    """The MMP / MMFP baselines: encoder, discrete-time decoder, and a prior p(z | tau).

    MMP: one Gaussian mixture per seen task (buffers ``gmm_*``); an unseen target takes the
    mixture of the nearest seen task in normalised (r, h). MMFP: the :class:`LatentFlow` of DMMP.
    ``robot``: the description it is built for (``model.robot``, as :class:`dmmp.DMMP`).
    """

    def __init__(self, cfg: MMPConfig, robot: RobotDescription) -> None:
        super().__init__()
        if cfg.prior not in ("mmp", "mmfp"):
            raise ValueError(f"MMPConfig.prior={cfg.prior!r}; accepted: 'mmp', 'mmfp'")
        q_min, q_max = joint_range(robot)
        self.cfg = cfg
        self.robot = robot
        self.encoder = Encoder(cfg, robot.dof)
        self.decoder = DiscreteDecoder(cfg, q_min, q_max)
        self.flow = LatentFlow(cfg.latent_dim, 2, cfg.flow_width, cfg.flow_depth)
        self._gmm_buffers(cfg.n_tasks, cfg.components)

    def _gmm_buffers(self, n_tasks: int, k: int) -> None:
        m = self.cfg.latent_dim
        self.register_buffer("gmm_cond", torch.zeros(n_tasks, 2))
        self.register_buffer("gmm_logw", torch.zeros(n_tasks, k))
        self.register_buffer("gmm_mu", torch.zeros(n_tasks, k, m))
        self.register_buffer("gmm_L", torch.eye(m).expand(n_tasks, k, m, m).clone())

    def set_mixtures(self, cond: torch.Tensor, logw: torch.Tensor, mu: torch.Tensor, L: torch.Tensor) -> None:
        """Install the per-task mixtures: ``cond: (n, 2)`` (r, h), ``logw: (n, k)``, ``mu: (n, k, m)``
        and ``L: (n, k, m, m)`` in the flow's standardised latent space (``flow.z_mean``, ``z_std``)."""
        from dataclasses import replace

        self.cfg = replace(self.cfg, n_tasks=cond.shape[0], components=logw.shape[1])
        self._gmm_buffers(cond.shape[0], logw.shape[1])
        for name, x in (("gmm_cond", cond), ("gmm_logw", logw), ("gmm_mu", mu), ("gmm_L", L)):
            getattr(self, name).copy_(x)

    def nearest_task(self, cond: torch.Tensor) -> torch.Tensor:
        """Index (B,) of the seen task nearest to each ``cond: (B, 2)`` in range-normalised (r, h)."""
        if self.cfg.n_tasks == 0:
            raise ValueError("this MMP has no fitted mixtures (train it with `python train.py --model mmp`)")
        space = tt.TaskSpace()
        scale = torch.tensor([space.r_max - space.r_min, space.h_max - space.h_min]).to(cond)
        return torch.cdist(cond / scale, self.gmm_cond / scale).argmin(1)

    def sample(self, tau: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n latents (n, m) from p(z | tau) for the canonical (theta = 0) target of ``tau: (3,)``."""
        cond = DMMP.condition(tau.reshape(1, 3)).to(self.gmm_mu.dtype).expand(n, 2)
        if self.cfg.prior == "mmfp":
            return self.flow.sample(cond, generator=generator)
        i = int(self.nearest_task(cond[:1])[0])
        comp = torch.multinomial(torch.softmax(self.gmm_logw[i], 0), n, replacement=True, generator=generator)
        eps = torch.randn(n, self.cfg.latent_dim, generator=generator, dtype=cond.dtype).to(cond.device)
        x = self.gmm_mu[i, comp] + torch.einsum("nij,nj->ni", self.gmm_L[i, comp], eps)
        return x * self.flow.z_std + self.flow.z_mean
