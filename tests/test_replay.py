"""replay.py (with replay_checks.py and replay_world.py): PyBullet replays of real throws from the
shipped dataset, judged against a robot's nominal limits: the Panda's, the FR3's, or an edited one.

Each log is built from a dataset throw (eq. (2) curve, exact derivatives at 1 kHz), with its
release state and predicted landing from throw_task, as plan.py will write them. The replay is
the independent judge: PyBullet's stock panda.urdf, its link velocities, mesh distances and a
simulated ball, against the nominal limits of the robot the log names (or of ``--robot``).
"""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import planlog
import replay
import replay_checks
from conftest import ROOT, first_throw_of_task, panda_log_robot, throw_log
import robot
import robots
import throw_task as tt

TASKS = (0, 26, 39)  # (1.1, 0, 0), (1.7, 0, 0.2) and the farthest, highest (2.0, 0, 0.3)
PANDA, FR3 = robots.PANDA, robots.FR3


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
    path = planlog.write_log(str(tmp_path / "throw.mcap"), t, q, dq, ddq, dddq, [plan], **panda_log_robot())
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
    assert set(report.pair_minima) == {f"{a}-{b}" for a, b in PANDA.model.checked_link_pairs}
    assert "every 10 ms" in checks["self-collision"].note


@pytest.mark.slow
def test_a_500_hz_log_is_interpolated_onto_the_1_khz_physics_clock(dataset, tmp_path):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 13), rate=500.0)
    path = planlog.write_log(str(tmp_path / "slow.mcap"), t, q, dq, ddq, dddq, [plan], **panda_log_robot())
    report = replay.replay(planlog.read_log(path))
    # every check holds but the controller's stream rate: a 500 Hz log is not one sample per 1 kHz cycle
    assert [c.name for c in report.failed] == ["stream rate"], report.table()
    assert report.series.t.shape == (5001,) and report.rate == pytest.approx(500.0)
    assert report.landing_vs_predicted_m < 0.005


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
    path = planlog.write_log(str(tmp_path / "fast.mcap"), t, q, dq, ddq, dddq, [plan], **panda_log_robot())
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    checks = checks_of(json.loads(out))
    velocity = checks["joint velocity"]
    assert not velocity["ok"] and velocity["worst"] > velocity["limit"]
    assert velocity["where"] in PANDA.joint_names and 0.0 < velocity["time"] < t[-1]
    assert velocity["worst"] == pytest.approx(np.abs(dq / np.array(PANDA.limits.dq_max)).max()
                                              * velocity["limit"])
    for name in ("velocity = d/dt position", "acceleration = d/dt velocity", "jerk = d/dt acceleration",
                 "logged torque", "joint position"):
        assert checks[name]["ok"], name


def test_a_log_cut_to_start_while_moving_fails_the_robot_ready_checks_and_exits_1(dataset, tmp_path, capsys):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 26))
    k = 1000  # start the log 1 s into the throw, the arm already moving
    plan = planlog.PlanMessage(**{**plan.__dict__, "release_time": plan.release_time - t[k]})
    path = planlog.write_log(str(tmp_path / "cut.mcap"), t[:-k], q[k:], dq[k:], ddq[k:], dddq[k:], [plan],
                             **panda_log_robot())
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    checks = checks_of(json.loads(out))
    start = checks["start at rest"]
    assert not start["ok"] and start["time"] == 0.0 and start["where"] in PANDA.joint_names
    assert start["worst"] == pytest.approx(np.abs(dq[k]).max(), rel=1e-6)
    assert checks["end at rest"]["ok"]
    assert not checks["controller acceleration"]["ok"]  # standing, then moving: a velocity step


@pytest.mark.slow
def test_a_log_whose_last_sample_still_moves_fails_end_at_rest_and_exits_1(dataset, tmp_path, capsys):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 26))
    k = 3500  # stop logging at 3.5 s, well after the release, while the arm still decelerates
    path = planlog.write_log(str(tmp_path / "short.mcap"), t[:k], q[:k], dq[:k], ddq[:k], dddq[:k], [plan],
                             **panda_log_robot())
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
    import transitions

    zero = torch.zeros(1, 7, dtype=torch.float64)
    gentle = dataclasses.replace(tt.solver_limits(PANDA), dddq_max=(200.0,) * 7)  # jerk phases of 10-100 ms
    goal = transitions.Boundary(torch.full((1, 7), 0.3, dtype=torch.float64), zero, zero)
    tr = transitions.ruckig_transition(transitions.Boundary(zero, zero, zero), goal, gentle)
    t = np.arange(int(round(tr.duration * 1000)) + 1) / 1000.0
    st = tr.states(t)
    q, dq, ddq, dddq = (x[0].numpy() for x in (st.q, st.dq, st.ddq, st.dddq))
    checks = {c.name: c for c in replay.robot_ready_checks(t, q, dq, ddq, PANDA)}
    assert all(c.ok for c in checks.values()), checks
    jerk = checks["controller jerk"]
    j = PANDA.joint_names.index(jerk.where)
    assert jerk.worst == pytest.approx(np.abs(dddq[:, j]).max(), rel=1e-6)
    checks = {c.name: c for c in replay.robot_ready_checks(t, 20 * q, 20 * dq, 20 * ddq, PANDA)}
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
    t = torch.arange(5001, dtype=torch.float64) / 1000.0
    found = None
    for r, h in ((1.8, 0.2), (1.65, 0.15), (2.0, 0.3), (1.5, 0.1)):
        tau = torch.tensor([r, 0.0, h])
        throw = planner.plan(tau, 100, generator=g)
        z = throw.schedule.pieces[0].z
        with torch.no_grad():
            q32 = model.decoder(z, t.float(), order=0).q[0].double().numpy()
        rr = replay.robot_ready_checks(t.numpy(), q32, np.zeros_like(q32), np.zeros_like(q32), PANDA)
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
    path = planlog.write_log(str(tmp_path / "f32.mcap"), t_log, q32, *exact[1:], msgs, **panda_log_robot())
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    checks = checks_of(json.loads(out))
    assert not checks["controller jerk"]["ok"] and checks["joint jerk"]["ok"]  # the exact jerk is fine
    path64 = planlog.write_log(str(tmp_path / "f64.mcap"), t_log, *exact, msgs, **panda_log_robot())
    rc, out, _ = run_main([path64, "--json"], capsys)
    assert checks_of(json.loads(out))["controller jerk"]["ok"]  # the same plan in float64


def test_a_jerk_that_steps_between_samples_is_consistent_and_a_wrong_jerk_is_not():
    import transitions

    lim = tt.solver_limits(PANDA)
    zero = torch.zeros(1, 7, dtype=torch.float64)
    start = transitions.Boundary(zero, zero, zero)
    end = transitions.Boundary(torch.full((1, 7), 0.4, dtype=torch.float64), zero, zero)
    tr = transitions.ruckig_transition(start, end, lim)
    n = int(round(tr.duration * 1000)) + 1
    t = np.arange(n) / 1000.0
    st = tr.states(t)
    q, dq, ddq, dddq = (x[0].numpy() for x in (st.q, st.dq, st.ddq, st.dddq))
    assert len(np.unique(np.round(dddq[:, 0]))) >= 3  # bang-bang jerk: it steps
    nominal, names = PANDA.limits, PANDA.joint_names
    acc = replay_checks.fd_check("a", dq, ddq, nominal.ddq_max, t, names, "rad/s^2", 0.01,
                                 next_limit=nominal.dddq_max)
    jerk = replay_checks.bracket_check("j", ddq, dddq, nominal.dddq_max, t, names, "rad/s^3", 0.01)
    assert acc.ok and jerk.ok, (acc, jerk)
    # without the allowance
    assert not replay_checks.fd_check("a", dq, ddq, nominal.ddq_max, t, names, "rad/s^2", 0.01).ok
    wrong = dddq.copy()
    wrong[n // 4:3 * n // 4, 4] += 0.05 * nominal.dddq_max[4]  # off by 5 % of its limit over half the motion
    bad = replay_checks.bracket_check("j", ddq, wrong, nominal.dddq_max, t, names, "rad/s^3", 0.01)
    assert not bad.ok and bad.where == "panda_joint5" and t[n // 4] < bad.time < t[3 * n // 4]


@pytest.mark.slow
def test_a_tampered_velocity_fails_the_derivative_check(dataset, tmp_path, capsys):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 0))
    dq = dq.copy()
    dq[:, 3] += 0.05  # [rad/s], no longer the derivative of q (tolerance 1 % of 2.175 rad/s)
    path = planlog.write_log(str(tmp_path / "tampered.mcap"), t, q, dq, ddq, dddq, [plan],
                             **panda_log_robot())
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
    path = planlog.write_log(str(tmp_path / "moved.mcap"), t, q, dq, ddq, dddq, [plan], **panda_log_robot())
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
    kin = robot.forward_kinematics(torch.tensor(q, dtype=torch.float64), PANDA.model)
    capsule = (robot.self_distance(kin, PANDA.model) if failing == "self-collision"
               else robot.floor_clearance(kin, PANDA.model))
    assert float(capsule) < -0.03
    t = np.arange(1001) / 1000.0
    q_t = np.tile(q, (t.shape[0], 1))
    zero = np.zeros_like(q_t)
    p_tcp = kin.frame("tcp")[1].numpy()
    plan = planlog.PlanMessage(stamp=0.0, target=(1.5, 0.0, 0.0), release_time=0.5,
                              release_position=tuple(p_tcp), release_velocity=(0.0, 0.0, 0.0),
                              predicted_landing=(p_tcp[0], p_tcp[1], 0.0), predicted_error_m=1.0,
                              constraint_margins={}, model={})
    path = planlog.write_log(str(tmp_path / "pose.mcap"), t, q_t, zero, zero, zero, [plan],
                             **panda_log_robot())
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



def test_an_unknown_robot_on_the_command_line_exits_2(far_throw_path, capsys):
    with pytest.raises(SystemExit) as exc:
        replay.main([far_throw_path, "--robot", "ur5"])
    assert exc.value.code == 2
    assert "fr3" in capsys.readouterr().err  # argparse names the accepted robots


# ------------------------------------------------------------------------------- robots
def _backward_accelerations(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 1 kHz controller's accelerations of the positions ``q: (L, 7)``, written out here: second
    backward differences (q_k - 2 q_(k-1) + q_(k-2)) / h^2, standing 3 cycles before the first
    sample and after the last. Returns their times and values."""
    h = t[1] - t[0]
    padded = np.concatenate([np.repeat(q[:1], 3, 0), q, np.repeat(q[-1:], 3, 0)])
    times = t[0] + h * (np.arange(padded.shape[0]) - 3)
    return times[2:], (padded[2:] - 2 * padded[1:-1] + padded[:-2]) / h**2


def _named(result: str, check: str) -> tuple[float, float, float, str]:
    """(worst, limit, time, joint) of ``check`` in the table's ``RESULT: FAIL: ...`` line."""
    import re

    m = re.search(re.escape(check) + r" \(([-\d.e+]+) rad/s\^2, limit <= ([\d.]+) rad/s\^2 at ([\d.]+) s, "
                  r"(\w+)\)", result)
    assert m is not None, f"{check} is not named in: {result}"
    return float(m[1]), float(m[2]), float(m[3]), m[4]


def _hardest_throw(dataset, task: int = 39) -> int:
    """The throw of ``task`` (39: (2.0, 0, 0.3)) whose logged acceleration peaks highest."""
    throws = torch.nonzero(dataset.task_index == task)[:, 0].tolist()
    return max(throws, key=lambda i: float(np.abs(throw_log(dataset, i)[3]).max()))


@pytest.fixture(scope="module")
def hard_throw_path(dataset, tmp_path_factory):
    """The Panda's log of :func:`_hardest_throw`."""
    t, q, dq, ddq, dddq, plan = throw_log(dataset, _hardest_throw(dataset))
    return planlog.write_log(str(tmp_path_factory.mktemp("hard") / "hard.mcap"), t, q, dq, ddq, dddq, [plan],
                             **panda_log_robot())


@pytest.mark.slow
def test_a_panda_log_judged_as_the_fr3_exits_1_naming_the_joint_the_limit_and_the_time(hard_throw_path,
                                                                                       capsys):
    """SPEC section 9: the FR3 refuses the Panda's throws, accelerations above its 10 rad/s^2.
    Without --robot the same log passes, as the Panda's."""
    rc, out, _ = run_main([hard_throw_path, "--robot", "fr3"], capsys)
    assert rc == 1
    assert "nominal limits of the fr3" in out and "the log was written for the panda" in out
    result = out.rstrip().splitlines()[-1]
    assert result.startswith("RESULT: FAIL: ")
    log = planlog.read_log(hard_throw_path)
    times, a = _backward_accelerations(log.t, log.q)
    ratio = np.abs(a) / 10.0  # SPEC section 9: 10 rad/s^2 on every joint
    i, j = np.unravel_index(np.argmax(ratio), ratio.shape)
    assert ratio[i, j] > 1.0
    worst, limit, when, joint = _named(result, "controller acceleration")
    assert (limit, joint) == (10.0, f"fr3_joint{j + 1}")
    assert worst == pytest.approx(abs(a[i, j]), rel=1e-5) and when == pytest.approx(times[i], abs=5e-4)
    # the logged accelerations, likewise
    k, jj = np.unravel_index(np.argmax(np.abs(log.ddq)), log.ddq.shape)
    worst, limit, when, joint = _named(result, "joint acceleration")
    assert (limit, joint) == (10.0, f"fr3_joint{jj + 1}")
    assert worst == pytest.approx(abs(log.ddq[k, jj]), rel=1e-5) and when == pytest.approx(log.t[k], abs=5e-4)
    # as the Panda's (the robot the log names): every check holds
    rc, out, _ = run_main([hard_throw_path], capsys)
    assert rc == 0 and out.rstrip().endswith("RESULT: OK"), out
    assert "nominal limits of the panda" in out


@pytest.mark.slow
def test_cli_exits_0_for_a_dataset_throw_and_json_prints_exactly_one_object(far_throw_path):
    """The same log as above, without --robot: judged as the Panda's, it passes. Its peak TCP
    speed against the Jacobian's, and the stock Panda's bound."""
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
    assert (obj["robot"], obj["log_robot"], obj["robot_fingerprint"], obj["robot_notes"]) == (
        "panda", "panda", PANDA.fingerprint(), [])
    names = {c["name"] for c in obj["checks"]}
    assert {"wrist speed", "hand angular speed"} <= names and "tcp speed" not in names
    # the stock arm: the TCP speed from the project's Jacobian at every (1 kHz) sample
    log = planlog.read_log(far_throw_path)
    J = robot.jacobian(torch.from_numpy(log.q), PANDA.model, "tcp")[..., :3, :]  # (L, 3, 7)
    speed = torch.linalg.vector_norm(J @ torch.from_numpy(log.dq)[..., None], dim=(-2, -1)).numpy()
    stock = obj["stock_arm"]
    assert stock["peak_tcp_speed"] == pytest.approx(speed.max(), abs=1e-6)
    assert stock["time"] == pytest.approx(log.t[np.argmax(speed)], abs=1e-9)
    assert stock["bound"] == 2.0 and speed.max() > 4.0 and stock["accepts"] is False  # a 2 m throw
    assert stock["checked"] is False  # informational: the Panda's limit row is the paper's wrist 3.4 m/s


@pytest.mark.slow
def test_changing_one_limit_of_the_description_changes_what_the_judge_accepts(far_throw_path):
    log = planlog.read_log(far_throw_path)
    nominal = np.array(PANDA.limits.ddq_max)
    j = int(np.argmax(np.abs(log.ddq).max(0) / nominal))
    peak = float(np.abs(log.ddq[:, j]).max())
    assert peak < nominal[j]  # the Panda's own limit holds (the test above: the log passes)
    tighter = tuple(0.9 * peak if k == j else x for k, x in enumerate(PANDA.limits.ddq_max))
    edited = PANDA.with_limits(ddq_max=tighter)
    report = replay.replay(log, description=edited)
    failed = {c.name: c for c in report.failed}
    assert set(failed) == {"joint acceleration", "controller acceleration"}, report.table()
    check = failed["joint acceleration"]
    assert (check.where, check.limit) == (f"panda_joint{j + 1}", pytest.approx(0.9 * peak))
    assert check.worst == pytest.approx(peak)
    assert check.time == pytest.approx(log.t[np.argmax(np.abs(log.ddq[:, j]))])
    assert any(PANDA.fingerprint() in n and edited.fingerprint() in n for n in report.robot_notes)


def test_changing_one_limit_changes_what_the_controller_accepts_for_both_robots(dataset):
    """The controller's accelerations (backward differences, written out here) against the
    Panda's and the FR3's limits, and against each with one limit changed."""
    t, q, dq, ddq, dddq, _ = throw_log(dataset, _hardest_throw(dataset))
    _, a = _backward_accelerations(t, q)
    peak = np.abs(a).max(0)  # (7,) [rad/s^2]

    def accel(description):
        checks = replay.robot_ready_checks(t, q, dq, ddq, description)
        return {c.name: c for c in checks}["controller acceleration"]

    panda = np.array(PANDA.limits.ddq_max)
    assert (peak < panda).all() and accel(PANDA).ok
    j = int(np.argmax(peak / panda))
    tighter = tuple(0.9 * peak[j] if k == j else x for k, x in enumerate(PANDA.limits.ddq_max))
    check = accel(PANDA.with_limits(ddq_max=tighter))
    assert not check.ok and check.where == f"panda_joint{j + 1}"
    assert check.limit == pytest.approx(0.9 * peak[j])
    assert check.worst == pytest.approx(peak[j], rel=1e-6)
    assert (peak > 10.0).any() and not accel(FR3).ok  # SPEC section 9: 10 rad/s^2 on every joint
    looser = tuple(max(10.0, 1.01 * x) for x in peak)
    assert accel(FR3.with_limits(ddq_max=looser)).ok
    assert accel(FR3.with_limits(ddq_max=looser)).where.startswith("fr3_joint")


def _quintic_toward_a_bound(joint: int, q0: float, q1: float, T: float = 1.5) -> tuple:
    """(t, q, dq, ddq, dddq) at 1 kHz: the FR3's ready pose, ``joint`` moving q0 -> q1 on the
    rest-to-rest quintic q0 + D (10 s^3 - 15 s^4 + 6 s^5), s = t / T, then standing 0.2 s."""
    h = 1e-3
    t = np.arange(int(round(T / h)) + 201) * h
    s = np.clip(t / T, 0.0, 1.0)
    D = q1 - q0
    q = np.tile(np.asarray(FR3.ready, dtype=np.float64), (t.shape[0], 1))
    dq, ddq, dddq = np.zeros_like(q), np.zeros_like(q), np.zeros_like(q)
    q[:, joint] = q0 + D * (10 * s**3 - 15 * s**4 + 6 * s**5)
    dq[:, joint] = D / T * (30 * s**2 - 60 * s**3 + 30 * s**4)
    ddq[:, joint] = D / T**2 * (60 * s - 180 * s**2 + 120 * s**3)
    dddq[:, joint] = np.where(t <= T, D / T**3 * (60 - 360 * s + 360 * s**2), 0.0)
    return t, q, dq, ddq, dddq


# SPEC section 9, written out: (q_min, q_max, dq_max, offset, decel) of joints 1 and 6
SPEC9 = {0: (-2.7501, 2.7501, 2.62, 0.30, 6.0), 5: (0.5409, 4.5205, 4.18, 0.35, 5.5)}
TOWARD = [(0, 1.0, 2.7501 - 0.01, "<="),  # up to 1 cm below q_max: the envelope there is 0.05 rad/s
          (5, 2.5, 0.5409 + 0.01, ">=")]  # down to 1 cm above q_min: the envelope there is 0


def _envelope(x: np.ndarray, joint: int) -> tuple[np.ndarray, np.ndarray]:
    """The position-based velocity limits of SPEC section 9 at positions ``x`` of ``joint``:
    (lower, upper) [rad/s]."""
    lo, hi, dq_max, offset, decel = SPEC9[joint]

    def side(room):
        return np.minimum(dq_max, np.maximum(0.0, -offset + np.sqrt(2.0 * decel * np.maximum(room, 0.0))))

    return -side(x - lo), side(hi - x)


@pytest.mark.parametrize("joint, q0, q1, sense", TOWARD)
def test_the_fr3s_position_based_velocity_rule_against_its_closed_form(joint, q0, q1, sense):
    """A quintic that approaches a joint's bound fast enough to break the FR3's velocity envelope but
    never reaches dq_max: the logged velocity and the controller's backward differences fail at
    the sample where the closed form says, and a constant limit alone would pass it."""
    lim = FR3.limits
    assert (lim.q_min[joint], lim.q_max[joint], lim.dq_max[joint], lim.dq_offset[joint],
            lim.dq_decel[joint]) == SPEC9[joint]
    dq_max = SPEC9[joint][2]
    t, q, dq, ddq, dddq = _quintic_toward_a_bound(joint, q0, q1)
    x, v = q[:, joint], dq[:, joint]
    assert np.abs(v).max() < dq_max and np.abs(ddq).max() < 10.0 and np.abs(dddq).max() < 5000.0
    lower, upper = _envelope(x, joint)
    excess = np.maximum(v - upper, lower - v) / dq_max
    i = int(np.argmax(excess))
    assert excess[i] > 0.01  # it breaks the envelope, by more than 1 % of dq_max
    check = replay_checks.velocity_check("joint velocity", dq, q, lim, t, FR3.joint_names, "logged")
    assert not check.ok and (check.where, check.time, check.sense) == (FR3.joint_names[joint], t[i], sense)
    assert check.worst == pytest.approx(v[i])
    assert check.limit == pytest.approx((upper if sense == "<=" else lower)[i])
    constant = dataclasses.replace(lim, dq_offset=None, dq_decel=None)
    assert replay_checks.velocity_check("joint velocity", dq, q, constant, t, FR3.joint_names).ok
    # The controller's view: backward differences, each against the envelope at the position it starts from.
    h = 1e-3
    padded = np.concatenate([np.repeat(x[:1], 3), x, np.repeat(x[-1:], 3)])
    times = h * (np.arange(padded.shape[0]) - 3)
    vb, start = np.diff(padded) / h, padded[:-1]
    lower_b, upper_b = _envelope(start, joint)
    excess_b = np.maximum(vb - upper_b, lower_b - vb) / dq_max
    k = int(np.argmax(excess_b))
    checks = {c.name: c for c in replay.robot_ready_checks(t, q, dq, ddq, FR3)}
    got = checks["controller velocity"]
    assert not got.ok and (got.where, got.sense) == (FR3.joint_names[joint], sense)
    assert got.time == pytest.approx(times[1:][k]) and got.worst == pytest.approx(vb[k], rel=1e-6)
    assert got.limit == pytest.approx((upper_b if sense == "<=" else lower_b)[k], rel=1e-6)
    assert checks["controller acceleration"].ok and checks["controller jerk"].ok
    assert checks["start at rest"].ok and checks["end at rest"].ok


@pytest.mark.slow
def test_an_fr3_log_is_judged_as_the_fr3s_by_default(tmp_path, capsys):
    """A log that records the FR3: its limits (the position-based velocity rule, the TCP speed cap, no
    angular limit) and its inertials (the logged effort, the FR3's, agrees with PyBullet's ID)."""
    joint, q0, q1, _ = TOWARD[0]
    t, q, dq, ddq, dddq = _quintic_toward_a_bound(joint, q0, q1)
    kin = robot.forward_kinematics(torch.from_numpy(q[750]), FR3.model)
    p_tcp = kin.frame("tcp")[1].numpy()
    plan = planlog.PlanMessage(stamp=0.0, target=(1.5, 0.0, 0.0), release_time=0.75,
                               release_position=tuple(p_tcp), release_velocity=(0.0, 0.0, 0.0),
                               predicted_landing=(p_tcp[0], p_tcp[1], 0.0), predicted_error_m=1.0,
                               constraint_margins={}, model={})
    path = planlog.write_log(str(tmp_path / "fr3.mcap"), t, q, dq, ddq, dddq, [plan], robot_name=FR3.name,
                             robot_fingerprint=FR3.fingerprint(), joint_names=FR3.joint_names)
    rc, out, _ = run_main([path, "--json"], capsys)
    assert rc == 1
    obj = json.loads(out)
    assert (obj["robot"], obj["log_robot"], obj["robot_notes"]) == ("fr3", "fr3", [])
    checks = checks_of(obj)
    assert not checks["joint velocity"]["ok"] and checks["joint velocity"]["where"] == "fr3_joint1"
    assert checks["logged torque"]["ok"] and checks["logged torque"]["worst"] < 1e-6
    assert "tcp speed" in checks and "hand angular speed" not in checks and "wrist speed" not in checks
    assert checks["tcp speed"]["limit"] == 3.0 and obj["stock_arm"]["checked"] is True
