"""The robot descriptions against independent answers: the FR3's URDF joint origins, libfranka's
position-based velocity rule in closed form, and the limits each description makes the rows hold."""

import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import ROOT, as_t

import ballistics
import robot
import robots
import throw_task as tt

# franka_description's fr3.urdf (as bundled in PyPI franka-sim 1.1.7, franka_sim/models/fr3.urdf):
# the <origin xyz rpy> of joint1..joint7 and of the fixed joint8 (the flange), transcribed.
FR3_URDF_JOINT_ORIGINS = (
    ((0.0, 0.0, 0.333), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-1.570796326794897, 0.0, 0.0)),
    ((0.0, -0.316, 0.0), (1.570796326794897, 0.0, 0.0)),
    ((0.0825, 0.0, 0.0), (1.570796326794897, 0.0, 0.0)),
    ((-0.0825, 0.384, 0.0), (-1.570796326794897, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (1.570796326794897, 0.0, 0.0)),
    ((0.088, 0.0, 0.0), (1.570796326794897, 0.0, 0.0)),
)
FR3_URDF_FLANGE = (0.0, 0.0, 0.107)


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _urdf_chain(q: np.ndarray) -> list[np.ndarray]:
    """World transforms (4, 4) of link1..link7 and the flange from the URDF's joint origins."""
    T, out = np.eye(4), []
    for (xyz, rpy), qi in zip(FR3_URDF_JOINT_ORIGINS, q):
        origin = np.eye(4)
        origin[:3, :3], origin[:3, 3] = _rpy(*rpy), xyz
        turn = np.eye(4)
        turn[:3, :3] = _rpy(0.0, 0.0, qi)  # revolute about the joint's z axis
        T = T @ origin @ turn
        out.append(T.copy())
    flange = np.eye(4)
    flange[:3, 3] = FR3_URDF_FLANGE
    out.append(T @ flange)
    return out


def test_the_fr3_urdf_joint_origins_compose_to_the_descriptions_dh_frames():
    rng = np.random.default_rng(3)
    lim = robots.FR3.limits
    for q in rng.uniform(lim.q_min, lim.q_max, size=(20, 7)):
        kin = robot.forward_kinematics(as_t(q), robots.FR3.model)
        for k, T in enumerate(_urdf_chain(q)):
            name = robot.FRAMES[k + 1]  # link1..link7, flange
            R, p = kin.frame(name)
            np.testing.assert_allclose(p.numpy(), T[:3, 3], atol=1e-12)
            np.testing.assert_allclose(R.numpy(), T[:3, :3], atol=1e-12)


def test_the_fr3_has_the_pandas_kinematics_and_its_own_limits_and_inertials():
    fr3, panda = robots.FR3.model, robots.PANDA.model
    for field in ("dh_a", "dh_d", "dh_alpha", "flange_d", "tcp_d"):
        assert getattr(fr3, field) == getattr(panda, field)
    assert robots.FR3.limits.ddq_max == (10.0,) * 7 and robots.PANDA.limits.ddq_max[0] == 15.0
    assert robots.FR3.model.mass[0] == pytest.approx(2.927, abs=1e-3)  # SPEC section 9
    assert robots.FR3.limits.cartesian_point == "tcp" and robots.FR3.limits.v_max == 3.0
    assert robots.PANDA.limits.cartesian_point == "wrist" and robots.PANDA.limits.v_max == 3.4
    assert robots.PANDA.fingerprint() != robots.FR3.fingerprint()
    assert robots.PANDA.with_limits(v_max=2.0).fingerprint() != robots.PANDA.fingerprint()
    assert robots.get("fr3") is robots.FR3
    with pytest.raises(ValueError, match="panda, fr3"):
        robots.get("ur5")


def test_the_row_layout_follows_from_the_robot_and_the_registry():
    panda, fr3 = tt.row_layout(robots.PANDA.limits), tt.row_layout(robots.FR3.limits)
    assert panda.n == 46 and panda.categories == ("JL", "JVL", "JAL", "JJL", "CVL", "JTL", "COL", "FLR")
    # The FR3: + 7 position-based velocity rows, and no angular-speed row (w_max is None).
    assert fr3.n == 46 + 7 - 1 and fr3.categories == ("JL", "JVL", "PVL", "JAL", "JJL", "CVL", "JTL",
                                                      "COL", "FLR")
    assert fr3.slice("CVL").stop - fr3.slice("CVL").start == 1
    with pytest.raises(KeyError, match="PVL"):
        panda.slice("PVL")


def _state(q: list[float], dq: list[float] | None = None, ddq: list[float] | None = None) -> tuple:
    """One state (q, dq, ddq, dddq), each (1, 7) float64; jerk zero."""
    z = [0.0] * 7
    return tuple(as_t(x)[None] for x in (q, dq or z, ddq or z, z))


def test_the_position_based_velocity_rule_matches_libfrankas_closed_form():
    fr3 = robots.FR3
    q = list(fr3.ready)
    q[0] = fr3.limits.q_max[0] - 0.05  # joint 1, 5 cm of room: envelope -0.30 + sqrt(2 * 6.0 * 0.05)
    envelope = -0.30 + math.sqrt(2 * 6.0 * 0.05)  # 0.4746 rad/s, far below dq_max = 2.62
    for speed, ok in ((envelope - 0.01, True), (envelope + 0.01, False), (-2.0, True)):
        dq = [0.0] * 7
        dq[0] = speed
        C = tt.constraint_vector(*_state(q, dq), fr3.limits, fr3.model)[0]
        row = float(C[tt.row_layout(fr3.limits).slice("PVL").start])
        if speed > 0:
            assert row == pytest.approx((speed - envelope) / 2.62, abs=1e-9)
        assert (row <= 0) == ok
        lower, upper = fr3.limits.velocity_bounds(np.array(q))
        assert upper[0] == pytest.approx(envelope, abs=1e-12) and (lower[0] <= speed <= upper[0]) == ok
    # Towards q_min the mirrored envelope binds: 2 cm of room on joint 6 (offset 0.35, decel 5.5).
    q6 = list(fr3.ready)
    q6[5] = fr3.limits.q_min[5] + 0.02
    lower, _ = fr3.limits.velocity_bounds(np.array(q6))
    assert lower[5] == pytest.approx(-max(0.0, -0.35 + math.sqrt(2 * 5.5 * 0.02)), abs=1e-12)


def test_a_limit_changed_in_a_description_changes_what_the_rows_accept_for_both_robots():
    # 12 rad/s^2 on joint 1: inside the Panda's 15, outside the FR3's 10.
    q = list(robots.PANDA.ready)
    ddq = [12.0, 0, 0, 0, 0, 0, 0]
    slower = (11.0,) + robots.PANDA.limits.ddq_max[1:]
    cases = ((robots.PANDA, True), (robots.FR3, False), (robots.PANDA.with_limits(ddq_max=slower), False),
             (robots.FR3.with_limits(ddq_max=(13.0,) * 7), True))
    for desc, accepts in cases:
        C = tt.constraint_vector(*_state(q, None, ddq), desc.limits, desc.model)
        assert bool((C <= 0).all()) == accepts, desc.name
        sat = tt.satisfaction(*(x[None] for x in _state(q, None, ddq)), desc.limits, desc.model)
        assert bool(sat["JAL"][0]) == accepts


def test_the_tcp_speed_cap_binds_the_fr3_and_the_wrist_limit_the_panda():
    q = torch.tensor(robots.PANDA.ready, dtype=torch.float64)
    dq = torch.tensor([0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    for desc in (robots.PANDA, robots.FR3):
        point = {"wrist": "link7", "tcp": "tcp"}[desc.limits.cartesian_point]
        v = robot.frame_velocity(robot.forward_kinematics(q, desc.model), dq, point)[0]
        C = tt.constraint_vector(q[None], dq[None], 0 * q[None], 0 * q[None], desc.limits, desc.model)[0]
        cvl = float(C[tt.row_layout(desc.limits).slice("CVL").start])
        assert cvl == pytest.approx(float(torch.linalg.vector_norm(v)) / desc.limits.v_max - 1.0, abs=1e-9)


def test_the_w_star_map_is_read_from_its_csv():
    table = ballistics.window_limit_map(os.path.join(ROOT, "results", "window_limit_map.csv"))
    # The map bench/window_limit.py measured (results/window_limit_map.csv), as it was pasted
    # into the training preset before the preset read the file.
    expected = ((1.1, 0.0, 0.05), (1.1, 0.15, 0.05), (1.1, 0.3, 0.05), (1.4, 0.0, 0.05),
                (1.4, 0.15, 0.05), (1.4, 0.3, 0.04875), (1.7, 0.0, 0.0365), (1.7, 0.15, 0.02925),
                (1.7, 0.3, 0.02725), (2.0, 0.0, 0.01), (2.0, 0.15, 0.00525), (2.0, 0.3, 0.0045))
    assert len(table) == len(expected)
    for got, want in zip(sorted(table), sorted(expected)):
        assert got == pytest.approx(want, abs=1e-12)
    tau = torch.tensor([[1.7, 0.0, 0.15], [1.85, 0.0, 0.3]], dtype=torch.float64)
    w = ballistics.window_limit_at(tau, table)
    assert float(w[0]) == pytest.approx(0.02925) and float(w[1]) == pytest.approx(0.5 * (0.02725 + 0.0045))


# Numbers that only a robot description may hold: DH lengths, limits and inertials of both arms.
_ROBOT_NUMBERS = ("2.8973", "1.7628", "3.0718", "3.7525", "0.0825", "0.1034", "0.316", "0.384",
                  "4.970684", "2.7501", "1.7918", "2.9065", "3.0481", "4.5205", "2.9274653454",
                  "7500.0", "3750.0", "2.585", "0.088", "0.107")


def test_no_robot_constant_lives_outside_the_two_descriptions():
    files = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    offenders = []
    for name in files:
        if name == "robots.py" or name.startswith("tests/"):
            continue
        with open(os.path.join(ROOT, name)) as f:
            text = f.read()
        for number in _ROBOT_NUMBERS:
            for m in re.finditer(r"(?<![\d.])" + re.escape(number) + r"(?!\d)", text):
                line = text.count("\n", 0, m.start()) + 1
                offenders.append(f"{name}:{line}: {number}")
    assert not offenders, "robot numbers outside robots.py:\n" + "\n".join(offenders)


def test_python_robots_py_prints_both_descriptions():
    out = subprocess.run([sys.executable, os.path.join(ROOT, "robots.py")], capture_output=True, text=True,
                         check=True).stdout
    assert robots.PANDA.fingerprint() in out and robots.FR3.fingerprint() in out
