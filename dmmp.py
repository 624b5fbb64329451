"""The networks of DMMP: encoder, differentiable decoder, latent flow (paper Sec. II-B, II-C).

- :class:`GeluMLP`: the networks' MLPs (:func:`mlp`); where no gradient is asked for, each layer
  runs as one oneDNN linear with its GELU fused (float32 rounding of torch's own).
- :class:`Encoder` g((q_1..q_L), eta) -> z in R^m.
- :class:`Decoder` f(z, t) = (q(z, t), eta(z)) with the linear-basis form of eq. (4),
  u(z, t) = sum_b psi_b(z) phi_b(t), squashed into the joint range:
  q = q_mid + q_half * tanh(u). Time derivatives up to the third are exact: the time basis
  phi(t) is an MLP of the scalar t whose derivatives are carried through every layer in
  closed form (:class:`TaylorMLP`), and the squash is differentiated by Faa di Bruno's
  formula. No derivative of psi is ever needed.
- :class:`BasisCache`: phi and its three derivatives evaluated once on a fixed time grid,
  so that decoding a batch of z is one matrix product (plus the squash).
- :class:`LatentFlow` v(nu, tau, z): a task-conditioned velocity field trained by flow
  matching on the straight (optimal-transport) path z_nu = (1 - nu) z0 + nu z1 and sampled
  by Euler steps of d nu = 0.1 (paper Sec. II-C, IV; training does, and the planner takes 5 by
  default, ``PlannerConfig.flow_steps``). Its flow time is called ``nu`` here
  (the paper's s), because ``s`` is the trajectory phase t / T everywhere else.

Saving and loading checkpoints is ``checkpoint_io.py``; planning with a trained model is
``planner.py``. A model is built for one robot (``DMMP(cfg, robot)``, a
``robot.RobotDescription``): its joint count sizes the networks, its margined joint range is
the decoder's squash range, and ``model.robot`` travels with it (checkpoints record its name).

Conventions: rad, s, m; ``z: (B, m)`` latent, ``t: (L,)`` time [s], ``tau: (B, 3)`` target;
``q: (B, L, D)``, D the robot's joints (7). Normalisation statistics are buffers, so they
travel with a checkpoint.
"""

from __future__ import annotations

import collections
import math
import weakref
from dataclasses import dataclass

import torch
from torch import nn

import spec
import throw_task as tt
from robot import ArmModel, RobotDescription


@dataclass(frozen=True)
class DMMPConfig:
    """Sizes of the DMMP networks. The paper: 1024-wide GELU MLPs of 4-6 layers."""

    latent_dim: int = 32  # m
    n_bases: int = 100  # N_b of eq. (4)
    width: int = 256  # hidden units per layer
    depth: int = 4  # hidden layers per MLP
    time_width: int = 128  # hidden units of the time basis phi(t) (Decoder.basis_net)
    time_freqs: int = 16  # Fourier features sin / cos(pi k s), k = 1..K, of the phase fed to phi(t)
    encoder_points: int = 100  # L time samples the encoder reads
    horizon: float = 5.0  # T [s]
    flow_width: int = 256
    flow_depth: int = 4
    # [s] width of the end windows of the at-rest construction (rest_correction): every
    # phi_b has dq = ddq = 0 at t = 0 and t = T, so every decoded trajectory starts and ends
    # at rest, whatever z. It must lie in (0, T / 2); there is no way to switch it off.
    rest_window: float = 0.5

    def __post_init__(self):
        if not 0.0 < self.rest_window < 0.5 * self.horizon:
            raise ValueError(f"DMMPConfig.rest_window = {self.rest_window} s; accepted: (0, horizon / 2) = "
                             f"(0, {0.5 * self.horizon}) s (the decoder is at rest at both ends by "
                             "construction)")


# --------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------
class GeluMLP(nn.Sequential):
    """Linear and exact-GELU layers in turn, ending on a linear one (:func:`mlp`).

    Where nothing can ask for gradients (``torch.no_grad`` or ``torch.inference_mode``, as the
    planner runs), on float32 CPU inputs ``(B, n_in)``, B >= 1, each layer runs as one oneDNN linear
    with its GELU fused (``torch.ops.mkldnn._linear_pointwise``, oneDNN's linear with a pointwise
    post-op). torch's own linear calls MKL's GEMM, which on the AMD EPYC this project is
    measured on takes 1.6x longer for the planner's (100, 256) x (256, 256) layers (91 against 58
    us, 2 threads). The two agree to float32 rounding, not bit for bit: summed in another order,
    a flow sample moves by about 1e-6 (``tests/test_dmmp.py``). It is ``nn.Sequential``'s own
    forward with gradients on, with :attr:`fused` False, with ``torch.backends.mkldnn`` disabled,
    with a forward hook on a layer, for another input width or dtype, and once its layers no longer
    follow the pattern (one appended, say). Its state dict is a Sequential's.

    On that path each weight is reordered once into oneDNN's blocked layout for the batch size
    it runs at (``torch.ops.mkldnn._reorder_linear_weight``), and kept for the last
    :data:`PACKED_BATCHES` batch sizes: 9-13 % less time a (100, 256) x (256, 256) layer, and the
    same numbers bit for bit as the weight unpacked (``tests/test_dmmp.py``: every layer shape of
    the project's networks, batches 1-5,000, 1 and 2 threads). A packed copy is made again once a
    weight is replaced, or changed in place by torch's own operations (an optimiser's step, a loaded
    state dict: its version counter moves). A change through ``.data``, which torch does not count,
    is not seen: call :meth:`clear_packed` after one.
    """

    fused = True  # False: nn.Sequential's forward everywhere (to compare the two)
    packed = True  # False: the fused path reads the weights as they are (to compare the two)

    def __init__(self, *layers: nn.Module) -> None:
        named = len(layers) == 1 and isinstance(layers[0], dict)  # nn.Sequential's own slicing
        modules = list(layers[0].values()) if named else list(layers)
        if not _gelu_pattern(modules):
            raise ValueError(f"GeluMLP takes Linear, GELU (exact), ..., Linear layers, got "
                             f"{[type(m).__name__ for m in modules]}")
        super().__init__(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        modules = tuple(self._modules.values())
        if not (self.fused and not torch.is_grad_enabled() and _onednn_linear() and x.dim() == 2
                and x.shape[0] > 0 and x.dtype == torch.float32 and x.device.type == "cpu"
                and torch.backends.mkldnn.enabled and self._fusable(modules)
                and x.shape[1] == modules[0].in_features):
            return super().forward(x)
        x = x.contiguous()
        linear = torch.ops.mkldnn._linear_pointwise
        weights = self._weights(modules, x.shape[0])
        for layer, w in zip(modules[:-1:2], weights):
            x = linear(x, w, layer.bias, "gelu", [], "none")  # GELU, exact (erf)
        return linear(x, weights[-1], modules[-1].bias, "none", [], "")

    def _weights(self, modules: tuple, batch: int) -> list:
        """Each linear layer's weight for a batch of ``batch`` rows: reordered for it (kept while the
        weight is unchanged, for the last :data:`PACKED_BATCHES` batch sizes), or as it is when
        :attr:`packed` is False or this torch has no reorder."""
        weights = [m.weight for m in modules[::2]]
        if not (self.packed and _onednn_reorder()):
            return weights
        try:  # what a packed copy was made from: the weight tensors themselves, and their versions
            versions = [w._version for w in weights]
        except RuntimeError:  # an inference tensor has no version: nothing to key a copy on
            return weights
        kept = _PACKED.get(self)  # outside the module: a copy or a pickle of it never carries one
        if kept is None:
            kept = _PACKED[self] = collections.OrderedDict()
        hit = kept.get(batch)
        if hit is None or hit[1] != versions or any(a is not b for a, b in zip(hit[0], weights)):
            reorder = torch.ops.mkldnn._reorder_linear_weight
            with torch.no_grad():
                hit = kept[batch] = (weights, versions, [reorder(w.detach(), batch) for w in weights])
            while len(kept) > PACKED_BATCHES:
                kept.popitem(last=False)
        kept.move_to_end(batch)
        return hit[2]

    def clear_packed(self) -> None:
        """Forget the packed weights (after a change through ``.data``, which torch does not count)."""
        _PACKED.pop(self, None)

    def _fusable(self, modules: tuple) -> bool:
        """The layers still follow the pattern (checked again after a change), in float32, and none
        has a forward hook (the fused path calls no layer's forward)."""
        if self.__dict__.get("_checked") != modules:
            self.__dict__["_checked"] = modules if _gelu_pattern(list(modules)) else None
            if self.__dict__["_checked"] is None:
                return False
        return not (any(m._forward_hooks or m._forward_pre_hooks for m in modules)
                    or any(m.weight.dtype != torch.float32 for m in modules[::2]))


def _gelu_pattern(modules: list) -> bool:
    """Linear, exact GELU, ..., Linear."""
    kinds = [type(m) for m in modules]
    return (kinds == [nn.Linear, nn.GELU] * (len(modules) // 2) + [nn.Linear]
            and all(m.approximate == "none" for m in modules[1::2]))


def _onednn_linear() -> bool:
    """Whether this torch build has oneDNN's fused linear (asked once)."""
    global _ONEDNN
    if _ONEDNN is None:
        try:
            _ONEDNN = (bool(torch.backends.mkldnn.is_available())
                       and hasattr(torch.ops.mkldnn, "_linear_pointwise"))
        except (AttributeError, RuntimeError):
            _ONEDNN = False
    return _ONEDNN


_ONEDNN: bool | None = None
PACKED_BATCHES = 4  # batch sizes a GeluMLP keeps its oneDNN-packed weights for
_PACKED: "weakref.WeakKeyDictionary[GeluMLP, collections.OrderedDict]" = weakref.WeakKeyDictionary()


def _onednn_reorder() -> bool:
    """Whether this torch build can reorder a linear weight for oneDNN (asked once)."""
    global _REORDER
    if _REORDER is None:
        try:
            _REORDER = hasattr(torch.ops.mkldnn, "_reorder_linear_weight")
        except (AttributeError, RuntimeError):
            _REORDER = False
    return _REORDER


_REORDER: bool | None = None


def mlp(n_in: int, n_out: int, width: int, depth: int) -> GeluMLP:
    """GELU MLP with ``depth`` hidden layers."""
    layers, d = [], n_in
    for _ in range(depth):
        layers += [nn.Linear(d, width), nn.GELU()]
        d = width
    layers.append(nn.Linear(d, n_out))
    return GeluMLP(*layers)


def _gelu_derivatives(x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """GELU(x) = x Phi(x) and its first three derivatives, in closed form."""
    pdf = torch.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)
    cdf = 0.5 * (1 + torch.erf(x / math.sqrt(2)))
    return x * cdf, cdf + x * pdf, pdf * (2 - x * x), x * pdf * (x * x - 4)


class TaylorMLP(nn.Module):
    """An MLP of one scalar input whose outputs come with exact 1st-3rd input derivatives.

    The input x is first lifted to Fourier features [x, sin(pi k x), cos(pi k x)], k = 1..K,
    whose derivatives are known in closed form (they let a small MLP represent the sharp
    motion around a release without fighting its spectral bias). Each layer then carries
    the value and its first three x-derivatives: a linear layer maps the value with its bias
    and the derivatives without it; GELU applies Faa di Bruno's formula
    d3y = g3 dh^3 + 3 g2 dh d2h + g1 d3h. Plain autograd differentiates all four with
    respect to the weights.
    """

    def __init__(self, n_out: int, width: int, depth: int, n_freq: int = 0) -> None:
        super().__init__()
        self.register_buffer("freq", math.pi * torch.arange(1, n_freq + 1, dtype=torch.float32))
        dims = [1 + 2 * n_freq] + [width] * depth + [n_out]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    def features(self, x: torch.Tensor, order: int) -> list[torch.Tensor]:
        """Fourier features of ``x: (L,)`` and their x-derivatives: ``order + 1`` tensors (L, 1 + 2K)."""
        a = self.freq.to(x.dtype)
        ax = x[:, None] * a
        sin, cos = torch.sin(ax), torch.cos(ax)
        one, zero = torch.ones_like(x[:, None]), torch.zeros_like(x[:, None])
        out = [torch.cat([x[:, None], sin, cos], 1),
               torch.cat([one, a * cos, -a * sin], 1),
               torch.cat([zero, -a ** 2 * sin, -a ** 2 * cos], 1),
               torch.cat([zero, -a ** 3 * cos, a ** 3 * sin], 1)]
        return out[:order + 1]

    def forward(self, x: torch.Tensor, order: int = 3) -> list[torch.Tensor]:
        """``x: (L,)`` -> list of ``order + 1`` tensors (L, n_out): d^k/dx^k of the output."""
        last = self.layers[-1]
        h = self.hidden(x, order)
        return [last(h[0])] + [h[k] @ last.weight.T for k in range(1, len(h))]

    def hidden(self, x: torch.Tensor, order: int = 3) -> list[torch.Tensor]:
        """The last hidden layer's activations at ``x: (L,)`` and their x-derivatives: ``order + 1``
        tensors (L, width). The output is their image under the last (linear) layer, so anything
        linear in the output can be contracted with its weights first (:class:`FactoredBasisCache`)."""
        h = self.features(x, order)
        for layer in self.layers[:-1]:
            h = [layer(h[0])] + [h[k] @ layer.weight.T for k in range(1, len(h))]
            g = _gelu_derivatives(h[0])
            out = [g[0]]
            if len(h) > 1:
                out.append(g[1] * h[1])
            if len(h) > 2:
                out.append(g[2] * h[1] * h[1] + g[1] * h[2])
            if len(h) > 3:
                out.append(g[3] * h[1] ** 3 + 3 * g[2] * h[1] * h[2] + g[1] * h[3])
            h = out
        return h


def _septic_window(x: torch.Tensor) -> list[torch.Tensor]:
    """w(x) = 1 - S(x), S(x) = 35x^4 - 84x^5 + 70x^6 - 20x^7 the septic smoothstep on [0, 1]
    (w = 0 beyond), and its first three x-derivatives: 4 tensors shaped like ``x >= 0``.

    w(0) = 1 with w', w'', w''' = 0 there; w = 0 with all three derivatives 0 for x >= 1.
    """
    x = x.clamp(0.0, 1.0)
    x2, x3, om = x * x, x ** 3, 1 - x
    return [1 - x2 * x2 * (35 - 84 * x + 70 * x2 - 20 * x3),
            -140 * x3 * om ** 3,
            -420 * x2 * om ** 2 * (1 - 2 * x),
            -840 * x * om * (1 - 5 * x + 5 * x2)]


def rest_correction(t: torch.Tensor, ends: torch.Tensor, horizon: float, window: float) -> list[torch.Tensor]:
    """What to subtract from a time basis so that its velocity and acceleration vanish at
    t = 0 and t = T, with its time derivatives up to the third, on ``t: (L,) [s]``.

    ``ends: (4, N)``: the basis functions' (v_0, a_0, v_T, a_T), their first and second time
    derivatives at t = 0 and at t = T = ``horizon``. Per end e the correction is
    c_e(t) = (v_e d + a_e d^2 / 2) w(|d| / window), d = t - t_e, w the septic window
    (:func:`_septic_window`). c_e has value 0, slope v_e, curvature a_e and jerk 0 at t_e,
    and vanishes with three derivatives beyond ``window``: the corrected basis keeps its end
    positions and end jerks, is unchanged outside the two windows, and is C^3 everywhere.
    Returns 4 tensors (L, N): the correction and its 1st-3rd time derivatives.
    """
    return [c @ ends for c in rest_coefficients(t, horizon, window)]  # each (L, 4) @ (4, N)


def rest_coefficients(t: torch.Tensor, horizon: float, window: float) -> list[torch.Tensor]:
    """The t-functions of :func:`rest_correction` that multiply v_0, a_0, v_T, a_T, and their
    time derivatives: 4 tensors (L, 4) for orders 0-3. They depend on t only, so they carry no
    gradient unless ``t`` does."""
    with torch.set_grad_enabled(torch.is_grad_enabled() and t.requires_grad):
        return _rest_coefficients(t, horizon, window)


def _rest_coefficients(t: torch.Tensor, horizon: float, window: float) -> list[torch.Tensor]:
    """The t-functions of :func:`rest_correction` that multiply v_0, a_0, v_T, a_T: 4 (L, 4)."""
    binom = ((1,), (1, 1), (1, 2, 1), (1, 3, 3, 1))
    coef = [[] for _ in range(4)]
    for e, t_end in enumerate((0.0, horizon)):
        d = t - t_end  # (L,)
        sign = 1.0 if e == 0 else -1.0  # |d| = sign * d on this end's side of [0, T]
        w = _septic_window(sign * d / window)
        w = [w[k] * (sign / window) ** k for k in range(4)]  # d^k w / dt^k
        one, zero = torch.ones_like(d), torch.zeros_like(d)
        for p in ([d, one, zero, zero], [0.5 * d * d, d, one, zero]):  # d^i/dt^i of d and d^2 / 2
            for k in range(4):
                coef[k].append(sum(binom[k][i] * p[i] * w[k - i] for i in range(k + 1)))
    return [torch.stack(c, 1) for c in coef]


def _squash(u: list[torch.Tensor], mid: torch.Tensor, half: torch.Tensor) -> list[torch.Tensor]:
    """q = mid + half tanh(u) and its time derivatives from those of u (Faa di Bruno): with y = tanh(u)
    and hs = half (1 - y^2), dq = hs u1, ddq = hs (u2 - 2 y u1^2), dddq = hs (u3 - 6 y u1 u2 +
    (6 y^2 - 2) u1^3), u_k the k-th time derivative of u. Written as fused multiply-adds, some in
    place: 16 elementwise passes instead of 27 (0.37 against 0.49 ms for one 5 s trajectory at 1 kHz
    in float64, alternating in one process), equal to the term-by-term sums to rounding (3e-16 of
    each one's largest value)."""
    y = torch.tanh(u[0])
    out = [torch.addcmul(mid, half, y)]
    if len(u) == 1:
        return out
    hs = half * torch.addcmul(torch.ones((), dtype=y.dtype, device=y.device), y, y, value=-1)
    out.append(hs * u[1])
    if len(u) > 2:
        a, w = u[1] * u[1], hs * y
        out.append(torch.addcmul(hs * u[2], w, a, value=-2))
    if len(u) > 3:
        d = hs * u[3]
        d.addcmul_(w, u[1] * u[2], value=-6)
        d.addcmul_(hs * torch.addcmul(torch.full((), -2.0, dtype=y.dtype, device=y.device), y, y, value=6),
                   a * u[1])
        out.append(d)
    return out


def _decoded(decoder: "Decoder", z: torch.Tensor, u: list[torch.Tensor],
             eta: torch.Tensor | None = None) -> "Decoded":
    """The :class:`Decoded` of the pre-squash sums ``u`` (u and its time derivatives, each (B, L, D))
    of ``z: (B, m)``: ``eta`` as given, else ``decoder.release_time(z)``."""
    eta = decoder.release_time(z) if eta is None else eta
    return Decoded(eta, *_squash(u, decoder.q_mid, decoder.q_half))


# --------------------------------------------------------------------------------------
# Autoencoder
# --------------------------------------------------------------------------------------
class Encoder(nn.Module):
    """g((q_1..q_L), eta) -> z. Inputs are standardised with buffers fitted to the data.

    ``cfg``: any config with ``encoder_points``, ``latent_dim``, ``width`` and ``depth`` (DMMP's or
    the baselines'); ``dof``: joints per sample."""

    def __init__(self, cfg: DMMPConfig, dof: int) -> None:
        super().__init__()
        n_in = cfg.encoder_points * dof + 1
        self.net = mlp(n_in, cfg.latent_dim, cfg.width, cfg.depth)
        self.register_buffer("in_mean", torch.zeros(n_in))
        self.register_buffer("in_std", torch.ones(n_in))

    def forward(self, q: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
        """``q: (B, L, D) [rad]``, ``eta: (B,) [s]`` -> ``z: (B, m)``."""
        x = torch.cat([q.flatten(1), eta[:, None]], 1)
        return self.net((x - self.in_mean) / self.in_std)


@dataclass
class Decoded:
    """Decoded trajectories and their exact time derivatives, each (B, L, D), and eta (B,).

    Derivatives above the order asked for are None.
    """

    eta: torch.Tensor  # [s] in (0, T)
    q: torch.Tensor  # [rad]
    dq: torch.Tensor | None = None  # [rad/s]
    ddq: torch.Tensor | None = None  # [rad/s^2]
    dddq: torch.Tensor | None = None  # [rad/s^3]


class Decoder(nn.Module):
    """f(z, t): q(z, t) = q_mid + q_half tanh(sum_b psi_b(z) phi_b(t)), eta(z) = T sigmoid(.).

    The time basis phi_b(t) (``basis_net``, a :class:`TaylorMLP` of the phase) is the paper's
    theta_b(t) of eq. (4), renamed because theta is the target's azimuth everywhere else.
    Checkpoints saved before the rename hold it as ``theta.*``; they load unchanged
    (:func:`_rename_basis_keys`).
    """

    def __init__(self, cfg: DMMPConfig, q_min: torch.Tensor, q_max: torch.Tensor) -> None:
        """``q_min, q_max: (D,)`` [rad]: the squash range, one entry per joint."""
        super().__init__()
        self.cfg = cfg
        self.dof = int(q_min.numel())  # D
        self.psi = mlp(cfg.latent_dim, cfg.n_bases, cfg.width, cfg.depth)
        self.eta_head = mlp(cfg.latent_dim, 1, cfg.width, max(1, cfg.depth // 2))
        self.basis_net = TaylorMLP(cfg.n_bases * self.dof, cfg.time_width, 3, cfg.time_freqs)
        self.register_load_state_dict_pre_hook(_rename_basis_keys)
        # The squash keeps every decoded joint inside [q_min, q_max] by construction.
        self.register_buffer("q_mid", 0.5 * (q_max + q_min))
        self.register_buffer("q_half", 0.5 * (q_max - q_min))

    def _end_derivatives(self, t: torch.Tensor) -> torch.Tensor:
        """E (4, N_b, D): every basis function's (v_0, a_0, v_T, a_T) [1/s, 1/s^2], in ``t``'s dtype."""
        T = self.cfg.horizon
        ends = self.basis_net(torch.tensor([-1.0, 1.0], dtype=t.dtype, device=t.device), 2)
        v, a = ends[1] * (2 / T), ends[2] * (2 / T) ** 2  # (2, N_b D) each: at t = 0 and t = T
        return torch.stack([v[0], a[0], v[1], a[1]]).reshape(4, self.cfg.n_bases, self.dof)

    def basis(self, t: torch.Tensor, order: int = 3) -> list[torch.Tensor]:
        """The time basis phi and its time derivatives on ``t: (L,) [s]``: ``order + 1`` tensors
        (L, N_b, D).

        phi is the network's basis minus :func:`rest_correction`, so every phi_b has zero
        velocity and acceleration at t = 0 and t = T. Then q = mid + half tanh(sum_b psi_b
        phi_b) has dq = ddq = 0 at both ends for every z: each term of dq and ddq of the
        squash holds u' or u''.
        """
        T, L, N, D = self.cfg.horizon, t.shape[0], self.cfg.n_bases, self.dof
        raw = self.basis_net(2 * t / T - 1, order)  # phase 2 t / T - 1: d/dt = 2 / T
        E = self._end_derivatives(t)
        corr = rest_correction(t, E.reshape(4, -1), T, self.cfg.rest_window)
        return [x.reshape(L, N, D) * (2 / T) ** k - corr[k].reshape(L, N, D) for k, x in enumerate(raw)]

    def release_time(self, z: torch.Tensor) -> torch.Tensor:
        """eta(z): (B,) [s], inside the solvers' release bounds (``spec.release_bounds``, 4 %-96 % of
        T) by construction."""
        lo, hi = spec.release_bounds(self.cfg.horizon)
        return lo + (hi - lo) * torch.sigmoid(self.eta_head(z)[:, 0])

    def decode_with_basis(self, z: torch.Tensor, phi: list[torch.Tensor]) -> Decoded:
        """Decode with a precomputed time basis ``phi`` (e.g. :meth:`basis`): one contraction per order."""
        psi = self.psi(z)  # (B, N_b)
        u = [torch.einsum("bn,lnj->blj", psi, p) for p in phi]
        return _decoded(self, z, u)

    def forward(self, z: torch.Tensor, t: torch.Tensor, order: int = 3) -> Decoded:
        """``z: (B, m)``, ``t: (L,) [s]`` -> :class:`Decoded` with derivatives up to ``order``.

        Equal to ``decode_with_basis(z, basis(t))``; the time scale and the rest correction are
        applied after the contraction with psi(z), where they cost (B, L, D), not (L, N_b, D).
        """
        T, L, N, D = self.cfg.horizon, t.shape[0], self.cfg.n_bases, self.dof
        psi = self.psi(z)  # (B, N_b)
        raw = self.basis_net(2 * t / T - 1, order)
        coef, E = rest_coefficients(t, T, self.cfg.rest_window), self._end_derivatives(t)
        pE = torch.einsum("bn,cnj->bcj", psi, E)  # (B, 4, D)
        u = [torch.einsum("bn,lnj->blj", psi, x.reshape(L, N, D)) * (2 / T) ** k
             - torch.einsum("lc,bcj->blj", coef[k], pE) for k, x in enumerate(raw)]
        return _decoded(self, z, u)

    def at_times(self, z: torch.Tensor, t: torch.Tensor, order: int = 3) -> Decoded:
        """Each trajectory at its own times ``t: (B, K)`` (e.g. its release): q etc. (B, K, D), the
        time derivatives up to ``order`` (higher ones None)."""
        B, K = t.shape
        T, N, D = self.cfg.horizon, self.cfg.n_bases, self.dof
        flat = t.reshape(-1)
        # psi is contracted with the basis network's last layer first (as FactoredBasisCache does):
        # (B, width, D) weights per trajectory instead of the (B K, N_b D) basis at every time
        h = self.basis_net.hidden(2 * flat / T - 1, order)  # (B K, width) each
        last = self.basis_net.layers[-1]
        coef, E = rest_coefficients(flat, T, self.cfg.rest_window), self._end_derivatives(flat)
        psi = self.psi(z)
        A = (psi @ last.weight.reshape(N, -1)).reshape(B, D, -1).transpose(1, 2)  # (B, width, D)
        bias = psi @ last.bias.reshape(N, D)  # (B, D)
        pE = torch.einsum("bn,cnj->bcj", psi, E)  # (B, 4, D)
        u = []
        for k, x in enumerate(h):
            uk = torch.bmm(x.reshape(B, K, -1), A)
            uk = (uk + bias[:, None, :]) if k == 0 else uk * (2 / T) ** k
            u.append(uk - torch.bmm(coef[k].reshape(B, K, 4), pE))
        return _decoded(self, z, u)

    def landing_error(self, z: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor, arm: ArmModel,
                      theta: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Landing error (B,) [m] and crossing flag (B,) of throws ``z: (B, m)`` released at
        ``eta: (B,)`` [s] by the arm ``arm`` (the model's robot: ``model.robot.model``), joint 1
        turned by ``theta``, for targets ``tau: (3,)`` or (B, 3); the flight is
        ``ballistics.landing_error``'s (through ``throw_task.task_error``)."""
        d = self.at_times(z, eta[:, None], order=1)  # a ball's flight needs q and dq only
        q_eta = tt.rotate_joint1(d.q[:, 0], theta) if theta else d.q[:, 0]
        return tt.task_error(q_eta, d.dq[:, 0], tau.expand(z.shape[0], 3), arm, task_space=None)


def _rename_basis_keys(module: nn.Module, state_dict: dict, prefix: str, *_) -> None:
    """Load-state-dict pre-hook of :class:`Decoder`: ``theta.*`` -> ``basis_net.*`` in place, so
    that checkpoints saved before the time basis was renamed load unchanged."""
    old = prefix + "theta."
    for key in [k for k in state_dict if k.startswith(old)]:
        state_dict[prefix + "basis_net." + key[len(old):]] = state_dict.pop(key)


class BasisCache:
    """The time basis phi(t) and its derivatives on a fixed grid, evaluated once after training.

    Stored time-major, ``by_row: (4, L * D, N_b)`` (each time's and joint's N_b basis values
    contiguous, so that gathering some times, :func:`decode_at_rows`, reads whole rows), and seen
    as the matrices Theta_k ``(N_b, L * D)`` (``matrices``, views): decoding a batch of z is one
    matrix product per derivative order, psi(z) @ Theta_k, plus the squash.
    """

    def __init__(self, decoder: Decoder, t: torch.Tensor) -> None:
        """``t: (L,)`` [s] the grid."""
        with torch.no_grad():
            self.t = t
            self.by_row = torch.stack([x.transpose(1, 2).reshape(-1, x.shape[1])  # from (L, N_b, D)
                                       for x in decoder.basis(t)]).contiguous()
            self.matrices = [m.T for m in self.by_row]

    def decode(self, decoder: Decoder, z: torch.Tensor, order: int = 3,
               rows: slice | torch.Tensor | None = None, psi: torch.Tensor | None = None,
               eta: torch.Tensor | None = None) -> Decoded:
        """``z: (B, m)`` -> trajectories on the cached grid, derivatives up to ``order``.

        ``rows`` (a step-1 slice, or an index tensor, into the grid) decodes only those times.
        ``psi: (B, N_b)``: ``decoder.psi(z)`` when the caller already has it; ``eta: (B,)`` likewise
        ``decoder.release_time(z)``, passed through as the result's eta.
        """
        psi = decoder.psi(z) if psi is None else psi  # (B, N_b)
        B, D = z.shape[0], decoder.dof
        if rows is None:
            L = self.t.shape[0]
            u = [(psi @ M).reshape(B, L, D) for M in self.matrices[:order + 1]]
        elif isinstance(rows, slice):
            start, stop, step = rows.indices(self.t.shape[0])
            if step != 1:
                raise ValueError(f"BasisCache.decode: rows must be a step-1 slice, got step {step}")
            u = [(psi @ M[:, D * start:D * stop]).reshape(B, max(0, stop - start), D)
                 for M in self.matrices[:order + 1]]
        else:
            u = [torch.einsum("bn,nlj->blj", psi, M.reshape(M.shape[0], -1, D).index_select(1, rows))
                 for M in self.matrices[:order + 1]]
        return _decoded(decoder, z, u, eta)

    def decode_joined(self, other: "BasisCache", decoder: Decoder, z: torch.Tensor, rows: slice,
                      order: int = 3, psi: torch.Tensor | None = None,
                      eta: torch.Tensor | None = None) -> Decoded:
        """One latent ``z: (1, m)`` on this grid followed by ``other``'s grid ``rows`` (a step-1 slice):
        ``(1, L + n, D)`` each, one product per order over both (``psi``, ``eta`` as :meth:`decode`)."""
        psi = decoder.psi(z) if psi is None else psi
        start, stop, step = rows.indices(other.t.shape[0])
        if step != 1 or z.shape[0] != 1:
            raise ValueError("BasisCache.decode_joined: one latent and a step-1 slice")
        D, n = decoder.dof, self.t.shape[0] + max(0, stop - start)
        # two products per order and their small results joined (joining the basis matrices would copy
        # them, transposed, at every call)
        u = [torch.cat([psi @ M, psi @ O[:, D * start:D * stop]], 1).reshape(1, n, D)
             for M, O in zip(self.matrices[:order + 1], other.matrices[:order + 1])]
        return _decoded(decoder, z, u, eta)


class FactoredBasisCache:
    """The time basis on a fixed grid, held as the basis network's last hidden layer: decoding one
    latent reads (L, width + 5) numbers per derivative order instead of (N_b, L D).

    phi_b(t) is linear in the last hidden activations h(t) (:meth:`TaylorMLP.hidden`), and the
    rest correction is linear in four t-functions (:func:`rest_coefficients`), so
    u(z, t) = sum_b psi_b(z) phi_b(t) = [h_k(t) (2/T)^k, [k = 0], c_k(t)] @ A(z), with
    A(z) = [psi W, psi b, -psi E] (width + 5, D) from the last layer's weights W and bias b and
    the end derivatives E. The same sums as :class:`BasisCache` taken in another order: equal to
    it to rounding (float64: about 1e-15 rad), less memory on the Panda's model (21 MB, and 8 MB
    more for the float32 copy of the derivatives' features below, against 112 MB at 1 kHz over
    5 s, float64), and a read about 2.5x faster for one latent.

    The features are stored time-last, ``(width + 5, 4 L)`` (order k's times at columns k L ..
    (k + 1) L - 1), so that one latent's decode is the product A(z)^T (D, width + 5) @ features:
    over the whole grid, one product with D = 7 rows and (order + 1) L columns (over part of it, one
    per order). Measured in one process on the Panda's model
    (2 threads), a whole 1 kHz decode took 5.2-5.7 ms this way against 6.3-6.4 ms with D as the
    product's narrow last dimension; the results differ by rounding (2e-15 rad).

    ``decode(..., derivatives32=True)`` takes the positions from the float64 features and the
    derivatives' sums u_k (k >= 1) from a float32 copy of theirs (``features32_t``, ``(width + 5,
    3 L)``), then squashes in float64: for one latent over the whole grid, 1.3 ms of products against
    3.6-3.9 ms. The positions are the float64 ones to rounding (4e-16 rad: a product of another
    width); the derivatives differ from them by up to 5e-6 of each one's largest value (float32
    rounding, grown by the sums' cancellation; measured on 36 planned Panda and FR3 throws), and the
    constraint rows of the states by up to 5e-6. At rest (t = 0 and the horizon) the float64 sums
    cancel to 0; there, and on the rows ``float64_rows`` asks for, the derivatives are summed in
    float64 too.
    """

    def __init__(self, decoder: Decoder, t: torch.Tensor) -> None:
        """``t: (L,)`` [s] the grid (in the decoder's dtype)."""
        T = decoder.cfg.horizon
        with torch.no_grad():
            self.t = t
            h = decoder.basis_net.hidden(2 * t / T - 1, 3)  # (L, width) each, d/dx^k
            coef = rest_coefficients(t, T, decoder.cfg.rest_window)  # (L, 4) each
            one = torch.ones_like(t)[:, None]
            # (width + 5, 4 L): the features of each derivative order, in time
            self.features_t = torch.cat([
                torch.cat([h[k] * (2 / T) ** k, one if k == 0 else 0 * one, coef[k]], 1) for k in range(4)
            ]).T.contiguous()
            L = t.shape[0]
            # (width + 5, 3 L): the derivatives' features in float32 (``decode(derivatives32=True)``)
            self.features32_t = self.features_t[:, L:].float().contiguous()
            # (N_b, width + 5, D): what psi contracts with, [W, b, -E] per basis function
            N, D = decoder.cfg.n_bases, decoder.dof
            last = decoder.basis_net.layers[-1]
            W = last.weight.reshape(N, D, -1).transpose(1, 2)  # (N_b, width, D)
            E = decoder._end_derivatives(t)  # (4, N_b, D)
            self.combine = torch.cat([W, last.bias.reshape(N, 1, D), -E.transpose(0, 1)], 1).contiguous()

    @property
    def features(self) -> torch.Tensor:
        """``(4, L, width + 5)``: the features per derivative order and time (a view)."""
        C, L = self.features_t.shape[0], self.t.shape[0]
        return self.features_t.reshape(C, 4, L).permute(1, 2, 0)

    def weights(self, psi: torch.Tensor) -> torch.Tensor:
        """A(z) ``(B, width + 5, D)`` of ``psi: (B, N_b)`` (= ``decoder.psi(z)``): one product."""
        N, C, D = self.combine.shape
        return (psi @ self.combine.reshape(N, C * D)).reshape(-1, C, D)

    def decode(self, decoder: Decoder, z: torch.Tensor, order: int = 3,
               rows: slice | torch.Tensor | None = None, psi: torch.Tensor | None = None,
               derivatives32: bool = False, float64_rows: tuple = (),
               eta: torch.Tensor | None = None, weights: torch.Tensor | None = None) -> Decoded:
        """As :meth:`BasisCache.decode`: ``z: (B, m)`` -> trajectories on the grid (or its ``rows``:
        a step-1 slice or an index tensor), derivatives up to ``order``; ``psi`` and ``eta`` as there;
        ``weights``: :meth:`weights` of that psi when the caller already has it.
        For one latent and a slice, each result is a time-last view ``(1, L, D)`` with strides
        ``(., 1, L)``, not contiguous.
        ``derivatives32`` (one latent, over a slice or the whole grid; elsewhere ignored): the
        derivatives' sums in float32, the positions' in float64 (the class docstring says how far
        they differ), except at the grid's first and last times and in ``float64_rows``, ``((a, b),
        ...)`` grid rows a..b-1, where they are summed in float64 too."""
        if rows is not None and not isinstance(rows, (slice, torch.Tensor)):
            raise TypeError(f"FactoredBasisCache.decode: rows must be a slice or an index tensor, got "
                            f"{type(rows).__name__}")
        # (B, C, D)
        A = weights if weights is not None else self.weights(decoder.psi(z) if psi is None else psi)
        L = self.t.shape[0]
        start, stop = 0, L
        if isinstance(rows, slice):
            start, stop, step = rows.indices(L)
            if step != 1:
                raise ValueError(f"FactoredBasisCache.decode: rows must be a step-1 slice, got step {step}")
            stop = max(start, stop)
        if z.shape[0] == 1 and not isinstance(rows, torch.Tensor):  # one latent: (D, C) @ (C, times)
            At = A[0].T
            if derivatives32 and order > 0:  # positions in float64, the derivatives' sums in float32
                u = [(At @ self.features_t[:, start:stop]).T[None]]
                At32 = At.to(self.features32_t.dtype)
                if (start, stop) == (0, L):
                    ud = (At32 @ self.features32_t[:, :order * L]).to(At.dtype).reshape(-1, order, L)
                else:
                    ud = torch.stack([At32 @ self.features32_t[:, k * L + start:k * L + stop]
                                      for k in range(order)], 1).to(At.dtype)  # (D, order, n)
                # in float64 where asked, and at rest at the grid's ends (where they cancel to 0): every
                # order's columns of those rows gathered into one product
                spans = [(max(a, start), min(b, stop)) for a, b in ((0, 1), (L - 1, L), *float64_rows)]
                at = [torch.arange(a, b, device=At.device) for a, b in spans if a < b]
                if at:
                    at = torch.cat(at)
                    cols = (torch.arange(1, order + 1, device=At.device)[:, None] * L + at).reshape(-1)
                    exact = At @ self.features_t.index_select(1, cols)  # (D, order * n)
                    ud[:, :, at - start] = exact.reshape(-1, order, at.numel())
                u += [ud[:, k].T[None] for k in range(order)]
            elif (start, stop) == (0, L):  # every time of every order in one product
                u = (At @ self.features_t[:, :(order + 1) * L]).reshape(-1, order + 1, L)
                u = [u[:, k].T[None] for k in range(order + 1)]
            else:
                u = [(At @ self.features_t[:, k * L + start:k * L + stop]).T[None] for k in range(order + 1)]
        elif isinstance(rows, torch.Tensor):  # the rows' columns of each order, gathered: (C, K, n)
            if rows.numel() and not (0 <= int(rows.min()) and int(rows.max()) < L):
                raise IndexError(f"FactoredBasisCache.decode: rows must lie in [0, {L}), got "
                                 f"{int(rows.min())}..{int(rows.max())}")
            k = torch.arange(order + 1, device=rows.device)[:, None]
            cols = (k * L + rows.reshape(1, -1)).reshape(-1)
            C = self.features_t.shape[0]
            F = self.features_t.index_select(1, cols).reshape(C, order + 1, rows.numel())
            u = list(torch.einsum("ckl,bcj->kblj", F, A))
        else:
            u = list(torch.einsum("klc,bcj->kblj", self.features[:order + 1, start:stop], A))
        return _decoded(decoder, z, u, eta)


def decode_at_rows(cache: "BasisCache", decoder: Decoder, z: torch.Tensor, rows: torch.Tensor,
                   order: int = 1, eta: torch.Tensor | None = None, psi: torch.Tensor | None = None
                   ) -> Decoded:
    """Each trajectory at its own rows of ``cache``'s grid: ``z: (B, m)``, ``rows: (B, K)`` long ->
    q etc. (B, K, D), derivatives up to ``order``; one gather and one multiply-and-sum for all
    the orders, no basis network. ``eta: (B,)`` when known (else decoded) is passed through as the
    result's eta; ``psi: (B, N_b)``: ``decoder.psi(z)`` when the caller already has it."""
    B, K = rows.shape
    D = decoder.dof
    psi = decoder.psi(z) if psi is None else psi  # (B, N_b)
    cols = (D * rows[..., None] + torch.arange(D, device=rows.device)).reshape(-1)  # (B K D,)
    by_row = cache.by_row[:order + 1]  # (o, L D, N_b)
    picked = by_row.index_select(1, cols).reshape(order + 1, B, K * D, by_row.shape[-1])
    # a multiply and a sum: for these shapes (B small matrix-vector products) 4x faster than einsum's bmm
    u = (picked * psi[None, :, None, :]).sum(-1).reshape(order + 1, B, K, D)
    return _decoded(decoder, z, list(u), eta)


# The quintic Hermite basis on [0, 1]: its weights of (f0, h f0', h^2 f0'', f1, h f1', h^2 f1'')
# (columns) in the powers 1, s, .., s^5 (rows).
_HERMITE5 = ((1, 0, 0, 0, 0, 0), (0, 1, 0, 0, 0, 0), (0, 0, 0.5, 0, 0, 0), (-10, -6, -1.5, 10, -4, 0.5),
             (15, 8, 1.5, -15, 7, -1), (-6, -3, -0.5, 6, -3, 0.5))


def hermite_weights(s: torch.Tensor, h: float) -> torch.Tensor:
    """The weights ``(..., 6)`` of (f0, f0', f0'', f1, f1', f1'') in the quintic Hermite
    interpolant at ``s: (...,)`` in [0, 1] of a step ``h`` [s]: exact for quintics, its error of
    order h^6 f^(6) / 46080."""
    powers = torch.stack([torch.ones_like(s), s, s * s, s ** 3, s ** 4, s ** 5], -1)  # (..., 6)
    scale = torch.tensor([1.0, h, h * h, 1.0, h, h * h], dtype=s.dtype, device=s.device)
    return (powers @ torch.tensor(_HERMITE5, dtype=s.dtype, device=s.device)) * scale


def hermite_pair(s: torch.Tensor, h: float, a: tuple, b: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """``(f, df)`` at ``s: (B,)`` in [0, 1] between two samples ``a`` and ``b``, each the four
    ``(f, df, d2f, d3f)`` of shape ``(B, D)``, a step ``h`` [s] apart: the quintic Hermite
    interpolants of f (from f, df, d2f at both) and of df (from df, d2f, d3f), with one set of
    weights (:func:`hermite_weights`)."""
    w = hermite_weights(s, h)[:, :, None]  # (B, 6, 1)
    values = torch.stack([*a, *b], 1)  # (B, 8, D): f, df, d2f, d3f at a, then at b
    of_f, of_df = (torch.tensor(i, device=values.device) for i in ((0, 1, 2, 4, 5, 6), (1, 2, 3, 5, 6, 7)))
    return (w * values.index_select(1, of_f)).sum(1), (w * values.index_select(1, of_df)).sum(1)


def decode_between_rows(cache: "BasisCache", decoder: Decoder, z: torch.Tensor, t: torch.Tensor,
                        psi: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(q, dq)``, each ``(B, D)``, of trajectories ``z: (B, m)`` at one time each, ``t: (B,)``
    [s] inside ``cache``'s uniform grid: the quintic Hermite interpolant between the two cached
    samples around t (q from q, dq, ddq; dq from dq, ddq, dddq; :func:`hermite_pair`), no basis
    network. On a 1 kHz grid its interpolation error is far below float32's rounding (the grid's
    own float32 times are within float32 rounding of i h). ``psi``: as :func:`decode_at_rows`."""
    grid = cache.t
    L = grid.shape[0]
    h = float(grid[-1] - grid[0]) / (L - 1)
    x = (t - grid[0]) / h
    i0 = torch.floor(x).long().clamp(0, L - 2)
    s = (x - i0.to(x.dtype)).clamp(0.0, 1.0)
    d = decode_at_rows(cache, decoder, z, torch.stack([i0, i0 + 1], 1), order=3, eta=t, psi=psi)  # (B, 2, D)
    states = (d.q, d.dq, d.ddq, d.dddq)
    return hermite_pair(s, h, tuple(x[:, 0] for x in states), tuple(x[:, 1] for x in states))


def reconstruction_weight(t: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
    """c(t) = exp(-4 (t - eta)^2) of the paper's Sec. IV: ``t: (L,)``, ``eta: (B,)`` -> (B, L)."""
    return torch.exp(-4.0 * (t[None, :] - eta[:, None]) ** 2)


def reconstruction_loss(q_hat: torch.Tensor, eta_hat: torch.Tensor, q: torch.Tensor, eta: torch.Tensor,
                        t: torch.Tensor, floor: float = 0.0, dq_hat: torch.Tensor | None = None,
                        dq: torch.Tensor | None = None, ddq_hat: torch.Tensor | None = None,
                        ddq: torch.Tensor | None = None, time_scale: float = 0.25,
                        eta_weight: float = 1.0) -> torch.Tensor:
    """Eq. (3): the c(t)-weighted integral of |q_hat - q|^2 over [0, T] plus (eta_hat - eta)^2.

    ``q_hat, q: (B, L, D)`` on the uniform grid ``t: (L,)``; ``eta_hat, eta: (B,)``. Returns
    the batch mean (trapezoidal rule in t). With the defaults it is exactly eq. (3).

    Two optional extensions (this project's, see README "Reconstruction"): ``floor`` adds a
    constant to c(t), so the motion far from the release is fitted too (eq. (3)'s weight is
    1e-7 there and the decoder is otherwise free to break every rate limit), and the
    derivatives ``dq_hat, dq`` [rad/s] and ``ddq_hat, ddq`` [rad/s^2] (each (B, L, D)) add
    the same weighted integral of their errors, scaled by ``time_scale`` [s] and its square
    to radians (0.25 s: a 0.04 rad/s error counts as 0.01 rad). The release velocity sets
    the landing, so it must be fitted, not only the positions. ``eta_weight`` [1/s^2] weighs the
    release time's term (1 is eq. (3)'s).
    """
    c = reconstruction_weight(t, eta) + floor  # weighted around each throw's own release time
    sq = ((q_hat - q) ** 2).sum(-1)
    if dq_hat is not None:
        sq = sq + time_scale ** 2 * ((dq_hat - dq) ** 2).sum(-1)
    if ddq_hat is not None:
        sq = sq + time_scale ** 4 * ((ddq_hat - ddq) ** 2).sum(-1)
    return (torch.trapezoid(c * sq, t, dim=-1) + eta_weight * (eta_hat - eta) ** 2).mean()


# --------------------------------------------------------------------------------------
# Latent flow
# --------------------------------------------------------------------------------------
class LatentFlow(nn.Module):
    """v(nu, tau, z): flow matching in a standardised latent space (buffers ``z_mean``, ``z_std``)."""

    def __init__(self, latent_dim: int, cond_dim: int, width: int, depth: int) -> None:
        super().__init__()
        self.net = mlp(latent_dim + cond_dim + 1, latent_dim, width, depth)
        self.register_buffer("z_mean", torch.zeros(latent_dim))
        self.register_buffer("z_std", torch.ones(latent_dim))
        self.register_buffer("c_mean", torch.zeros(cond_dim))
        self.register_buffer("c_std", torch.ones(cond_dim))

    def fit_normalisation(self, z: torch.Tensor, cond: torch.Tensor) -> None:
        """Set the buffers from training latents ``z: (N, m)`` and conditions ``cond: (N, c)``."""
        self.z_mean.copy_(z.mean(0))
        self.z_std.copy_(z.std(0).clamp_min(1e-6))
        self.c_mean.copy_(cond.mean(0))
        self.c_std.copy_(cond.std(0).clamp_min(1e-6))

    def velocity(self, nu: torch.Tensor, cond: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``nu: (B,)`` flow time in [0, 1], ``cond: (B, c)``, standardised ``x: (B, m)`` -> (B, m)."""
        c = (cond - self.c_mean) / self.c_std
        return self.net(torch.cat([x, c, nu[:, None]], 1))

    def loss(self, z: torch.Tensor, cond: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """Conditional flow matching on x_nu = (1 - nu) x0 + nu x1, target x1 - x0 (batch mean)."""
        x1 = (z - self.z_mean) / self.z_std
        x0 = torch.randn(x1.shape, generator=generator, dtype=x1.dtype, device=x1.device)
        nu = torch.rand(x1.shape[0], generator=generator, dtype=x1.dtype, device=x1.device)
        x = (1 - nu[:, None]) * x0 + nu[:, None] * x1
        return ((self.velocity(nu, cond, x) - (x1 - x0)) ** 2).sum(-1).mean()

    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None, d_nu: float = 0.1,
               x0: torch.Tensor | None = None, temperature: float = 1.0) -> torch.Tensor:
        """z ~ p(z | cond) for ``cond: (B, c)``: Euler steps of ``d_nu`` from x0 ~ N(0, I) -> (B, m).

        ``temperature`` < 1 draws x0 ~ N(0, temperature^2 I): samples nearer the modes, less
        diverse (1 is the paper's sampler).
        """
        B = cond.shape[0]
        m = self.z_mean.shape[0]
        if x0 is None:
            x0 = temperature * torch.randn(B, m, generator=generator, dtype=cond.dtype, device=cond.device)
        x = x0
        n = int(round(1.0 / d_nu))
        for i in range(n):
            nu = torch.full((B,), i / n, dtype=cond.dtype, device=cond.device)
            x = x + self.velocity(nu, cond, x) / n
        return x * self.z_std + self.z_mean


# --------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------
def joint_range(robot: RobotDescription) -> tuple[torch.Tensor, torch.Tensor]:
    """The decoders' squash range of ``robot``: its safety-margined joint range
    (``throw_task.solver_limits``), ``(q_min, q_max)``, each (D,) float32 [rad]."""
    lim = tt.solver_limits(robot)
    return torch.tensor(lim.q_min, dtype=torch.float32), torch.tensor(lim.q_max, dtype=torch.float32)


class DMMP(nn.Module):
    """Encoder, decoder and latent flow of one DMMP model (conditioned on tau = (r, h)) for ``robot``.

    ``model.robot`` is the :class:`robot.RobotDescription` it was built for (a plain attribute,
    not a buffer): checkpoints record its name and fingerprint, and ``checkpoint_io`` sets it
    from the record when loading.
    """

    def __init__(self, cfg: DMMPConfig, robot: RobotDescription) -> None:
        super().__init__()
        q_min, q_max = joint_range(robot)
        self.cfg = cfg
        self.robot = robot
        self.encoder = Encoder(cfg, robot.dof)
        self.decoder = Decoder(cfg, q_min, q_max)
        self.flow = LatentFlow(cfg.latent_dim, 2, cfg.flow_width, cfg.flow_depth)

    @staticmethod
    def condition(tau: torch.Tensor) -> torch.Tensor:
        """The flow's condition for targets ``tau: (B, 3)`` at theta = 0: (r, h), (B, 2)."""
        r = torch.linalg.vector_norm(tau[:, :2], dim=-1)
        return torch.stack([r, tau[:, 2]], -1)
