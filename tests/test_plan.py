"""plan.py: transitions (closed form vs finite differences), the nearest rule, the CLI contract."""

import json
import math
import os

import pytest
import torch

import dmmp
import plan
import robot
import throw_task as tt
import trajopt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHECKPOINT = os.path.join(ROOT, "checkpoints", "dmmp.pt")


def test_hermite_functions_have_unit_boundary_values_and_the_residual_vanishes_at_both_ends():
    s = torch.tensor([0.0, 1.0], dtype=torch.float64)
    H, beta = plan.transition_basis(s, 10)
    # h_q0, h_q1, h_v0, h_v1, h_a0, h_a1: function f has derivative f // 2 equal to 1 at end f % 2
    for f in range(6):
        order, end = f // 2, f % 2
        for k in range(3):
            for e in range(2):
                want = 1.0 if (k == order and e == end) else 0.0
                assert float(H[k][f][e]) == pytest.approx(want, abs=1e-12), (f, k, e)
    for k in range(3):
        assert float(beta[k].abs().max()) < 1e-12


def test_transition_derivatives_equal_finite_differences_and_match_both_boundaries():
    g = torch.Generator().manual_seed(0)
    P, B = 3, 10

    def rnd(*shape, scale=1.0):
        return scale * torch.randn(*shape, generator=g, dtype=torch.float64)

    start = plan.Boundary(rnd(P, 7), rnd(P, 7), rnd(P, 7, scale=3.0))
    end = plan.Boundary(rnd(P, 7), rnd(P, 7), rnd(P, 7, scale=3.0))
    D = torch.tensor([0.5, 1.0, 1.7], dtype=torch.float64)
    w = rnd(P, B, 7)
    t = torch.rand(P, 50, generator=g, dtype=torch.float64) * D[:, None] * 0.9 + 0.05 * D[:, None]
    st = plan.transition(start, end, D, w, t)
    h = 1e-6
    up = plan.transition(start, end, D, w, t + h)
    dn = plan.transition(start, end, D, w, t - h)
    for lo, hi_, name in ((st.dq, (up.q - dn.q) / (2 * h), "dq"), (st.ddq, (up.dq - dn.dq) / (2 * h), "ddq"),
                          (st.dddq, (up.ddq - dn.ddq) / (2 * h), "dddq")):
        assert torch.allclose(lo, hi_, rtol=1e-6, atol=1e-5), name
    ends = plan.transition(start, end, D, w, torch.stack([torch.zeros(P, dtype=torch.float64), D], 1))
    for a, b in ((ends.q[:, 0], start.q), (ends.dq[:, 0], start.dq), (ends.ddq[:, 0], start.ddq),
                 (ends.q[:, 1], end.q), (ends.dq[:, 1], end.dq), (ends.ddq[:, 1], end.ddq)):
        assert torch.allclose(a, b, atol=1e-10)


def test_nearest_switch_only_considers_times_before_the_release():
    t = torch.linspace(0, 5, 6)
    q = torch.zeros(2, 6, 7)
    q[0, 4] = 1.0  # candidate 0 passes q_c = 1 at t = 4 s, after its release at 3 s
    q[1, 2] = 0.9  # candidate 1 comes within 0.1 rad (per joint) of it at t = 2 s
    q_c = torch.ones(7)
    dist, j = plan.nearest_switch(q_c, q, t, torch.tensor([3.0, 3.0]))
    assert int(torch.argmin(dist)) == 1 and int(j[1]) == 2
    assert float(dist[1]) == pytest.approx(0.1 * math.sqrt(7), rel=1e-5)
    dist, _ = plan.nearest_switch(q_c, q, t, torch.tensor([0.0, 0.0]))
    assert torch.isinf(dist).all()


def test_found_transition_between_two_dataset_throws_holds_every_limit_at_2khz():
    data = trajopt.ThrowDataset.load(os.path.join(ROOT, "data", "throws.pt"))
    a, b = data.params[0:1], data.params[200:201]
    sa = trajopt.evaluate(a, torch.tensor([1.0]))
    sb = trajopt.evaluate(b, torch.tensor([1.5]))
    start = plan.Boundary(sa.q[:, 0], sa.dq[:, 0], sa.ddq[:, 0])
    end = plan.Boundary(sb.q[:, 0], sb.dq[:, 0], sb.ddq[:, 0])
    tr = plan.find_transition(start, end)
    assert tr is not None
    t = torch.linspace(0, tr.duration, int(2000 * tr.duration) + 1)
    st = plan.transition(start, end, torch.tensor([tr.duration]), tr.w[None], t[None])
    sat = tt.satisfaction(st.q[0], st.dq[0], st.ddq[0], st.dddq[0], tt.solver_limits())
    assert all(bool(sat[c]) for c in tt.CATEGORIES), {c: float(sat.worst[..., i]) for i, c in
                                                       enumerate(tt.CATEGORIES)}


@pytest.fixture(scope="module")
def planner():
    model, _ = dmmp.load_checkpoint(CHECKPOINT)
    return dmmp.Planner(model)


def _jumps(st: trajopt.States, k: int) -> tuple:
    """Largest one-sample change of q, dq, ddq across sample k (at 1 kHz)."""
    return tuple(float((x[k] - x[k - 1]).abs().max()) for x in (st.q, st.dq, st.ddq))


def test_retargeted_trajectory_is_continuous_at_both_switches_and_feasible_throughout(planner):
    g = torch.Generator().manual_seed(3)
    tau1 = tt.task_from_polar(torch.tensor(1.4), torch.tensor(0.2), torch.tensor(0.1)).float()
    tau2 = tt.task_from_polar(torch.tensor(1.8), torch.tensor(-0.3), torch.tensor(0.25)).float()
    throw = plan.plan_throw(planner, tau1, 100, g)
    at = round(0.5 * throw.release_time, 3)
    moved = plan.retarget(planner, throw, tau2, at, 100, g)
    assert moved.switch_times[0] == pytest.approx(at) and len(moved.switch_times) == 2
    t, st = plan.executed_trajectory(planner, moved)
    rows = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, tt.solver_limits())
    assert float(rows.amax()) <= 0
    lim = robot.PandaLimits()
    dt = float(t[1] - t[0])
    for sw in moved.switch_times:
        k = int(round(sw / dt))
        dq_jump, ddq_jump = _jumps(st, k)[1:]
        # Continuous: one sample changes dq by at most ddq_max dt and ddq by at most dddq_max dt.
        assert dq_jump <= max(lim.ddq_max) * dt * 1.01
        assert ddq_jump <= max(lim.dddq_max) * dt * 1.01
    # The release of the executed throw lands at the new target, as the ballistic model predicts.
    k = int(round(moved.release_time / dt))
    err, crosses = tt.task_error(st.q[k].double(), st.dq[k].double(), tau2.double())
    assert bool(crosses) and float(err) < tt.SUCCESS_TOLERANCE + 0.01


def test_cli_json_prints_one_object_and_writes_the_log(tmp_path, capsys):
    out = tmp_path / "p.mcap"
    code = plan.main(["--target", "1.5", "0.1", "--theta", "0.3", "--json", "--out", str(out)])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    for key in ("target", "release_time", "predicted_error_m", "n_candidates", "n_feasible", "plan_ms",
                "log"):
        assert key in summary
    assert summary["target"] == pytest.approx([1.5 * math.cos(0.3), 1.5 * math.sin(0.3), 0.1], abs=1e-6)
    assert summary["n_candidates"] == 100 and 1 <= summary["n_feasible"] <= 100
    assert summary["predicted_error_m"] < tt.SUCCESS_TOLERANCE
    assert os.path.getsize(out) > 0 and summary["log"] == str(out)


@pytest.mark.parametrize("argv, needle", [
    (["--target", "abc", "0.1"], "not a number"),
    (["--target", "nan", "0.1"], "finite"),
    (["--target", "2.5", "0.1"], "r in [1.1, 2.0]"),
    (["--target", "1.5", "0.5"], "h in [0.0, 0.3]"),
    (["--target", "1.5", "0.1", "--theta", "4"], "[-pi, pi]"),
    (["--target", "1.5", "0.1", "--q-current", "0", "0", "0", "0", "0", "1", "0"], "joint 4"),
    (["--target", "1.5", "0.1", "--retarget", "1.8", "0.1"], "--at"),
    (["--target", "1.5", "0.1", "--n", "0"], "--n"),
    (["--target", "1.5", "0.1", "--temperature", "0"], "(0, 1]"),
])
def test_bad_input_exits_2_and_says_what_is_accepted(argv, needle, capsys, tmp_path):
    code = plan.main([*argv, "--out", str(tmp_path / "x.mcap")])
    assert code == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


def test_missing_checkpoint_names_the_training_command(capsys, tmp_path):
    code = plan.main(["--target", "1.5", "0.1", "--checkpoint", str(tmp_path / "none.pt")])
    assert code == 4
    assert "python train.py" in capsys.readouterr().err


def test_no_feasible_candidate_exits_3_and_writes_no_log(monkeypatch, capsys, tmp_path):
    real = dmmp.Planner.plan

    def none_kept(self, tau, n=100, generator=None, prefer=None):
        p = real(self, tau, n, generator, prefer)
        return dmmp.Plan(p.tau, p.theta, p.z[:0], p.eta[:0], p.error[:0], n, None, p.ms)

    monkeypatch.setattr(dmmp.Planner, "plan", none_kept)
    out = tmp_path / "x.mcap"
    code = plan.main(["--target", "1.5", "0.1", "--out", str(out)])
    assert code == 3
    assert "--n" in capsys.readouterr().err
    assert not out.exists()


def test_retargeted_plan_log_replays_in_pybullet_and_lands_at_the_new_target(tmp_path, capsys):
    import replay

    out = tmp_path / "retarget.mcap"
    code = plan.main(["--target", "1.3", "0.0", "--theta", "0.2", "--retarget", "1.7", "0.2",
                      "--theta2", "-0.2", "--at", "1.0", "--json", "--out", str(out)])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["switch_times"]) == 2 and summary["switch_times"][0] == pytest.approx(1.0)
    assert summary["replan_ms"] > 0
    log = replay.read_log(str(out))
    # one /plan message at t = 0 and one at each switch; the last describes the executed throw
    assert [pm.stamp for pm in log.plans] == pytest.approx([0.0, *summary["switch_times"]])
    # every topic, on a monotonic clock
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        times = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            times.setdefault(channel.topic, []).append(message.log_time)
    assert topics == {"/joint_states", "/plan", "/tf", "/scene"}
    for topic, ts in times.items():
        assert all(b >= a for a, b in zip(ts, ts[1:])), topic
    assert (log.t[1:] > log.t[:-1]).all()
    # continuous q, dq, ddq at both switches, read from the log itself
    lim = robot.PandaLimits()
    dt = float(log.t[1] - log.t[0])
    for sw in summary["switch_times"]:
        k = int(round(sw / dt))
        assert abs(log.q[k] - log.q[k - 1]).max() <= max(lim.dq_max) * dt
        assert abs(log.dq[k] - log.dq[k - 1]).max() <= max(lim.ddq_max) * dt
        assert abs(log.ddq[k] - log.ddq[k - 1]).max() <= max(lim.dddq_max) * dt
    report = replay.replay(log)
    failed = [c.name for c in report.checks if not c.ok]
    assert report.ok, (failed, report.landing_error_m)
    assert report.landing_error_m < tt.SUCCESS_TOLERANCE
    assert report.landing_vs_predicted_m < 0.005  # PyBullet's ball vs the plan's predicted landing


def test_plan_from_a_given_configuration_joins_the_nearest_candidate_and_replays(tmp_path, capsys):
    import replay

    out = tmp_path / "from_q.mcap"
    q_c = ["0.1", "-0.4", "0.0", "-2.2", "0.0", "1.9", "0.8"]
    code = plan.main(["--target", "1.6", "0.1", "--q-current", *q_c, "--json", "--out", str(out)])
    assert code == 0
    json.loads(capsys.readouterr().out)
    log = replay.read_log(str(out))
    assert log.q[0] == pytest.approx([float(x) for x in q_c], abs=1e-6)  # starts where the robot is
    assert abs(log.dq[0]).max() < 1e-9 and abs(log.ddq[0]).max() < 1e-9  # at rest
    report = replay.replay(log)
    assert report.ok, ([c.name for c in report.checks if not c.ok], report.landing_error_m)
