"""replay.py: the MCAP plan log round trip, and PyBullet replays of real throws from the shipped dataset.

Each log is built from a dataset throw (eq. (2) curve, exact derivatives at 1 kHz), with its
release state and predicted landing from throw_task, as plan.py will write them. The replay is
the independent judge: PyBullet's stock panda.urdf, its link velocities, mesh distances and a
simulated ball, against the nominal limits.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import planlog
import replay
from conftest import ROOT, first_throw_of_task, throw_log
import robot
import throw_task as tt

TASKS = (0, 26, 39)  # (1.1, 0, 0), (1.7, 0, 0.2) and the farthest, highest (2.0, 0, 0.3)


def run_main(argv, capsys) -> tuple[int, str, str]:
    rc = replay.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def checks_of(report_json: dict) -> dict:
    return {c["name"]: c for c in report_json["checks"]}


# ------------------------------------------------------------------------------- dataset throws
@pytest.mark.parametrize("task", TASKS)
@pytest.mark.slow
def test_dataset_throw_replays_in_pybullet_onto_its_target_with_every_check_holding(dataset, tmp_path, task):
    i = first_throw_of_task(dataset, task)
    t, q, dq, ddq, dddq, plan = throw_log(dataset, i)
    path = planlog.write_log(str(tmp_path / "throw.mcap"), t, q, dq, ddq, dddq, [plan])
    report = replay.replay(planlog.read_log(path))
    assert report.ok, report.table()
    assert report.landing_error_m < tt.SUCCESS_TOLERANCE
    # PyBullet's ball against the closed-form flight: the 1 kHz semi-implicit Euler step lowers
    # the ball by about g dt t_flight / 2 (1-3 mm here), nothing else differs.
    assert report.landing_vs_predicted_m < 0.005, report.landing_vs_predicted_m
    checks = {c.name: c for c in report.checks}
    assert checks["logged torque"].worst < 1e-6  # PyBullet ID on the project's inertials vs the RNEA
    assert checks["release position"].worst < 1e-6 and checks["release velocity"].worst < 1e-5
    assert checks["self-collision"].worst > 0.0 and checks["floor clearance"].worst > 0.0
    assert set(report.pair_minima) == {f"{a}-{b}" for a, b in robot.PANDA.checked_link_pairs}
    assert "every 10 ms" in checks["self-collision"].note


@pytest.mark.slow
def test_a_500_hz_log_is_interpolated_onto_the_1_khz_physics_clock(dataset, tmp_path):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 13), rate=500.0)
    path = planlog.write_log(str(tmp_path / "slow.mcap"), t, q, dq, ddq, dddq, [plan])
    report = replay.replay(planlog.read_log(path))
    # every check holds but the controller's stream rate: a 500 Hz log is not one sample per 1 kHz cycle
    assert [c.name for c in report.failed] == ["stream rate"], report.table()
    assert report.series.t.shape == (5001,) and report.rate == pytest.approx(500.0)
    assert report.landing_vs_predicted_m < 0.005


@pytest.mark.slow
def test_cli_exits_0_for_a_dataset_throw_and_json_prints_exactly_one_object(far_throw_path):
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "replay.py"), far_throw_path, "--json"],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    obj = json.loads(proc.stdout)  # the whole of stdout is one JSON document ...
    assert isinstance(obj, dict) and proc.stdout.strip().count("\n") == 0  # ... on one line
    assert {"checks", "landing_error_m", "ok", "file"} <= set(obj)
    assert obj["ok"] is True and obj["file"] == far_throw_path
    assert obj["landing_error_m"] < tt.SUCCESS_TOLERANCE
    assert all(c["ok"] for c in obj["checks"])
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_table_names_every_check_and_the_result(far_throw_path, capsys):
    rc, out, _ = run_main([far_throw_path], capsys)
    assert rc == 0
    for name in ("joint position", "joint velocity", "joint torque", "wrist speed", "self-collision",
                 "floor clearance", "velocity = d/dt position", "landing"):
        assert name in out
    assert out.rstrip().endswith("RESULT: OK")


@pytest.mark.slow
def test_plot_writes_a_png(far_throw_path, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    png = tmp_path / "fig7.png"
    rc, _, _ = run_main([far_throw_path, "--plot", png], capsys)
    assert rc == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------- failures
@pytest.mark.slow
def test_a_faster_clock_breaks_the_velocity_limit_and_exits_1(dataset, tmp_path, capsys):
    # The same path 1.5x faster: velocities x1.5 beyond the limit, derivatives still consistent.
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 39), speed=1.5)
    path = planlog.write_log(str(tmp_path / "fast.mcap"), t, q, dq, ddq, dddq, [plan])
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    checks = checks_of(json.loads(out))
    velocity = checks["joint velocity"]
    assert not velocity["ok"] and velocity["worst"] > velocity["limit"]
    assert velocity["where"] in robot.JOINT_NAMES and 0.0 < velocity["time"] < t[-1]
    assert velocity["worst"] == pytest.approx(np.abs(dq / np.array(robot.PandaLimits().dq_max)).max()
                                              * velocity["limit"])
    for name in ("velocity = d/dt position", "acceleration = d/dt velocity", "jerk = d/dt acceleration",
                 "logged torque", "joint position"):
        assert checks[name]["ok"], name


def test_a_log_cut_to_start_while_moving_fails_the_robot_ready_checks_and_exits_1(dataset, tmp_path, capsys):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 26))
    k = 1000  # start the log 1 s into the throw, the arm already moving
    plan = planlog.PlanMessage(**{**plan.__dict__, "release_time": plan.release_time - t[k]})
    path = planlog.write_log(str(tmp_path / "cut.mcap"), t[:-k], q[k:], dq[k:], ddq[k:], dddq[k:], [plan])
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    checks = checks_of(json.loads(out))
    start = checks["start at rest"]
    assert not start["ok"] and start["time"] == 0.0 and start["where"] in robot.JOINT_NAMES
    assert start["worst"] == pytest.approx(np.abs(dq[k]).max(), rel=1e-6)
    assert checks["end at rest"]["ok"]
    assert not checks["controller acceleration"]["ok"]  # standing, then moving: a velocity step


@pytest.mark.slow
def test_a_log_whose_last_sample_still_moves_fails_end_at_rest_and_exits_1(dataset, tmp_path, capsys):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 26))
    k = 3500  # stop logging at 3.5 s, well after the release, while the arm still decelerates
    path = planlog.write_log(str(tmp_path / "short.mcap"), t[:k], q[:k], dq[:k], ddq[:k], dddq[:k], [plan])
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    checks = checks_of(json.loads(out))
    end = checks["end at rest"]
    assert not end["ok"] and end["time"] == pytest.approx(t[k - 1])
    assert checks["start at rest"]["ok"]


def test_controller_differences_of_a_rest_to_rest_bang_bang_motion_are_its_jerk():
    # Ruckig's rest-to-rest motion has piecewise-constant jerk: the third backward difference of
    # its samples is exactly the jerk of a phase wherever the stencil lies inside one, and a mean
    # of neighbouring phases where it does not, so its maximum is the largest phase jerk.
    import dataclasses

    import transitions

    zero = torch.zeros(1, 7, dtype=torch.float64)
    gentle = dataclasses.replace(tt.solver_limits(), dddq_max=(200.0,) * 7)  # jerk phases of 10-100 ms
    goal = transitions.Boundary(torch.full((1, 7), 0.3, dtype=torch.float64), zero, zero)
    tr = transitions.ruckig_transition(transitions.Boundary(zero, zero, zero), goal, gentle)
    t = np.arange(int(round(tr.duration * 1000)) + 1) / 1000.0
    st = tr.states(t)
    q, dq, ddq, dddq = (x[0].numpy() for x in (st.q, st.dq, st.ddq, st.dddq))
    nominal = robot.PandaLimits()
    checks = {c.name: c for c in replay.robot_ready_checks(t, q, dq, ddq, nominal)}
    assert all(c.ok for c in checks.values()), checks
    jerk = checks["controller jerk"]
    j = robot.JOINT_NAMES.index(jerk.where)
    assert jerk.worst == pytest.approx(np.abs(dddq[:, j]).max(), rel=1e-6)
    checks = {c.name: c for c in replay.robot_ready_checks(t, 20 * q, 20 * dq, 20 * ddq, nominal)}
    assert not checks["controller jerk"].ok  # 4000 rad/s^3 on every joint: above joint 2's 3750


@pytest.mark.slow
def test_float32_positions_break_the_controllers_jerk_and_exit_1(tmp_path, capsys):
    # The planner's network runs in float32; positions evaluated in float32 carry 1e-7 rad of
    # rounding, which a 1 kHz controller's third difference turns into thousands of rad/s^3.
    import checkpoint_io
    from planner import Planner

    model, _ = checkpoint_io.load_checkpoint(os.path.join(ROOT, "checkpoints", "dmmp.pt"))
    planner = Planner(model)
    g = torch.Generator().manual_seed(0)
    lim = robot.PandaLimits()
    t = torch.arange(5001, dtype=torch.float64) / 1000.0
    found = None
    for r, h in ((1.8, 0.2), (1.65, 0.15), (2.0, 0.3), (1.5, 0.1)):
        tau = torch.tensor([r, 0.0, h])
        throw = planner.plan(tau, 100, generator=g)
        z = throw.schedule.pieces[0].z
        with torch.no_grad():
            q32 = model.decoder(z, t.float(), order=0).q[0].double().numpy()
        rr = replay.robot_ready_checks(t.numpy(), q32, np.zeros_like(q32), np.zeros_like(q32), lim)
        if not {c.name: c for c in rr}["controller jerk"].ok:
            found = throw
            break
    assert found is not None, "float32 positions of four plans all kept the jerk limit"
    t_log = found.t
    exact = [found.q, found.dq, found.ddq, found.dddq]
    msgs = [planlog.PlanMessage(stamp=0.0, target=tuple(float(x) for x in found.tau),
                               release_time=found.release_time,
                               release_position=(0.0, 0.0, 0.0), release_velocity=(0.0, 0.0, 0.0),
                               predicted_landing=tuple(float(x) for x in found.tau), predicted_error_m=0.0,
                               constraint_margins={}, model={})]
    path = planlog.write_log(str(tmp_path / "f32.mcap"), t_log, q32, *exact[1:], msgs)
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    checks = checks_of(json.loads(out))
    assert not checks["controller jerk"]["ok"] and checks["joint jerk"]["ok"]  # the exact jerk is fine
    path64 = planlog.write_log(str(tmp_path / "f64.mcap"), t_log, *exact, msgs)
    rc, out, _ = run_main([path64, "--json"], capsys)
    assert checks_of(json.loads(out))["controller jerk"]["ok"]  # the same plan in float64


def test_a_jerk_that_steps_between_samples_is_consistent_and_a_wrong_jerk_is_not():
    import transitions

    lim = tt.solver_limits()
    zero = torch.zeros(1, 7, dtype=torch.float64)
    start = transitions.Boundary(zero, zero, zero)
    end = transitions.Boundary(torch.full((1, 7), 0.4, dtype=torch.float64), zero, zero)
    tr = transitions.ruckig_transition(start, end, lim)
    n = int(round(tr.duration * 1000)) + 1
    t = np.arange(n) / 1000.0
    st = tr.states(t)
    q, dq, ddq, dddq = (x[0].numpy() for x in (st.q, st.dq, st.ddq, st.dddq))
    assert len(np.unique(np.round(dddq[:, 0]))) >= 3  # bang-bang jerk: it steps
    nominal = robot.PandaLimits()
    acc = replay._fd_check("a", dq, ddq, nominal.ddq_max, t, "rad/s^2", 0.01, next_limit=nominal.dddq_max)
    jerk = replay._bracket_check("j", ddq, dddq, nominal.dddq_max, t, "rad/s^3", 0.01)
    assert acc.ok and jerk.ok, (acc, jerk)
    assert not replay._fd_check("a", dq, ddq, nominal.ddq_max, t, "rad/s^2", 0.01).ok  # without the allowance
    wrong = dddq.copy()
    wrong[n // 4:3 * n // 4, 4] += 0.05 * nominal.dddq_max[4]  # off by 5 % of its limit over half the motion
    bad = replay._bracket_check("j", ddq, wrong, nominal.dddq_max, t, "rad/s^3", 0.01)
    assert not bad.ok and bad.where == "panda_joint5" and t[n // 4] < bad.time < t[3 * n // 4]


@pytest.mark.slow
def test_a_tampered_velocity_fails_the_derivative_check(dataset, tmp_path, capsys):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 0))
    dq = dq.copy()
    dq[:, 3] += 0.05  # [rad/s], no longer the derivative of q (tolerance 1 % of 2.175 rad/s)
    path = planlog.write_log(str(tmp_path / "tampered.mcap"), t, q, dq, ddq, dddq, [plan])
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    checks = checks_of(json.loads(out))
    fd = checks["velocity = d/dt position"]
    assert not fd["ok"] and fd["where"] == "panda_joint4"
    assert fd["worst"] == pytest.approx(0.05, abs=1e-3)
    assert checks["joint velocity"]["ok"]  # still within the limit: only the consistency check sees it


@pytest.mark.slow
def test_a_target_moved_10_cm_away_lands_10_cm_off_and_exits_1(dataset, tmp_path, capsys):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 26), shift=(0.10, 0.0, 0.0))
    path = planlog.write_log(str(tmp_path / "moved.mcap"), t, q, dq, ddq, dddq, [plan])
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    obj = json.loads(out)
    assert 0.08 < obj["landing_error_m"] < 0.12
    failed = [c["name"] for c in obj["checks"] if not c["ok"]]
    assert failed == ["landing"]


@pytest.mark.parametrize("q, failing, where", [
    ((0.0, -1.7, 0.0, -3.0, 0.0, 0.4, 0.0), "self-collision", "hand-"),  # elbow shut, the hand in the base
    ((0.0, 1.7, 0.0, -0.3, 0.0, 1.0, 0.0), "floor clearance", "hand"),  # leaning forward into the floor
])
def test_a_pose_inside_the_robot_or_the_floor_fails_the_mesh_check(tmp_path, capsys, q, failing, where):
    # One second at rest there: within every joint limit, the capsule model agrees it is a collision.
    kin = robot.forward_kinematics(torch.tensor(q, dtype=torch.float64))
    capsule = robot.self_distance(kin) if failing == "self-collision" else robot.floor_clearance(kin)
    assert float(capsule) < -0.03
    t = np.arange(1001) / 1000.0
    q_t = np.tile(q, (t.shape[0], 1))
    zero = np.zeros_like(q_t)
    p_tcp = kin.frame("tcp")[1].numpy()
    plan = planlog.PlanMessage(stamp=0.0, target=(1.5, 0.0, 0.0), release_time=0.5,
                              release_position=tuple(p_tcp), release_velocity=(0.0, 0.0, 0.0),
                              predicted_landing=(p_tcp[0], p_tcp[1], 0.0), predicted_error_m=1.0,
                              constraint_margins={}, model={})
    path = planlog.write_log(str(tmp_path / "pose.mcap"), t, q_t, zero, zero, zero, [plan])
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    check = checks_of(json.loads(out))[failing]
    assert not check["ok"] and check["worst"] < 0.0 and check["limit"] == 0.0
    assert check["where"].startswith(where)


@pytest.fixture(scope="module")
def broken_files(far_throw_path, tmp_path_factory):
    """A truncated log, random bytes, an empty file and a valid MCAP without our topics."""
    from mcap.writer import CompressionType, Writer

    d = tmp_path_factory.mktemp("broken")
    blob = open(far_throw_path, "rb").read()
    files = {"truncated": d / "truncated.mcap", "cut near the end": d / "cut.mcap",
             "random": d / "random.mcap", "empty": d / "empty.mcap", "foreign": d / "foreign.mcap"}
    files["truncated"].write_bytes(blob[: len(blob) // 2])
    files["cut near the end"].write_bytes(blob[:-20])
    files["random"].write_bytes(np.random.default_rng(0).bytes(4096))
    files["empty"].write_bytes(b"")
    with open(files["foreign"], "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        try:
            w.start(profile="", library="someone else")
            cid = w.register_channel("/chatter", "json", w.register_schema("std.String", "jsonschema", b"{}"))
            w.add_message(cid, log_time=0, publish_time=0, data=b'{"data": "hello"}')
        finally:
            w.finish()
    return files


@pytest.mark.parametrize("kind, words", [
    ("truncated", "truncated"), ("cut near the end", "truncated"), ("random", "not an MCAP file"),
    ("empty", "empty file"), ("foreign", "not a DMMP plan log"), ("missing", "no such file")])
def test_unreadable_files_exit_2_with_a_message_naming_the_file(broken_files, tmp_path, capsys, kind, words):
    path = broken_files.get(kind, tmp_path / "missing.mcap")
    rc, out, err = run_main([path], capsys)
    assert rc == 2
    assert out == ""
    assert str(path) in err and words in err, err
    assert "Traceback" not in err
    with pytest.raises(planlog.LogError):
        planlog.read_log(path)


def test_foreign_mcap_message_lists_what_the_file_has(broken_files, capsys):
    _, _, err = run_main([broken_files["foreign"], "--json"], capsys)
    assert "/chatter" in err and planlog.SCHEMA_JOINTS in err


def test_bad_arguments_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        replay.main(["--no-such-flag"])
    assert exc.value.code == 2


# ------------------------------------------------------------------------------- the file format
