"""Shared fixtures: PyBullet in DIRECT mode as the independent oracle, random configurations."""

import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import robot  # noqa: E402

DATA = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "throws.pt")


# PyBullet link indices of the stock panda.urdf for our FRAMES (link0 is the base, -1).
BULLET_LINK = {"link1": 0, "link2": 1, "link3": 2, "link4": 3, "link5": 4, "link6": 5,
               "link7": 6, "flange": 7, "hand": 8}
GRASPTARGET = 11  # panda_grasptarget sits at hand * Tz(0.105); our TCP is hand * Tz(0.1034)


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


def random_configurations(n: int, seed: int, limits: robot.PandaLimits = robot.PandaLimits()) -> np.ndarray:
    """(n, 7) [rad] uniform within the nominal joint limits."""
    rng = np.random.default_rng(seed)
    return rng.uniform(limits.q_min, limits.q_max, size=(n, 7))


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
