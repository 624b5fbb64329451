"""The tracking model (tracking.py) against a simulated joint-impedance servo.

The servo is integrated here on its own, independently of the model's formula: the FR3's rigid-body
dynamics (robot.mass_matrix, robot.inverse_dynamics), gravity compensated, with dry friction
``F tanh(dq / 0.01)``, driven by ``tau = K (q_c - q) + D (dq_c - dq)`` with ``dq_c`` the backward
difference of the command, as franka-sim's position servo does; integrated linearly implicitly at
1 kHz (stable at these gains), so that the state answers a command one cycle later.
"""

import numpy as np
import pytest
import torch

import robot
import robots
import tracking

K = np.array([4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0])  # franka-sim's position gains
D = K / 10.0
F = np.array([1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.5])  # [N m] dry friction
H = 1e-3


def servo(q_c: np.ndarray, model) -> np.ndarray:
    """The measured positions ``(N, 7)`` of the servo sent ``q_c: (N, 7)`` from rest at ``q_c[0]``."""
    q, dq = q_c[0].copy(), np.zeros(7)
    out = np.empty_like(q_c)
    prev = q_c[0]
    for k in range(q_c.shape[0]):
        out[k] = q
        dq_c = (q_c[k] - prev) / H
        prev = q_c[k]
        # One batched RNEA: the mass matrix's columns (unit accelerations), the Coriolis, the gravity.
        qs = torch.tensor(q).expand(9, 7)
        dqs = torch.zeros(9, 7, dtype=torch.float64)
        dqs[7] = torch.tensor(dq)
        ddqs = torch.zeros(9, 7, dtype=torch.float64)
        ddqs[:7] = torch.eye(7, dtype=torch.float64)
        with torch.no_grad():
            tau = robot.inverse_dynamics(qs, dqs, ddqs, model).numpy()
        M = (tau[:7] - tau[8]).T
        bias = tau[7] - tau[8] + F * np.tanh(dq / 0.01)
        # M (dq+ - dq) / h = K (q_c - q - h dq+) + D (dq_c - dq+) - bias
        A = M + H * np.diag(D) + H * H * np.diag(K)
        rhs = M @ dq + H * (K * (q_c[k] - q) + D * dq_c - bias)
        dq = np.linalg.solve(A, rhs)
        q = q + H * dq
    return out


def plan(q0: np.ndarray, delta: np.ndarray, move: float = 0.6, hold: float = 0.4) -> np.ndarray:
    """A rest-to-rest quintic from ``q0`` by ``delta`` in ``move`` s, then ``hold`` s standing: (N, 7)."""
    s = np.clip(np.arange(int((move + hold) * 1000)) * H / move, 0.0, 1.0)[:, None]
    return q0 + delta * s**3 * (10 - 15 * s + 6 * s**2)


@pytest.fixture(scope="module")
def fr3():
    return robots.get("fr3")


@pytest.fixture(scope="module")
def identified(fr3):
    """A model identified from two servo runs of moves the test below does not use."""
    lo, hi = np.array(fr3.limits.q_min), np.array(fr3.limits.q_max)
    mid = 0.5 * (lo + hi)
    runs = []
    moves = (np.array([0.5, -0.4, 0.5, 0.6, -0.6, 0.5, 0.8]),
             np.array([-0.4, 0.5, -0.6, -0.5, 0.7, -0.6, -0.7]))
    for delta in moves:
        # Out and back: each joint moves both ways, so that the friction sign is not the lag's twin.
        out = plan(mid, delta, hold=0.1)
        q_p = np.concatenate([out, plan(out[-1], -delta, move=0.45, hold=0.3)])
        runs.append((q_p, servo(q_p, fr3.model)))
    return tracking.identify(runs, fr3, source="two simulated servo runs")


def test_identified_compliance_and_time_constant_are_the_servos_gains(identified):
    tm = identified.model
    # The heavy joints carry the motion's torque: there the error is tau / K low-passed at D / K.
    for j in range(4):
        assert 1.0 / tm.compliance[j] == pytest.approx(K[j], rel=0.2), (j, tm)  # friction takes a share
        assert tm.time_constant[j] == pytest.approx(D[j] / K[j], abs=0.03), (j, tm)
        assert tm.r2[j] > 0.95, (j, tm.r2)
    # The state answers a command a cycle later: a lag of one cycle.
    assert np.allclose(tm.lag, H, rtol=0.2), tm.lag


def test_feedforward_cancels_the_servos_tracking_error(fr3, identified):
    lo, hi = np.array(fr3.limits.q_min), np.array(fr3.limits.q_max)
    q_p = plan(0.5 * (lo + hi) + 0.1, np.array([0.6, 0.5, -0.5, 0.7, 0.5, -0.7, 0.6]), move=0.5)
    q_p = np.concatenate([np.repeat(q_p[:1], 300, 0), q_p])  # standing 0.3 s first, as a stream does
    plain = np.abs(servo(q_p, fr3.model) - q_p).max(axis=0)
    q_c = tracking.compensate(identified.model, q_p, fr3.model, taper=300)
    compensated = np.abs(servo(q_c, fr3.model) - q_p).max(axis=0)
    assert plain.min() > 1e-3, plain  # the servo lags by mrad without the feedforward ...
    assert np.all(compensated < 0.25 * plain), (plain, compensated)  # ... and at least 4x less with it
    # The command still starts and ends where the plan does, at rest.
    assert np.abs(q_c[0] - q_p[0]).max() < 1e-12 and np.abs(q_c[-1] - q_p[-1]).max() < 1e-12
    assert np.abs(q_c[-1] - q_c[-2]).max() < 1e-9


def test_the_low_pass_is_backward_euler_from_rest():
    """Its step response against the closed form of y_n = y_(n-1) + h (1 - y_n) / T: 1 - (T / (T + h))^(n+1);
    forward Euler, 1 - (1 - h / T)^(n+1), differs by 2 % at T = 10 h."""
    T = np.array([0.01, 0.1])
    y = tracking.low_pass(np.ones((50, 2)), T)
    n = np.arange(50)[:, None]
    np.testing.assert_allclose(y, 1.0 - (T / (T + H)) ** (n + 1), rtol=1e-12)
    assert abs(y[9, 0] - (1.0 - (1.0 - H / T[0]) ** 10)) > 0.02


def test_a_standing_command_predicts_no_error_the_robot_compensating_gravity(fr3, identified):
    q = np.repeat(np.array(fr3.limits.q_min)[None] * 0.5 + np.array(fr3.limits.q_max)[None] * 0.5, 50, 0)
    assert np.abs(tracking.predicted_error(identified.model, q, fr3.model)).max() < 1e-12


def test_a_model_of_another_robot_or_not_a_model_is_refused(tmp_path, identified):
    path = tmp_path / "tm.json"
    tracking.save(identified.model, path)
    assert tracking.load(path, "fr3") == identified.model
    with pytest.raises(ValueError, match="the fr3's tracking model; the robot here is the panda"):
        tracking.load(path, "panda")
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": 1, "robot": "fr3"}')
    with pytest.raises(ValueError, match="not a tracking model"):
        tracking.load(bad)
    with pytest.raises(ValueError, match="time_constant must be positive"):
        tracking.TrackingModel("fr3", (0.0,), (0.0,), (0.0,), (0.0,))


def _execution(q_c: np.ndarray, q: np.ndarray, t: np.ndarray, **info) -> object:
    import execlog

    n = t.shape[0]
    return execlog.Execution(t=t, q=q, dq=np.zeros((n, 7)), tau_J=np.zeros((n, 7)), q_d=q_c, q_c=q_c,
                             joint_names=robots.PANDA.joint_names,
                             info={"outcome": "completed", "cycles": str(n), **info})


def test_execution_logs_are_read_back_onto_the_1_khz_grid_and_unfit_runs_are_left_out(far_throw_path,
                                                                                       tmp_path):
    import execlog

    t = np.arange(400) / 1000.0
    q_c = np.sin(np.outer(t, np.arange(1, 8)))
    q = q_c - 1e-3
    keep = np.ones(400, dtype=bool)
    keep[[100, 250, 251]] = False  # three lost cycles: gaps in the robot's stamps
    logs = {
        "gaps": _execution(q_c[keep], q[keep], t[keep], lost_cycles="3"),
        "lost_many": _execution(q_c, q, t, lost_cycles="40"),
        "reflex": _execution(q_c, q, t, outcome="reflex"),
    }
    paths = {k: execlog.write_execution_log(far_throw_path, str(tmp_path / f"{k}.exec.mcap"), ex)
             for k, ex in logs.items()}
    runs, robot_name = tracking.runs_of(list(paths.values()))
    assert robot_name == "panda" and len(runs) == 1  # the one that ran to its end, within 5 lost cycles
    got_c, got = runs[0]
    assert got_c.shape == (400, 7)  # the gaps filled back in, between their neighbours
    np.testing.assert_allclose(got_c[keep], q_c[keep], atol=1e-12)
    np.testing.assert_allclose(got_c[~keep], q_c[~keep], atol=1e-4)  # linear over 2 ms of sin(7 t)
    np.testing.assert_allclose(got_c - got, 1e-3, atol=1e-12)
    with pytest.raises(ValueError, match="is a plan log, not an execution log"):
        tracking.runs_of([far_throw_path])
    ff = execlog.write_execution_log(far_throw_path, str(tmp_path / "ff.exec.mcap"),
                                     _execution(q_c, q, t, feedforward="/x/tm.json"))
    with pytest.raises(ValueError, match="ran with a feedforward already"):
        tracking.runs_of([ff])
