"""``bench/servo_lockstep.py``: the chatter and hold measures against closed forms, and franka-sim's
own servo stepped offline on a synthetic command, in the simulator's venv."""

import importlib.util
import json
import os
import subprocess

import numpy as np
import pytest

import simenv

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _bench():
    path = os.path.join(ROOT, "bench", "servo_lockstep.py")
    spec = importlib.util.spec_from_file_location("servo_lockstep", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_smooth_motion_has_no_gap_and_a_500_hz_alternation_its_amplitude():
    b = _bench()
    t = np.arange(200) * 1e-3
    q = np.sin(3.0 * t)[:, None] * np.ones((1, 2))
    dq = 3.0 * np.cos(3.0 * t)[:, None] * np.ones((1, 2))
    assert b.gaps(t, q, dq).max() < 1e-4  # central difference error of sin(3t) at 1 kHz: 1.5e-6 x 3
    # a velocity alternating +-0.3 rad/s about the true one, whose positions carry no trace of it
    dq_chatter = dq + 0.3 * (-1.0) ** np.arange(200)[:, None] * np.array([[1.0, 0.0]])
    g = b.gaps(t, q, dq_chatter)
    assert abs(g[:, 0].max() - 0.3) < 1e-4 and g[:, 1].max() < 1e-4
    s = b.summary(g)
    assert s["cycles"] == 198 and s["max_gap"][1] < 1e-4


def test_the_kick_is_the_measured_velocity_off_the_commands_and_nothing_when_it_follows():
    b = _bench()
    t = np.arange(300) * 1e-3
    q_c = np.sin(2.0 * t)[:, None] * np.ones((1, 3))
    dq = 2.0 * np.cos(2.0 * t)[:, None] * np.ones((1, 3))
    assert b.kick(t, dq, q_c).max() < 1e-5
    dq[150, 1] += 0.4  # one cycle of joint 2 kicked 0.4 rad/s above the command
    k = b.kick(t, dq, q_c)
    assert abs(k.max() - 0.4) < 1e-5 and int((k > 0.3).sum()) == 1 and k.shape == (290,)


def test_a_target_standing_still_while_the_command_moves_is_found_with_its_length():
    b = _bench()
    q_c = np.linspace(0.0, 1.0, 100)[:, None] * np.ones((1, 7))
    q_d = q_c.copy()
    q_d[40:45] = q_d[39]  # 5 cycles reporting the target of cycle 39
    q_d[70:72] = q_d[69]  # 2 cycles: shorter than a hold
    q_c[90:] = q_c[89]  # the final stand: the command stands still too
    q_d[90:] = q_d[89]
    assert b.stalls(q_d, q_c) == [(40, 5)]
    assert b.stalls(q_d, q_c, shortest=2) == [(40, 5), (70, 2)]


@pytest.mark.slow
def test_frankas_servo_in_lockstep_tracks_a_smooth_command_and_kicks_after_a_held_or_early_target(tmp_path):
    problem = simenv.check()
    assert problem is None, f"franka-sim's env is needed: {problem}"
    layout = simenv.layout()
    # every joint from franka-sim's start pose, rest to rest in 2 s, up to 0.8 rad/s
    t = np.arange(2001) * 1e-3
    start = np.array([0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785])
    amp = np.array([0.5, 0.3, 0.5, 0.3, 0.5, 0.3, 0.5])
    q = start + amp * (1.0 - np.cos(np.pi * t / 2.0))[:, None]
    path = str(tmp_path / "stream.npz")
    np.savez(path, q=q)
    env = {**os.environ, "FR3_MJCF": str(layout.mjcf), "PYTHONPATH": ""}
    script = os.path.join(ROOT, "bench", "servo_lockstep.py")

    def run(*extra):
        r = subprocess.run([str(layout.python), script, "--child", path, *extra], capture_output=True,
                           text=True, env=env, check=True)
        return json.loads(r.stdout.strip().splitlines()[-1])

    smooth = run()
    assert smooth["cycles"] == 0 and smooth["tracking_max"] < 0.02
    # a held target's first two steps keep the commanded velocity (a [0, 2] beat costs nothing)...
    beats = run("--beat", "0.02", "--hold", "2", "--seed", "1")
    assert beats["velocity_error_max"] < smooth["velocity_error_max"] + 0.05
    # ...from the third, franka-sim's feedforward drops to zero and its servo brakes with KD dq
    held = run("--beat", "0.02", "--hold", "6", "--seed", "1")
    assert held["velocity_error_max"] > smooth["velocity_error_max"] + 0.1
    # and a step that sees the next row early, then none, differences two rows over one step
    early = run("--early", "0.02", "--seed", "1")
    assert early["velocity_error_max"] > smooth["velocity_error_max"] + 0.1
