"""The release window: its search against a closed form and a brute-force scan, the replay's independent
check of a claimed window, and the gripper's lead (open_command_time)."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

import ballistics
import checkpoint_io
import logwriter
import plan
import planlog
import planner as pl
import replay
import robots
import spec
import throw_task as tt
from conftest import CHECKPOINT

ARM = robots.PANDA.model


@pytest.fixture(scope="module")
def planner():
    model, _ = checkpoint_io.load_checkpoint(CHECKPOINT)
    return pl.Planner(model)


def test_the_window_of_a_spinning_base_throw_matches_its_closed_form():
    # Only joint 1 turns, at omega: a ball released dt later leaves from the same pose turned by
    # omega dt about the base axis, so it lands turned by omega dt too. With the target where the
    # ball released at t_r lands, the error of a release at t_r + dt is 2 rho sin(omega |dt| / 2),
    # rho the landing's distance from the axis: each side of the window is
    # (2 / omega) asin(tol / (2 rho)), whatever the search.
    q0 = torch.tensor([[0.1, -0.2, 0.0, -1.9, 0.0, 2.2, 0.8]], dtype=torch.float64)
    omega, t_r = 1.7, 1.0
    dq = torch.zeros(1, 7, dtype=torch.float64)
    dq[0, 0] = omega
    p, v = tt.release_state(q0, dq, ARM)
    landing = ballistics.crossing(p, v, 0.0).point[0]
    rho = float(torch.linalg.vector_norm(landing[:2]))
    tol = spec.SUCCESS_TOLERANCE - pl.PlannerConfig().window_margin

    def lands(t):
        t = torch.from_numpy(np.asarray(t, dtype=np.float64))
        q = q0.repeat(t.shape[0], 1)
        q[:, 0] = q0[0, 0] + omega * (t - t_r)
        err, crosses = tt.task_error(q, dq.expand_as(q), landing.expand(t.shape[0], 3), ARM, task_space=None)
        return (crosses & (err < tol)).numpy()

    want = 2.0 / omega * math.asin(tol / (2.0 * rho))
    early, late = ballistics.release_window(lands, t_r, cap=0.2)
    assert 0.005 < want < 0.2
    assert early == pytest.approx(want, abs=6e-5) and late == pytest.approx(want, abs=6e-5)
    # beyond the cap a side reads as the cap; a planned instant that misses has no window
    assert ballistics.release_window(lands, t_r, cap=0.5 * want) == (0.5 * want, 0.5 * want)
    assert ballistics.release_window(lambda t: np.zeros(np.shape(t), bool), t_r, cap=0.05) == (0.0, 0.0)


@pytest.mark.parametrize("r, h, theta", [(1.2, 0.0, 0.3), (1.6, 0.15, -0.5), (2.0, 0.3, 0.0)])
def test_the_executed_throws_window_agrees_with_a_brute_force_scan_at_0p1_ms(planner, r, h, theta):
    throw = planner.plan(pl.target(r, h, theta), seed=3)
    early, late = throw.release_window
    active = throw.schedule.plans[-1]
    tol = spec.SUCCESS_TOLERANCE - throw.window_margin
    k = np.arange(1, 601)  # 0.1 ms steps out to 60 ms
    sides = []
    for sign in (-1.0, 1.0):
        t = torch.from_numpy(throw.release_time + sign * 1e-4 * k)
        st = planner.sample_pieces(throw.schedule.pieces, t.sort().values)
        if sign < 0:
            st = type(st)(*(x.flip(0) for x in (st.q, st.dq, st.ddq, st.dddq)))
        err, crosses = tt.task_error(st.q, st.dq, active.tau.double().expand(k.size, 3), ARM, task_space=None)
        miss = np.flatnonzero(~(crosses & (err < tol)).numpy())
        sides.append(1e-4 * (miss[0] if miss.size else k.size))
    cap = planner.config.window_cap
    for got, brute in zip((early, late), sides):
        assert abs(got - min(brute, cap)) <= 1e-3, (early, late, sides)
    summary = throw.summary()
    assert summary["release_window_ms"] == pytest.approx([1e3 * early, 1e3 * late])
    assert min(summary["release_window_ms"]) >= 0


def test_states_between_the_1khz_samples_match_the_exact_trajectory(planner):
    """grid_hermite (what the window refinement and the release state read) against the
    trajectory evaluated exactly at the same off-grid log times; and the executed plan's
    prediction either way."""
    throw = planner.plan(pl.target(1.7, 0.2, -0.3), seed=5)
    pieces = throw.schedule.pieces
    grid = planner.sample_pieces(pieces, torch.from_numpy(np.array(throw.t)))
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0.0, float(throw.t[-1]) - 1e-3, 400))
    q, dq = pl.grid_hermite(pieces, grid, t)
    exact = planner.sample_pieces(pieces, torch.from_numpy(t), order=1)
    assert float((q - exact.q).abs().max()) < 1e-11  # [rad]
    assert float((dq - exact.dq).abs().max()) < 1e-8  # [rad/s]
    on = np.array(throw.t[10:20])  # on the grid: the samples themselves
    q_on, _ = pl.grid_hermite(pieces, grid, on)
    np.testing.assert_array_equal(q_on.numpy(), throw.q[10:20])
    active = throw.schedule.plans[-1]
    fast, slow = planner.predict_landing(active, pieces, grid), planner.predict_landing(active, pieces)
    assert fast.error == pytest.approx(slow.error, abs=1e-10)
    assert fast.window == pytest.approx(slow.window, abs=planner.config.window_fine + 1e-9)
    # a transition's jerk jumps: between samples there the interpolant is not used
    moved = planner.plan(pl.target(1.5, 0.1), seed=1, q_current=torch.tensor(
        [0.1, -0.4, 0.0, -2.2, 0.0, 1.9, 0.8], dtype=torch.float64))
    tr = moved.schedule.pieces[0]
    assert tr.kind == "transition"
    grid2 = planner.sample_pieces(moved.schedule.pieces, torch.from_numpy(np.array(moved.t)))
    assert pl.grid_hermite(moved.schedule.pieces, grid2, np.array([0.5 * tr.t1 + 3e-4])) is None
    # nor across a plan piece's end: its last sample belongs to the transition that follows
    cut = [dataclasses.replace(pieces[0], t1=1.0), pl.Piece("transition", 1.0, float(throw.t[-1]))]
    assert pl.grid_hermite(cut, grid, np.array([1.0 - 5e-4])) is None
    assert pl.grid_hermite(cut, grid, np.array([1.0 - 1.5e-3])) is not None
    assert pl.grid_hermite(cut, grid, np.array([1.0])) is not None  # a sample itself


def _write(throw, path):
    logwriter.write_plan_log(str(path), throw, logwriter.LogSource({"model": "test"}, {}))
    return planlog.read_log(str(path))


@pytest.mark.slow
def test_replay_passes_a_logs_own_window_and_fails_a_wider_claim_naming_the_instant(planner, tmp_path,
                                                                                     capsys):
    throw = planner.plan(pl.target(1.9, 0.25, 0.2), seed=1)
    early, late = throw.release_window
    assert late < planner.config.window_cap  # a window with a measured end, not the search's cap
    log = _write(throw, tmp_path / "own.mcap")
    assert log.plans[-1].release_window_ms == pytest.approx((1e3 * early, 1e3 * late))
    own = {c.name: c for c in replay.replay(log).checks}
    assert own["release window"].ok, own["release window"]
    # a copy whose /plan claims 5 ms more on each side than the throw has
    wider = (1e3 * early + 5.0, 1e3 * late + 5.0)
    claims = [dataclasses.replace(pm, release_window_ms=wider) for pm in log.plans]
    path = planlog.write_log(str(tmp_path / "tampered.mcap"), log.t, log.q, log.dq, log.ddq, log.dddq, claims,
                             metadata=log.metadata, robot_name=log.robot,
                             robot_fingerprint=log.robot_fingerprint,
                             joint_names=robots.get(log.robot).joint_names)
    assert replay.main([path, "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    failed = {c["name"]: c for c in report["checks"] if not c["ok"]}
    assert set(failed) == {"release window"}, failed
    where = failed["release window"]["where"]
    offset_ms = float(where.split()[1])
    assert offset_ms < -1e3 * early or offset_ms > 1e3 * late  # the instant that missed lies in the claim's
    # the instant, as printed (to 0.01 ms)
    assert failed["release window"]["time"] == pytest.approx(throw.release_time + offset_ms / 1e3, abs=1e-5)


def test_the_release_lead_moves_open_command_time_and_nothing_else(planner):
    tau = pl.target(1.5, 0.1, 0.2)
    plain, led = planner.plan(tau, seed=4), planner.plan(tau, seed=4, release_lead=0.3)
    np.testing.assert_array_equal(plain.q, led.q)
    assert plain.release_time == led.release_time and plain.release_window == led.release_window
    assert plain.open_command_time == plain.release_time
    assert led.open_command_time == pytest.approx(led.release_time - 0.3, abs=1e-12)
    a, b = plain.summary(), led.summary()
    assert {k for k in a if a[k] != b[k]} <= {"open_command_time", "release_lead_ms", "plan_ms", "check_ms",
                                             "phases_ms"}  # and the wall times
    with pytest.raises(pl.BadInput, match="longer than the plan's release time"):
        planner.plan(tau, seed=4, release_lead=led.release_time + 0.01)


def test_once_the_open_command_has_gone_out_no_retarget_changes_the_release(planner):
    throw = planner.plan(pl.target(1.5, 0.1), seed=5, release_lead=0.6)
    at = pl.on_grid(throw.open_command_time + 0.05)  # after the command, before the last safe switch
    assert at < throw.release_time - planner.config.safe_switch_margin
    kept = planner.retarget(throw, pl.target(1.8, 0.2), at, seed=6, budget_ms=1e4)
    assert not kept.replans[-1].ok and "open command" in kept.replans[-1].reason
    assert kept.schedule.pieces is throw.schedule.pieces and kept.release_time == throw.release_time
    # a switch before the command keeps the lead: the new release's command comes after the switch
    early = pl.on_grid(0.5 * throw.open_command_time)
    moved = planner.retarget(throw, pl.target(1.8, 0.2), early, seed=6, budget_ms=1e4)
    assert moved.replans[-1].ok, moved.replans[-1].reason
    assert moved.schedule.release_lead == 0.6 and moved.switch_times[0] == pytest.approx(early)
    assert moved.open_command_time == pytest.approx(moved.release_time - 0.6, abs=1e-12)
    assert moved.open_command_time > early and moved.release_time != throw.release_time


def test_a_lead_longer_than_the_release_time_exits_2(capsys, tmp_path):
    out = tmp_path / "x.mcap"
    assert plan.main(["--target", "1.5", "0.1", "--release-lead", "9000", "--out", str(out)]) == 2
    assert "release lead" in capsys.readouterr().err and not out.exists()
    assert plan.main(["--target", "1.5", "0.1", "--release-lead", "-1", "--out", str(out)]) == 2
    assert "--release-lead" in capsys.readouterr().err


def test_the_log_carries_the_window_margin_and_open_command_time(planner, tmp_path):
    throw = planner.plan(pl.target(1.4, 0.05, -0.2), seed=2, release_lead=0.05)
    log = _write(throw, tmp_path / "p.mcap")
    pm = log.plans[-1]
    assert pm.release_window_ms == pytest.approx(tuple(1e3 * w for w in throw.release_window))
    assert pm.release_window_margin_m == throw.window_margin == planner.config.window_margin
    assert pm.open_command_time == pytest.approx(throw.release_time - 0.05, abs=1e-9)


def test_the_executed_plans_window_read_with_its_release_in_one_pass_equals_the_scan_it_replaces(planner):
    """The executed plan's release and the window's first scan are read from the 1 kHz samples in one
    pass; the prediction equals the one from separate evaluations (lands at every scanned instant,
    then the refinement), to the bit."""
    import trajopt

    throw = planner.plan(pl.target(1.6, 0.1, theta=0.2), seed=2)
    plan = throw.schedule.plans[-1]
    st = trajopt.States(*(torch.from_numpy(np.array(x)) for x in (throw.q, throw.dq, throw.ddq, throw.dddq)))
    landings = planner.check.landings
    one_pass = landings.predict(plan, throw.schedule.pieces, st)
    lands = landings.lands(plan, throw.schedule.pieces, st)
    cfg = planner.config
    separate = ballistics.release_window(lands, plan.release_time, cfg.window_cap, cfg.window_step,
                                         cfg.window_fine)
    assert one_pass.window == separate and min(separate) > 0.0
    assert one_pass == throw.predictions[-1]
