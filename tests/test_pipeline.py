"""`python train.py --quick` end to end (the Panda's, and the FR3's on a handful of throws), and what
its checkpoint plans."""


import dataclasses
import os
import shutil

import pytest
import torch

import checkpoint_io
import collect
import dmmp
import robots
import throw_task as tt
import train
import train_config
import trajopt
from conftest import CHECKPOINT, DATA, quick_args

PANDA = robots.PANDA


@pytest.mark.slow
def test_quick_pipeline_writes_a_loadable_checkpoint_per_stage(quick_run):
    out, ck = quick_run
    model, blob = checkpoint_io.load_checkpoint(ck)
    assert blob["stage"] == "window" and blob["extra"]["preset"] == "quick"
    assert blob["robot"] == {"name": "panda", "fingerprint": PANDA.fingerprint()} and model.robot == PANDA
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
    # the last finished stage holds the model: it alone is loaded, nothing is retrained
    assert text.count("done before, loaded") == 1 and "stage window: done before, loaded" in text
    assert text.count("superseded by the finished stage window") == 3 and " s, checkpoint" not in text


@pytest.mark.slow
def test_a_stage_trained_with_other_settings_is_refused_not_reused(quick_run, capsys):
    out, ck = quick_run
    before = (out / "stages" / "fit.pt").stat().st_mtime
    assert train.main(quick_args(out, ck) + ["--fit-steps", "301"]) == 2
    err = capsys.readouterr().err
    # the final stage's record holds every earlier stage's settings: the change is found there
    assert "window.pt was trained with other settings (fit differ" in err and "--out-dir" in err
    assert (out / "stages" / "fit.pt").stat().st_mtime == before  # nothing lost


@pytest.mark.slow
def test_a_stage_file_holding_another_stages_model_is_refused(quick_run, tmp_path, capsys):
    out, ck = quick_run
    stages = tmp_path / "stages"
    stages.mkdir()
    shutil.copy(out / "stages" / "window.pt", stages / "tmo.pt")  # the final model under an earlier name
    assert train.main(quick_args(tmp_path, tmp_path / "x.pt")) == 2
    err = capsys.readouterr().err
    assert "tmo.pt holds the model after stage 'window', not 'tmo'" in err
    assert "copy it in as window.pt" in err
    assert not (tmp_path / "x.pt").exists()


def _independent_keep(model, z: torch.Tensor, t: torch.Tensor, tau: torch.Tensor, tol: float,
                      release_rows: float) -> torch.Tensor:
    """Whether each latent of ``z: (n, m)`` passes rejection sampling, recomputed apart from the planner:
    the network itself (not the planner's basis caches) on the check grid ``t`` and at the 1 kHz samples
    within ``release_rows`` [s] of the one nearest its release, joint 1 turned by the target's azimuth,
    every margined row of the model's robot; its release state from the network at eta, FK and the
    Jacobian, and the ball's descent through h written out (SPEC section 8). (n,) bool."""
    import math

    import numpy as np

    import robot

    lim, arm = tt.solver_limits(model.robot), model.robot.model
    theta = math.atan2(float(tau[1]), float(tau[0]))
    with torch.no_grad():
        d = model.decoder(z, t)
        rows = tt.constraint_vector(tt.rotate_joint1(d.q, theta), d.dq, d.ddq, d.dddq, lim, arm)
        rows_ok = rows.amax((1, 2)) <= 0
        k = round(1e3 * release_rows)
        ms = torch.round(1e3 * d.eta.double())[:, None] + torch.arange(-k, k + 1)
        near = model.decoder.at_times(z, (ms.clamp(0, 1e3 * model.cfg.horizon) / 1e3).to(z.dtype))
        rows = tt.constraint_vector(tt.rotate_joint1(near.q, theta), near.dq, near.ddq, near.dddq, lim, arm)
        rows_ok &= rows.amax((1, 2)) <= 0
        rel = model.decoder.at_times(z, d.eta[:, None], order=1)
    q_eta = tt.rotate_joint1(rel.q[:, 0].double(), theta)
    p = robot.forward_kinematics(q_eta, arm).frame("tcp")[1].numpy()
    v = (robot.jacobian(q_eta, arm, "tcp")[:, :3] @ rel.dq[:, 0].double()[..., None])[..., 0].numpy()
    g, target = 9.81, tau.double().numpy()
    lands = []
    for i in range(z.shape[0]):
        D = v[i, 2] ** 2 + 2 * g * (p[i, 2] - target[2])
        s = (v[i, 2] + math.sqrt(D)) / g if D >= 0 else -1.0
        point = p[i] + v[i] * s - np.array([0.0, 0.0, 0.5 * g * s * s])
        lands.append(D >= 0 and s > 0 and float(np.linalg.norm(point - target)) < tol)
    return rows_ok & torch.tensor(lands)


@pytest.mark.slow
def test_the_planner_keeps_exactly_the_candidates_an_independent_check_keeps(quick_run):
    """True of every outcome, whatever a model's quality: of the 100 latents sampled for each target,
    the planner keeps exactly those that hold every margined row on its check grid and about their
    release, and land within the tolerance (:func:`_independent_keep`), in sampling order; so it
    never keeps one that breaks a limit or misses. The quick model rarely keeps any; the shipped one
    keeps most."""
    from planner import Planner

    _, ck = quick_run
    kept_by = {}
    for name, path in (("quick", ck), ("shipped", CHECKPOINT)):
        model, _ = checkpoint_io.load_checkpoint(path)
        planner = Planner(model)
        kept_by[name] = 0
        for target in ((1.4, 0.0, 0.1), (1.0, 1.0, 0.2), (1.9, 0.0, 0.3)):
            tau = torch.tensor(target)
            z = planner.sample(tau, 100, torch.Generator().manual_seed(0))
            kept = planner.candidates(tau, 100, torch.Generator().manual_seed(0))
            assert kept.n_sampled == 100
            want = _independent_keep(model, z, planner.t, tau, planner.config.success_tol,
                                     planner.config.release_rows)
            assert torch.equal(kept.z, z[want]), (name, len(kept), int(want.sum()))
            kept_by[name] += len(kept)
    assert kept_by["shipped"] > 150  # the comparison was about real candidates too
    with pytest.raises(ValueError, match="outside the task space"):
        planner.select(torch.tensor([3.0, 0.0, 0.1]), 10)


def test_missing_dataset_or_checkpoint_names_the_command(tmp_path, capsys):
    assert train.main(["--quick", "--data", str(tmp_path / "none.pt"), "--out-dir", str(tmp_path)]) == 2
    assert "python train.py collect" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="python train.py"):
        checkpoint_io.load_checkpoint(tmp_path / "none.pt")
    missing = ["--robot", "fr3", "--data", str(tmp_path / "none.pt"), "--out-dir", str(tmp_path)]
    assert train.main(missing) == 2
    assert "python train.py collect --robot fr3" in capsys.readouterr().err


def test_training_the_fr3_on_the_pandas_dataset_is_refused_naming_both(tmp_path, capsys):
    assert train.main(["--robot", "fr3", "--quick", "--data", DATA, "--out-dir", str(tmp_path)]) == 2
    assert "throws.pt holds throws of the panda; asked for the fr3" in capsys.readouterr().err
    assert not os.listdir(tmp_path)  # refused before any stage


def test_an_unknown_robot_is_refused_by_the_command_line(capsys):
    with pytest.raises(SystemExit):
        train.main(["--robot", "ur5", "--quick"])
    assert "invalid choice: 'ur5'" in capsys.readouterr().err


def test_each_robots_window_limit_is_its_measured_map(capsys, tmp_path, monkeypatch):
    """W* from results/window_limit[_fr3]_map.csv, read here with the csv module (ms -> s)."""
    import csv

    from conftest import ROOT

    def read(name: str) -> tuple:
        with open(os.path.join(ROOT, "results", name), newline="") as f:
            rows = list(csv.DictReader(f))
        return tuple((float(r["r"]), float(r["h"]), float(r["w_star_ms"]) / 1000) for r in rows)

    want = read("window_limit_map.csv")
    assert len(want) == 12 and want[-1] == (2.0, 0.3, 0.0045)
    panda = train_config.presets(PANDA)
    assert panda["default"].window.window_limit == want and panda["quick"].window.window_limit == want
    assert panda["default"].tmo.window_offsets == (0.005, 0.010)  # ballistics.WINDOW_OFFSETS
    # The FR3's map grids its space inside the reach edge (r_min, the middle, the edge's nearest r).
    want_fr3 = read("window_limit_fr3_map.csv")
    assert {r for r, _, _ in want_fr3} == {1.1, 1.3, 1.5} and len(want_fr3) == 9
    fr3 = train_config.presets(robots.FR3)
    assert fr3["default"].window.window_limit == want_fr3 and fr3["quick"].window.window_limit == want_fr3
    # everything else of a preset is the same for both robots
    assert dataclasses.replace(fr3["default"].window, window_limit=want) == panda["default"].window
    # A robot without a map takes every offset, and says so.
    monkeypatch.setitem(train_config.WINDOW_LIMIT_MAPS, "fr3", str(tmp_path / "none.csv"))
    capsys.readouterr()
    assert train_config.presets(robots.FR3)["default"].window.window_limit == ()
    assert "no W* map for the fr3" in capsys.readouterr().out


@pytest.mark.slow
def test_shipped_checkpoint_plans_a_throw_that_passes_an_independent_dense_check():
    # The quick model rarely has a feasible candidate; the shipped one does for this target.
    from conftest import independent_landing_error

    path = CHECKPOINT
    from planner import Planner

    model, _ = checkpoint_io.load_checkpoint(path)
    planner = Planner(model)
    tau = torch.tensor([1.5, 0.0, 0.1])
    plan = planner.select(tau, 100, torch.Generator().manual_seed(0))
    assert plan.feasible, f"{plan.n_kept} kept"
    z = plan.z[plan.chosen:plan.chosen + 1]
    d = planner.trajectory(z, torch.linspace(0, model.cfg.horizon, 5001), 0.0)
    lim, arm = tt.solver_limits(model.robot), model.robot.model
    assert float(tt.constraint_vector(d.q, d.dq, d.ddq, d.dddq, lim, arm).max()) <= 0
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


def test_edge_share_draws_that_share_of_tasks_from_the_far_strip_and_leaves_the_rest_as_before():
    import tmo

    space = robots.FR3.task_space
    plain = tmo.sample_tasks(400, torch.Generator().manual_seed(3), space)
    edged = tmo.sample_tasks(400, torch.Generator().manual_seed(3), space, edge_share=0.25, edge_strip=0.1)
    torch.testing.assert_close(edged[100:], plain[100:])  # the same draws past the edge share
    r, h = edged[:100, 0], edged[:100, 2]
    r_min, r_edge = space.r_min, space.r_edge(h).to(r)
    assert bool(((r - r_min) / (r_edge - r_min) >= 0.9 - 1e-6).all()) and bool((r <= r_edge + 1e-6).all())
    assert bool(space.contains(edged).all())
    torch.testing.assert_close(edged[:100, 2], plain[:100, 2])  # the heights as drawn


def test_the_fr3s_default_preset_continues_near_its_edge_and_the_pandas_does_not():
    fr3 = train.presets(robots.FR3)["default"]
    assert fr3.edge is not None and fr3.edge.edge_share == 0.5
    assert fr3.edge.window_weight == fr3.window.window_weight
    assert fr3.edge.constraint_offset < fr3.window.constraint_offset and fr3.edge.release_penalty > 0
    assert train.presets(PANDA)["default"].edge is None and train.presets(PANDA)["quick"].edge is None


def test_shipped_checkpoint_was_trained_with_the_default_preset():
    """The README's claim that `python train.py` reproduces the shipped model rests on this."""
    import dataclasses

    _, blob = checkpoint_io.load_checkpoint(CHECKPOINT)
    default = train.presets(PANDA)["default"]
    assert blob["extra"]["preset"] == "default" and blob["stage"] == "window"
    # Settings added after the shipped model was trained go here, with the value that leaves it
    # unchanged (a default that moves off it makes this test fail until the model is retrained).
    later = {"edge_share": 0.0, "edge_strip": 0.15, "release_penalty": 0.0, "eta_weight": 1.0,
             "tail_weight": 0.0, "tail_from": 0.03}
    added: dict = {"tmo": {"window_weight": 0.0, "window_offsets": (0.005, 0.010), "window_limit": (),
                           "window_reach": 0.9, **later}, "window": later, "fit": {"eta_weight": 1.0}}
    # Where the default moved off the shipped model on purpose, with the measurement that allows it:
    # 20,000 fit and 16,000 TMO steps, compiled (docs/NOTES.md section 18), against the 30,000 and
    # 19,000 eager it was trained with; how a stage runs is not compared (train._stage does not either).
    moved = {"fit": {"steps": 30000}, "tmo": {"steps": 19000}}
    for stage in ("fit", "flow", "tmo", "window"):
        trained_with = {**added.get(stage, {}), **blob["extra"][stage], "compiled": None}
        expected = {**dataclasses.asdict(getattr(default, stage)), **moved.get(stage, {}), "compiled": None}
        assert trained_with == expected, stage
    assert (default.fit.steps, default.tmo.steps) == (20000, 16000) and default.edge is None
    assert blob["config"] == dataclasses.asdict(default.model)



def test_shipped_fr3_checkpoint_is_the_readmes_fr3_command_continued_twice_with_the_tail_term():
    """checkpoints/dmmp_fr3.pt is the README's FR3 command (`train.py --robot fr3 --fit-steps 12000
    --tmo-steps 19000 --eta-weight 100`, the default preset otherwise; its step 4c's 12,000 steps are
    train_config.DEFAULT_EDGE_STEPS), then step 4c continued twice for 12,000 steps with the tail term
    at 10 and TMO's release-time weight at 300 (`train.py continue ... --tail-weight 10 --eta-weight
    300 --seed 7`, then `continue` again with `--seed 8`; docs/NOTES.md section 39). The first
    continuation is recorded as the stage `tail`: it ran before `train.py continue` existed, by the same
    arithmetic, which that command reproduces to the weight (section 39)."""
    _, blob = checkpoint_io.load_checkpoint(os.path.join(os.path.dirname(CHECKPOINT), "dmmp_fr3.pt"))
    default = train.presets(robots.FR3)["default"]
    assert blob["extra"]["preset"] == "default" and blob["stage"] == "continued" and default.tail is None
    flags = {"fit": {"steps": 12000, "eta_weight": 100.0}, "tmo": {"steps": 19000, "eta_weight": 100.0},
             "window": {"eta_weight": 100.0}, "edge": {"eta_weight": 100.0}}
    defaults = {"fit": train_config.FitConfig(), "flow": train_config.FlowConfig()}
    for stage in ("fit", "flow", "tmo", "window", "edge"):
        expected = {**dataclasses.asdict(getattr(default, stage)), **flags.get(stage, {}), "compiled": None}
        # a stage recorded before a field existed ran at that field's default (train._stage)
        before = dataclasses.asdict(defaults.get(stage, train_config.TMOConfig()))
        trained_with = {**before, **blob["extra"][stage], "compiled": None}
        assert trained_with == expected, stage
    assert blob["extra"]["edge"]["steps"] == train_config.DEFAULT_EDGE_STEPS == 12000
    assert blob["config"] == dataclasses.asdict(default.model)
    # the two continuations: what `train.py continue` makes of the edge stage with those flags
    edge = dataclasses.replace(default.edge, eta_weight=100.0)
    held = dataclasses.replace(edge, steps=12000, warmup=100, tail_weight=10.0, tail_from=0.03,
                               eta_weight=300.0)
    assert held == dataclasses.replace(train_config.tail_continuation(edge, 12000), eta_weight=300.0)
    expected = {**dataclasses.asdict(held), "compiled": None}
    assert {**blob["extra"]["tail"], "compiled": None} == expected
    assert {**blob["extra"]["continued"], "compiled": None} == expected
    (origin,) = blob["extra"]["continued_from"]
    assert (origin["stage"], origin["seed"]) == ("tail", 8)
    assert {**origin["config"], "compiled": None} == expected


def test_tail_steps_add_step_4d_after_4c_and_are_refused_for_a_robot_without_an_edge(monkeypatch, tmp_path,
                                                                                       capsys):
    """`--tail-steps N` continues step 4c with the tail term (train_config.tail_continuation); the
    Panda has no step 4c, so the flag is refused, naming why, before any data is read."""
    seen = {}

    def fake_pipeline(preset, data, out_dir, description, **kw):
        seen["preset"] = preset
        os.makedirs(out_dir, exist_ok=True)
        torch.save({}, os.path.join(out_dir, "tail.pt"))

    monkeypatch.setattr(train, "run_pipeline", fake_pipeline)
    data = tmp_path / "throws.pt"
    data.write_bytes(b"")
    args = ["--robot", "fr3", "--data", str(data), "--tail-steps", "250", "--eta-weight", "100",
            "--out-dir", str(tmp_path / "run"), "--checkpoint", str(tmp_path / "final.pt")]
    assert train.main(args) == 0
    preset = seen["preset"]
    expected = dataclasses.replace(train_config.tail_continuation(preset.edge, 250), eta_weight=100.0)
    assert preset.tail == expected and preset.tail.steps == 250
    assert (preset.tail.tail_weight, preset.tail.tail_from, preset.edge.tail_weight) == (10.0, 0.03, 0.0)
    assert (tmp_path / "final.pt").exists()  # the final model is step 4d's
    code = train.main(["--robot", "panda", "--data", str(data), "--tail-steps", "250",
                       "--out-dir", str(tmp_path / "p")])
    assert code == 2 and "only a robot with a reach edge" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()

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
    quick = train.presets(PANDA)["quick"]
    medians = {}
    for weight in (0.0, 100.0):
        torch.manual_seed(0)
        cfg = dataclasses.replace(quick.fit, steps=200, release_weight=weight)
        out = tmp_path / f"w{weight:g}"
        out.mkdir()
        if kind == "dmmp":
            model = dmmp.DMMP(quick.model, PANDA)
            train.fit_manifold(model, data, cfg, str(out), log=lambda *a, **k: None)
        else:
            model = baselines.DiscreteMMP(train.baseline_config(quick, "mmfp"), PANDA)
            train.fit_discrete_manifold(model, data, cfg, str(out), log=lambda *a, **k: None)
        medians[weight] = float(table1.autoencoded_landing(model.eval(), data).median())
    assert medians[100.0] < 0.5 * medians[0.0], medians


@pytest.mark.parametrize("flag", ["--release-weight", "--fit-grad-clip", "--eta-weight"])
def test_a_negative_fit_override_is_refused(flag, capsys):
    assert train.main(["--quick", flag, "-1", "--data", DATA]) == 2
    assert f"{flag} must be >= 0" in capsys.readouterr().err


@pytest.mark.slow
def test_an_fr3_quick_run_on_a_handful_of_its_throws_writes_an_fr3_checkpoint(tmp_path, capsys):
    """A few FR3 throws collected here, then `train.py --robot fr3 --quick` cut to a few steps per stage."""
    cfg = collect.CollectConfig(robot="fr3", runs_per_task=4, max_iters=300, first_tasks=2, compiled=False)
    collect.collect(cfg, str(tmp_path / "collect"), log=lambda *a, **k: None)
    data = collect.merge(cfg, str(tmp_path / "collect"), str(tmp_path / "fr3.pt"), log=lambda *a, **k: None)
    assert data.robot == "fr3" and len(data) >= 4
    ck = tmp_path / "final.pt"
    short = ["--fit-steps", "20", "--flow-steps", "20", "--tmo-steps", "5", "--window-steps", "5"]
    stages = str(tmp_path / "stages")
    args = ["--robot", "fr3", "--quick", "--data", str(tmp_path / "fr3.pt"), "--out-dir", stages,
            "--checkpoint", str(ck), "--eta-weight", "50", *short]
    assert train.main(args) == 0
    model, blob = checkpoint_io.load_checkpoint(ck)
    # --eta-weight reaches the fit and every TMO stage's reconstruction, and is recorded with them
    assert [blob["extra"][stage]["eta_weight"] for stage in ("fit", "tmo", "window")] == [50.0] * 3
    assert blob["robot"] == {"name": "fr3", "fingerprint": robots.FR3.fingerprint()}
    assert model.robot == robots.FR3
    limit = tuple(tuple(x) for x in blob["extra"]["window"]["window_limit"])
    assert limit == train_config.window_limit_table(robots.FR3)
    lim = tt.solver_limits(robots.FR3)  # the decoder squashes into the FR3's margined joint range
    torch.testing.assert_close(model.decoder.q_mid, 0.5 * (torch.tensor(lim.q_max) + torch.tensor(lim.q_min)))
    with pytest.raises(ValueError, match="final.pt was trained for the fr3; asked to plan for the panda"):
        checkpoint_io.load_checkpoint(ck, PANDA)
    # its stages resume for the FR3, and are refused for the Panda (naming both)
    capsys.readouterr()
    assert train.main(args) == 0
    assert capsys.readouterr().out.count("stage window: done before, loaded") == 1
    panda = ["--quick", "--data", DATA, "--out-dir", stages, "--checkpoint", str(tmp_path / "p.pt"), *short]
    assert train.main(panda) == 2
    assert "window.pt was trained for the fr3; asked to plan for the panda" in capsys.readouterr().err


def test_continue_runs_the_last_tmo_stage_again_with_changed_weights_and_leaves_its_source(
        quick_run, tmp_path, capsys):
    """`train.py continue CHECKPOINT` (the experiments of docs/NOTES.md sections 37-38): the model's
    last TMO stage as its preset defines it, from its weights, with the weights given changed; only the
    decoder learns, the same seed gives the same model (given before or after `continue`), the source
    file is not touched, and a directory holding another continuation is refused."""
    out, ck = quick_run
    before = ck.read_bytes()
    src, blob = checkpoint_io.load_checkpoint(ck)
    common = ["--data", DATA, "--steps", "3", "--tail-weight", "10", "--eta-weight", "50"]
    assert train.main(["continue", str(ck), *common, "--seed", "3", "--out-dir", str(tmp_path / "a")]) == 0
    assert train.main(["--seed", "3", "continue", str(ck), *common, "--out-dir", str(tmp_path / "b")]) == 0
    assert ck.read_bytes() == before
    a, blob_a = checkpoint_io.load_checkpoint(tmp_path / "a" / "continued.pt")
    b, _ = checkpoint_io.load_checkpoint(tmp_path / "b" / "continued.pt")
    window = train.presets(PANDA)["quick"].window  # the quick run's last stage, as its preset makes it
    want = dataclasses.replace(window, steps=3, warmup=1, tail_weight=10.0, eta_weight=50.0)
    assert blob_a["stage"] == "continued" and blob_a["extra"]["continued"] == dataclasses.asdict(want)
    origin = blob_a["extra"]["continued_from"]
    assert len(origin) == 1 and origin[0]["path"] == str(ck) and origin[0]["seed"] == 3
    assert origin[0]["sha256"] == checkpoint_io.identity(str(ck), blob)["sha256"]
    for name in ("encoder", "flow"):
        for (k, x), y in zip(getattr(src, name).state_dict().items(), getattr(a, name).state_dict().values()):
            assert torch.equal(x, y), k
    assert any(not torch.equal(x, y) for x, y in zip(src.decoder.parameters(), a.decoder.parameters()))
    for x, y in zip(a.state_dict().values(), b.state_dict().values()):
        assert torch.equal(x, y)
    # a model whose record holds one path (an older form) continues, its record growing into a list
    older = tmp_path / "older.pt"
    checkpoint_io.save_checkpoint(older, a, "continued", {**blob_a["extra"], "continued_from": "x/tmo.pt"})
    assert train.main(["continue", str(older), "--data", DATA, "--steps", "1",
                       "--out-dir", str(tmp_path / "c")]) == 0
    _, blob_c = checkpoint_io.load_checkpoint(tmp_path / "c" / "continued.pt")
    assert [o["path"] for o in blob_c["extra"]["continued_from"]] == ["x/tmo.pt", str(older)]
    capsys.readouterr()
    # refused: a finished continuation in the directory, one with other settings, a stage that is not TMO
    assert train.main(["continue", str(ck), *common, "--seed", "3", "--out-dir", str(tmp_path / "a")]) == 2
    assert "exists (a finished continuation)" in capsys.readouterr().err
    (tmp_path / "a" / "continued.pt").unlink()
    assert train.main(["continue", str(ck), *common, "--seed", "4", "--out-dir", str(tmp_path / "a")]) == 2
    assert "other settings (seed differ)" in capsys.readouterr().err
    assert train.main(["continue", str(out / "stages" / "fit.pt"), "--data", DATA, "--steps", "3",
                       "--out-dir", str(tmp_path / "d")]) == 2
    assert "its last stage is 'fit'" in capsys.readouterr().err and not (tmp_path / "d").exists()
    assert train.main(["continue", str(ck), "--data", DATA, "--steps", "0",
                       "--out-dir", str(tmp_path / "e")]) == 2
    assert "--steps must be >= 1" in capsys.readouterr().err and not (tmp_path / "e").exists()
