"""throw_task.py against independent answers: a ball simulated in PyBullet, closed forms, gradcheck."""

import dataclasses
import inspect
import math

import numpy as np
import pytest
import torch
from conftest import GRASPTARGET, as_t, bullet_frame_velocity, random_configurations, set_joints

import ballistics
import robot
import robots
import spec
import throw_task as tt
import trajopt

G = 9.81  # [m/s^2] SPEC section 3, written out: the tests' own answer
PANDA = robots.PANDA
MODEL, LIM = PANDA.model, PANDA.limits
LAYOUT = tt.row_layout(LIM)


def simulate_ball(p, client, p0, v0, h, dt=1e-4, t_max=5.0):
    """Drop a small sphere from p0 with velocity v0 in PyBullet; where it comes down through z = h.

    Returns (point (3,), time) by linear interpolation between the two steps that bracket
    the crossing, or None if it does not cross within t_max.
    """
    p.resetSimulation(physicsClientId=client)
    p.setGravity(0, 0, -G, physicsClientId=client)
    p.setTimeStep(dt, physicsClientId=client)
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.01, physicsClientId=client)
    ball = p.createMultiBody(baseMass=0.05, baseCollisionShapeIndex=shape, basePosition=list(p0),
                             physicsClientId=client)
    p.changeDynamics(ball, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
    p.resetBaseVelocity(ball, linearVelocity=list(v0), physicsClientId=client)
    prev, t = np.array(p0, dtype=float), 0.0
    descending = False
    while t < t_max:
        p.stepSimulation(physicsClientId=client)
        t += dt
        cur = np.array(p.getBasePositionAndOrientation(ball, physicsClientId=client)[0])
        descending = cur[2] < prev[2]
        if descending and prev[2] >= h > cur[2]:
            a = (prev[2] - h) / (prev[2] - cur[2])
            return prev + a * (cur - prev), t - dt + a * dt
        prev = cur
    return None


# The robot fixtures of test_robot.py load bodies into the shared client; this module resets it,
# so it gets a client of its own.
@pytest.fixture(scope="module")
def ball_world():
    import pybullet as p

    client = p.connect(p.DIRECT)
    yield p, client
    p.disconnect(client)


# ------------------------------------------------------------------------------- ballistics
def test_ballistic_crossing_matches_a_ball_simulated_in_pybullet(ball_world):
    p, client = ball_world
    rng = np.random.default_rng(0)
    for _ in range(8):
        p0 = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.4, 1.4)])
        v0 = np.array([rng.uniform(1.0, 4.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 3.0)])
        h = rng.uniform(0.0, 0.3)
        sim = simulate_ball(p, client, p0, v0, h)
        cross = ballistics.crossing(as_t(p0), as_t(v0), h)
        assert sim is not None and bool(cross.crosses)
        assert np.linalg.norm(cross.point.numpy() - sim[0]) < 5e-3
        assert float(cross.time) == pytest.approx(sim[1], abs=2e-3)


def test_horizontal_throw_lands_where_the_closed_form_says():
    # From height 1 m at 3 m/s horizontally, to z = 0: t = sqrt(2 / g), x = 3 t.
    cross = ballistics.crossing(as_t([0.0, 0.0, 1.0]), as_t([3.0, 0.0, 0.0]), 0.0)
    t = math.sqrt(2.0 / G)
    assert float(cross.time) == pytest.approx(t, rel=1e-12)
    np.testing.assert_allclose(cross.point.numpy(), [3.0 * t, 0.0, 0.0], atol=1e-12)


def test_ball_that_never_reaches_the_height_gets_a_continuous_surrogate():
    p0 = as_t([0.0, 0.0, 0.2])
    target = as_t([1.5, 0.0, 0.3])
    # v_z^2 = 2 g (h - p_z) is the boundary: above it the ball comes down through h at its apex.
    vz_star = math.sqrt(2 * G * 0.1)
    gaps = []
    for eps in (1e-4, 1e-6, 1e-8, 1e-10):
        below = ballistics.crossing(p0, as_t([2.0, 0.0, vz_star - eps]), 0.3)
        above = ballistics.crossing(p0, as_t([2.0, 0.0, vz_star + eps]), 0.3)
        assert not bool(below.crosses) and bool(above.crosses)
        gaps.append(float(torch.linalg.vector_norm(below.point - above.point)))
    # The crossing time has a square-root branch point there: the gap closes like sqrt(eps).
    assert gaps == sorted(gaps, reverse=True) and gaps[-1] < 1e-5
    # Falling from below h never crosses it either; the surrogate is the release point.
    falling = ballistics.crossing(p0, as_t([2.0, 0.0, -1.0]), 0.3)
    assert not bool(falling.crosses)
    torch.testing.assert_close(falling.point, p0)
    # The surrogate error keeps the height deficit, so throwing higher lowers it.
    e_low = float(torch.linalg.vector_norm(below.point - target))
    lower = ballistics.crossing(p0, as_t([2.0, 0.0, 1.0]), 0.3)  # apex further below h
    assert not bool(lower.crosses)
    assert float(torch.linalg.vector_norm(lower.point - target)) > e_low


def test_task_error_equals_landing_distance_from_fk_and_pybullet_tcp_velocity(bullet, stock_panda):
    p, client = bullet
    q = np.array([0.0, 0.3, 0.0, -1.8, 0.0, 2.2, 0.8])
    dq = np.array([0.0, 1.5, 0.0, 1.2, 0.0, 0.8, 0.0])
    set_joints(p, client, stock_panda, q, dq)
    v_gt, w_gt, p_gt = bullet_frame_velocity(p, client, stock_panda, GRASPTARGET)
    st = p.getLinkState(stock_panda, GRASPTARGET, computeForwardKinematics=1, physicsClientId=client)
    z_axis = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)[:, 2]
    p_tcp = p_gt + (MODEL.tcp_d - 0.105) * z_axis
    v_tcp = v_gt + np.cross(w_gt, p_tcp - p_gt)
    h = 0.1
    # Closed-form landing from PyBullet's release state.
    t = (v_tcp[2] + math.sqrt(v_tcp[2] ** 2 + 2 * G * (p_tcp[2] - h))) / G
    landing = p_tcp + v_tcp * t - np.array([0, 0, 0.5 * G * t * t])
    target = np.array([landing[0] + 0.3, landing[1] - 0.4, h])
    err, crosses = tt.task_error(as_t(q), as_t(dq), as_t(target), MODEL, task_space=None)
    assert bool(crosses)
    assert float(err) == pytest.approx(0.5, abs=1e-6)


# ------------------------------------------------------------------------------- task space
def test_task_grids_are_the_papers():
    seen, unseen = tt.seen_tasks(), tt.unseen_tasks()
    assert seen.shape == (40, 3) and unseen.shape == (27, 3)
    np.testing.assert_allclose(sorted(set(np.round(seen[:, 0].numpy(), 6))), np.arange(1.1, 2.05, 0.1))
    np.testing.assert_allclose(sorted(set(np.round(seen[:, 2].numpy(), 6))), [0.0, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(sorted(set(np.round(unseen[:, 0].numpy(), 6))), np.arange(1.15, 1.96, 0.1))
    np.testing.assert_allclose(sorted(set(np.round(unseen[:, 2].numpy(), 6))), [0.05, 0.15, 0.25])
    assert bool((seen[:, 1] == 0).all()) and bool((unseen[:, 1] == 0).all())
    tt.TaskSpace().check(seen)
    tt.TaskSpace().check(unseen)


def test_joint1_rotation_serves_any_azimuth_with_the_same_error():
    # Rotating joint 1 by theta rotates the release state about the base axis; the landing
    # point rotates with it, so the error to the rotated target is unchanged.
    q = torch.tensor([0.1, 0.4, -0.2, -1.7, 0.1, 2.0, 0.7], dtype=torch.float64)
    dq = torch.tensor([0.0, 1.6, 0.1, 1.3, 0.0, 0.9, 0.0], dtype=torch.float64)
    tau = tt.task_from_polar(*(torch.tensor(x, dtype=torch.float64) for x in (1.6, 0.0, 0.1)))
    e0, _ = tt.task_error(q, dq, tau, MODEL)
    for theta in (0.7, -1.9, 2.5):
        tau_t = tt.task_from_polar(*(torch.tensor(x, dtype=torch.float64) for x in (1.6, theta, 0.1)))
        e_t, _ = tt.task_error(tt.rotate_joint1(q, theta), dq, tau_t, MODEL)
        assert float(e_t) == pytest.approx(float(e0), abs=1e-10)
        r, th, h = tt.polar_from_task(tau_t)
        assert (float(r), float(th), float(h)) == pytest.approx((1.6, theta, 0.1))


def test_rotation_beyond_joint1_limit_is_flagged_by_the_constraint_rows():
    q = torch.zeros(1, 7, dtype=torch.float64)
    q[0, 3], q[0, 5], q[0, 0] = -1.5, 1.5, 2.5
    z = torch.zeros_like(q)
    lim = LIM
    ok = tt.constraint_vector(q, z, z, z, lim, MODEL)[0, LAYOUT.slice("JL")]
    bad = tt.constraint_vector(tt.rotate_joint1(q, 0.6), z, z, z, lim, MODEL)[0, LAYOUT.slice("JL")]
    assert float(ok.max()) <= 0 and float(bad[0]) > 0


# ------------------------------------------------------------------------------- objective
def test_objective_integrates_squared_jerk_exactly_for_a_constant_jerk():
    q = torch.tensor([0.0, 0.3, 0.0, -1.8, 0.0, 2.2, 0.8], dtype=torch.float64)
    dq = torch.tensor([0.0, 1.5, 0.0, 1.2, 0.0, 0.8, 0.0], dtype=torch.float64)
    t = torch.linspace(0, 5, 101, dtype=torch.float64)
    dddq = torch.full((101, 7), 2.0, dtype=torch.float64)
    J = tt.objective(q, dq, dddq, t, tt.task_from_polar(*(torch.tensor(x, dtype=torch.float64)
                                                          for x in (1.5, 0.0, 0.1))), MODEL)
    assert float(J.jerk) == pytest.approx(7 * 4.0 * 5.0)
    assert float(J.total) == pytest.approx(float(J.task) + tt.ObjectiveConfig().w_jerk * 140.0)
    assert float(J.task) == pytest.approx(float(J.error) ** 2)


# ------------------------------------------------------------------------------- constraints
def safe_state():
    """A folded, collision-free configuration at rest: every row clearly negative."""
    q = torch.tensor([[0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]], dtype=torch.float64)
    return q, torch.zeros_like(q), torch.zeros_like(q), torch.zeros_like(q)


def test_constraint_vector_has_46_rows_all_negative_at_a_safe_rest_state():
    C = tt.constraint_vector(*safe_state(), tt.solver_limits(PANDA), MODEL)
    assert C.shape == (1, 46) == (1, LAYOUT.n)
    assert float(C.max()) < 0
    assert sum(s.stop - s.start for s in LAYOUT.rows.values()) == 46


@pytest.mark.parametrize("category,joint,field,value", [
    ("JVL", 3, "dq", 1.1 * 2.175), ("JAL", 1, "ddq", 1.1 * 7.5), ("JJL", 6, "dddq", -1.1 * 10000.0),
])
def test_one_violated_rate_limit_shows_in_exactly_one_row_with_its_ratio(category, joint, field, value):
    q, dq, ddq, dddq = safe_state()
    states = {"dq": dq, "ddq": ddq, "dddq": dddq}
    states[field][0, joint] = value
    C = tt.constraint_vector(q, states["dq"], states["ddq"], states["dddq"], LIM, MODEL)
    row = LAYOUT.slice(category).start + joint
    # The velocity rows see the motion through the Cartesian row too; rates of the others do not.
    violated = torch.nonzero(C[0] > 0).flatten().tolist()
    assert row in violated
    assert float(C[0, row]) == pytest.approx(0.1)
    sat = tt.satisfaction(q[None], states["dq"][None], states["ddq"][None], states["dddq"][None], LIM, MODEL)
    assert not bool(sat[category][0])
    assert all(bool(sat[c][0]) for c in LAYOUT.categories if c not in (category, "JTL", "CVL"))


def test_torque_rows_use_pybullet_inverse_dynamics_ratios(bullet, tmp_path):
    p, client = bullet
    path = tmp_path / "panda.urdf"
    path.write_text(robot.urdf_text(MODEL, PANDA.joint_names))
    body = p.loadURDF(str(path), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                      physicsClientId=client)
    p.setGravity(0, 0, -G, physicsClientId=client)
    q = np.array([0.2, 0.6, -0.3, -1.5, 0.4, 1.9, 0.3])
    dq = np.array([0.5, -0.4, 0.3, 0.6, -0.2, 0.4, 0.1])
    ddq = np.array([3.0, -2.0, 4.0, 5.0, -6.0, 7.0, 8.0])
    torque_ref = np.array(p.calculateInverseDynamics(body, q.tolist(), dq.tolist(), ddq.tolist(),
                                                     physicsClientId=client))
    lim = LIM
    C = tt.constraint_vector(as_t(q), as_t(dq), as_t(ddq), torch.zeros(7, dtype=torch.float64), lim, MODEL)
    expected = np.abs(torque_ref) / np.array(lim.torque_max) - 1
    np.testing.assert_allclose(C[LAYOUT.slice("JTL")].numpy(), expected, atol=1e-5)


def test_cartesian_row_applies_to_the_configured_point():
    q, _, _, _ = safe_state()
    dq = torch.tensor([[0.0, 2.0, 0.0, 2.0, 0.0, 2.5, 0.0]], dtype=torch.float64)
    z = torch.zeros_like(q)
    speeds = {}
    for point, frame in (("wrist", "link7"), ("flange", "flange"), ("tcp", "tcp")):
        lim = dataclasses.replace(LIM, cartesian_point=point)
        C = tt.constraint_vector(q, dq, z, z, lim, MODEL)
        v = robot.frame_velocity(robot.forward_kinematics(q, MODEL), dq, frame)[0]
        speeds[point] = float(v.norm())
        assert float(C[0, 42]) == pytest.approx(speeds[point] / 3.4 - 1.0)
    assert speeds["wrist"] < speeds["tcp"]  # the wrist moves slower than the tool tip here


@pytest.mark.parametrize("description", [robots.PANDA, robots.FR3], ids=lambda d: d.name)
def test_the_release_instants_cartesian_rows_are_the_speed_of_the_limit_point_by_finite_differences(
        description):
    lim = tt.solver_limits(description)
    model = description.model
    q = torch.from_numpy(random_configurations(16, 3, description.limits))
    dq = torch.from_numpy(np.random.default_rng(4).uniform(-2.0, 2.0, size=(16, 7)))
    rows = tt.release_cartesian_rows(q, dq, lim, model)  # (16, C)
    assert rows.shape == (16, 1 if lim.w_max is None else 2)
    # Independent: the limit point's position by FK, differenced along dq (central, h = 1e-6 s).
    frame = {"wrist": "link7", "flange": "flange", "tcp": "tcp"}[lim.cartesian_point]
    h = 1e-6
    p1 = robot.forward_kinematics(q + h * dq, model).frame(frame)[1]
    p0 = robot.forward_kinematics(q - h * dq, model).frame(frame)[1]
    speed = torch.linalg.vector_norm((p1 - p0) / (2 * h), dim=-1)
    torch.testing.assert_close(rows[:, 0], speed / lim.v_max - 1.0, atol=1e-7, rtol=0)
    # ... and the same value as the CVL rows of the full check at that state
    z = torch.zeros_like(q)
    C = tt.constraint_vector(q, dq, z, z, lim, model)  # (16, K)
    cvl = C[:, tt.row_layout(lim).slice("CVL")]
    torch.testing.assert_close(rows, cvl, atol=1e-12, rtol=0)
    # ... and rejection sampling's one-FK screen gives these rows and task_error's landing
    tau = tt.task_from_polar(torch.tensor(1.5), torch.tensor(0.2), torch.tensor(0.1)).double().expand(16, 3)
    err, crosses, screened = tt.release_screen(q, dq, tau, lim, model)
    want_err, want_crosses = tt.task_error(q, dq, tau, model, task_space=None)
    torch.testing.assert_close(screened, rows, atol=1e-12, rtol=0)
    torch.testing.assert_close(err, want_err, atol=1e-12, rtol=0)
    assert torch.equal(crosses, want_crosses)


@pytest.mark.parametrize("description", [robots.PANDA, robots.FR3], ids=lambda d: d.name)
def test_the_release_report_is_the_tcps_fk_state_its_landing_and_its_rows_for_any_batch_shape(description):
    lim, model = tt.solver_limits(description), description.model
    q = torch.from_numpy(random_configurations(12, 5, description.limits)).reshape(3, 4, 7)
    dq = torch.from_numpy(np.random.default_rng(6).uniform(-2.0, 2.0, size=(3, 4, 7)))
    tau = torch.tensor([1.6, -0.3, 0.2], dtype=torch.float64)
    r = tt.release_report(q, dq, tau, lim, model)
    assert r.p.shape == r.v.shape == (3, 4, 3) and r.error.shape == r.crosses.shape == (3, 4)
    p, v = tt.release_state(q, dq, model)
    torch.testing.assert_close(r.p, p, atol=1e-12, rtol=0)
    torch.testing.assert_close(r.v, v, atol=1e-12, rtol=0)
    err, crosses = ballistics.landing_error(p, v, tau.expand(3, 4, 3))
    torch.testing.assert_close(r.error, err, atol=1e-12, rtol=0)
    assert torch.equal(r.crosses, crosses) and bool(crosses.any())
    torch.testing.assert_close(r.cartesian, tt.release_cartesian_rows(q, dq, lim, model), atol=1e-12, rtol=0)
    # A kernel is handed the internal layout, and at least two states: one state is padded.
    seen = []

    def kernel(*x):
        seen.append(x[0].shape)
        return tt.release_report_rows(*x, lim, model)

    one = tt.release_report(q[0, :1], dq[0, :1], tau, lim, model, kernel=kernel)
    assert seen == [(7, 2)] and one.error.shape == (1,)
    torch.testing.assert_close(one.error, r.error[0, :1], atol=1e-12, rtol=0)
    torch.testing.assert_close(one.cartesian, r.cartesian[0, :1], atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="tau"):
        tt.release_report(q, dq, torch.zeros(2, dtype=torch.float64), lim, model)
    with pytest.raises(ValueError, match="gravity"):
        tt.release_report(q, dq, tau, lim, model, gravity=9.0, kernel=kernel)
    assert tt.release_report(q[:0, 0], dq[:0, 0], tau, lim, model, kernel=kernel).error.shape == (0,)
    assert seen == [(7, 2)]  # no states: evaluated eager, the kernel not called


def test_margined_limits_reject_a_state_exactly_at_the_nominal_limit():
    q, dq, ddq, dddq = safe_state()
    dq[0, 4] = LIM.dq_max[4]
    nominal = tt.constraint_vector(q, dq, ddq, dddq, LIM, MODEL)
    margined = tt.constraint_vector(q, dq, ddq, dddq, tt.solver_limits(PANDA), MODEL)
    assert float(nominal[0, 14 + 4]) == pytest.approx(0.0, abs=1e-12)
    assert float(margined[0, 14 + 4]) == pytest.approx(1 / 0.97 - 1)


def test_satisfaction_fails_a_trajectory_that_breaks_a_limit_at_one_sample_only():
    q, dq, ddq, dddq = (x.expand(50, 7).clone() for x in safe_state())
    ddq[31, 2] = -12.0  # 1.2 x the joint-3 acceleration limit at one instant
    sat = tt.satisfaction(q[None], dq[None], ddq[None], dddq[None], LIM, MODEL)
    assert not bool(sat["JAL"][0])
    assert bool(sat.ok[0, [i for i, c in enumerate(LAYOUT.categories) if c not in ("JAL", "JTL")]].all())
    assert float(sat.worst[0, LAYOUT.categories.index("JAL")]) == pytest.approx(0.2)


def test_self_collision_and_floor_rows_turn_positive_when_capsules_hit():
    q = torch.tensor([[0.0, -1.7, 0.0, -3.0, 0.0, 0.4, 0.0]], dtype=torch.float64)  # hand in the base
    z = torch.zeros_like(q)
    C = tt.constraint_vector(q, z, z, z, LIM, MODEL)
    kin = robot.forward_kinematics(q, MODEL)
    assert float(C[0, 44]) == pytest.approx(-float(robot.self_distance(kin, MODEL)) / tt.DISTANCE_SCALE)
    assert float(C[0, 44]) > 0
    low = torch.tensor([[0.0, 1.7, 0.0, -0.3, 0.0, 2.0, 0.0]], dtype=torch.float64)  # reaching to the floor
    C_low = tt.constraint_vector(low, z, z, z, LIM, MODEL)
    assert float(robot.floor_clearance(robot.forward_kinematics(low, MODEL), MODEL)) < 0
    assert float(C_low[0, 45]) > 0


def test_one_state_report_gives_the_rows_the_nominal_margins_and_the_torques():
    """state_report's three outputs against the functions each replaces: the margined rows,
    the rows against the nominal limits, and robot.inverse_dynamics, in float64."""
    rng = np.random.default_rng(3)
    q = torch.tensor(random_configurations(64, seed=3))
    dq, ddq, dddq = (torch.tensor(rng.uniform(-1, 1, (64, 7)) * s) for s in (2.0, 10.0, 8000.0))
    margined, nominal = tt.solver_limits(PANDA), LIM
    report = tt.state_report(q, dq, ddq, dddq, margined, nominal, MODEL)
    rows = tt.constraint_vector(q, dq, ddq, dddq, margined, MODEL)
    torch.testing.assert_close(report.rows, rows, rtol=0, atol=1e-12)
    want = tt.category_worst(tt.constraint_vector(q, dq, ddq, dddq, nominal, MODEL), nominal).amax(0)
    torch.testing.assert_close(report.nominal_worst, want, rtol=0, atol=1e-12)
    torch.testing.assert_close(report.torque, robot.inverse_dynamics(q, dq, ddq, MODEL), rtol=0, atol=1e-12)
    margined_worst = tt.category_worst(report.rows, margined).amax(0)
    assert bool((report.nominal_worst <= margined_worst).all())  # the nominal limits are wider...
    assert bool((report.nominal_worst < margined_worst).any())  # ...and it shows
    with pytest.raises(ValueError, match="shape"):
        tt.state_report(q[None], dq[None], ddq[None], dddq[None], margined, nominal, MODEL)


@pytest.mark.slow
def test_compiled_constraint_vector_equals_eager():
    rng = np.random.default_rng(4)
    q = as_t(random_configurations(64, seed=5)).float()
    dq, ddq, dddq = (torch.tensor(rng.normal(size=(64, 7)), dtype=torch.float32) for _ in range(3))
    lim = tt.solver_limits(PANDA)
    eager = tt.constraint_vector(q, dq, ddq, dddq, lim, MODEL)
    compiled = tt.constraint_vector(q, dq, ddq, dddq, lim, MODEL, compiled=True)
    torch.testing.assert_close(compiled, eager, atol=1e-4, rtol=1e-4)


# ------------------------------------------------------------------------------- batching, gradients, inputs
def test_batched_constraints_and_errors_equal_a_per_sample_loop():
    rng = np.random.default_rng(6)
    q = as_t(random_configurations(6, seed=7)).reshape(2, 3, 7)
    dq, ddq, dddq = (as_t(rng.normal(size=q.shape)) for _ in range(3))
    tau = as_t(np.stack([np.full((2, 3), 1.5), np.zeros((2, 3)), np.full((2, 3), 0.1)], -1))
    C = tt.constraint_vector(q, dq, ddq, dddq, tt.solver_limits(PANDA), MODEL)
    err, _ = tt.task_error(q, dq, tau, MODEL)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(C[i, j], tt.constraint_vector(q[i, j], dq[i, j], ddq[i, j], dddq[i, j],
                                                                     tt.solver_limits(PANDA), MODEL))
            torch.testing.assert_close(err[i, j], tt.task_error(q[i, j], dq[i, j], tau[i, j], MODEL)[0])


@pytest.mark.slow
def test_gradcheck_throw_error_and_constraint_vector_in_float64():
    rng = np.random.default_rng(8)
    q = as_t(random_configurations(2, seed=9)).requires_grad_(True)
    dq, ddq, dddq = (as_t(rng.normal(size=(2, 7))).requires_grad_(True) for _ in range(3))
    tau = as_t([[1.5, 0.2, 0.1], [1.9, -0.3, 0.25]])
    assert torch.autograd.gradcheck(lambda a, b: tt.task_error(a, b, tau, MODEL)[0], (q, dq))
    assert torch.autograd.gradcheck(
        lambda a, b, c, d: tt.constraint_vector(a, b, c, d, tt.solver_limits(PANDA), MODEL),
        (q, dq, ddq, dddq))


def test_bad_task_input_raises_a_clear_value_error():
    q = torch.zeros(7, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"outside the task space.*r in \[1.1, 2.0\]"):
        tt.task_error(q, q, as_t([2.5, 0.0, 0.1]), MODEL)
    with pytest.raises(ValueError, match=r"h = 0.5"):
        tt.TaskSpace().check(as_t([1.5, 0.0, 0.5]))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        tt.task_error(q, q, as_t([1.5, 0.0]), MODEL)
    with pytest.raises(ValueError, match="NaN"):
        tt.TaskSpace().check(as_t([1.5, float("nan"), 0.1]))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 7\)"):
        tt.constraint_vector(torch.zeros(3, 8), torch.zeros(3, 8), torch.zeros(3, 8), torch.zeros(3, 8),
                             tt.solver_limits(PANDA), MODEL)
    with pytest.raises(ValueError, match="46 rows"):
        tt.category_worst(torch.zeros(3, 45), LIM)


def test_the_planner_and_the_judge_read_one_gravity_one_tolerance_and_one_release_window():
    # spec.py holds them; every default of the planner's side is that one value.
    assert spec.GRAVITY == G and spec.SUCCESS_TOLERANCE == 0.04
    assert tt.SUCCESS_TOLERANCE == spec.SUCCESS_TOLERANCE  # the alias many modules use
    defaults = [inspect.signature(f).parameters["gravity"].default
                for f in (ballistics.crossing, tt.task_error)]
    models = [MODEL.gravity, robots.FR3.model.gravity]
    assert defaults + [tt.ObjectiveConfig().gravity] + models == [spec.GRAVITY] * 5
    for T in (5.0, 2.0):
        lo, hi = trajopt.release_bounds(trajopt.CurveConfig(horizon=T))
        assert (lo, hi) == spec.release_bounds(T)
        assert lo == pytest.approx(0.04 * T) and hi == pytest.approx(0.96 * T)
    with pytest.raises(ValueError, match="positive"):
        spec.release_bounds(0.0)


# ------------------------------------------------------------------------------- a robot's task space
def test_the_fr3s_task_space_ends_at_its_measured_reach_edge_and_the_pandas_does_not():
    fr3, panda = robots.FR3.task_space, robots.PANDA.task_space
    # The edge is linear between its measured heights (written out here, from robots.FR3's three points).
    (h0, r0), (h1, r1), (h2, r2) = fr3.edge
    for h in (0.0, 0.05, 0.1, 0.15, 0.2, 0.3):
        want = r0 + (r1 - r0) * h / h1 if h <= h1 else r1 + (r2 - r1) * (h - h1) / (h2 - h1)
        assert abs(float(fr3.r_edge(torch.tensor(h, dtype=torch.float64))) - want) < 1e-12
    assert float(panda.r_edge(torch.tensor(0.1))) == panda.r_max == 2.0
    seen = tt.seen_tasks(space=fr3)
    r = torch.linalg.vector_norm(seen[:, :2], dim=-1)
    assert len(seen) == 23 and len(tt.seen_tasks(space=panda)) == 40
    assert bool((r <= fr3.r_edge(seen[:, 2]) + 1e-9).all())
    with pytest.raises(ValueError, match=r"beyond the reach edge: 1.75 m at this height.*TCP speed"):
        fr3.check(torch.tensor([1.8, 0.0, 0.0]))
    fr3.check(torch.tensor([1.75, 0.0, 0.0]))
    panda.check(torch.tensor([1.8, 0.0, 0.0]))


def test_tmo_samples_tasks_inside_the_robots_space_and_the_pandas_draws_are_unchanged():
    import tmo

    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    panda = tmo.sample_tasks(500, g1, robots.PANDA.task_space)
    u = torch.rand(500, 2, generator=g2)  # the paper's box: r = 1.1 + 0.9 u0, h = 0.3 u1
    assert torch.equal(panda, torch.stack([1.1 + 0.9 * u[:, 0], torch.zeros(500), 0.3 * u[:, 1]], 1))
    fr3 = tmo.sample_tasks(2000, torch.Generator().manual_seed(4), robots.FR3.task_space)
    assert bool(robots.FR3.task_space.contains(fr3).all())
    assert float(fr3[:, 0].max()) > 1.7  # and it reaches out to the edge


def test_the_tail_loss_is_zero_up_to_its_start_and_the_squared_excess_beyond():
    err = torch.tensor([0.0, 0.02, 0.03, 0.035, 0.05, 0.2], dtype=torch.float64, requires_grad=True)
    loss = tt.tail_loss(err, 0.03)
    expected = torch.tensor([0.0, 0.0, 0.0, 0.005 ** 2, 0.02 ** 2, 0.17 ** 2], dtype=torch.float64)
    assert torch.allclose(loss, expected, rtol=0, atol=1e-15)
    loss.sum().backward()
    assert torch.allclose(err.grad, 2 * torch.clamp(err.detach() - 0.03, min=0), rtol=0, atol=1e-15)
    x = torch.tensor([0.031, 0.04, 0.12], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda e: tt.tail_loss(e, 0.03), (x,))
