"""planner.py and plan.py: the nearest rule, re-targeting, tracking, the checked executed throw, the
robot it plans for, the CLI."""

import copy
import dataclasses
import json
import math
import os
import time

import numpy as np
import pytest
import torch

import checkpoint_io
import dmmp
import kernels
import logwriter
import plan
import planner as pl
import planner_sampling
import planner_timeline
import robot
import robots
import throw_task as tt
import trajopt
from conftest import CHECKPOINT, independent_landing_error, states_in_layout

PANDA = robots.PANDA


def test_nearest_switch_only_considers_times_before_the_release():
    t = torch.linspace(0, 5, 6)
    q = torch.zeros(2, 6, 7)
    q[0, 4] = 1.0  # candidate 0 passes q_c = 1 at t = 4 s, after its release at 3 s
    q[1, 2] = 0.9  # candidate 1 comes within 0.1 rad (per joint) of it at t = 2 s
    q_c = torch.ones(7)
    dist, j = pl.nearest_switch(q_c, q, t, torch.tensor([3.0, 3.0]))
    assert int(torch.argmin(dist)) == 1 and int(j[1]) == 2
    assert float(dist[1]) == pytest.approx(0.1 * math.sqrt(7), rel=1e-5)
    dist, _ = pl.nearest_switch(q_c, q, t, torch.tensor([0.0, 0.0]))
    assert torch.isinf(dist).all()


@pytest.fixture(scope="module")
def planner():
    model, _ = checkpoint_io.load_checkpoint(CHECKPOINT)
    return pl.Planner(model)


def _executed(throw: pl.ExecutedThrow) -> tuple:
    """``(t (L,), States (L, 7 each))`` of a checked throw, as float64 tensors."""
    return torch.from_numpy(throw.t.copy()), trajopt.States(
        *(torch.from_numpy(x.copy()) for x in (throw.q, throw.dq, throw.ddq, throw.dddq)))


def _jumps(st: trajopt.States, k: int) -> tuple:
    """Largest one-sample change of q, dq, ddq across sample k (at 1 kHz)."""
    return tuple(float((x[k] - x[k - 1]).abs().max()) for x in (st.q, st.dq, st.ddq))


def test_retargeted_trajectory_is_continuous_at_both_switches_and_feasible_throughout(planner):
    tau1 = tt.task_from_polar(torch.tensor(1.4), torch.tensor(0.2), torch.tensor(0.1)).float()
    tau2 = tt.task_from_polar(torch.tensor(1.8), torch.tensor(-0.3), torch.tensor(0.25)).float()
    throw = planner.plan(tau1, 100, seed=3)
    at = round(0.5 * throw.release_time, 3)
    # a re-target may find no feasible transition into its nearest candidates (it then keeps the
    # plan, tested elsewhere; seed 4 does); seed 5's switches, and the properties below are its
    moved = planner.retarget(throw, tau2, at, 100, seed=5, budget_ms=1e4)
    assert moved.replans[-1].ok, moved.replans[-1].reason
    assert moved.switch_times[0] == pytest.approx(at) and len(moved.switch_times) == 2
    t, st = _executed(moved)
    lim = PANDA.limits
    dt = float(t[1] - t[0])
    for sw in moved.switch_times:
        k = int(round(sw / dt))
        dq_jump, ddq_jump = _jumps(st, k)[1:]
        # Continuous: one sample changes dq by at most ddq_max dt and ddq by at most dddq_max dt.
        assert dq_jump <= max(lim.ddq_max) * dt * 1.01
        assert ddq_jump <= max(lim.dddq_max) * dt * 1.01
    # The release of the executed throw lands at the new target, by an independent flight.
    k = int(round(moved.release_time / dt))
    err = independent_landing_error(st.q[k].numpy(), st.dq[k].numpy(), tau2.double().numpy())
    assert err < tt.SUCCESS_TOLERANCE + 0.01


def test_warm_up_takes_the_objects_alive_out_of_the_full_collections_walk(planner):
    """After warm_up, a full garbage collection no longer walks the objects of torch, the model and
    the planner (gc.freeze): it would otherwise fall, at 85-100 ms, inside some planning call."""
    import gc

    gc.unfreeze()
    try:
        planner.warm_up(freeze_gc=False)
        assert gc.get_freeze_count() == 0
        t0 = time.perf_counter()
        gc.collect()
        walked = time.perf_counter() - t0
        planner.warm_up()
        assert gc.get_freeze_count() > 10_000
        t0 = time.perf_counter()
        gc.collect()
        assert time.perf_counter() - t0 < 0.5 * walked, (walked, time.perf_counter() - t0)
    finally:
        gc.unfreeze()


def test_derivatives_summed_in_float32_keep_float64_positions_and_the_check_reads_float64_where_it_must(
        planner):
    """The check's float32 pass takes the plan's derivatives summed in float32 (its positions in
    float64): on the shipped model's planned latents, they are within 5e-6 of each one's largest
    value of the float64 decode and of the decoder evaluated directly, and the positions are
    within 1e-14 rad. The executed throw carries the float64 derivatives at rest at both ends and
    about its release, where the landing and the window are read."""
    plans, cache = planner.plans, planner.plans.cache64
    L = cache.t.shape[0]
    for i, (r, h, theta) in enumerate(((1.3, 0.0, 0.0), (1.7, 0.25, 0.4), (1.95, 0.1, -0.6))):
        throw = planner.plan(pl.target(r, h, theta=theta), 100, seed=i)
        z = throw.schedule.plans[-1].z.double()
        with torch.no_grad():
            exact = cache.decode(plans.decoder64, z)
            some = torch.tensor([0, 1, 777, 2500, L - 2, L - 1])
            direct = plans.decoder64(z, cache.t[some], order=3)
            for rows in (slice(None), slice(300, 4100)):
                mixed = cache.decode(plans.decoder64, z, rows=rows, derivatives32=True)
                torch.testing.assert_close(mixed.q, exact.q[:, rows], rtol=0, atol=1e-14)
                for x, y in zip((exact.dq, exact.ddq, exact.dddq), (mixed.dq, mixed.ddq, mixed.dddq)):
                    x = x[:, rows]
                    assert 0 < float((y - x).abs().max()) <= 5e-6 * float(x.abs().max())
            mixed = cache.decode(plans.decoder64, z, derivatives32=True)
            for x, y in zip((direct.dq, direct.ddq, direct.dddq), (mixed.dq, mixed.ddq, mixed.dddq)):
                torch.testing.assert_close(y[:, some], x, rtol=0, atol=5e-6 * float(x.abs().max()))
        # what the check keeps: float64 at rest at both ends, and about the release
        d = plans.trajectory(z, torch.tensor(throw.t), throw.schedule.plans[-1].theta)
        k = int(round(throw.release_time * 1000))
        reach = int(round(planner.config.window_cap * 1000)) + 1
        for got, want in ((throw.dq, d.dq[0]), (throw.ddq, d.ddq[0]), (throw.dddq, d.dddq[0])):
            for part in (slice(0, 1), slice(-1, None), slice(k - reach, k + reach + 1)):
                np.testing.assert_allclose(got[part], want[part].numpy(), rtol=0, atol=1e-12)
        assert np.abs(throw.dq[[0, -1]]).max() < 1e-12 and np.abs(throw.ddq[[0, -1]]).max() < 1e-12
    # a re-target: the state its transition hands over to, which the float64 pass decides, carries
    # the float64 derivatives, and the transition's own states are its closed form's
    moved = planner.retarget(throw, pl.target(1.4, 0.1, theta=0.3), round(0.5 * throw.release_time, 3), 100,
                             seed=7, budget_ms=1e4)
    pieces = moved.schedule.pieces
    assert moved.replans[-1].ok and [pc.kind for pc in pieces] == ["plan", "transition", "plan"]
    handover = int(round(pieces[1].t1 * 1000))
    times = torch.tensor(moved.t[int(round(pieces[1].t0 * 1000)):handover + 1])
    exact = plans.sample_pieces(pieces, times)
    for got, want in ((moved.dq, exact.dq), (moved.ddq, exact.ddq), (moved.dddq, exact.dddq)):
        np.testing.assert_allclose(got[handover - times.numel() + 1:handover + 1], want.numpy(),
                                   rtol=0, atol=1e-12)


def test_a_retargets_check_takes_the_samples_already_sent_as_sent_and_judges_as_a_whole_check(planner):
    """The samples before the switch are the current throw's, bit for bit (what the robot has been
    sent), and the check of the rest gives the verdict, margins, torques and peak TCP speed of a
    check of the whole new trajectory, run here without the current throw."""
    tau1, tau2 = pl.target(1.5, 0.1, theta=0.2), pl.target(1.8, 0.2, theta=-0.3)
    throw = planner.plan(tau1, 100, seed=3)
    at = round(0.5 * throw.release_time, 3)
    moved = planner.retarget(throw, tau2, at, 100, seed=5, budget_ms=1e4)
    assert moved.replans[-1].ok, moved.replans[-1].reason
    k = int(round(at * 1000))
    assert planner.check.shared_samples(moved.schedule, throw) == k
    for new, old in ((moved.q, throw.q), (moved.dq, throw.dq), (moved.ddq, throw.ddq),
                     (moved.dddq, throw.dddq), (moved.effort, throw.effort)):
        assert np.array_equal(new[:k], old[:k])
    whole = planner.check.execute(moved.schedule, None)  # no previous throw: every sample evaluated
    np.testing.assert_allclose(moved.q, whole.q, rtol=0, atol=1e-9)
    # the derivatives where the float32 pass decided are summed in float32, by one product over the
    # whole grid or one per order over a part of it: within 5e-6 of each one's largest value
    for new, full in ((moved.dq, whole.dq), (moved.ddq, whole.ddq), (moved.dddq, whole.dddq)):
        np.testing.assert_allclose(new, full, rtol=0, atol=5e-6 * np.abs(full).max())
    np.testing.assert_allclose(moved.effort, whole.effort, rtol=0, atol=1e-4)
    assert moved.margins.keys() == whole.margins.keys()
    for cat in whole.margins:
        assert moved.margins[cat] == pytest.approx(whole.margins[cat], abs=1e-5), cat
    assert moved.worst_row == pytest.approx(whole.worst_row, abs=1e-5)
    assert moved.peak_tcp_speed == pytest.approx(whole.peak_tcp_speed, abs=1e-5)
    # the peak from the robot's own FK over the whole executed trajectory, independently
    q, dq = (torch.from_numpy(x.copy()) for x in (moved.q, moved.dq))
    v, _ = robot.tcp_velocity(q, dq, PANDA.model)
    assert moved.peak_tcp_speed == pytest.approx(float(torch.linalg.vector_norm(v, dim=-1).max()), abs=1e-5)
    # a schedule whose first piece is not the throw's shares nothing with it, nor does a throw checked
    # for another robot's description
    other = planner.plan(tau2, 100, seed=8)
    assert planner.check.shared_samples(other.schedule, throw) == 0
    foreign = copy.copy(throw)
    foreign.robot = robots.FR3
    assert planner.check.shared_samples(moved.schedule, foreign) == 0
    # re-targeted again inside its transition: the plan, and the transition up to the new switch
    pieces = moved.schedule.pieces
    assert pieces[1].kind == "transition" and pieces[1].t1 - pieces[1].t0 > 0.06
    at2 = round(pieces[1].t0 + 0.05, 3)
    again = planner.retarget(moved, pl.target(1.3, 0.0, theta=0.1), at2, 100, seed=6, budget_ms=1e4)
    assert again.replans[-1].ok, again.replans[-1].reason
    k2 = int(round(at2 * 1000))
    assert planner.check.shared_samples(again.schedule, moved) == k2
    assert np.array_equal(again.q[:k2], moved.q[:k2]) and np.array_equal(again.dddq[:k2], moved.dddq[:k2])


@pytest.mark.slow
def test_cli_json_prints_one_object_and_writes_the_log(tmp_path, capsys):
    out = tmp_path / "p.mcap"
    threads = torch.get_num_threads()
    code = plan.main(["--target", "1.5", "0.1", "--theta", "0.3", "--json", "--out", str(out),
                      "--kernels-dir", str(tmp_path / "no_kernels"), "--threads", "1"])
    assert code == 0
    assert torch.get_num_threads() == threads  # main() leaves the caller's threads as they were
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    # no compiled kernels there: one line on stderr says so and how to build them, and it runs eager
    assert "no compiled kernels" in captured.err and "--warm-up" in captured.err
    for key in ("target", "release_time", "predicted_error_m", "n_sampled", "n_checked", "n_kept", "plan_ms",
                "q_start", "log", "release_window_ms", "kernels", "robot", "robot_fingerprint", "stock_arm"):
        assert key in summary
    assert summary["robot"] == "panda" and summary["robot_fingerprint"] == PANDA.fingerprint()
    assert summary["kernels"] == {"rejection_check": "eager", "executed_check": "eager"}
    import planlog

    log = planlog.read_log(str(out))
    assert log.robot == "panda" and log.robot_fingerprint == PANDA.fingerprint()  # the log says it too
    assert log.q[0] == pytest.approx(summary["q_start"], abs=1e-12)  # the robot must be moved here first
    assert abs(log.dq[0]).max() < 1e-9 and abs(log.ddq[0]).max() < 1e-9  # at rest there
    assert abs(log.dq[-1]).max() < 1e-9 and abs(log.ddq[-1]).max() < 1e-9  # and at the end
    assert summary["target"] == pytest.approx([1.5 * math.cos(0.3), 1.5 * math.sin(0.3), 0.1], abs=1e-6)
    assert summary["n_sampled"] == 100 and 1 <= summary["n_kept"] <= summary["n_checked"] <= 100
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
    (["--target", "1.5", "0.1", "--flow-steps", "2.5"], "--flow-steps: '2.5'; accepted: an integer"),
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
    real = planner_sampling.RejectionSampler.screen  # where every planning call gets its candidates

    def none_on_target(self, tau, n=100, generator=None, deadline=None, windows=True):
        s = real(self, tau, n, generator, deadline, windows)
        return dataclasses.replace(s, z=s.z[:0], psi=s.psi[:0], eta=s.eta[:0], error=s.error[:0],
                                   window_est=None if s.window_est is None else s.window_est[:0])

    monkeypatch.setattr(planner_sampling.RejectionSampler, "screen", none_on_target)
    out = tmp_path / "x.mcap"
    code = plan.main(["--target", "1.5", "0.1", "--out", str(out)])
    assert code == 3
    assert "--n" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_retargeted_plan_log_replays_in_pybullet_and_lands_at_the_new_target(tmp_path, capsys):
    import planlog
    import replay

    out = tmp_path / "retarget.mcap"
    code = plan.main(["--target", "1.3", "0.0", "--theta", "0.2", "--retarget", "1.7", "0.2",
                      "--theta2", "-0.2", "--at", "1.0", "--budget-ms", "10000", "--json", "--out", str(out)])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["switch_times"]) == 2 and summary["switch_times"][0] == pytest.approx(1.0)
    assert len(summary["replan_ms"]) == 1 and summary["replan_ms"][0] > 0 and summary["replans"][0]["ok"]
    log = planlog.read_log(str(out))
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
    lim = PANDA.limits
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


@pytest.mark.slow
def test_plan_from_a_given_configuration_joins_the_nearest_candidate_and_replays(tmp_path, capsys):
    import planlog
    import replay

    out = tmp_path / "from_q.mcap"
    q_c = ["0.1", "-0.4", "0.0", "-2.2", "0.0", "1.9", "0.8"]
    code = plan.main(["--target", "1.6", "0.1", "--q-current", *q_c, "--json", "--out", str(out)])
    assert code == 0
    json.loads(capsys.readouterr().out)
    log = planlog.read_log(str(out))
    assert log.q[0] == pytest.approx([float(x) for x in q_c], abs=1e-9)  # starts where the robot is
    assert abs(log.dq[0]).max() < 1e-9 and abs(log.ddq[0]).max() < 1e-9  # at rest
    report = replay.replay(log)
    assert report.ok, ([c.name for c in report.checks if not c.ok], report.landing_error_m)


@pytest.mark.slow
def test_plan_from_q_current_starts_exactly_there_at_rest_in_float64(planner, tmp_path, capsys):
    q_c = [0.123456789012, -0.4, 0.05, -2.2, 0.0, 1.9, 0.8]
    out = tmp_path / "exact.mcap"
    argv = ["--target", "1.5", "0.05", "--q-current", *map(repr, q_c), "--json", "--out", str(out)]
    assert plan.main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    import planlog

    log = planlog.read_log(str(out))
    assert np.abs(log.q[0] - np.array(q_c)).max() <= 1e-9
    assert summary["q_start"] == pytest.approx(q_c, abs=1e-9)
    assert np.abs(log.dq[0]).max() == 0.0 and np.abs(log.ddq[0]).max() == 0.0


def test_an_exhausted_time_budget_keeps_the_current_plan_and_returns_at_once(planner):
    g = torch.Generator().manual_seed(5)
    tau1 = tt.task_from_polar(torch.tensor(1.3), torch.tensor(0.0), torch.tensor(0.0)).float()
    tau2 = tt.task_from_polar(torch.tensor(1.9), torch.tensor(1.5), torch.tensor(0.25)).float()
    throw = planner.plan(tau1, 100, generator=g)
    at = round(0.5 * throw.release_time, 3)
    for budget in (0.0, 5.0):
        t0 = time.perf_counter()
        kept = planner.retarget(throw, tau2, at, 100, generator=g, budget_ms=budget)
        elapsed = 1e3 * (time.perf_counter() - t0)
        assert not kept.replans[-1].ok and "out of time" in kept.replans[-1].reason
        # the current plan, unchanged
        assert kept.schedule.pieces is throw.schedule.pieces and kept.tau is throw.tau
        # the budget is checked before every step; the longest single step (the 100 x 100-point
        # rejection check) is the most it can overrun by
        assert elapsed < budget + 60.0, elapsed
    ok = planner.retarget(throw, tau2, at, 100, generator=g, budget_ms=1e4)
    assert ok.replans[-1].ok and ok.replans[-1].ms < 1e4


def test_a_retargets_budget_and_its_reported_time_cover_the_float64_check_of_the_new_throw(planner,
                                                                                           monkeypatch):
    g = torch.Generator().manual_seed(7)
    tau1, tau2 = pl.target(1.3, 0.0), pl.target(1.7, 0.2, theta=-0.2)
    throw = planner.plan(tau1, 100, generator=g)
    at = round(0.4 * throw.release_time, 3)
    t0 = time.perf_counter()
    ok = planner.retarget(throw, tau2, at, 100, seed=3, budget_ms=1e5)
    wall = 1e3 * (time.perf_counter() - t0)
    assert ok.replans[-1].ok and ok.schedule.pieces is not throw.schedule.pieces
    # measured outside >= reported >= the float64 check's own time (ThrowCheck's clock)
    assert wall >= ok.replans[-1].ms >= ok.check_ms > 0.0, (wall, ok.replans[-1].ms, ok.check_ms)
    # A check that would end past the deadline is not started: the current plan is kept, saying so.
    monkeypatch.setattr(planner.check, "expected_ms", lambda schedule, states=None: 1e9)
    kept = planner.retarget(throw, tau2, at, 100, seed=3, budget_ms=1e5)
    assert not kept.replans[-1].ok and "float64 1 kHz check" in kept.replans[-1].reason
    assert kept.schedule.pieces is throw.schedule.pieces
    monkeypatch.undo()
    # A joined candidate that fails the float64 check gives way to the next one in the ranking.
    tried = []
    execute = planner.check.execute

    def first_fails(schedule, *args, **kwargs):
        tried.append(schedule)
        if len(tried) == 1:
            raise pl.NoFeasiblePlan("a failure for the test", 100)
        return execute(schedule, *args, **kwargs)

    monkeypatch.setattr(planner.check, "execute", first_fails)
    second = planner.retarget(throw, tau2, at, 100, seed=3, budget_ms=1e5)
    assert len(tried) >= 2 and second.replans[-1].ok, (len(tried), second.replans[-1])
    first_z, second_z = tried[0].plans[-1].z, tried[-1].plans[-1].z
    assert torch.equal(first_z, ok.schedule.plans[-1].z)  # the same ranking as the first call's
    assert not torch.equal(first_z, second_z) and torch.equal(second.schedule.plans[-1].z, second_z)


def test_no_switch_is_planned_after_the_last_safe_switch_point(planner):
    g = torch.Generator().manual_seed(6)
    tau = tt.task_from_polar(torch.tensor(1.5), torch.tensor(0.0), torch.tensor(0.1)).float()
    throw = planner.plan(tau, 100, generator=g)
    late = round(throw.release_time - 0.5 * planner.config.safe_switch_margin, 3)
    kept = planner.retarget(throw, tau, late, 100, generator=g, budget_ms=1e4)
    assert not kept.replans[-1].ok and "last safe switch point" in kept.replans[-1].reason
    assert kept.schedule.pieces is throw.schedule.pieces


@pytest.mark.slow
def test_track_switches_at_each_report_and_throws_at_the_last_report_before_the_safe_point(planner, tmp_path):
    import planlog
    import replay

    box = {"box": [[0.0, 1.5, 0.1, 0.0], [0.3, 1.55, 0.1, 0.1], [0.6, 1.6, 0.12, 0.2],
                   [5.0, 1.2, 0.0, -0.5]]}  # the last report comes after any safe switch point
    track = tmp_path / "box.json"
    track.write_text(json.dumps(box))
    reports = plan.read_track(str(track))
    g = torch.Generator().manual_seed(0)
    throw = planner.plan(reports[0][1], 100, generator=g)
    # the time bound is the command line's business (and bench/track.py's); here a loaded CI
    # machine must not turn a replan into a kept plan
    throw = planner.track(throw, reports, 100, generator=g, budget_ms=1e4)
    replans = throw.replans
    assert [r.trigger for r in replans] == pytest.approx([0.3, 0.6])  # t = 0 equals the start: no replan
    assert [r.switch for r in replans] == pytest.approx([0.4, 0.7])  # switch_delay after each report
    assert all(r.ok for r in replans), replans
    # each replan switches into a transition and from it into its plan; a replan that comes while
    # the previous transition runs cuts it, so there are 3 or 4 switches
    assert {0.4, 0.7} <= set(throw.switch_times) and len(throw.switch_times) in (3, 4)
    # the throw goes to the last report before the last safe switch point
    want = tt.task_from_polar(torch.tensor(1.6), torch.tensor(0.2), torch.tensor(0.12))
    torch.testing.assert_close(throw.tau.double(), want.double(), atol=1e-6, rtol=0)
    t, st = _executed(throw)
    _, blob = checkpoint_io.load_checkpoint(CHECKPOINT)
    out = str(tmp_path / "track.mcap")
    logwriter.write_plan_log(out, throw, logwriter.LogSource.of_checkpoint(CHECKPOINT, blob))
    log = planlog.read_log(out)
    assert [pm.stamp for pm in log.plans] == pytest.approx([0.0, *throw.switch_times])
    lim = PANDA.limits
    dt = float(log.t[1] - log.t[0])
    for sw in throw.switch_times:  # q, dq, ddq continuous at every switch, read from the log
        k = int(round(sw / dt))
        assert abs(log.q[k] - log.q[k - 1]).max() <= max(lim.dq_max) * dt
        assert abs(log.dq[k] - log.dq[k - 1]).max() <= max(lim.ddq_max) * dt
        assert abs(log.ddq[k] - log.ddq[k - 1]).max() <= max(lim.dddq_max) * dt
    report = replay.replay(log)
    assert report.ok, report.table()


@pytest.mark.slow
def test_track_on_the_command_line_reports_every_replan_within_the_switch_delay(tmp_path, capsys):
    track = tmp_path / "box.json"
    track.write_text(json.dumps({"box": [[0.0, 1.5, 0.1, 0.0], [0.4, 1.6, 0.1, 0.1]]}))
    out = tmp_path / "track.mcap"
    code = plan.main(["--target", "1.5", "0.1", "--track", str(track), "--budget-ms", "10000", "--json",
                      "--out", str(out)])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["replans"]) == 1 and summary["replans"][0]["switch"] == pytest.approx(0.5)
    assert len(summary["replan_ms"]) == 1
    # capped at the switch delay whatever --budget-ms says: kept, or ready in time
    assert summary["replan_ms"][0] <= 1e3 * pl.PlannerConfig().switch_delay + 60.0
    assert out.exists()


@pytest.mark.parametrize("doc, needle", [
    ("not json", "not JSON"),
    ('{"box": []}', "at least one report"),
    ('{"box": [[0.0, 1.5, 0.1]]}', "[t, r, h, theta]"),
    ('{"box": [[0.5, 1.5, 0.1, 0.0], [0.2, 1.6, 0.1, 0.0]]}', "increase"),
    ('{"box": [[0.0, 2.5, 0.1, 0.0]]}', "r in [1.1, 2.0]"),
])
def test_bad_track_files_exit_2_naming_what_is_wrong(doc, needle, tmp_path, capsys):
    track = tmp_path / "box.json"
    track.write_text(doc)
    code = plan.main(["--target", "1.5", "0.1", "--track", str(track), "--out", str(tmp_path / "x.mcap")])
    assert code == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.slow
def test_serve_answers_every_line_in_order_and_survives_bad_requests(tmp_path):
    import io

    import planlog

    good1, good2 = tmp_path / "a.mcap", tmp_path / "b.mcap"
    lines = [json.dumps({"target": [1.5, 0.1], "theta": 0.2, "out": str(good1)}),
             "this is not json",
             json.dumps({"target": [2.5, 0.1]}),
             json.dumps({"theta": 0.1}),
             json.dumps({"target": [1.4, 0.0], "speed": 3}),
             json.dumps({"target": [1.7, 0.2], "q_current": [0.1, -0.4, 0.0, -2.2, 0.0, 1.9, 0.8], "seed": 3,
                         "out": str(good2)})]
    stdout = io.StringIO()
    assert plan.main(["--serve"], stdin=io.StringIO("\n".join(lines) + "\n"), stdout=stdout) == 0
    answers = [json.loads(x) for x in stdout.getvalue().splitlines()]
    assert [a["ok"] for a in answers] == [True, False, False, False, False, True]
    for a, needle in zip(answers[1:5], ("not JSON", "r in [1.1, 2.0]", '"target" is required', "speed")):
        assert needle in a["error"]
    assert answers[0]["log"] == str(good1) and answers[5]["log"] == str(good2)
    for a in (answers[0], answers[5]):  # each answer names the robot and what its stock arm would say
        assert a["robot"] == "panda" and a["robot_fingerprint"] == PANDA.fingerprint()
        assert a["stock_arm"]["accepts"] == (a["stock_arm"]["peak_tcp_speed"] <= PANDA.stock_tcp_speed)
    assert answers[0]["target"] == pytest.approx([1.5 * math.cos(0.2), 1.5 * math.sin(0.2), 0.1], abs=1e-6)
    # end of input waited for the background writer: both logs are whole and replay
    for path, a in ((good1, answers[0]), (good2, answers[5])):
        log = planlog.read_log(str(path))
        assert log.q[0] == pytest.approx(a["q_start"], abs=1e-12)
    assert not list(tmp_path.glob("*.tmp"))


def test_planner_trajectory_reads_the_float64_cache_on_the_1khz_grid_and_evaluates_off_it(planner):
    g = torch.Generator().manual_seed(1)
    c = planner.candidates(torch.tensor([1.5, 0.0, 0.1]), 20, g)
    z = c.z[:1]
    on = torch.tensor([0.0, 0.25, 1.0, 2.001, 4.999, 5.0], dtype=torch.float64)
    cached = planner.trajectory(z, on, 0.3)
    with torch.no_grad():
        direct = planner.decoder64(z.double(), on)
    direct_q = tt.rotate_joint1(direct.q, 0.3)
    pairs = ((cached.q, direct_q), (cached.dq, direct.dq), (cached.ddq, direct.ddq),
             (cached.dddq, direct.dddq))
    for a, b in pairs:
        assert a.dtype == torch.float64
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    off = planner.trajectory(z, on + 2.5e-4, 0.3)  # between grid points: evaluated, not cached
    assert float((off.q - cached.q).abs().max()) > 0


def test_a_latent_decoded_again_reuses_its_float64_psi_and_each_latent_has_its_own(planner):
    """PlanTrajectories keeps psi(z) of its last few latents: decoding one again runs no MLP and gives
    the same states bit for bit; another latent, or one evicted, is decoded afresh, and every
    decode equals the decoder's own on those times."""
    g = torch.Generator().manual_seed(2)
    zs = planner.candidates(torch.tensor([1.6, 0.0, 0.15]), 12, g).z
    plans = planner.plans
    calls = []
    hook = plans.decoder64.psi.register_forward_hook(lambda *a: calls.append(1))
    t = torch.arange(0, 5001, 7, dtype=torch.float64) / 1000.0
    try:
        first = plans.trajectory(zs[:1], t, 0.0)
        n = len(calls)
        again = plans.trajectory(zs[:1].clone(), t, 0.0)  # an equal latent, another tensor
        assert len(calls) == n
        for name in ("q", "dq", "ddq", "dddq"):
            assert torch.equal(getattr(first, name), getattr(again, name)), name
        for i in range(1, 1 + planner_timeline.PSI_KEPT):  # others fill the cache, each decoded afresh
            before = len(calls)
            other = plans.trajectory(zs[i:i + 1], t, 0.0)
            assert len(calls) == before + 1
            with torch.no_grad():
                direct = plans.decoder64(zs[i:i + 1].double(), t)
            torch.testing.assert_close(other.q, direct.q, rtol=0, atol=1e-12)
            torch.testing.assert_close(other.dddq, direct.dddq, rtol=0, atol=1e-9)
        before = len(calls)
        plans.trajectory(zs[:1], t, 0.0)  # the first latent was evicted: its psi is computed again
        assert len(calls) == before + 1
    finally:
        hook.remove()


@pytest.fixture(scope="module")
def checked(planner):
    """One throw of the planner's float64 check."""
    return planner.plan(pl.target(1.3, 0.0), seed=1)


@pytest.fixture(scope="module")
def independent(bullet, checked, tmp_path_factory):
    """What PyBullet and closed forms say of ``checked``'s 1 kHz samples, per sample: the torques
    (PyBullet's inverse dynamics of ``robot.urdf_text``, the hand a link of its own), the wrist's
    linear and the hand's angular velocity, and the capsules' lowest point above the floor
    (PyBullet's link frames)."""
    p, client = bullet
    path = tmp_path_factory.mktemp("urdf") / "panda.urdf"
    path.write_text(robot.urdf_text(PANDA.model, PANDA.joint_names, hand_as_link=True))
    body = p.loadURDF(str(path), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                      physicsClientId=client)
    p.setGravity(0, 0, -9.81, physicsClientId=client)  # SPEC section 3
    link = {f"link{i}": i - 1 for i in range(1, 8)} | {"flange": 7, "hand": 8}  # the URDF's link indices
    floor = [c for c in PANDA.model.capsules if c[0] in PANDA.model.floor_capsules]
    frames = sorted({c[1] for c in floor})
    torque, v_wrist, w_hand, clearance = [], [], [], []
    for q, dq, ddq in zip(checked.q, checked.dq, checked.ddq):
        for j in range(7):
            p.resetJointState(body, j, float(q[j]), float(dq[j]), physicsClientId=client)
        torque.append(p.calculateInverseDynamics(body, q.tolist(), dq.tolist(), ddq.tolist(),
                                                 physicsClientId=client))
        states = dict(zip(["link7", "hand", *frames], p.getLinkStates(
            body, [link["link7"], link["hand"], *(link[f] for f in frames)], computeLinkVelocity=1,
            computeForwardKinematics=1, physicsClientId=client)))
        st = states["link7"]  # velocity of the link's COM: moved to the frame's origin (the wrist)
        w = np.array(st[7])
        v_wrist.append(np.array(st[6]) - np.cross(w, np.array(st[0]) - np.array(st[4])))
        w_hand.append(states["hand"][7])
        lowest = math.inf
        for _, frame, radius, a, b in floor:
            R = np.array(p.getMatrixFromQuaternion(states[frame][5])).reshape(3, 3)
            for end in (a, b):
                lowest = min(lowest, float((R @ np.array(end) + np.array(states[frame][4]))[2]) - radius)
        clearance.append(lowest)
    return {"torque": np.array(torque), "v_wrist": np.array(v_wrist), "w_hand": np.array(w_hand),
            "clearance": np.array(clearance)}


def _worst_rows(throw: pl.ExecutedThrow, bullet_answers: dict, lim: robot.Limits) -> dict:
    """The worst row of each category but COL over every sample of ``throw`` against ``lim``, in the
    closed forms of throw_task's table, from the samples themselves and PyBullet's answers."""
    q_min, q_max = np.array(lim.q_min), np.array(lim.q_max)
    half = 0.5 * (q_max - q_min)
    return {
        "JL": max(((throw.q - q_max) / half).max(), ((q_min - throw.q) / half).max()),
        "JVL": (np.abs(throw.dq) / np.array(lim.dq_max) - 1).max(),
        "JAL": (np.abs(throw.ddq) / np.array(lim.ddq_max) - 1).max(),
        "JJL": (np.abs(throw.dddq) / np.array(lim.dddq_max) - 1).max(),
        "JTL": (np.abs(bullet_answers["torque"]) / np.array(lim.torque_max) - 1).max(),
        "CVL": max((np.linalg.norm(bullet_answers["v_wrist"], axis=1) / lim.v_max - 1).max(),
                   (np.linalg.norm(bullet_answers["w_hand"], axis=1) / lim.w_max - 1).max()),
        "FLR": ((lim.min_floor_clearance - bullet_answers["clearance"]) / 0.1).max(),
    }


def test_only_the_planners_check_makes_an_executed_throw_and_only_that_can_be_logged(checked, tmp_path):
    throw = checked
    assert isinstance(throw, pl.ExecutedThrow) and throw.worst_row <= 0
    with pytest.raises(TypeError, match="1 kHz check"):
        pl.ExecutedThrow(PANDA, throw.schedule, throw.t, (throw.q, throw.dq, throw.ddq, throw.dddq),
                         throw.effort, dict(throw.margins), throw.predictions, throw.worst_row, 0.0, (0,),
                         0.002)
    with pytest.raises(ValueError):  # the checked arrays are read-only
        throw.q[0, 0] = 1.0
    # and in C order, (L, 7) row by row, whatever layout the check decoded them in
    arrays = (throw.t, throw.q, throw.dq, throw.ddq, throw.dddq, throw.effort)
    assert all(x.flags.c_contiguous for x in arrays)
    source = logwriter.LogSource({"model": "test"}, {})
    with pytest.raises(TypeError, match="ExecutedThrow"):
        logwriter.write_plan_log(str(tmp_path / "x.mcap"), throw.schedule, source)  # unchecked
    assert not (tmp_path / "x.mcap").exists()


def test_the_float64_check_holds_every_margined_limit_by_pybullets_and_closed_form_answers(checked,
                                                                                             independent):
    """Recomputed without the planner's code: every category but COL holds against the safety-margined
    limits at every 1 kHz sample, and the check's worst row is no better than the worst of them."""
    worst = _worst_rows(checked, independent, PANDA.limits.with_margin(robot.SafetyMargin()))
    assert all(w <= 0 for w in worst.values()), worst
    assert max(worst.values()) <= checked.worst_row + 1e-4  # the torques: PyBullet within 1e-4 N m
    assert checked.worst_row <= 0


def test_the_log_carries_the_effort_and_margins_of_the_planners_one_pass(checked, independent, tmp_path):
    """What the log holds is the throw's own pass (float32 over its float64 states), and that pass is
    right: the effort is PyBullet's inverse dynamics of the logged states, the margins each
    category's worst row against the nominal limits as closed forms and PyBullet give them."""
    import planlog

    throw = checked
    np.testing.assert_allclose(throw.effort, independent["torque"], rtol=0, atol=1e-4)
    want = _worst_rows(throw, independent, PANDA.limits)
    assert set(throw.margins) == set(tt.row_layout(PANDA.limits).categories)
    for category, value in want.items():
        # PyBullet's torques agree within 1e-4 N m, its link orientations (quaternions) within 1e-7 m;
        # the float32 pass within 1e-5 (planner_check.REPORT32_GUARD / 10)
        tol = {"JTL": 1e-4}.get(category, 1e-5)
        assert throw.margins[category] == pytest.approx(value, abs=tol), category
    out = str(tmp_path / "m.mcap")
    logwriter.write_plan_log(out, throw, logwriter.LogSource({"model": "test"}, {}))
    log = planlog.read_log(out)
    np.testing.assert_array_equal(log.effort, throw.effort)
    assert log.plans[-1].constraint_margins == dict(throw.margins)
    assert log.robot == "panda" and log.robot_fingerprint == PANDA.fingerprint()


@pytest.mark.parametrize("description", [PANDA, robots.FR3], ids=["panda", "fr3"])
def test_the_checks_float32_pass_is_within_a_tenth_of_its_guard_of_the_float64_pass(description, checked):
    """The float32 pass decides a throw only when its worst row lies REPORT32_GUARD inside the limit;
    that is sound because its rows, nominal worsts and TCP speeds stay within a tenth of the
    guard of the float64 pass's, on states across the joint ranges and beyond most rate limits,
    and on a shipped throw's own 1 kHz samples."""
    import planner_check

    lim, nominal, arm = tt.solver_limits(description), description.limits, description.model
    cases = [states_in_layout(4000, torch.float64, seed, description.limits) for seed in (0, 1)]
    if description is PANDA:
        cases.append([torch.from_numpy(np.ascontiguousarray(x.T)) for x in
                      (checked.q, checked.dq, checked.ddq, checked.dddq)])
    bound = planner_check.REPORT32_GUARD / 10
    for s64 in cases:
        want = tt.state_report_rows(*s64, lim, nominal, arm)
        got = tt.state_report_rows(*(x.float() for x in s64), lim, nominal, arm)
        assert got[0].dtype == torch.float32
        assert float((got[0].double() - want[0]).abs().max()) < bound
        assert float((got[1].double() - want[1]).abs().max()) < bound
        assert float((got[3].double() - want[3]).abs().max()) < bound  # each state's TCP speed
        # torques within 1e-3 N m (0.0012 % of the smallest torque limit, 12 N m)
        assert float((got[2].double() - want[2]).abs().max()) < 1e-3


def test_a_throw_within_the_guard_of_a_limit_is_decided_by_the_float64_pass(planner, monkeypatch):
    """With the guard wider than the throw's distance to its limit the float64 pass runs and its
    effort is float64 RNEA exactly; with the default guard the float32 pass decides, and its
    effort is RNEA to float32 precision."""
    import planner_check

    tau = pl.target(1.3, 0.0)
    fast = planner.plan(tau, seed=1)
    assert fast.worst_row < -planner_check.REPORT32_GUARD
    assert fast.schedule.phases["rows64"] == 0.0 and fast.schedule.phases["rows32"] > 0
    monkeypatch.setattr(planner_check, "REPORT32_GUARD", 1.0)  # every throw is within 1.0 of a limit
    exact = planner.plan(tau, seed=1)
    assert exact.schedule.phases["rows64"] > 0
    np.testing.assert_array_equal(exact.q, fast.q)
    ref = robot.inverse_dynamics(*(torch.from_numpy(x.copy()) for x in (exact.q, exact.dq, exact.ddq)),
                                 PANDA.model).numpy()
    np.testing.assert_allclose(exact.effort, ref, rtol=0, atol=1e-9)
    gap = float(np.abs(fast.effort - ref).max())
    assert 0 < gap < 1e-3
    assert exact.worst_row == pytest.approx(fast.worst_row, abs=planner_check.REPORT32_GUARD / 10)
    # a re-target's time-optimal transition reaches its rate limits: its states (and the plan's
    # states within the guard: none here) are decided by the float64 pass, whose torques the throw
    # then carries
    monkeypatch.setattr(planner_check, "REPORT32_GUARD", 1e-4)
    moved = planner.retarget(fast, pl.target(1.5, 0.1, 0.4), pl.on_grid(0.5 * fast.release_time), seed=3,
                             budget_ms=1e5)
    assert moved.replans[-1].ok and moved.schedule.phases["rows64"] > 0
    lim = tt.solver_limits(PANDA)
    s64 = [torch.from_numpy(np.ascontiguousarray(x.T)) for x in (moved.q, moved.dq, moved.ddq, moved.dddq)]
    per_state = tt.state_report_rows(*s64, lim, PANDA.limits, PANDA.model)[0].amax(0).numpy()
    near = per_state > -planner_check.REPORT32_GUARD
    tr = [p for p in moved.schedule.pieces if p.kind == "transition"][0]
    inside = (moved.t >= tr.t0) & (moved.t <= tr.t1)
    assert near[inside].mean() > 0.5 and not near[~inside].any()
    ref = robot.inverse_dynamics(*(torch.from_numpy(x.copy()) for x in (moved.q, moved.dq, moved.ddq)),
                                 PANDA.model).numpy()
    np.testing.assert_allclose(moved.effort[inside], ref[inside], rtol=0, atol=1e-9)
    assert 0 < float(np.abs(moved.effort[~inside] - ref[~inside]).max()) < 1e-3
    assert moved.worst_row == pytest.approx(float(per_state.max()), abs=1e-12)
    # and a planner told to check every state in float64 does, with the same verdict
    exact_planner = pl.Planner(planner.model, dataclasses.replace(planner.config, check_rows32=False))
    every = exact_planner.plan(tau, seed=1)
    assert every.schedule.phases["rows32"] == 0.0 and every.schedule.phases["rows64"] > 0
    np.testing.assert_allclose(every.effort, exact.effort, rtol=0, atol=1e-12)
    assert every.worst_row == pytest.approx(exact.worst_row, abs=1e-12)


def test_the_summary_says_the_robot_and_whether_its_stock_arm_accepts_the_throw(checked):
    """The peak TCP speed of the summary is the one of the 1 kHz samples, by central differences of
    the TCP's positions; a stock Panda's bound is 2 m/s (users' reports)."""
    throw = checked
    summary = throw.summary()
    assert summary["robot"] == "panda" and summary["robot_fingerprint"] == PANDA.fingerprint()
    p = robot.forward_kinematics(torch.from_numpy(throw.q.copy()), PANDA.model).frame("tcp")[1].numpy()
    speed = np.linalg.norm(p[2:] - p[:-2], axis=1) / (2e-3)  # (L - 2,) at the inner samples
    stock = summary["stock_arm"]
    assert stock["peak_tcp_speed"] == pytest.approx(speed.max(), abs=2e-3)
    assert stock["bound"] == 2.0 and "panda-py" in stock["source"]
    assert stock["accepts"] == bool(speed.max() <= 2.0)
    json.dumps(summary, allow_nan=False)  # a JSON answer


def test_the_summary_and_the_log_carry_the_same_float64_predicted_landing(planner, tmp_path):
    import planlog

    throw = planner.plan(pl.target(1.7, 0.2, theta=-0.4), seed=2)
    out = str(tmp_path / "p.mcap")
    logwriter.write_plan_log(out, throw, logwriter.LogSource({"model": "test"}, {}))
    log = planlog.read_log(out)
    assert log.plans[-1].predicted_error_m == throw.summary()["predicted_error_m"]
    # and it is the landing of the float64 release state, by an independent flight
    active = throw.schedule.plans[-1]
    d = planner.trajectory(active.z, torch.tensor([active.eta], dtype=torch.float64), active.theta)
    err = independent_landing_error(d.q[0, 0].numpy(), d.dq[0, 0].numpy(), throw.tau.double().numpy())
    assert err == pytest.approx(throw.predicted_error, abs=1e-9)


def test_a_retargets_samples_do_not_depend_on_the_first_calls_draws(planner, monkeypatch):
    drawn = []
    real = planner_sampling.RejectionSampler.sample

    def recording(self, tau, n, generator=None):
        z = real(self, tau, n, generator)
        drawn.append(z.clone())
        return z

    monkeypatch.setattr(planner_sampling.RejectionSampler, "sample", recording)
    tau1, tau2 = pl.target(1.4, 0.1), pl.target(1.8, 0.2, theta=0.3)
    for n in (100, 37):
        throw = planner.plan(tau1, n, seed=0)
        planner.retarget(throw, tau2, pl.on_grid(0.4 * throw.release_time), 50, seed=9, budget_ms=1e4)
    first_a, retarget_a, first_b, retarget_b = drawn
    assert first_a.shape[0] == 100 and first_b.shape[0] == 37
    torch.testing.assert_close(retarget_a, retarget_b, rtol=0, atol=0)  # the same 50 latents


def _euler_by_hand(flow: dmmp.LatentFlow, cond: torch.Tensor, x0: torch.Tensor, steps: int) -> torch.Tensor:
    """The latent ODE dx/dnu = v(nu, cond, x) from x0 by ``steps`` explicit Euler steps, written out."""
    x, h = x0.clone(), 1.0 / steps
    for i in range(steps):
        x = x + h * flow.net(torch.cat([x, (cond - flow.c_mean) / flow.c_std,
                                        torch.full((x.shape[0], 1), i * h)], 1))
    return x * flow.z_std + flow.z_mean


@pytest.mark.parametrize("steps", [10, 5, 1])  # 10: the paper's ds = 0.1; 5: the default
def test_the_sampler_integrates_the_latent_ode_with_the_configured_euler_steps(planner, steps):
    sampler = planner_sampling.RejectionSampler(planner.model, planner.robot, planner.limits,
                                                pl.PlannerConfig(flow_steps=steps))
    tau = pl.target(1.5, 0.15, theta=0.4)  # the flow sees (r, h) only
    with torch.no_grad():
        z = sampler.sample(tau, 16, torch.Generator().manual_seed(3))
        x0 = torch.randn(16, z.shape[1], generator=torch.Generator().manual_seed(3))
        want = _euler_by_hand(planner.model.flow, torch.tensor([[1.5, 0.15]]).expand(16, 2), x0, steps)
    torch.testing.assert_close(z, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("steps", [0, -3, 2.5, True])
def test_a_flow_step_count_that_is_not_a_positive_integer_is_refused_naming_it(steps):
    with pytest.raises(ValueError, match=r"flow_steps = .*accepted: an integer >= 1"):
        pl.PlannerConfig(flow_steps=steps)


# --------------------------------------------------------------------------------------
# The robot it plans for
# --------------------------------------------------------------------------------------
def test_a_panda_checkpoint_asked_to_plan_for_the_fr3_exits_4_naming_both(capsys, tmp_path):
    out = tmp_path / "x.mcap"
    assert plan.main(["--target", "1.5", "0.1", "--robot", "fr3", "--out", str(out)]) == 4
    err = capsys.readouterr().err
    assert "trained for the panda" in err and "plan for the fr3" in err and plan.DEFAULT_CHECKPOINT in err
    assert not out.exists()
    assert plan.main(["--target", "1.5", "0.1", "--robot", "ur5", "--out", str(out)]) == 2  # not a robot
    assert "fr3" in capsys.readouterr().err and not out.exists()


def _with_robot(model: dmmp.DMMP, description: robot.RobotDescription) -> dmmp.DMMP:
    """A copy of ``model`` (the same weights) whose robot is ``description``."""
    other = copy.deepcopy(model)
    other.robot = description
    return other


@pytest.fixture(scope="module")
def panda_model(planner):
    return planner.model


def test_a_lowered_acceleration_limit_in_the_panda_description_keeps_exactly_the_candidates_within_it(
        planner, panda_model):
    """Joint 1's acceleration limit lowered from 15 to 10.8 rad/s^2: of the same samples, the planner
    keeps those it kept before whose joint 1 stays within the new margined limit at every check point
    and at every 1 kHz sample within ``release_rows`` of the release (a closed form on the
    accelerations, those about the release from the float64 decoder at those times), and fewer of them.
    Some of the candidates the check points alone would keep break the limit about their release."""
    ddq_max = (10.8, *PANDA.limits.ddq_max[1:])
    slower = pl.Planner(_with_robot(panda_model, PANDA.with_limits(ddq_max=ddq_max)))
    assert slower.robot.fingerprint() != PANDA.fingerprint()
    tau = pl.target(1.6, 0.1)
    before = planner.candidates(tau, 100, torch.Generator().manual_seed(0))
    after = slower.candidates(tau, 100, torch.Generator().manual_seed(0))
    cap = 0.97 * 10.8  # SafetyMargin: 3 % off every rate limit
    with torch.no_grad():
        ddq = planner.cache.decode(panda_model.decoder, before.z).ddq.double().numpy()  # (K, L, 7)
    on_grid = (np.abs(ddq[..., 0]) / cap).max(1) <= 1.0
    k = round(1e3 * planner.config.release_rows)
    about_release = []
    for i in range(len(before)):
        ms = round(1e3 * float(before.eta[i])) + np.arange(-k, k + 1)
        d = planner.trajectory(before.z[i:i + 1], torch.from_numpy(ms / 1e3), 0.0, order=2)
        worst = float(d.ddq[0, :, 0].abs().max()) / cap
        assert abs(worst - 1.0) > 1e-4  # no candidate so near the limit that float32 rounding decides
        about_release.append(worst <= 1.0)
    about_release = np.array(about_release)
    assert 0 < len(after) < len(before) and (on_grid & ~about_release).any()
    torch.testing.assert_close(after.z, before.z[torch.from_numpy(on_grid & about_release)], rtol=0, atol=0)
    throw = slower.plan(tau, seed=0)
    assert np.abs(throw.ddq[:, 0]).max() <= 0.97 * 10.8 and throw.robot is slower.robot
    assert throw.summary()["robot_fingerprint"] == slower.robot.fingerprint()


def test_a_lowered_cartesian_limit_in_the_panda_description_leaves_no_feasible_plan(panda_model):
    crawl = pl.Planner(_with_robot(panda_model, PANDA.with_limits(v_max=1.0)))  # 1 m/s at the wrist
    with pytest.raises(pl.NoFeasiblePlan, match="rejection sampling") as info:
        crawl.plan(pl.target(1.6, 0.1), seed=0)
    # The message says how near the samples came: the same draws under the real limit land as many.
    real = pl.Planner(panda_model).sampler.screen(pl.target(1.6, 0.1), 100, torch.Generator().manual_seed(0))
    slow = crawl.sampler.screen(pl.target(1.6, 0.1), 100, torch.Generator().manual_seed(0))
    assert len(slow) == 0 and slow.landed_over_cap == len(real) + real.landed_over_cap > 50
    assert slow.nearest_error == pytest.approx(real.nearest_error, abs=1e-9)
    said = str(info.value)
    assert f"{slow.landed_over_cap} landed but broke the Cartesian speed cap at their release" in said


def test_rejection_drops_exactly_the_candidates_over_the_cartesian_cap_at_their_own_release(panda_model,
                                                                                          monkeypatch):
    """The TCP is fastest near the release, between the check grid's points and between the 1 kHz
    samples about the release: a candidate is kept only if the speed at its own eta holds too. With
    the wrist cap lowered to 3.2 m/s and only the check grid's times (``release_rows`` 0, so that the
    release instant alone is what differs), the candidates the grid alone keeps, less those kept, are
    exactly those whose wrist speed at eta (the float64 trajectory, FK differenced along dq) is over
    the margined cap. With the samples about the release too, the planner keeps a subset of those."""
    capped = pl.Planner(_with_robot(panda_model, PANDA.with_limits(v_max=3.2)),
                        pl.PlannerConfig(release_rows=0.0))
    default = pl.Planner(capped.model)
    kept_default = default.candidates(pl.target(1.9, 0.2), 100, torch.Generator().manual_seed(0))
    tau = pl.target(1.9, 0.2)
    kept = capped.candidates(tau, 100, torch.Generator().manual_seed(0))
    screen = tt.release_screen  # its landing kept, its Cartesian rows at the release all held
    monkeypatch.setattr(tt, "release_screen", lambda q, dq, tau, lim, model, **kw: (
        *screen(q, dq, tau, lim, model, **kw)[:2], torch.zeros((*q.shape[:-1], 1), dtype=q.dtype)))
    grid_only = capped.candidates(tau, 100, torch.Generator().manual_seed(0))
    monkeypatch.undo()
    assert len(kept) < len(grid_only)
    cap = 0.97 * 3.2  # SafetyMargin: 3 % off the Cartesian limit
    over = []
    for i in range(len(grid_only)):
        z, eta = grid_only.z[i:i + 1], float(grid_only.eta[i])
        d = capped.trajectory(z, torch.tensor([eta], dtype=torch.float64), 0.0, order=1)
        q, dq = d.q[0], d.dq[0]  # (1, 7)
        h = 1e-6
        p1 = robot.forward_kinematics(q + h * dq, panda_model.robot.model).frame("link7")[1]
        p0 = robot.forward_kinematics(q - h * dq, panda_model.robot.model).frame("link7")[1]
        over.append(float(torch.linalg.vector_norm((p1 - p0) / (2 * h))) > cap)
    over = torch.tensor(over)
    assert over.any() and not over.all()
    torch.testing.assert_close(kept.z, grid_only.z[~over], rtol=0, atol=0)
    assert 0 < len(kept_default) <= len(kept)
    assert all(any(torch.equal(a, b) for b in kept.z) for a in kept_default.z)


def _fake_kernels(name: str, fingerprint: str) -> kernels.Kernels:
    def unused(*_):
        raise AssertionError("kernels of another robot must not run")

    return kernels.Kernels(report32=unused, report64=unused, release32=unused, release64=unused,
                           folder="kernels/" + name, robot=name, robot_fingerprint=fingerprint)


@pytest.fixture(scope="module")
def tiny_fr3():
    """An untrained DMMP of the FR3, small and fixed by its seed."""
    torch.manual_seed(0)
    cfg = dmmp.DMMPConfig(latent_dim=4, n_bases=8, width=16, depth=1, time_width=16, time_freqs=2,
                          encoder_points=8, flow_width=16, flow_depth=1)
    return dmmp.DMMP(cfg, robots.FR3).eval()


def test_kernels_of_another_robot_or_of_another_version_of_its_description_are_refused(panda_model, tiny_fr3):
    with pytest.raises(ValueError, match="built for the panda.*plans for the fr3"):
        pl.Planner(tiny_fr3, kernels=_fake_kernels("panda", PANDA.fingerprint()))
    with pytest.raises(ValueError, match="built for the fr3.*plans for the panda"):
        pl.Planner(panda_model, kernels=_fake_kernels("fr3", robots.FR3.fingerprint()))
    edited = PANDA.with_limits(v_max=3.0)
    with pytest.raises(ValueError, match=edited.fingerprint()):
        pl.Planner(_with_robot(panda_model, edited), kernels=_fake_kernels("panda", PANDA.fingerprint()))


def test_the_fr3_planner_keeps_what_the_fr3s_limits_allow_and_a_changed_limit_changes_it(tiny_fr3):
    """An untrained FR3 model, with a tolerance that lets every crossing ball count: the rejection
    check holds its samples to the FR3's 52 rows; joint 2's acceleration limit lowered keeps exactly
    those within it (a closed form), and the FR3's joint 6 range decides which q_current it accepts."""
    config = pl.PlannerConfig(success_tol=100.0)
    fr3 = pl.Planner(tiny_fr3, config)
    assert fr3.robot is robots.FR3 and tt.row_layout(fr3.limits).n == 52
    tau = pl.target(1.5, 0.1)
    before = fr3.candidates(tau, 200, torch.Generator().manual_seed(1))
    with torch.no_grad():
        ddq = fr3.cache.decode(tiny_fr3.decoder, before.z).ddq.double().numpy()
    limit = float(np.median(np.abs(ddq[..., 1]).max(1))) / 0.97  # about half the kept stay within it
    slower = pl.Planner(_with_robot(tiny_fr3, robots.FR3.with_limits(ddq_max=(10.0, limit, *(10.0,) * 5))),
                        config)
    after = slower.candidates(tau, 200, torch.Generator().manual_seed(1))
    within = (np.abs(ddq[..., 1]) / (0.97 * limit)).max(1) <= 1.0
    assert len(before) > 50 and 0 < len(after) < len(before)
    torch.testing.assert_close(after.z, before.z[torch.from_numpy(within)], rtol=0, atol=0)
    q = [0.0, 0.0, 0.0, -1.5, 0.0, 0.3, 0.0]  # joint 6 at 0.3 rad: inside the Panda's range, not the FR3's
    assert pl.check_q_current(q, PANDA)[5] == 0.3
    with pytest.raises(pl.BadInput, match="joint 6 = 0.3 rad is outside the fr3's limits"):
        pl.check_q_current(q, robots.FR3)
    with pytest.raises(pl.BadInput, match="joint 6"):
        fr3.plan(tau, seed=0, q_current=torch.tensor(q, dtype=torch.float64))
    wider = robots.FR3.with_limits(q_min=(*robots.FR3.limits.q_min[:5], 0.0, robots.FR3.limits.q_min[6]))
    assert pl.check_q_current(q, wider)[5] == 0.3


def test_warm_up_builds_the_kernels_of_the_checkpoints_robot_and_exits_6_when_it_cannot(monkeypatch, tmp_path,
                                                                                      capsys):
    calls = []

    def failing(description, folder):
        calls.append((description, folder))
        raise RuntimeError("simulated build failure")

    monkeypatch.setattr(kernels, "build", failing)
    assert plan.main(["--warm-up", "--kernels-dir", str(tmp_path)]) == 6
    assert calls == [(PANDA, str(tmp_path))]  # the shipped checkpoint's robot
    assert "simulated build failure" in capsys.readouterr().err
    # without a usable checkpoint there is no robot to build for; bad input is refused before building
    assert plan.main(["--warm-up", "--checkpoint", str(tmp_path / "none.pt")]) == 4
    assert plan.main(["--warm-up", "--target", "2.5", "0.1"]) == 2
    assert len(calls) == 1


def test_lazy_selection_chooses_the_throw_the_exhaustive_one_does_and_counts_what_it_checked(planner):
    """Checking candidates' rows in ranked order, until one passes every check, picks the same throw
    as checking every candidate first (the rule before lazy checking), on targets across the task
    space; each count means one thing: sampled >= on target >= checked >= kept >= tried >= 1, and the
    exhaustive selection keeps exactly what RejectionSampler.candidates keeps from the same draw."""
    g = torch.Generator().manual_seed(3)
    lazy_checks = []
    for i in range(8):
        r, h, th = 1.1 + 0.9 * float(torch.rand(1, generator=g)), 0.3 * float(torch.rand(1, generator=g)), \
            2 * float(torch.rand(1, generator=g)) - 1
        tau = pl.target(r, h, theta=th)
        lazy = planner.select(tau, 100, torch.Generator().manual_seed(i))
        full = planner.select(tau, 100, torch.Generator().manual_seed(i), exhaustive=True)
        kept = planner.candidates(tau, 100, torch.Generator().manual_seed(i))
        assert full.n_kept == len(kept) and full.n_checked == full.n_on_target
        torch.testing.assert_close(torch.sort(full.z, 0).values, torch.sort(kept.z, 0).values, rtol=0, atol=0)
        assert lazy.feasible == full.feasible
        if lazy.feasible:
            torch.testing.assert_close(lazy.z[lazy.chosen], full.z[full.chosen], rtol=0, atol=0)
            np.testing.assert_array_equal(lazy.throw.q, full.throw.q)
            assert 100 >= lazy.n_on_target >= lazy.n_checked >= lazy.n_kept >= lazy.n_tried >= 1
            assert lazy.chosen == lazy.n_kept - 1  # the last kept is the one that passed
            s = lazy.throw.schedule
            assert (s.n_sampled, s.n_checked, s.n_kept) == (100, lazy.n_checked, lazy.n_kept)
            lazy_checks.append(lazy.n_checked)
    assert lazy_checks and max(lazy_checks) < 100  # it did not check them all


def test_checking_in_order_gives_each_candidates_own_verdict_and_screens_the_rest_in_one_batch(planner,
                                                                                                monkeypatch):
    """RejectionSampler.in_order yields the verdict holds() gives each candidate alone, on a target
    where some fail and on one where joint 1 would have to turn beyond its range for every
    candidate; after SCREEN_AFTER failures the next ones are screened in batches, so that the second
    target costs a few checks of their own instead of one per candidate."""
    sampler = planner.sampler
    alone = []
    holds = sampler.holds
    monkeypatch.setattr(sampler, "holds", lambda s, i: alone.append(i) or holds(s, i))
    for tau, all_fail in ((pl.target(1.9, 0.25, theta=0.9), False), (pl.target(1.8, 0.2, theta=2.39), True)):
        s = sampler.screen(tau, 100, torch.Generator().manual_seed(0))
        order = planner_sampling.ranking(s, True).tolist()
        assert len(order) > 20
        alone.clear()
        got = list(sampler.in_order(s, order))
        calls = list(alone)
        want = [holds(s, i) for i in order]
        assert [i for i, _ in got] == order and [h for _, h in got] == want
        if all_fail:
            assert not any(want)
            assert len(calls) == planner_sampling.SCREEN_AFTER  # the rest passed over by the batch
        else:
            assert 0 < sum(want) < len(want)
            assert len(calls) < len(order)  # the batches passed some over


def test_candidates_whose_decoded_positions_leave_the_joint_range_are_passed_over_with_their_verdict(
        planner, monkeypatch):
    """With the positions decoded for the nearest rule (a re-target's candidates), a candidate whose
    positions leave the margined joint range beyond POSITION_GUARD is passed over without a check of
    its own: at an azimuth of 2.3 rad most candidates do, and in_order still yields holds()' verdict
    for every one. Which ones leave the range is computed here from the network at the check times."""
    sampler = planner.sampler
    tau = pl.target(1.5, 0.1, theta=2.3)
    s = sampler.with_positions(sampler.screen(tau, 100, torch.Generator().manual_seed(0), windows=False))
    with torch.no_grad():
        q = planner.model.decoder(s.z, sampler.t).q.double()
    q[..., 0] += 2.3
    lim = planner.limits
    beyond = torch.maximum(q - torch.tensor(lim.q_max, dtype=torch.float64),
                           torch.tensor(lim.q_min, dtype=torch.float64) - q).amax((1, 2))
    assert bool(((beyond - planner_sampling.POSITION_GUARD).abs() > 1e-5).all())  # none at the guard
    out = sampler.out_of_range(s)
    assert out == set(torch.nonzero(beyond > planner_sampling.POSITION_GUARD).flatten().tolist())
    assert 0 < len(out) < len(s)
    alone = []
    holds = sampler.holds
    monkeypatch.setattr(sampler, "holds", lambda s_, i: alone.append(i) or holds(s_, i))
    order = list(range(len(s)))
    got = list(sampler.in_order(s, order))
    assert not set(alone) & out
    assert [h for _, h in got] == [holds(s, i) for i in order]


def test_lazy_joining_joins_the_candidate_that_joining_the_kept_set_joins(planner):
    """Re-targeting checks the rows of candidates as the nearest rule reaches them; the joined
    candidate, its switch and its transition are those of the rule over the candidates rejection
    sampling keeps when every one is checked first."""
    from planner_replan import Tally, nearest_rule

    rp = planner.replanner
    throw = planner.plan(pl.target(1.5, 0.1, theta=0.2), seed=0)
    joined = 0
    cases = [(1.8, 0.2, -0.3, 0.4), (1.2, 0.0, 0.6, 0.6), (1.6, 0.25, 0.1, 0.5)]
    for i, (r, h, th, frac) in enumerate(cases):
        tau2, at = pl.target(r, h, theta=th), pl.on_grid(frac * throw.release_time)
        current = planner.plans.state_at(throw.schedule, at)
        full = planner.candidates(tau2, 100, torch.Generator().manual_seed(i))
        lazy = rp.on_target(tau2, 100, torch.Generator().manual_seed(i))
        lead = planner.config.lead
        a = rp.join(full, nearest_rule(full, planner.t, current.q[0], lead), current, at)
        tally = Tally()
        b = rp.join(lazy, nearest_rule(lazy, planner.t, current.q[0], lead), current, at, tally=tally)
        assert (a is None) == (b is None)
        if a is not None:
            joined += 1
            torch.testing.assert_close(lazy.z[b.row], full.z[a.row], rtol=0, atol=0)
            assert [(p.kind, p.t0, p.t1) for p in b.pieces] == [(p.kind, p.t0, p.t1) for p in a.pieces]
            assert 1 <= tally.kept <= tally.checked <= len(lazy) and tally.kept <= len(full)
    assert joined >= 2


def test_a_draw_with_nothing_on_target_is_no_plan_lazily_and_exhaustively(planner, monkeypatch):
    """When no sample lands on target, both selections report no feasible plan and say why, and the
    benchmarks' exhaustive one counts the task as a failure rather than failing itself."""
    real = planner_sampling.RejectionSampler.screen

    def none_on_target(self, tau, n=100, generator=None, deadline=None, windows=True):
        s = real(self, tau, n, generator, deadline, windows)
        return dataclasses.replace(s, z=s.z[:0], psi=s.psi[:0], eta=s.eta[:0], error=s.error[:0],
                                   window_est=None if s.window_est is None else s.window_est[:0])

    monkeypatch.setattr(planner_sampling.RejectionSampler, "screen", none_on_target)
    for exhaustive in (False, True):
        sel = planner.select(pl.target(1.5, 0.1), 100, torch.Generator().manual_seed(0),
                             exhaustive=exhaustive)
        assert not sel.feasible and sel.throw is None
        assert (sel.n_on_target, sel.n_checked, sel.n_kept) == (0, 0, 0)
        assert "none of 100 candidates passed rejection sampling" in sel.reason
    assert len(planner.candidates(pl.target(1.5, 0.1), 100, torch.Generator().manual_seed(0))) == 0


def test_a_retarget_whose_candidates_all_release_too_soon_says_so(planner):
    """With a join lead longer than any release, the nearest rule admits no switch point in any
    candidate: the re-target keeps the plan and says that no candidate can be joined, not that
    none passed rejection sampling (none of them had its rows checked)."""
    throw = planner.plan(pl.target(1.5, 0.1), seed=0)
    hurried = pl.Planner(planner.model, dataclasses.replace(planner.config, lead=10.0))
    kept = hurried.retarget(throw, pl.target(1.7, 0.2), pl.on_grid(0.5 * throw.release_time), seed=1,
                            budget_ms=1e5)
    assert not kept.replans[-1].ok and kept.schedule.pieces is throw.schedule.pieces
    assert "can be joined" in kept.replans[-1].reason and "rows of" not in kept.replans[-1].reason


def test_the_verbs_run_without_autograd_and_give_the_throw_they_give_with_it_bit_for_bit(planner,
                                                                                          monkeypatch):
    # each verb runs under torch.inference_mode (about 5 % less time); the undecorated verbs under
    # no_grad must give the same arrays, predictions and margins, bit for bit
    tau1, tau2 = pl.target(1.55, 0.12, theta=-0.2), pl.target(1.85, 0.25, theta=0.35)
    reports = [(0.4, pl.target(1.7, 0.2, theta=0.1)), (0.55, pl.target(1.75, 0.15, theta=0.2))]
    runs = []
    for undecorated in (False, True):
        if undecorated:
            for verb in ("select", "plan", "retarget", "track"):
                monkeypatch.setattr(pl.Planner, verb, getattr(pl.Planner, verb).__wrapped__)
        planner.plans._psi.clear()  # each run decodes its latents afresh
        with torch.no_grad():
            throw = planner.plan(tau1, 100, seed=3)
            moved = planner.retarget(throw, tau2, pl.on_grid(0.5 * throw.release_time), 100, seed=4,
                                     budget_ms=1e4)
            tracked = planner.track(throw, reports, 100, seed=5, budget_ms=1e4)
        runs.append((throw, moved, tracked))
    assert runs[0][1].replans[-1].ok and runs[0][2].replans and all(r.ok for r in runs[0][2].replans)
    for a, b in zip(*runs):
        for name in ("q", "dq", "ddq", "dddq", "effort"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.predictions == b.predictions and dict(a.margins) == dict(b.margins)
    # the decorated verbs made inference tensors (no_grad alone would not), the undecorated ones did not
    for decorated, plain in zip(*runs):
        assert decorated.schedule.plans[-1].z.is_inference() and not plain.schedule.plans[-1].z.is_inference()


def test_a_verb_that_runs_first_leaves_the_robots_constants_usable_with_gradients(monkeypatch):
    # the robot's constants (inertials, capsule index) are cached on first use; an eager planner's
    # first rows are computed inside a verb, under inference mode, and must not leave inference
    # tensors there for a later computation with gradients (trajectory optimisation, TMO)
    monkeypatch.setattr(robot, "_CACHE", {})
    model, _ = checkpoint_io.load_checkpoint(CHECKPOINT)
    eager = pl.Planner(model)  # no kernels: the rows run eager, inside the verb
    eager.plan(pl.target(1.5, 0.1), 100, seed=0)
    assert robot._CACHE, "the verb built no constants: the test does not test the cache"
    arm = model.robot.model
    q = torch.randn(4, 7, generator=torch.Generator().manual_seed(0), requires_grad=True)
    robot.inverse_dynamics(q, torch.ones_like(q), torch.ones_like(q), arm).square().sum().backward()
    assert q.grad is not None and bool(torch.isfinite(q.grad).all())
    g = torch.Generator().manual_seed(1)
    q64 = (0.3 * torch.randn(2, 7, generator=g, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: robot.inverse_dynamics(x, torch.ones_like(x), x, arm), (q64,))
