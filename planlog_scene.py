"""What a plan log draws for Foxglove: the link frames and the ball on ``/tf``, the 3D ``/scene``.

``planlog.write_log`` calls :func:`frame_transforms` and :func:`scene_message`; nothing here is
read back (``planlog.read_log`` reads ``/joint_states`` and ``/plan`` only) and nothing here is
judged. The messages are foxglove-sdk's own schemas, so Foxglove's 3D panel shows the arm
swinging with no URDF and no set-up: ``/scene`` built from its message classes, ``/tf`` encoded a
block at a time by ``planlog_format.encode_frame_transforms``, byte for byte what those classes
write (a 5 s log's writing: 24.6 against 28.1 ms of CPU with the classes, the two alternating in
one process).

- ``/tf`` (``foxglove.FrameTransforms``) at ``TF_RATE`` (50 Hz): the pose of every frame of
  ``robot.FRAMES`` (link0..link7 = DH frames, flange, hand, tcp) from ``robot.forward_kinematics``
  of the log's robot, and of the ball, each with parent ``world`` (= the robot base frame, z up),
  so any frame's pose is read directly. The ball sits at the TCP until the release and then
  follows the drag-free flight of the plan in effect (``ballistics``) down to the target height.
- ``/scene`` (``foxglove.SceneUpdate``) at every plan stamp: the target box (0.2 x 0.2 x 0.1 m,
  its top at the target height), the ball (a sphere locked to the ``ball`` frame), the predicted
  flight (a line strip from the release down to the target height, ``ballistics``), and the arm:
  the robot's collision capsules (a cylinder and two spheres each), locked to their link frames.

Units m, s, rad; quaternions (x, y, z, w). Shapes: N /tf instants, F frames, J joints.
"""

from __future__ import annotations

import math
import types
from typing import Iterator

import numpy as np
import torch

import ballistics
import robot
from planlog_format import (BALL_FRAME, BALL_RADIUS, NS, TARGET_BOX, TF_RATE, TOPIC_SCENE, TOPIC_TF, WORLD,
                            PlanMessage, encode_frame_transforms, to_ns)

ARM_COLOR = (0.85, 0.85, 0.9, 1.0)  # (r, g, b, a): Franka's light grey


def _fg() -> types.ModuleType:
    """Foxglove's message classes (foxglove-sdk), imported when a log is written."""
    import foxglove.messages as fm

    return fm


def schemas() -> dict:
    """topic -> the ``foxglove.Schema`` of ``/tf`` and ``/scene`` (foxglove-sdk's own)."""
    fm = _fg()
    return {TOPIC_TF: fm.FrameTransforms.get_schema(), TOPIC_SCENE: fm.SceneUpdate.get_schema()}


def quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` as (x, y, z, w), w >= 0."""
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    # Shepperd: from the largest of 4w^2, 4x^2, 4y^2, 4z^2, for a well-conditioned square root.
    cand = np.stack([1 + tr, 1 + 2 * m[:, 0, 0] - tr, 1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr], 1)
    k = cand.argmax(1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, k[:, None], 1)[:, 0], 1e-300))  # (N,)
    big = s * s / 4
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    options = np.stack([  # (4 cases, N, xyzw)
        np.stack([d21, d02, d10, big], 1),
        np.stack([big, s01, s02, d21], 1),
        np.stack([s01, big, s12, d02], 1),
        np.stack([s02, s12, big, d10], 1)])
    out = options[k, np.arange(m.shape[0])] / s[:, None]
    out *= np.where(out[:, 3:] >= 0, 1.0, -1.0)
    return out.reshape(*R.shape[:-2], 4)


def plan_at(plans: list[PlanMessage], ns: int) -> PlanMessage:
    """The plan in effect at log time ``ns``: the last one stamped at or before it."""
    current = plans[0]
    for pm in plans:
        if to_ns(pm.stamp) <= ns:
            current = pm
    return current


def ball_position(pm: PlanMessage, t: float, p_tcp: np.ndarray, gravity: float) -> np.ndarray:
    """Where /tf puts the ball at time ``t`` [s]: at the TCP ``p_tcp: (3,)`` before the release,
    then on the plan's predicted flight, stopping where it comes down through the target height."""
    if t < pm.release_time:
        return p_tcp
    s = t - pm.release_time
    t_f = ballistics.flight_time(np.asarray(pm.release_position), np.asarray(pm.release_velocity),
                                 pm.target[2], gravity)
    if t_f is not None:
        s = min(s, t_f)
    return ballistics.ball_point(np.asarray(pm.release_position), np.asarray(pm.release_velocity), s, gravity)


def frame_transforms(t: np.ndarray, q: np.ndarray, plans: list[PlanMessage],
                     model: robot.ArmModel) -> Iterator[tuple[int, bytes]]:
    """``(log time [ns], encoded foxglove.FrameTransforms)`` at ``TF_RATE``: the samples of
    ``t: (L,)``, ``q: (L, J)`` nearest to multiples of 1 / TF_RATE, every frame and the ball."""
    ns = np.rint(t * NS).astype(np.int64)
    h = (t[-1] - t[0]) / (t.shape[0] - 1)
    tf_index = np.unique(np.round(np.arange(0.0, t[-1] + 1e-9, 1.0 / TF_RATE) / h).astype(int))
    tf_index = tf_index[tf_index < t.shape[0]]
    with torch.no_grad():
        kin = robot.forward_kinematics(torch.from_numpy(q[tf_index]), model)
    p_world_frame = kin.p_world_frame.numpy()  # (N, F, 3) [m]
    quat_world_frame = quaternion(kin.R_world_frame.numpy())  # (N, F, 4) as (x, y, z, w)
    tcp = robot.FRAMES.index("tcp")
    stamps = ns[tf_index]
    balls = np.stack([ball_position(plan_at(plans, int(n)), float(t[i]), p_world_frame[k, tcp], model.gravity)
                      for k, (i, n) in enumerate(zip(tf_index.tolist(), stamps.tolist()))])  # (N, 3)
    p_all = np.concatenate([p_world_frame, balls[:, None, :]], 1)
    unit = np.zeros((len(tf_index), 1, 4))
    unit[..., 3] = 1.0  # the ball's frame is not rotated
    quat_all = np.concatenate([quat_world_frame, unit], 1)
    encoded = encode_frame_transforms(stamps, WORLD, (*robot.FRAMES, BALL_FRAME), p_all, quat_all)
    yield from zip(stamps.tolist(), encoded)


def _stamp(ns: int) -> object:
    return _fg().Timestamp(sec=ns // NS, nsec=ns % NS)


def _pose(position: object = (0.0, 0.0, 0.0), orientation: object = (0.0, 0.0, 0.0, 1.0)) -> object:
    fm = _fg()
    x, y, z = (float(c) for c in position)
    qx, qy, qz, qw = (float(c) for c in orientation)
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))


def _vec(v: object) -> object:
    return _fg().Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _color(r: float, g: float, b: float, a: float) -> object:
    return _fg().Color(r=r, g=g, b=b, a=a)


def scene_message(pm: PlanMessage, stamp_ns: int, model: robot.ArmModel) -> bytes:
    """Encoded ``foxglove.SceneUpdate`` of one plan: target box, ball (locked to the ``ball``
    frame), predicted flight and the arm's capsules (locked to their link frames)."""
    fm = _fg()

    def entity(eid: str, frame: str, locked: bool, **prims: object) -> object:
        return fm.SceneEntity(timestamp=_stamp(stamp_ns), frame_id=frame, id=eid,
                              lifetime=fm.Duration(sec=0, nsec=0), frame_locked=locked, **prims)

    x, y, z = pm.target
    box = fm.CubePrimitive(pose=_pose((x, y, z - 0.5 * TARGET_BOX[2])), size=_vec(TARGET_BOX),
                           color=_color(0.55, 0.35, 0.15, 0.8))
    d = 2 * BALL_RADIUS
    ball = fm.SpherePrimitive(pose=_pose(), size=_vec((d, d, d)), color=_color(1.0, 0.4, 0.0, 1.0))
    p0, v0 = np.asarray(pm.release_position), np.asarray(pm.release_velocity)
    t_f = ballistics.flight_time(p0, v0, z, model.gravity)
    s = np.linspace(0.0, 1.0 if t_f is None else t_f, 60)
    points = [fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
              for p in (ballistics.ball_point(p0, v0, si, model.gravity) for si in s)]
    blue = _color(0.1, 0.5, 1.0, 1.0)
    line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_pose(), thickness=0.01,
                            scale_invariant=False, points=points, color=blue)
    landing = fm.SpherePrimitive(pose=_pose(pm.predicted_landing), size=_vec((0.03, 0.03, 0.03)), color=blue)
    arm = [entity(f"arm/{name}", frame, True, **prims) for name, frame, prims in arm_capsules(model)]
    return fm.SceneUpdate(entities=[
        entity("target", WORLD, False, cubes=[box]),
        entity("ball", BALL_FRAME, True, spheres=[ball]),
        entity("flight", WORLD, False, lines=[line], spheres=[landing]),
        *arm,
    ]).encode()


def arm_capsules(model: robot.ArmModel) -> list[tuple[str, str, dict]]:
    """The model's collision capsules as Foxglove primitives, each in its link's frame: a
    cylinder from A to B and a sphere at each end, radius r. ``(capsule name, frame, primitives)``.

    Frame-locked to the ``/tf`` frames of the same names, they draw the arm swinging in
    Foxglove's 3D panel with no URDF and no set-up.
    """
    fm = _fg()
    out = []
    for name, frame, r, a, b in model.capsules:
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        axis = b - a
        length = float(np.linalg.norm(axis))
        z = axis / length
        # the rotation taking the cylinder's z axis onto A -> B: about z x d by the angle between them
        cross, cos = np.cross([0.0, 0.0, 1.0], z), float(z[2])
        if np.linalg.norm(cross) < 1e-12:
            quat = (0.0, 0.0, 0.0, 1.0) if cos > 0 else (1.0, 0.0, 0.0, 0.0)
        else:
            half = 0.5 * math.acos(max(-1.0, min(1.0, cos)))
            u = cross / np.linalg.norm(cross) * math.sin(half)
            quat = (float(u[0]), float(u[1]), float(u[2]), math.cos(half))
        cylinder = fm.CylinderPrimitive(pose=_pose(0.5 * (a + b), quat), size=_vec((2 * r, 2 * r, length)),
                                        bottom_scale=1.0, top_scale=1.0, color=_color(*ARM_COLOR))
        ends = [fm.SpherePrimitive(pose=_pose(p), size=_vec((2 * r, 2 * r, 2 * r)), color=_color(*ARM_COLOR))
                for p in (a, b)]
        out.append((name, frame, {"cylinders": [cylinder], "spheres": ends}))
    return out
