"""Table I: the metric functions on hand-made throws, the MMP / MMFP baselines, and
`bench/table1.py --quick` end to end."""

import csv
import importlib.util
import math
import os

import numpy as np
import pytest
import torch

import baselines
import checkpoint_io
import dmmp
import robot
import robots
import throw_task as tt
import train
import trajopt
from conftest import DATA, ROOT

MODEL, LIM = robots.PANDA.model, robots.PANDA.limits
CATS = tt.row_layout(LIM).categories  # JL JVL JAL JJL CVL JTL COL FLR


@pytest.fixture(scope="module")
def throw():
    """One shipped dataset throw on 1,001 times: its states (1, L, 7) each and release state (1, 7)."""
    data = trajopt.ThrowDataset.load(DATA)
    params = data.params[0:1]
    params = trajopt.CurveParams(*(x.double() for x in (params.q0, params.qT, params.w, params.eta)))
    st = trajopt.evaluate(params, trajopt.dense_times(1001, dtype=torch.float64))
    q_eta, dq_eta = trajopt.release(params)
    return st, q_eta, dq_eta, data.tau[0].double()


def _landing_point(q_eta: torch.Tensor, dq_eta: torch.Tensor, h: float) -> np.ndarray:
    """Closed-form descent through z = h of a ball released at the TCP (velocity from the Jacobian)."""
    p = robot.forward_kinematics(q_eta, MODEL).frame("tcp")[1].numpy()
    v = (robot.jacobian(q_eta, MODEL, "tcp")[:3] @ dq_eta).numpy()
    g = 9.81  # SPEC section 3, written out
    t = (v[2] + math.sqrt(v[2] ** 2 + 2 * g * (p[2] - h))) / g
    return p + v * t - np.array([0.0, 0.0, 0.5 * g * t * t])


def test_a_dataset_throw_passes_every_category_and_hits_its_target(throw):
    st, q_eta, dq_eta, tau = throw
    m = tt.throw_metrics(st.q, st.dq, st.ddq, st.dddq, q_eta, dq_eta, tau, LIM, MODEL)
    assert bool(m.ok.all()) and bool(m.success[0]) and float(m.error[0]) < 0.01


@pytest.mark.parametrize("category, field", [("JVL", "dq"), ("JAL", "ddq"), ("JJL", "dddq")])
def test_a_state_over_one_limit_breaks_exactly_that_category(category, field):
    # At rest at a dataset throw's start, with joint 7's rate 5 % over its limit at one sample:
    # joint 7 turns the hand about its own axis (no wrist speed, 2.7 rad/s of hand spin < 5,
    # a fraction of a N m of torque), so nothing else may break.
    data = trajopt.ThrowDataset.load(DATA)
    L = 50
    q = data.q0[0].double().expand(1, L, 7).clone()
    states = {k: torch.zeros(1, L, 7, dtype=torch.float64) for k in ("dq", "ddq", "dddq")}
    states[field][0, 10, 6] = 1.05 * getattr(LIM, f"{field}_max")[6]
    m = tt.throw_metrics(q, states["dq"], states["ddq"], states["dddq"], q[:, 0], states["dq"][:, 0],
                         torch.tensor([1.5, 0.0, 0.1]), LIM, MODEL)
    broken = [c for c, ok in zip(m.categories, m.ok[0].tolist()) if not ok]
    assert broken == [category]
    states[field][0, 10, 6] = 0.95 * getattr(LIM, f"{field}_max")[6]
    m = tt.throw_metrics(q, states["dq"], states["ddq"], states["dddq"], q[:, 0], states["dq"][:, 0],
                         torch.tensor([1.5, 0.0, 0.1]), LIM, MODEL)
    assert bool(m.ok.all())


def test_a_throw_aimed_10_cm_past_its_landing_misses_by_10_cm(throw):
    st, q_eta, dq_eta, tau = throw
    h = float(tau[2])
    land = _landing_point(q_eta[0], dq_eta[0], h)
    direction = np.array([land[0], land[1], 0.0]) / np.linalg.norm(land[:2])
    for miss, hit in ((0.10, False), (0.03, True)):
        target = torch.tensor(land + miss * direction)
        target[2] = h
        m = tt.throw_metrics(st.q, st.dq, st.ddq, st.dddq, q_eta, dq_eta, target, LIM, MODEL)
        assert float(m.error[0]) == pytest.approx(miss, abs=1e-6)
        assert bool(m.crosses[0]) and bool(m.success[0]) is hit


def test_a_ball_that_never_reaches_the_target_height_fails_however_close(throw):
    st, q_eta, dq_eta, _ = throw
    p = robot.forward_kinematics(q_eta[0], MODEL).frame("tcp")[1].numpy()
    v = (robot.jacobian(q_eta[0], MODEL, "tcp")[:3] @ dq_eta[0]).numpy()
    g = 9.81  # SPEC section 3, written out
    assert v[2] > 0
    apex = p + v * (v[2] / g) - np.array([0.0, 0.0, 0.5 * v[2] ** 2 / g])
    target = torch.tensor(apex + np.array([0.0, 0.0, 0.03]))  # 3 cm above the apex: never reached
    m = tt.throw_metrics(st.q, st.dq, st.ddq, st.dddq, q_eta, dq_eta, target, LIM, MODEL)
    assert not bool(m.crosses[0]) and not bool(m.success[0])
    assert float(m.error[0]) == pytest.approx(0.03, abs=1e-6)  # the surrogate: the apex


def test_summarise_pools_batches_into_percentages():
    a = tt.ThrowMetrics(error=torch.tensor([0.01, 0.2]), crosses=torch.tensor([True, True]),
                        success=torch.tensor([True, False]), ok=torch.ones(2, 8, dtype=torch.bool),
                        categories=CATS)
    ok = torch.ones(2, 8, dtype=torch.bool)
    ok[0, 1] = False
    b = tt.ThrowMetrics(error=torch.tensor([0.03, 0.06]), crosses=torch.tensor([True, False]),
                        success=torch.tensor([True, False]), ok=ok, categories=CATS)
    row = tt.summarise([a, b])
    assert row["n"] == 4 and row["SR"] == pytest.approx(50.0) and row["Error"] == pytest.approx(0.075)
    assert row["JVL"] == pytest.approx(75.0) and row["JL"] == pytest.approx(100.0)
    assert row["All"] == pytest.approx(75.0)
    assert tt.summarise([]) == {"n": 0}


# --------------------------------------------------------------------------------------
# Baselines
# --------------------------------------------------------------------------------------
def test_finite_differences_of_a_sine_approach_its_derivatives():
    t = torch.linspace(0, 5, 1001, dtype=torch.float64)
    q = torch.sin(t)[None, :, None].expand(1, -1, 7)
    dq, ddq, dddq = baselines.finite_differences(q, float(t[1] - t[0]))
    inner = slice(5, -5)
    assert torch.allclose(dq[0, inner, 0], torch.cos(t)[inner], atol=1e-5)
    assert torch.allclose(ddq[0, inner, 0], -torch.sin(t)[inner], atol=1e-4)
    assert torch.allclose(dddq[0, inner, 0], -torch.cos(t)[inner], atol=1e-3)


@pytest.mark.slow
def test_em_recovers_two_separated_gaussians():
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.randn(400, 3, generator=g, dtype=torch.float64) * 0.5 + 3,
                   torch.randn(200, 3, generator=g, dtype=torch.float64) * 0.5 - 3])
    logw, mu, L = baselines.fit_gmm(x, 2, g, reg=1e-6)
    order = torch.argsort(mu[:, 0], descending=True)
    assert torch.allclose(logw.exp()[order], torch.tensor([2 / 3, 1 / 3], dtype=torch.float64), atol=0.01)
    assert torch.allclose(mu[order], torch.tensor([[3.0] * 3, [-3.0] * 3], dtype=torch.float64), atol=0.1)
    cov = L @ L.transpose(1, 2)
    assert torch.allclose(cov, 0.25 * torch.eye(3, dtype=torch.float64).expand(2, 3, 3), atol=0.06)
    # The log density integrates the way a density must: compare with scipy's for one point.
    from scipy.stats import multivariate_normal

    p = x[:3]
    ref = np.log(sum(float(logw[k].exp()) * multivariate_normal(mu[k].numpy(), cov[k].numpy()).pdf(p.numpy())
                     for k in range(2)))
    assert np.allclose(baselines.gmm_log_prob(p, logw, mu, L).numpy(), ref, atol=1e-8)


def test_discrete_release_interpolates_between_grid_samples():
    model = baselines.DiscreteMMP(baselines.MMPConfig(encoder_points=11, width=16, depth=1), robots.PANDA)
    t = model.decoder.t
    q = (t[None, :, None] * torch.arange(1, 8)).expand(1, 11, 7)  # q_j = (j + 1) t
    d = dmmp.Decoded(torch.tensor([1.25]), q, *baselines.finite_differences(q, float(t[1] - t[0])))
    q_eta, dq_eta = model.decoder.release(d)
    assert torch.allclose(q_eta[0], 1.25 * torch.arange(1, 8).float())
    assert torch.allclose(dq_eta[0], torch.arange(1, 8).float(), atol=1e-5)


@pytest.fixture(scope="module")
def quick_baselines(tmp_path_factory):
    out = tmp_path_factory.mktemp("baselines")
    for kind in ("mmp", "mmfp"):
        assert train.main(["--quick", "--model", kind, "--data", DATA, "--out-dir", str(out / "stages"),
                           "--checkpoint", str(out / f"{kind}.pt")]) == 0
    return out


@pytest.mark.slow
def test_baselines_share_one_autoencoder_and_sample_near_their_latents(quick_baselines, capsys):
    out = quick_baselines
    mmp, blob = checkpoint_io.load_checkpoint(out / "mmp.pt", kinds=("mmp",))
    mmfp, _ = checkpoint_io.load_checkpoint(out / "mmfp.pt", kinds=("mmfp",))
    assert mmp.robot == robots.PANDA and blob["robot"]["name"] == "panda"  # the baselines record theirs too
    quick = train.presets(robots.PANDA)["quick"]  # its grid: 4 candidates (the default's: 24)
    assert blob["stage"] == "prior" and mmp.cfg.n_tasks == 40 and mmp.cfg.components in quick.gmm_components
    assert set(blob["extra"]["gmm_selection"]) == {train.gmm_key(k, reg) for k in quick.gmm_components
                                                   for reg in quick.gmm_regs}
    for name, x in mmp.encoder.state_dict().items():  # MMFP reused the autoencoder MMP trained
        assert torch.equal(x, mmfp.encoder.state_dict()[name])
    # MMP samples for a seen task lie where that task's latents lie.
    data = trajopt.ThrowDataset.load(DATA)
    tau = data.tasks[5].float()
    z = mmp.sample(tau, 500, torch.Generator().manual_seed(0))
    ds = train.dataset_states(data, mmp.cfg.encoder_points, "cpu")
    with torch.no_grad():
        z_task = mmp.encoder(ds.q[data.task_index == 5], ds.eta[data.task_index == 5])
    assert torch.allclose(z.mean(0), z_task.mean(0), atol=0.25 * float(z_task.std(0).mean()) + 1e-3)
    with pytest.raises(ValueError, match="accepted here: dmmp"):
        checkpoint_io.load_checkpoint(out / "mmp.pt")
    assert train.main(["--quick", "--model", "mmfp", "--data", DATA, "--out-dir", str(out / "stages"),
                       "--checkpoint", str(out / "again.pt")]) == 0
    assert capsys.readouterr().out.count("done before, loaded") == 2


@pytest.fixture(params=["mmp", "mmfp"])
def untrained_baseline(request, tmp_path):
    """A checkpoint of an untrained MMP or MMFP of tiny sizes: ``(kind, path)``. What plan.py
    refuses is the model kind the checkpoint names, so nothing needs training."""
    kind = request.param
    cfg = baselines.MMPConfig(prior=kind, latent_dim=2, encoder_points=4, width=8, depth=1, flow_width=8,
                              flow_depth=1)
    path = tmp_path / f"{kind}.pt"
    checkpoint_io.save_checkpoint(path, baselines.DiscreteMMP(cfg, robots.PANDA), stage="prior")
    return kind, path


def test_plan_cli_refuses_a_baseline_checkpoint(untrained_baseline, capsys):
    import plan

    kind, path = untrained_baseline
    model, blob = checkpoint_io.load_checkpoint(path, kinds=(kind,))  # a well-formed checkpoint of that kind
    assert blob["model"] == kind and isinstance(model, baselines.DiscreteMMP)
    assert plan.main(["--target", "1.5", "0.1", "--checkpoint", str(path)]) == 4
    err = capsys.readouterr().err
    assert "cannot plan" in err and repr(kind) in err and str(path) in err


# --------------------------------------------------------------------------------------
# bench/table1.py --quick
# --------------------------------------------------------------------------------------
def _table1():
    spec = importlib.util.spec_from_file_location("table1", os.path.join(ROOT, "bench", "table1.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_quick_table_runs_end_to_end_and_is_well_formed(quick_run, quick_baselines, tmp_path):
    table1 = _table1()
    out, ck = quick_run
    res = tmp_path / "results"
    assert table1.main(["--quick", "--dmmp", str(ck), "--dmmp-flow", str(out / "stages" / "flow.pt"),
                        "--mmp", str(quick_baselines / "mmp.pt"), "--mmfp", str(quick_baselines / "mmfp.pt"),
                        "--workers", "1", "--out-dir", str(res)]) == 0
    lines = (res / "table1.md").read_text().splitlines()
    n_cols = 3 + len(table1.COLS) + 2
    for grid in ("Seen", "Unseen"):
        start = lines.index(f"### {grid} tasks")
        body = [ln for ln in lines[start + 4:] if ln.startswith("|")][:2 * len(table1.ROWS)]
        assert [ln.split("|")[1].strip() for ln in body[::2]] == list(table1.ROWS)
        assert all(ln.split("|")[2].strip() == "*paper*" for ln in body[1::2])
        assert all(ln.count("|") == n_cols + 1 for ln in body)
    start = lines.index("### Reconstruction: dataset throws through each autoencoder")
    recon = [ln for ln in lines[start + 4:start + 4 + 9] if ln.startswith("|")]
    assert len(recon) == 9  # 3 autoencoders x (training, 2 held-out files)
    sets = {"training (every 50th)", "held out: heldout_seen.pt", "held out: heldout_unseen.pt"}
    assert {ln.split("|")[2].strip() for ln in recon} == sets
    assert all(0 <= float(ln.split("|")[5].strip(" %")) <= 100 for ln in recon)
    with open(res / "table1.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * len(table1.ROWS)
    for r in rows:
        if int(r["n"]):
            assert 0 <= float(r["SR"]) <= 100 and float(r["Error"]) >= 0
            assert all(0 <= float(r[c]) <= 100 for c in CATS)
        assert float(r["paper_SR"]) >= 0
    for name in ("fig6_dataset.png", "fig7_profile.png", "fig8_throws.png"):
        assert (res / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_table_names_a_missing_checkpoint(tmp_path, capsys):
    assert _table1().main(["--mmp", str(tmp_path / "none.pt"), "--out-dir", str(tmp_path)]) == 2
    assert "--mmp" in capsys.readouterr().err


def _autoencoders(ck, baselines_dir) -> dict:
    """The quick DMMP and the quick baselines' discrete autoencoder."""
    return {"dmmp": checkpoint_io.load_checkpoint(str(ck))[0],
            "discrete": checkpoint_io.load_checkpoint(str(baselines_dir / "mmfp.pt"), kinds=("mmfp",))[0]}


@pytest.mark.slow
def test_a_refined_latent_lands_closer_than_the_encoded_one_and_leaves_the_networks_alone(quick_run,
                                                                                       quick_baselines):
    table1 = _table1()
    _, ck = quick_run
    data = trajopt.ThrowDataset.load(DATA)
    sets = {"training": data.rows(torch.arange(0, len(data), 97)),
            "held out: some": data.rows(torch.arange(5, len(data), 97))}
    models = _autoencoders(ck, quick_baselines)
    weights = {name: {k: v.clone() for k, v in m.state_dict().items()} for name, m in models.items()}
    rows = table1.reconstruction_rows(models, sets, refine=("dmmp", "discrete"), refine_steps=100)
    assert set(rows) == {(m, d) for m in models for d in sets} | {
        (f"{m}, latent refined", "held out: some") for m in models}  # refined on held-out sets only
    for name, m in models.items():
        for k, v in m.state_dict().items():
            assert torch.equal(v, weights[name][k]), (name, k)
        encoded, refined = rows[(name, "held out: some")], rows[(f"{name}, latent refined", "held out: some")]
        assert refined["median [cm]"] < 0.8 * encoded["median [cm]"], name
        assert refined["< 4 cm"] >= encoded["< 4 cm"], name


@pytest.mark.slow
def test_reconstruction_rows_come_from_the_model_and_grow_when_the_decoder_is_perturbed(quick_run,
                                                                                       quick_baselines):
    table1 = _table1()
    out, ck = quick_run
    data = trajopt.ThrowDataset.load(DATA)
    sets = {"some": data.rows(torch.arange(0, len(data), 97))}
    models = _autoencoders(ck, quick_baselines)
    before = table1.reconstruction_rows(models, sets)
    # independent of the table code: one throw autoencoded by hand, landing by the closed form
    model, k = models["dmmp"], 3
    one = sets["some"].rows(torch.tensor([k]))
    t = torch.linspace(0, model.cfg.horizon, model.cfg.encoder_points)
    st = trajopt.evaluate(one.params, t, one.curve)
    with torch.no_grad():
        z = model.encoder(st.q, one.eta)
        rel = model.decoder.at_times(z, model.decoder.release_time(z)[:, None])
    land = _landing_point(rel.q[0, 0].double(), rel.dq[0, 0].double(), float(one.tau[0, 2]))
    by_hand = float(np.linalg.norm(land - one.tau[0].double().numpy()))
    assert float(table1.autoencoded_landing(model, one)[0]) == pytest.approx(by_hand, rel=1e-3, abs=1e-4)
    torch.manual_seed(0)
    for name, m in models.items():
        with torch.no_grad():
            last = m.decoder.psi[-1] if name == "dmmp" else m.decoder.net[-1]
            last.weight.add_(0.05 * torch.randn_like(last.weight))
    after = table1.reconstruction_rows(models, sets)
    for key in before:
        assert before[key]["n"] == len(sets["some"])
        assert after[key]["median [cm]"] > before[key]["median [cm]"] + 1.0, key
        assert after[key]["< 4 cm"] <= before[key]["< 4 cm"]
