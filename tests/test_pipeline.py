"""`python train.py --quick` end to end, and what its checkpoint plans."""


import dataclasses

import pytest
import torch

import checkpoint_io

from planner import Planner

import dmmp
import throw_task as tt
import train
import trajopt
from conftest import CHECKPOINT, DATA, quick_args


@pytest.mark.slow
def test_quick_pipeline_writes_a_loadable_checkpoint_per_stage(quick_run):
    out, ck = quick_run
    model, blob = checkpoint_io.load_checkpoint(ck)
    assert blob["stage"] == "window" and blob["extra"]["preset"] == "quick"
    for stage in ("fit", "flow", "tmo", "window"):
        assert (out / "stages" / f"{stage}.pt").exists()
        assert (out / "stages" / f"curve_{stage}.csv").exists()
    # The flow's normalisation travelled with the weights.
    std = model.flow.z_std
    assert float(std.min()) > 0 and not torch.allclose(std, torch.ones_like(std))


@pytest.mark.slow
def test_rerun_resumes_from_the_stage_checkpoints(quick_run, capsys):
    out, ck = quick_run
    assert train.main(quick_args(out, ck)) == 0
    text = capsys.readouterr().out
    assert text.count("done before, loaded") == 4


@pytest.mark.slow
def test_a_stage_trained_with_other_settings_is_refused_not_reused(quick_run, capsys):
    out, ck = quick_run
    before = (out / "stages" / "fit.pt").stat().st_mtime
    assert train.main(quick_args(out, ck) + ["--fit-steps", "301"]) == 2
    err = capsys.readouterr().err
    assert "fit.pt was trained with other settings (fit differ" in err and "--out-dir" in err
    assert (out / "stages" / "fit.pt").stat().st_mtime == before  # nothing lost


@pytest.mark.slow
def test_plans_from_the_quick_checkpoint_never_fail_the_dense_check(quick_run):
    _, ck = quick_run
    model, _ = checkpoint_io.load_checkpoint(ck)
    planner = Planner(model)
    lim = tt.solver_limits()
    t = torch.linspace(0, model.cfg.horizon, 5001)
    for tau in (torch.tensor([1.4, 0.0, 0.1]), torch.tensor([1.0, 1.0, 0.2])):
        plan = planner.select(tau, 100, torch.Generator().manual_seed(0))
        assert plan.n_candidates == 100 and plan.n_feasible <= 100
        if plan.feasible:
            d = planner.trajectory(plan.z[plan.chosen:plan.chosen + 1], t, plan.theta)
            C = tt.constraint_vector(d.q, d.dq, d.ddq, d.dddq, lim)
            assert float(C.max()) <= 0
            assert float(plan.error[plan.chosen]) < tt.SUCCESS_TOLERANCE
        else:
            assert plan.chosen is None and plan.z.shape[0] == plan.n_feasible
    with pytest.raises(ValueError, match="outside the task space"):
        planner.select(torch.tensor([3.0, 0.0, 0.1]), 10)


def test_missing_dataset_or_checkpoint_names_the_command(tmp_path, capsys):
    assert train.main(["--quick", "--data", str(tmp_path / "none.pt"), "--out-dir", str(tmp_path)]) == 2
    assert "python train.py collect" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="python train.py"):
        checkpoint_io.load_checkpoint(tmp_path / "none.pt")


@pytest.mark.slow
def test_shipped_checkpoint_plans_a_throw_that_passes_an_independent_dense_check():
    # The quick model rarely has a feasible candidate; the shipped one does for this target.
    from conftest import independent_landing_error

    path = CHECKPOINT
    model, _ = checkpoint_io.load_checkpoint(path)
    planner = Planner(model)
    tau = torch.tensor([1.5, 0.0, 0.1])
    plan = planner.select(tau, 100, torch.Generator().manual_seed(0))
    assert plan.feasible, f"{plan.n_feasible} kept"
    z = plan.z[plan.chosen:plan.chosen + 1]
    d = planner.trajectory(z, torch.linspace(0, model.cfg.horizon, 5001), 0.0)
    assert float(tt.constraint_vector(d.q, d.dq, d.ddq, d.dddq, tt.solver_limits()).max()) <= 0
    with torch.no_grad():
        rel = model.decoder.at_times(z, plan.eta[plan.chosen:plan.chosen + 1, None])
    q_eta, dq_eta = (x[0, 0].double().numpy() for x in (rel.q, rel.dq))
    err = independent_landing_error(q_eta, dq_eta, tau.double().numpy())
    assert err == pytest.approx(float(plan.error[plan.chosen]), abs=1e-3)
    assert err < tt.SUCCESS_TOLERANCE


def test_task_coordinates_span_the_task_space_corners():
    tau = torch.tensor([[1.1, 0.0, 0.0], [0.0, 2.0, 0.3], [1.55 * 0.6, 1.55 * 0.8, 0.15]])
    assert torch.allclose(train.task_coordinates(tau), torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]),
                          atol=1e-6)


def test_shipped_model_latents_carry_the_task_in_their_first_two_coordinates():
    model, blob = checkpoint_io.load_checkpoint(CHECKPOINT)
    assert blob["extra"]["fit"]["task_latent_weight"] > 0
    data = trajopt.ThrowDataset.load(DATA)
    ds = train.dataset_states(data, model.cfg.encoder_points, "cpu")
    with torch.no_grad():
        z = model.encoder(ds.q, ds.eta)
        coords = train.task_coordinates(ds.tau)
        # within a few % of the task range ([-1, 1]); the landing loss of the fit pulls against the
        # task term (median 0.015, max 0.12 here; 0.002 and 0.017 without it)
        err = (z[:, :2] - coords).abs()
        assert float(err.median()) < 0.03 and float(torch.quantile(err, 0.99)) < 0.08
        assert float(err.max()) < 0.15
        # and so do the flow's samples for a target between the grid tasks
        tau_new = torch.tensor([[1.63, 0.0, 0.17]])
        g = torch.Generator().manual_seed(0)
        zs = model.flow.sample(dmmp.DMMP.condition(tau_new).expand(200, 2), generator=g)
        assert float((zs[:, :2] - train.task_coordinates(tau_new)).abs().median()) < 0.05


def test_tmo_weights_grow_geometrically_from_the_configured_to_growth_times_them():
    cfg = train.TMOConfig(steps=1000, task_weight=100.0, constraint_weight=1e4, weight_growth=100.0)
    assert cfg.weights(0) == pytest.approx((100.0, 1e4))
    assert cfg.weights(500) == pytest.approx((1e3, 1e5))  # half-way: sqrt(100) times
    assert cfg.weights(1000) == pytest.approx((1e4, 1e6))
    assert cfg.weights(5000) == pytest.approx((1e4, 1e6))  # clamped past the end (a resumed longer run)
    flat = train.TMOConfig(steps=1000, weight_growth=1.0)
    assert flat.weights(0) == flat.weights(1000) == (flat.task_weight, flat.constraint_weight)


def test_shipped_checkpoint_was_trained_with_the_default_preset():
    """The README's claim that `python train.py` reproduces the shipped model rests on this."""
    import dataclasses

    _, blob = checkpoint_io.load_checkpoint(CHECKPOINT)
    default = train.presets()["default"]
    assert blob["extra"]["preset"] == "default" and blob["stage"] == "window"
    # Settings added after the shipped model was trained go here, with the value that leaves it
    # unchanged (a default that moves off it makes this test fail until the model is retrained).
    added: dict = {"tmo": {"window_weight": 0.0, "window_offsets": (0.005, 0.010), "window_limit": (),
                           "window_reach": 0.9}}
    for stage in ("fit", "flow", "tmo", "window"):
        trained_with = {**added.get(stage, {}), **blob["extra"][stage]}
        assert trained_with == dataclasses.asdict(getattr(default, stage)), stage
    assert blob["config"] == dataclasses.asdict(default.model)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["dmmp", "discrete"])
def test_the_release_loss_brings_autoencoded_landings_closer(kind, dataset, tmp_path):
    """FitConfig.release_weight: the same short fit, with and without the landing loss, for DMMP's
    autoencoder and the baselines' discrete one."""
    import baselines
    import importlib.util
    import os

    from conftest import ROOT

    spec = importlib.util.spec_from_file_location("table1", os.path.join(ROOT, "bench", "table1.py"))
    table1 = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table1)
    data = dataset.rows(torch.nonzero(dataset.task_index < 4).flatten())
    quick = train.presets()["quick"]
    medians = {}
    for weight in (0.0, 100.0):
        torch.manual_seed(0)
        cfg = dataclasses.replace(quick.fit, steps=400, release_weight=weight)
        out = tmp_path / f"w{weight:g}"
        out.mkdir()
        if kind == "dmmp":
            model = dmmp.DMMP(quick.model)
            train.fit_manifold(model, data, cfg, str(out), log=lambda *a, **k: None)
        else:
            model = baselines.DiscreteMMP(train.baseline_config(quick, "mmfp"))
            train.fit_discrete_manifold(model, data, cfg, str(out), log=lambda *a, **k: None)
        medians[weight] = float(table1.autoencoded_landing(model.eval(), data).median())
    assert medians[100.0] < 0.5 * medians[0.0], medians


@pytest.mark.parametrize("flag", ["--release-weight", "--fit-grad-clip"])
def test_a_negative_fit_override_is_refused(flag, capsys):
    assert train.main(["--quick", flag, "-1", "--data", DATA]) == 2
    assert f"{flag} must be >= 0" in capsys.readouterr().err
