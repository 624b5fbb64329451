"""dmmp.py: decoder derivatives against autograd and finite differences, the basis cache,
flow matching on a known conditional distribution, and the checkpoint format with the robot it
records (old checkpoints are the Panda's; another robot's is refused, naming both)."""

import copy
import os
import math

import pytest
import torch

import checkpoint_io

import dmmp
import robots
import throw_task as tt

TINY = dmmp.DMMPConfig(latent_dim=4, n_bases=8, width=32, depth=2, time_width=16, encoder_points=10,
                       flow_width=32, flow_depth=2)


@pytest.fixture()
def model():
    torch.manual_seed(0)
    return dmmp.DMMP(TINY, robots.PANDA).double()


def test_decoder_time_derivatives_equal_autograd(model):
    z = torch.randn(1, TINY.latent_dim, dtype=torch.float64)
    t = torch.linspace(0.2, 4.8, 9, dtype=torch.float64).requires_grad_(True)
    d = model.decoder(z, t)
    for j in range(7):
        (dq,) = torch.autograd.grad(d.q[0, :, j].sum(), t, create_graph=True)
        (ddq,) = torch.autograd.grad(dq.sum(), t, create_graph=True)
        (dddq,) = torch.autograd.grad(ddq.sum(), t, create_graph=True)
        torch.testing.assert_close(d.dq[0, :, j], dq)
        torch.testing.assert_close(d.ddq[0, :, j], ddq)
        torch.testing.assert_close(d.dddq[0, :, j], dddq)


def test_decoder_time_derivatives_equal_central_differences(model):
    z = torch.randn(3, TINY.latent_dim, dtype=torch.float64)
    t = torch.linspace(0.1, 4.9, 11, dtype=torch.float64)
    h = 1e-5
    with torch.no_grad():
        d, plus, minus = model.decoder(z, t), model.decoder(z, t + h), model.decoder(z, t - h)
    for lower, higher in (("q", "dq"), ("dq", "ddq"), ("ddq", "dddq")):
        fd = (getattr(plus, lower) - getattr(minus, lower)) / (2 * h)
        assert (fd - getattr(d, higher)).abs().max() < 1e-6 * (1 + getattr(d, higher).abs().max())



def test_the_squash_written_in_place_has_the_gradients_of_its_finite_differences():
    """Training backpropagates through the squash's in-place multiply-adds (dmmp._squash): gradcheck
    against finite differences, every derivative order, float64."""
    g = torch.Generator().manual_seed(2)
    u = [torch.randn(2, 3, 7, dtype=torch.float64, generator=g).requires_grad_(True) for _ in range(4)]
    mid = torch.randn(7, dtype=torch.float64, generator=g)
    half = torch.rand(7, dtype=torch.float64, generator=g).requires_grad_(True)
    for order in range(1, 5):
        squashed = lambda h, *x: tuple(dmmp._squash(list(x), mid, h))  # noqa: E731
        assert torch.autograd.gradcheck(squashed, (half, *u[:order]))


def test_cached_basis_decode_equals_network_decode(model):
    t = torch.linspace(0, 5, 101, dtype=torch.float64)
    cache = dmmp.BasisCache(model.decoder, t)
    z = torch.randn(6, TINY.latent_dim, dtype=torch.float64)
    with torch.no_grad():
        a, b = model.decoder(z, t), cache.decode(model.decoder, z)
    for name in ("q", "dq", "ddq", "dddq", "eta"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name))


def test_decoding_each_trajectory_at_its_own_times_equals_the_network_at_those_times(model):
    """at_times contracts psi with the basis network's last layer first; the decoder's forward
    (the whole basis at shared times, then psi) of each trajectory alone is the independent answer,
    and so are the parameter gradients TMO takes through it."""
    z = torch.randn(5, TINY.latent_dim, dtype=torch.float64)
    t = torch.rand(5, 6, dtype=torch.float64) * TINY.horizon
    d = model.decoder.at_times(z, t)
    for b in range(5):
        ref = model.decoder(z[b:b + 1], t[b])
        for name in ("q", "dq", "ddq", "dddq"):
            torch.testing.assert_close(getattr(d, name)[b], getattr(ref, name)[0], rtol=1e-12, atol=1e-12)
    params = [p for n, p in model.decoder.named_parameters() if not n.startswith("eta_head")]
    grads = torch.autograd.grad((d.q ** 2).sum() + (d.dddq ** 2).sum(), params)
    refs = [model.decoder(z[b:b + 1], t[b]) for b in range(5)]
    ref_grads = torch.autograd.grad(sum((r.q ** 2).sum() + (r.dddq ** 2).sum() for r in refs), params)
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-10)


def test_decoder_stays_inside_joint_limits_and_horizon_by_construction(model):
    z = 50 * torch.randn(64, TINY.latent_dim, dtype=torch.float64)
    with torch.no_grad():
        d = model.decoder(z, torch.linspace(0, 5, 51, dtype=torch.float64), order=0)
    lim = tt.solver_limits(robots.PANDA)
    assert bool((d.q >= torch.tensor(lim.q_min, dtype=torch.float64) - 1e-6).all())  # float32 buffers
    assert bool((d.q <= torch.tensor(lim.q_max, dtype=torch.float64) + 1e-6).all())
    assert bool(((d.eta >= 0.2 - 1e-9) & (d.eta <= 4.8 + 1e-9)).all())
    assert d.dq is None  # not asked for


def test_untrained_decoder_is_at_rest_at_both_ends_for_any_latent(model):
    z = 5 * torch.randn(256, TINY.latent_dim, dtype=torch.float64)  # far outside any training latent
    with torch.no_grad():
        d = model.decoder(z, torch.tensor([0.0, TINY.horizon], dtype=torch.float64))
        moving = model.decoder(z, torch.tensor([1.0, 2.5], dtype=torch.float64))
    assert float(d.dq.abs().max()) < 1e-12 and float(d.ddq.abs().max()) < 1e-12
    assert float(moving.dq.abs().max()) > 1e-2  # the construction stops the ends only
    assert float(d.dddq.abs().max()) > 0  # the end jerk is kept: a rest-to-rest start is smooth


def test_shipped_model_is_at_rest_at_both_ends_over_1000_random_latents():
    from conftest import CHECKPOINT

    shipped, _ = checkpoint_io.load_checkpoint(CHECKPOINT)
    g = torch.Generator().manual_seed(0)
    flow = shipped.flow
    # latents spread twice as wide as the training latents, and the flow's own samples
    z = torch.cat([flow.z_mean + 2 * flow.z_std * torch.randn(500, flow.z_mean.shape[0], generator=g),
                   flow.sample(_task_conditions(500, g), generator=g)])
    ends = torch.tensor([0.0, shipped.cfg.horizon])
    with torch.no_grad():
        # what the planner checks (the float32 basis cache) and what the robot is sent (float64)
        cached = dmmp.BasisCache(shipped.decoder, ends).decode(shipped.decoder, z)
        d = copy.deepcopy(shipped.decoder).double()(z.double(), ends.double())
        moving = shipped.decoder(z, torch.tensor([1.5]))
    assert z.shape[0] == 1000
    for x in (cached, d):
        assert float(x.dq.abs().max()) < 1e-5 and float(x.ddq.abs().max()) < 1e-5
    assert float(moving.dq.abs().max()) > 0.1  # a real throw in between
    lim = tt.solver_limits(shipped.robot)
    assert bool((d.dddq.abs() <= torch.tensor(lim.dddq_max)).all())  # the end jerk stays within limits


def _task_conditions(n: int, g: torch.Generator) -> torch.Tensor:
    """Flow conditions (r, h) uniform over the task space: (n, 2)."""
    space = tt.TaskSpace()
    u = torch.rand(n, 2, generator=g)
    return torch.stack([space.r_min + (space.r_max - space.r_min) * u[:, 0],
                        space.h_min + (space.h_max - space.h_min) * u[:, 1]], 1)


def test_rest_correction_changes_nothing_outside_its_windows_nor_end_positions_or_jerks(model):
    dec = model.decoder
    T, win = TINY.horizon, TINY.rest_window
    t = torch.linspace(0.0, T, 501, dtype=torch.float64)
    with torch.no_grad():
        corrected = dec.basis(t)
        raw = [x.reshape(t.shape[0], TINY.n_bases, 7) * (2 / T) ** k
               for k, x in enumerate(dec.basis_net(2 * t / T - 1, 3))]
    outside = (t >= win) & (t <= T - win)
    ends = torch.tensor([0, t.shape[0] - 1])
    for k in range(4):
        torch.testing.assert_close(corrected[k][outside], raw[k][outside], rtol=0, atol=1e-12)
    for k in (0, 3):  # value and jerk at both ends are the network's own
        torch.testing.assert_close(corrected[k][ends], raw[k][ends], rtol=0, atol=1e-10)
    for k in (1, 2):
        assert float(corrected[k][ends].abs().max()) < 1e-12
        assert float(raw[k][ends].abs().max()) > 1e-3  # the network alone is not at rest


def test_rest_correction_derivatives_equal_central_differences_across_the_window_edges(model):
    z = torch.randn(2, TINY.latent_dim, dtype=torch.float64)
    t = torch.tensor([0.0, 0.01, 0.2, 0.49, 0.5, 0.51, 4.49, 4.5, 4.51, 4.99, 5.0], dtype=torch.float64)
    h = 1e-6  # the window is C^3: its 4th derivative steps at the window's edge, so the jerk's
    # central difference errs by O(h) there
    with torch.no_grad():
        d, plus, minus = model.decoder(z, t), model.decoder(z, t + h), model.decoder(z, t - h)
    for lower, higher in (("q", "dq"), ("dq", "ddq"), ("ddq", "dddq")):
        fd = (getattr(plus, lower) - getattr(minus, lower)) / (2 * h)
        # at t = 0 and T the difference reaches past the horizon, where the window's clamp ends
        assert (fd - getattr(d, higher))[:, 1:-1].abs().max() < 1e-4 * (1 + getattr(d, higher).abs().max())


def test_rest_window_outside_the_horizon_is_refused():
    for window in (0.0, -0.1, 2.5, 3.0):
        with pytest.raises(ValueError, match="rest_window"):
            dmmp.DMMPConfig(rest_window=window)


def test_reconstruction_weight_peaks_at_the_release():
    t = torch.linspace(0, 5, 501)
    c = dmmp.reconstruction_weight(t, torch.tensor([2.0]))
    assert float(c.max()) == pytest.approx(1.0) and float(t[c.argmax()]) == pytest.approx(2.0)
    assert float(c[0, 300]) == pytest.approx(math.exp(-4.0), rel=1e-5)  # one second later


def test_the_release_time_term_of_the_reconstruction_is_weighed_by_eta_weight():
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 5, 101)
    q_hat, q = torch.randn(3, 101, 7, generator=g), torch.randn(3, 101, 7, generator=g)
    eta_hat, eta = torch.tensor([1.9, 2.4, 2.0]), torch.tensor([2.0, 2.0, 2.1])
    base = dmmp.reconstruction_loss(q_hat, eta_hat, q, eta, t, floor=0.1, eta_weight=0.0)
    for w in (1.0, 100.0):
        got = dmmp.reconstruction_loss(q_hat, eta_hat, q, eta, t, floor=0.1, eta_weight=w)
        assert float(got - base) == pytest.approx(w * (0.01 + 0.16 + 0.01) / 3, rel=1e-5)
    # the default is eq. (3)'s weight of 1
    default = dmmp.reconstruction_loss(q_hat, eta_hat, q, eta, t, floor=0.1)
    assert float(default - base) == pytest.approx(0.06, rel=1e-5)


@pytest.mark.slow
def test_flow_matching_learns_a_two_mode_conditional_distribution():
    # p(x | c): two equally likely modes at (+-(1 + c), c), std 0.1, for c in [0, 1].
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    n = 4096
    c = torch.rand(n, 1, generator=g)
    sign = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)
    x = torch.stack([sign * (1 + c[:, 0]), c[:, 0]], 1) + 0.1 * torch.randn(n, 2, generator=g)
    flow = dmmp.LatentFlow(2, 1, width=128, depth=3)
    flow.fit_normalisation(x, c)
    opt = torch.optim.Adam(flow.parameters(), lr=2e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 2000)
    for _ in range(2000):
        idx = torch.randint(0, n, (256,), generator=g)
        loss = flow.loss(x[idx], c[idx], generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    for cond in (0.2, 0.8):
        with torch.no_grad():
            s = flow.sample(torch.full((2000, 1), cond), generator=g)
        right = (s[:, 0] - (1 + cond)).abs() < 0.35
        left = (s[:, 0] + (1 + cond)).abs() < 0.35
        assert 0.35 < float(right.float().mean()) < 0.65  # both modes, about equally
        # (a single Gaussian of the same spread would put about a quarter there)
        assert float((left | right).float().mean()) > 0.85
        assert float(s[left | right, 1].mean()) == pytest.approx(cond, abs=0.1)
        assert float(s[right, 0].mean()) == pytest.approx(1 + cond, abs=0.1)


def test_checkpoint_round_trips_and_rejects_other_versions_and_corrupt_files(model, tmp_path):
    path = tmp_path / "model.pt"
    model = model.float()
    checkpoint_io.save_checkpoint(path, model, stage="fit")
    again, blob = checkpoint_io.load_checkpoint(path)
    assert blob["stage"] == "fit" and again.cfg == TINY and again.robot == robots.PANDA
    for (k, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
        torch.testing.assert_close(a, b, msg=k)
    blob["format_version"] = 0
    torch.save(blob, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="format version 0"):
        checkpoint_io.load_checkpoint(tmp_path / "old.pt")
    (tmp_path / "bad.pt").write_bytes(path.read_bytes()[:500])
    with pytest.raises(ValueError, match="not a readable DMMP checkpoint") as err:
        checkpoint_io.load_checkpoint(tmp_path / "bad.pt")
    assert "bad.pt" in str(err.value) and "python train.py" in str(err.value)
    pickled = {"format": checkpoint_io.CHECKPOINT_FORMAT, "config": dmmp.DMMPConfig()}
    torch.save(pickled, tmp_path / "pickled.pt")
    with pytest.raises(ValueError, match="safe load refuses") as err:  # a dataclass needs unpickling
        checkpoint_io.load_checkpoint(tmp_path / "pickled.pt")
    assert "weights_only" not in str(err.value)
    with pytest.raises(FileNotFoundError, match="python train.py"):
        checkpoint_io.load_checkpoint(tmp_path / "missing.pt")


def test_weights_saved_under_the_old_basis_name_load_into_basis_net(model):
    # Checkpoints written before the time basis was renamed hold it as decoder.theta.*.
    new = model.state_dict()
    old = {k.replace("decoder.basis_net.", "decoder.theta."): v for k, v in new.items()}
    assert any(k.startswith("decoder.theta.") for k in old) and not any("basis_net" in k for k in old)
    again = dmmp.DMMP(TINY, robots.PANDA).double()
    again.load_state_dict(old)  # strict: a missing or unexpected key fails
    assert list(again.state_dict()) == list(new)
    for k, v in again.state_dict().items():
        assert torch.equal(v, new[k]), k
    z, t = torch.randn(2, TINY.latent_dim, dtype=torch.float64), torch.linspace(0, 5, 11, dtype=torch.float64)
    with torch.no_grad():
        a, b = model.decoder(z, t), again.decoder(z, t)
    for name in ("eta", "q", "dq", "ddq", "dddq"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_a_checkpoint_saved_before_the_basis_rename_loads():
    from conftest import ROOT

    # the shipped pre-TMO model was saved under the old name of the time basis
    path = os.path.join(ROOT, "checkpoints", "dmmp_flow.pt")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    old = [k for k in blob["state_dict"] if k.startswith("decoder.theta.")]
    assert old, "the shipped checkpoint was re-saved; this test guards the old key names"
    shipped = dmmp.DMMP(dmmp.DMMPConfig(**blob["config"]), robots.PANDA)
    shipped.load_state_dict(blob["state_dict"])
    for k in old:
        assert torch.equal(shipped.state_dict()[k.replace("decoder.theta.", "decoder.basis_net.")],
                           blob["state_dict"][k]), k


def test_cached_basis_decodes_a_slice_or_chosen_rows_like_the_whole_grid(model):
    t = torch.linspace(0, 5, 101, dtype=torch.float64)
    cache = dmmp.BasisCache(model.decoder, t)
    z = torch.randn(3, TINY.latent_dim, dtype=torch.float64)
    rows = torch.tensor([0, 7, 50, 100])
    with torch.no_grad():
        whole = cache.decode(model.decoder, z)
        tail = cache.decode(model.decoder, z, rows=slice(40, None))
        some = cache.decode(model.decoder, z, rows=rows)
    for name in ("q", "dq", "ddq", "dddq"):
        torch.testing.assert_close(getattr(tail, name), getattr(whole, name)[:, 40:])
        torch.testing.assert_close(getattr(some, name), getattr(whole, name)[:, rows])


def test_a_grid_joined_with_another_caches_rows_decodes_as_the_network_at_both_sets_of_times(model):
    """``BasisCache.decode_joined``: one latent on a coarse grid followed by a fine grid's rows 200..220
    (the rejection check's grid and the 1 kHz samples about a release), against the network at those
    very times; and against the two caches decoded apart, to rounding."""
    coarse = dmmp.BasisCache(model.decoder, torch.linspace(0, 5, 101, dtype=torch.float64))
    fine = dmmp.BasisCache(model.decoder, torch.linspace(0, 5, 5001, dtype=torch.float64))
    z = torch.randn(1, TINY.latent_dim, dtype=torch.float64)
    with torch.no_grad():
        joined = coarse.decode_joined(fine, model.decoder, z, slice(200, 221))
        apart = (coarse.decode(model.decoder, z), fine.decode(model.decoder, z, rows=slice(200, 221)))
        t = torch.cat([coarse.t, fine.t[200:221]])
        direct = model.decoder(z, t)
    assert joined.q.shape == (1, 122, model.decoder.dof)
    for name in ("q", "dq", "ddq", "dddq"):
        got = getattr(joined, name)
        both = torch.cat([getattr(x, name) for x in apart], 1)
        torch.testing.assert_close(got, both, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(got, getattr(direct, name), rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="one latent"):
        coarse.decode_joined(fine, model.decoder, torch.cat([z, z]), slice(0, 3))


def _quintic_hermite(s, h, f0, df0, d2f0, f1, df1, d2f1):
    """The quintic Hermite interpolant at ``s`` in [0, 1] of a step ``h``, written out term by term:
    the reference that ``dmmp.hermite_pair``'s weights are checked against."""
    s2 = s * s
    s3 = s2 * s
    s4, s5 = s3 * s, s3 * s2
    return ((1 - 10 * s3 + 15 * s4 - 6 * s5) * f0 + (s - 6 * s3 + 8 * s4 - 3 * s5) * h * df0
            + (0.5 * s2 - 1.5 * s3 + 1.5 * s4 - 0.5 * s5) * h * h * d2f0
            + (10 * s3 - 15 * s4 + 6 * s5) * f1 + (-4 * s3 + 7 * s4 - 3 * s5) * h * df1
            + (0.5 * s3 - s4 + 0.5 * s5) * h * h * d2f1)


def test_decoding_between_cached_samples_matches_the_network_at_those_times(model):
    """decode_between_rows (the rejection check's release state) against the decoder evaluated
    at the very times, float64, on a 1 kHz grid; and the interpolant is exact for a quintic."""
    cache = dmmp.BasisCache(model.decoder, torch.linspace(0, 5, 5001, dtype=torch.float64))
    z = torch.randn(40, TINY.latent_dim, dtype=torch.float64)
    t = torch.rand(40, dtype=torch.float64) * 4.0 + 0.5
    with torch.no_grad():
        q, dq = dmmp.decode_between_rows(cache, model.decoder, z, t)
        exact = model.decoder.at_times(z, t[:, None], order=1)
    torch.testing.assert_close(q, exact.q[:, 0], rtol=0, atol=1e-11)
    torch.testing.assert_close(dq, exact.dq[:, 0], rtol=0, atol=1e-8)
    # the planner's own case: a float32 network and cache, releases near both ends of the grid too
    m32 = copy.deepcopy(model).float()
    cache32 = dmmp.BasisCache(m32.decoder, torch.linspace(0, 5, 5001))
    t32 = torch.cat([t.float(), torch.tensor([0.0004, 4.9996])])
    z32 = torch.cat([z.float(), z[:2].float()])
    with torch.no_grad():
        q32, dq32 = dmmp.decode_between_rows(cache32, m32.decoder, z32, t32)
        exact32 = model.decoder.at_times(z32.double(), t32.double()[:, None], order=1)  # float64
    torch.testing.assert_close(q32.double(), exact32.q[:, 0], rtol=0, atol=1e-5)
    torch.testing.assert_close(dq32.double(), exact32.dq[:, 0], rtol=0, atol=1e-4)
    c = torch.randn(6, dtype=torch.float64)
    f = [lambda x, k=k: sum(c[i] * math.perm(i, k) * x ** (i - k) for i in range(k, 6)) for k in range(3)]
    h, x0, s = 0.3, 0.7, torch.tensor([[0.0], [0.25], [0.8], [1.0]], dtype=torch.float64)
    got = _quintic_hermite(s, h, f[0](x0), f[1](x0), f[2](x0), f[0](x0 + h), f[1](x0 + h), f[2](x0 + h))
    torch.testing.assert_close(got, f[0](x0 + h * s), rtol=0, atol=1e-12)
    # and the pair of interpolants from one set of weights: f and its derivative, exact for a quintic
    # and a quartic, and equal to the interpolant written out term by term
    g = [lambda x, k=k: f[k](x) if k < 3 else sum(c[i] * math.perm(i, 3) * x ** (i - 3) for i in range(3, 6))
         for k in range(4)]
    at = tuple(torch.full((4, 1), float(g[k](x0)), dtype=torch.float64) for k in range(4))
    nxt = tuple(torch.full((4, 1), float(g[k](x0 + h)), dtype=torch.float64) for k in range(4))
    val, der = dmmp.hermite_pair(s[:, 0], h, at, nxt)
    torch.testing.assert_close(val, f[0](x0 + h * s), rtol=0, atol=1e-12)
    torch.testing.assert_close(val, _quintic_hermite(s, h, *at[:3], *nxt[:3]), rtol=0, atol=1e-14)
    torch.testing.assert_close(der, f[1](x0 + h * s), rtol=0, atol=1e-11)


# ------------------------------------------------------------------------------- the robot of a model
def test_a_model_is_sized_and_squashed_for_the_robot_it_is_built_for():
    torch.manual_seed(0)
    model = dmmp.DMMP(TINY, robots.FR3).double()
    assert model.robot is robots.FR3
    lim = tt.solver_limits(robots.FR3)  # the FR3's margined ranges, e.g. joint 6 in [0.5609, 4.5005] rad
    lo, hi = torch.tensor(lim.q_min), torch.tensor(lim.q_max)  # float32, as the squash buffers
    torch.testing.assert_close(model.decoder.q_mid, (0.5 * (hi + lo)).double())
    torch.testing.assert_close(model.decoder.q_half, (0.5 * (hi - lo)).double())
    z = 50 * torch.randn(64, TINY.latent_dim, dtype=torch.float64)
    with torch.no_grad():
        d = model.decoder(z, torch.linspace(0, 5, 51, dtype=torch.float64), order=0)
    assert bool((d.q[..., 5] >= lim.q_min[5] - 1e-6).all())  # never below 0.5609 rad, where the Panda's goes


def test_a_checkpoint_records_its_robot_and_is_refused_for_another_naming_both(tmp_path):
    for description in (robots.PANDA, robots.FR3):
        torch.manual_seed(0)
        path = tmp_path / f"{description.name}.pt"
        checkpoint_io.save_checkpoint(path, dmmp.DMMP(TINY, description), stage="fit")
        blob = torch.load(path, map_location="cpu", weights_only=True)
        assert blob["robot"] == {"name": description.name, "fingerprint": description.fingerprint()}
        model, _ = checkpoint_io.load_checkpoint(path)  # the recorded robot, by name
        assert model.robot == description
        same, _ = checkpoint_io.load_checkpoint(path, description)
        assert same.robot == description
    with pytest.raises(ValueError, match=r"panda\.pt was trained for the panda; asked to plan for the fr3"):
        checkpoint_io.load_checkpoint(tmp_path / "panda.pt", robots.FR3)
    with pytest.raises(ValueError, match=r"fr3\.pt was trained for the fr3; asked to plan for the panda"):
        checkpoint_io.load_checkpoint(tmp_path / "fr3.pt", robots.PANDA)


def test_a_checkpoint_of_an_earlier_version_of_the_description_loads_with_a_note(tmp_path):
    path = tmp_path / "model.pt"
    checkpoint_io.save_checkpoint(path, dmmp.DMMP(TINY, robots.PANDA), stage="fit")
    edited = robots.PANDA.with_limits(ddq_max=(10.0,) * 7)  # a limit changed since the training
    model, blob = checkpoint_io.load_checkpoint(path, edited)
    assert model.robot == edited  # the current description is used
    assert robots.PANDA.fingerprint() in blob["robot_note"] and edited.fingerprint() in blob["robot_note"]
    _, plain = checkpoint_io.load_checkpoint(path)
    assert "robot_note" not in plain


@pytest.mark.parametrize("name", ["dmmp.pt", "dmmp_flow.pt", "dmmp_tmo.pt"])
def test_a_shipped_checkpoint_that_records_no_robot_loads_as_the_pandas(name):
    from conftest import ROOT

    path = os.path.join(ROOT, "checkpoints", name)
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert "robot" not in raw  # saved before checkpoints recorded their robot
    model, blob = checkpoint_io.load_checkpoint(path)
    assert model.robot is robots.PANDA and "robot_note" not in blob
    for k, v in model.state_dict().items():  # its numbers, unchanged
        saved = raw["state_dict"].get(k, raw["state_dict"].get(k.replace("basis_net.", "theta.")))
        assert torch.equal(v, saved), k
    with pytest.raises(ValueError, match=f"{name} was trained for the panda; asked to plan for the fr3"):
        checkpoint_io.load_checkpoint(path, robots.FR3)


def test_the_landing_error_is_the_ball_released_by_the_arm_it_is_given():
    """Decoder.landing_error of the shipped model's flow samples against FK, the Jacobian and the
    closed-form descent of conftest (which also asserts that each ball comes down through h)."""
    from conftest import CHECKPOINT, independent_landing_error

    shipped, _ = checkpoint_io.load_checkpoint(CHECKPOINT)
    tau = torch.tensor([1.5, 0.0, 0.1])
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        z = shipped.flow.sample(dmmp.DMMP.condition(tau[None]).expand(8, 2), generator=g).double()
        decoder = copy.deepcopy(shipped.decoder).double()
        eta = decoder.release_time(z)
        err, crosses = decoder.landing_error(z, eta, tau.double(), shipped.robot.model)
        d = decoder.at_times(z, eta[:, None], order=1)
    assert bool(crosses.all())
    want = [independent_landing_error(d.q[i, 0].numpy(), d.dq[i, 0].numpy(), tau.double().numpy())
            for i in range(8)]
    torch.testing.assert_close(err, torch.tensor(want, dtype=torch.float64), rtol=0, atol=1e-9)


def _rough_basis_model(seed: int) -> tuple:
    """A small float64 model whose time basis has large random weights (derivatives of every size),
    and a 2,001-point grid over its horizon: ``(model, t (2001,) [s])``."""
    model = dmmp.DMMP(dmmp.DMMPConfig(latent_dim=8, n_bases=12, width=32, depth=2, time_width=24),
                      robots.PANDA).double()
    torch.manual_seed(seed)
    for p in model.decoder.basis_net.parameters():
        p.data.normal_(0.0, 0.5)
    return model, torch.linspace(0.0, model.cfg.horizon, 2001, dtype=torch.float64)


def test_factored_basis_cache_equals_the_basis_cache_and_the_decoder_in_float64():
    """The 1 kHz float64 cache held as the basis network's last hidden layer gives the same q and its
    three derivatives as the full basis (N_b, L D) and as the decoder evaluated directly, on the whole
    grid, on a slice and at scattered rows, for one latent and for several."""
    model, t = _rough_basis_model(seed=0)
    full, factored = dmmp.BasisCache(model.decoder, t), dmmp.FactoredBasisCache(model.decoder, t)
    z = torch.randn(3, 8, dtype=torch.float64)
    with torch.no_grad():
        direct = model.decoder(z, t)
        for rows in (None, slice(250, 1800), torch.tensor([0, 17, 999, 2000])):
            for zz in (z[:1], z):
                a = full.decode(model.decoder, zz, rows=rows)
                b = factored.decode(model.decoder, zz, rows=rows)
                for x, y in zip((a.q, a.dq, a.ddq, a.dddq), (b.q, b.dq, b.ddq, b.dddq)):
                    torch.testing.assert_close(y, x, rtol=0, atol=1e-10 * max(1.0, float(x.abs().max())))
                torch.testing.assert_close(b.eta, a.eta, rtol=0, atol=0)
        b = factored.decode(model.decoder, z)
        for x, y in zip((direct.q, direct.dq, direct.ddq, direct.dddq), (b.q, b.dq, b.ddq, b.dddq)):
            torch.testing.assert_close(y, x, rtol=0, atol=1e-10 * max(1.0, float(x.abs().max())))
        assert factored.decode(model.decoder, z[:1], order=1).ddq is None
        for empty in (slice(7, 7), torch.zeros(0, dtype=torch.long)):  # no rows: empty, as the full cache
            for zz in (z[:1], z):
                assert factored.decode(model.decoder, zz, rows=empty).q.shape == \
                    full.decode(model.decoder, zz, rows=empty).q.shape == (zz.shape[0], 0, 7)
    assert factored.features.numel() < full.matrices[0].numel() * 4  # less to read than the full basis


def test_float32_derivatives_are_summed_in_float64_exactly_on_the_rows_asked_and_at_rest():
    """FactoredBasisCache.decode(derivatives32=True): on a slice that starts inside the grid, the rows of
    ``float64_rows`` (overlapping spans, one sticking out of the slice, one outside it) and the grid's
    ends carry the float64 sums; every other row the float32 ones, for every order asked."""
    model, t = _rough_basis_model(seed=1)
    cache = dmmp.FactoredBasisCache(model.decoder, t)
    z = torch.randn(1, 8, dtype=torch.float64)
    spans = ((400, 420), (410, 430), (295, 305), (1900, 1950))
    with torch.no_grad():
        for rows, order in ((slice(300, 1200), 3), (slice(300, 1200), 2), (slice(0, 2001), 3)):
            start, stop, _ = rows.indices(2001)
            exact = cache.decode(model.decoder, z, order=order, rows=rows)
            mixed = cache.decode(model.decoder, z, order=order, rows=rows, derivatives32=True,
                                 float64_rows=spans)
            in64 = torch.zeros(2001, dtype=torch.bool)
            for a, b in ((0, 1), (2000, 2001), *spans):
                in64[a:b] = True
            in64 = in64[start:stop]
            torch.testing.assert_close(mixed.q, exact.q, rtol=0, atol=1e-15)
            for k, (x, y) in enumerate(zip((exact.dq, exact.ddq, exact.dddq)[:order],
                                           (mixed.dq, mixed.ddq, mixed.dddq)[:order])):
                scale = float(x.abs().max())
                # float64 sums where asked (to the products' rounding), float32 ones elsewhere
                assert float((y[0, in64] - x[0, in64]).abs().max()) < 1e-13 * scale, (rows, k)
                off = (y[0, ~in64] - x[0, ~in64]).abs().max()
                assert 1e-12 * scale < float(off) < 1e-5 * scale, (rows, k)
            assert (mixed.dddq is None) == (order < 3)


def test_the_shipped_fr3_model_releases_its_training_throws_when_and_where_they_were_released():
    """The fit's shortcut (docs/NOTES.md section 28): with eq. (3)'s release-time weight of 1 beside
    the landing loss, every decoded release time sat at one value, from one pose, and the FR3's
    reach edge had no throw. Its model is trained with FitConfig.eta_weight = 100 now. Measured on
    the shipped model (step 4c continued with the tail term, TMO's release-time weight 300):
    |eta_hat - eta| median 0.026 s (0.614 before), spread 0.57 of the data's (0.17), release
    position 0.34 m off (0.58): TMO moves the releases, less than the shortcut did (after step 4c
    alone: 0.025 s, 0.39, 0.29 m; docs/NOTES.md section 39)."""
    import trajopt
    import train_loop
    from conftest import ROOT

    model, blob = checkpoint_io.load_checkpoint(os.path.join(ROOT, "checkpoints", "dmmp_fr3.pt"))
    assert blob["extra"]["fit"]["eta_weight"] == 100.0
    data = trajopt.ThrowDataset.load(os.path.join(ROOT, "data", "throws_fr3.pt"))
    ds = train_loop.dataset_states(data, model.cfg.encoder_points, "cpu")
    with torch.no_grad():
        z = model.encoder(ds.q, ds.eta)
        eta_hat = model.decoder.release_time(z)
        q_hat, dq_hat = dmmp.decode_between_rows(dmmp.BasisCache(model.decoder, torch.linspace(0, 5, 5001)),
                                                 model.decoder, z, eta_hat)
    gap = (eta_hat - data.eta).abs()
    assert float(gap.median()) < 0.05 and float(eta_hat.std()) > 0.35 * float(data.eta.std())
    # the release pose: the TCP's height and reach from the base axis, against the data's own
    p_hat, _ = tt.release_state(q_hat, dq_hat, model.robot.model)
    p, _ = tt.release_state(*trajopt.release(data.params, data.curve), model.robot.model)
    assert float((p_hat - p).norm(dim=-1).median()) < 0.4


def test_an_mlp_without_gradients_runs_onednns_fused_layers_and_agrees_with_its_float64_sums(monkeypatch):
    """Under no_grad / inference_mode a float32 GeluMLP runs each layer as one oneDNN linear with its
    GELU fused; with gradients it is nn.Sequential's forward. Both agree with the same layers summed
    in float64 to float32 rounding, and the gradients flow where they are asked for."""
    torch.manual_seed(0)
    net = dmmp.mlp(35, 32, 256, 4)
    calls = []
    fused = torch.ops.mkldnn._linear_pointwise
    monkeypatch.setattr(torch.ops.mkldnn, "_linear_pointwise", lambda *a: calls.append(a[3]) or fused(*a))

    def float64_sums(x):
        x = x.double()
        for layer in net:
            x = torch.nn.functional.gelu(x) if isinstance(layer, torch.nn.GELU) else \
                x @ layer.weight.double().T + layer.bias.double()
        return x

    for batch in (1, 100):
        x = torch.randn(batch, 35)
        want = float64_sums(x)
        calls.clear()
        with torch.inference_mode():
            got = net(x)
        assert calls == ["gelu"] * 4 + ["none"]  # the fused path ran, one call a layer
        with torch.no_grad():
            assert torch.equal(net(x), got)
        plain = net(x.requires_grad_())  # gradients asked for: torch's own layers
        assert len(calls) == 10 and plain.requires_grad
        for y in (got, plain):
            torch.testing.assert_close(y.double(), want, rtol=0, atol=1e-5)
        plain.sum().backward()
        assert x.grad is not None and net[0].weight.grad is not None
        net.zero_grad()
    calls.clear()
    with torch.no_grad():
        copy.deepcopy(net).double()(torch.randn(3, 35, dtype=torch.float64))  # float64: torch's own
        assert net(torch.randn(0, 35)).shape == (0, 32)  # empty: torch's own
    assert calls == []


def test_a_gelu_mlps_packed_weights_give_the_unpacked_numbers_bit_for_bit_and_follow_a_changed_weight(
        monkeypatch):
    """The fused path's weights reordered for each batch size: the same numbers bit for bit as the
    weights read as they are (the project's layer widths, batches 1-5,000, 1 and 2 threads); a
    weight changed by an optimiser's step, or by a loaded state dict, is packed again; only the
    last PACKED_BATCHES batch sizes are kept."""
    torch.manual_seed(3)
    threads = torch.get_num_threads()
    nets = [dmmp.mlp(35, 32, 256, 4), dmmp.mlp(3, 700, 128, 2), dmmp.mlp(32, 100, 256, 3)]
    try:
        for n_threads in (1, 2):
            torch.set_num_threads(n_threads)
            for net in nets:
                for batch in (1, 2, 7, 100, 333, 5000):
                    x = torch.randn(batch, net[0].in_features)
                    with torch.no_grad():
                        monkeypatch.setattr(dmmp.GeluMLP, "packed", False)
                        want = net(x)
                        monkeypatch.setattr(dmmp.GeluMLP, "packed", True)
                        assert torch.equal(net(x), want), (net[0].in_features, batch, n_threads)
    finally:
        torch.set_num_threads(threads)
    net, x = nets[0], torch.randn(100, 35)
    assert len(dmmp._PACKED[net]) == dmmp.PACKED_BATCHES  # the last batch sizes only

    def both():
        with torch.no_grad():
            monkeypatch.setattr(dmmp.GeluMLP, "packed", True)
            got = net(x)
            monkeypatch.setattr(dmmp.GeluMLP, "packed", False)
            want = net(x)
            monkeypatch.setattr(dmmp.GeluMLP, "packed", True)
        return got, want

    before, _ = both()
    saved = copy.deepcopy(net.state_dict())
    net(x).square().sum().backward()
    torch.optim.SGD(net.parameters(), lr=0.5).step()
    got, want = both()
    assert torch.equal(got, want) and not torch.equal(got, before)  # packed again after the step
    net.load_state_dict(saved)
    got, want = both()
    assert torch.equal(got, want) and torch.equal(got, before)  # and after the load
    net[0].weight = torch.nn.Parameter(2.0 * net[0].weight.detach())  # a weight replaced
    got, want = both()
    assert torch.equal(got, want) and not torch.equal(got, before)
    with torch.no_grad():
        net[0].weight.data.mul_(0.5)  # torch does not count a change through .data: cleared by hand
    net.clear_packed()
    got, want = both()
    assert torch.equal(got, want) and torch.equal(got, before)
    twin = copy.deepcopy(net)  # a used net copies (no oneDNN tensor rides along) and packs its own
    with torch.no_grad():
        assert torch.equal(twin(x), got) and dmmp._PACKED[twin] is not dmmp._PACKED[net]


def test_a_gelu_mlp_is_only_linear_and_exact_gelu_layers_and_says_so():
    """The fused forward relies on the layers' pattern: anything else is refused, a slice included
    (a slice that ends on a GELU would lose it there)."""
    lin, gelu = torch.nn.Linear(4, 4), torch.nn.GELU()
    for bad in ((lin, torch.nn.ReLU(), lin), (lin, torch.nn.GELU(approximate="tanh"), lin), (lin, gelu)):
        with pytest.raises(ValueError, match="Linear, GELU \\(exact\\), ..., Linear"):
            dmmp.GeluMLP(*bad)
    net = dmmp.mlp(4, 2, 8, 2)
    assert isinstance(net[:3], dmmp.GeluMLP) and isinstance(net[-1], torch.nn.Linear)
    with pytest.raises(ValueError, match="got \\['Linear', 'GELU'\\]"):
        net[:2]


def test_a_gelu_mlp_falls_back_to_torchs_own_layers_where_the_fused_path_would_not_be_them(monkeypatch):
    """fused off, a forward hook on a layer, a layer appended after construction, torch's oneDNN
    switched off: the Sequential's own forward, bit for bit, and the hook fires."""
    torch.manual_seed(1)
    net = dmmp.mlp(6, 3, 16, 2)
    x = torch.randn(5, 6)
    calls = []
    fused = torch.ops.mkldnn._linear_pointwise
    monkeypatch.setattr(torch.ops.mkldnn, "_linear_pointwise", lambda *a: calls.append(1) or fused(*a))

    def plain(m):
        with torch.no_grad():
            return torch.nn.Sequential.forward(m, x)

    with torch.no_grad():
        net(x)
        assert calls, "the fused path did not run: nothing below is a fallback"
        calls.clear()
        monkeypatch.setattr(dmmp.GeluMLP, "fused", False)
        assert torch.equal(net(x), plain(net))
        monkeypatch.setattr(dmmp.GeluMLP, "fused", True)
        seen = []
        want = plain(net)
        hook = net[2].register_forward_hook(lambda *a: seen.append(1))
        assert torch.equal(net(x), want) and seen == [1]  # the hooked layer's own forward ran
        hook.remove()
        with torch.backends.mkldnn.flags(enabled=False):
            assert torch.equal(net(x), plain(net))
        longer = copy.deepcopy(net)
        longer.append(torch.nn.Sigmoid())
        assert torch.equal(longer(x), plain(longer)) and bool((longer(x) > 0).all())
    assert calls == []
