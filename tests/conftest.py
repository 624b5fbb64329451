"""Shared fixtures: PyBullet in DIRECT mode as the independent oracle, random configurations."""

import math
import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import ballistics  # noqa: E402
import robot  # noqa: E402
import robots  # noqa: E402
import simenv  # noqa: E402
import throw_task as tt  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "data", "throws.pt")
CHECKPOINT = os.path.join(ROOT, "checkpoints", "dmmp.pt")


# PyBullet link indices of the stock panda.urdf for our FRAMES (link0 is the base, -1).
BULLET_LINK = {"link1": 0, "link2": 1, "link3": 2, "link4": 3, "link5": 4, "link6": 5,
               "link7": 6, "flange": 7, "hand": 8}
GRASPTARGET = 11  # panda_grasptarget sits at hand * Tz(0.105); our TCP is hand * Tz(0.1034)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes seconds (training, optimisation, a PyBullet replay); "
                                       "`python -m pytest -q -m \"not slow\"` leaves them out")


def bullet_pose(p, client, body, link):
    """URDF link frame (R (3, 3), p (3,)) of ``link``, computed by PyBullet."""
    st = p.getLinkState(body, link, computeForwardKinematics=1, physicsClientId=client)
    return np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3), np.array(st[4])


def bullet_frame_velocity(p, client, body, link):
    """Linear velocity of the URDF link frame origin and angular velocity, from PyBullet.

    PyBullet reports the velocity of the link's centre of mass; move it to the frame origin
    with PyBullet's own angular velocity.
    """
    st = p.getLinkState(body, link, computeLinkVelocity=1, computeForwardKinematics=1,
                        physicsClientId=client)
    w = np.array(st[7])
    return np.array(st[6]) - np.cross(w, np.array(st[0]) - np.array(st[4])), w, np.array(st[4])


@pytest.fixture(scope="session")
def bullet():
    """A headless PyBullet client; yields the pybullet module bound to it."""
    import pybullet as p

    client = p.connect(p.DIRECT)
    try:
        yield p, client
    finally:
        p.disconnect(client)


@pytest.fixture(scope="session")
def stock_panda(bullet):
    """pybullet_data's franka_panda/panda.urdf, fixed base: its link frames are the DH frames."""
    import pybullet_data

    p, client = bullet
    path = os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")
    return p.loadURDF(path, useFixedBase=True, physicsClientId=client)


def random_configurations(n: int, seed: int, limits: robot.Limits = robots.PANDA.limits) -> np.ndarray:
    """(n, 7) [rad] uniform within the nominal joint limits."""
    rng = np.random.default_rng(seed)
    return rng.uniform(limits.q_min, limits.q_max, size=(n, 7))


def states_in_layout(n: int, dtype, seed: int, limits: robot.Limits = robots.PANDA.limits) -> list:
    """(q, dq, ddq, dddq), each (7, n) (the kernels' layout): configurations uniform within ``limits``,
    rates uniform within -+2.5 rad/s, -+12 rad/s^2, -+9,000 rad/s^3 (beyond most of either robot's limits)."""
    rng = np.random.default_rng(seed)
    q = random_configurations(n, seed=seed, limits=limits)
    rest = [rng.uniform(-1, 1, (n, 7)) * s for s in (2.5, 12.0, 9000.0)]
    return [torch.tensor(x, dtype=dtype).T.contiguous() for x in (q, *rest)]


def set_joints(p, client, body, q, dq=None):
    """Put the 7 arm joints of ``body`` at q (and dq)."""
    for j in range(7):
        p.resetJointState(body, j, float(q[j]), 0.0 if dq is None else float(dq[j]), physicsClientId=client)


def as_t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


def quick_args(out, ck) -> list:
    """``train.py --quick`` on the shipped dataset into ``out / "stages"``, final model ``ck``."""
    return ["--quick", "--data", DATA, "--out-dir", str(out / "stages"), "--checkpoint", str(ck)]


@pytest.fixture(scope="session")
def quick_run(tmp_path_factory):
    """One `python train.py --quick` run for the whole session: (out dir, final checkpoint)."""
    import train

    out = tmp_path_factory.mktemp("quick")
    ck = out / "final.pt"
    assert train.main(quick_args(out, ck)) == 0
    return out, ck


@pytest.fixture(scope="session")
def dataset():
    """The shipped dataset, loaded once."""
    import trajopt

    return trajopt.ThrowDataset.load(DATA)


def first_throw_of_task(dataset, task: int) -> int:
    return int(torch.nonzero(dataset.task_index == task)[0])


def throw_log(dataset, i: int, rate: float = 1000.0, speed: float = 1.0, shift=(0.0, 0.0, 0.0)):
    """Throw ``i`` sampled at ``rate`` [Hz] on a clock ``speed`` times faster (q(t) -> q(speed t), each
    derivative scaled by speed^k), target moved by ``shift`` [m]. Returns (t, q, dq, ddq, dddq, plan)."""
    import planlog
    import trajopt

    params = trajopt.CurveParams(*(x[i:i + 1].double() for x in (dataset.q0, dataset.qT, dataset.w,
                                                                  dataset.eta)))
    horizon = trajopt.CurveConfig().horizon / speed
    t = torch.arange(int(round(horizon * rate)) + 1, dtype=torch.float64) / rate
    st = trajopt.evaluate(params, t * speed)
    q, dq, ddq, dddq = (x[0].numpy() * speed ** k for k, x in enumerate((st.q, st.dq, st.ddq, st.dddq)))
    q_eta, dq_eta = trajopt.release(params)
    p, v = tt.release_state(q_eta, dq_eta * speed, robots.PANDA.model)
    tau = dataset.tau[i].double()
    landing = ballistics.crossing(p, v, tau[2]).point[0]
    plan = planlog.PlanMessage(
        stamp=0.0, target=tuple((tau.numpy() + np.array(shift)).tolist()),
        release_time=float(params.eta[0]) / speed, release_position=tuple(p[0].tolist()),
        release_velocity=tuple(v[0].tolist()), predicted_landing=tuple(landing.tolist()),
        predicted_error_m=float(torch.linalg.vector_norm(landing[:2] - tau[:2])),
        constraint_margins={"JL": -0.1, "JVL": -0.05}, model={"name": "dataset", "index": str(i)})
    return t.numpy(), q, dq, ddq, dddq, plan


@pytest.fixture(scope="session")
def far_throw_path(dataset, tmp_path_factory):
    """The log of the first throw at (2.0, 0, 0.3)."""
    import planlog

    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 39))
    return planlog.write_log(str(tmp_path_factory.mktemp("logs") / "far.mcap"), t, q, dq, ddq, dddq, [plan],
                             **panda_log_robot())


def panda_log_robot() -> dict:
    """The robot keywords of ``planlog.write_log`` for a Panda log."""
    return {"robot_name": robots.PANDA.name, "robot_fingerprint": robots.PANDA.fingerprint(),
            "joint_names": robots.PANDA.joint_names}


def independent_landing_error(q_eta: np.ndarray, dq_eta: np.ndarray, target: np.ndarray,
                              model: robot.ArmModel = robots.PANDA.model) -> float:
    """TCP from FK, its velocity from the Jacobian, then the closed-form ballistic descent through z = h."""
    q, dq = torch.tensor(q_eta, dtype=torch.float64), torch.tensor(dq_eta, dtype=torch.float64)
    p = robot.forward_kinematics(q, model).frame("tcp")[1].numpy()
    v = (robot.jacobian(q, model, "tcp")[:3] @ dq).numpy()
    g, h = 9.81, target[2]  # SPEC section 3, written out: an independent answer
    disc = v[2] ** 2 + 2 * g * (p[2] - h)
    assert disc >= 0, "the ball never reaches the target height"
    t = (v[2] + math.sqrt(disc)) / g
    landing = p + v * t - np.array([0.0, 0.0, 0.5 * g * t * t])
    return float(np.linalg.norm(landing[:2] - target[:2]))


@pytest.fixture(scope="session")
def franka_sim():
    """A franka-sim server (FR3, MuJoCo) on 127.0.0.1:1337, its gripper on 1338, motion limits enforced.

    For libfranka clients, which always connect to those ports: one server per host, for the whole
    session. Fails (not skips) when the simulator's env is not built (``python simenv.py build``) or
    when something already listens on either port.
    """
    problem = simenv.check()
    if problem is not None:
        pytest.fail(problem)
    sim = simenv.server(enforce_motion_limits=True)
    try:
        sim.start()
    except RuntimeError as exc:
        pytest.fail(str(exc))
    try:
        yield sim
    finally:
        sim.stop()
