"""The types of a robot description: an arm model, the limits its controller enforces, a safety margin.

A :class:`RobotDescription` is one robot as data (its name, :class:`ArmModel`, nominal
:class:`Limits`, ready pose, joint names, the stock arm's measured TCP speed cap). The numbers of
the two robots are in ``robots.py``; the physics that reads them is ``robot.py`` (which
re-exports these names, so ``robot.Limits`` is this module's ``Limits``). Paper Sec. IV
(constraints); SPEC sections 1-4 (Panda), 9 (FR3).

Units: rad, rad/s, rad/s^2, rad/s^3, N m, N m/s, m, m/s, kg. Frames: modified DH (``robot.py``).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, replace

import numpy as np
import torch

import ballistics
import spec

CARTESIAN_POINTS = ("wrist", "flange", "tcp")


@dataclass(frozen=True)
class SafetyMargin:
    """The one place where solver safety margins live (SPEC section 2).

    Trajectory optimisation, TMO and rejection sampling judge against
    ``description.limits.with_margin(SafetyMargin())`` (``throw_task.solver_limits``);
    evaluation and replay against the nominal ``description.limits``.
    """

    rate: float = 0.03  # relative shrink of every velocity/acceleration/jerk/torque/Cartesian limit
    position: float = 0.02  # [rad] pulled in from both ends of every joint range
    distance: float = 0.01  # [m] added to the self-distance and floor-clearance minima
    # Where tracking needs more room than ``rate`` (the measured joint velocity and TCP speed of an
    # arm's own controller overshoot what it is sent): the relative shrink of the joint velocity
    # limits (with the position-based envelope's deceleration) and of the Cartesian speed limit.
    velocity: float | None = None  # None: ``rate``
    cartesian: float | None = None  # None: ``rate``


@dataclass(frozen=True)
class TaskSpace:
    """The targets a robot serves (paper Sec. IV): r in [r_min, r_max], h in [h_min, h_max], and r no
    farther than :attr:`edge` where one was measured.

    ``edge`` holds (h [m], r [m]) pairs, sorted by h: the farthest r at which trajectory optimisation
    found a throw under every limit of the robot (``bench/reach.py``); between two heights the edge
    is linear. ``binding`` names the limit that ends the space there, for the refusal message.
    """

    r_min: float = 1.1  # [m] horizontal distance of the box from the base axis
    r_max: float = 2.0  # [m]
    h_min: float = 0.0  # [m] box height
    h_max: float = 0.3  # [m]
    tolerance: float = 1e-6  # [m] slack on the bounds for rounding
    edge: tuple = ()  # ((h, r_edge), ...) [m]: the measured edge of the robot's reach; () = none
    binding: str = ""  # the limit that binds at the edge
    source: str = ""  # how the edge was measured

    def r_edge(self, h: torch.Tensor) -> torch.Tensor:
        """The farthest served r [m] at heights ``h: (...,)`` [m]: ``r_max``, or the edge below it."""
        h = torch.as_tensor(h, dtype=torch.float64)
        if not self.edge:
            return torch.full_like(h, self.r_max)
        hs = torch.tensor([e[0] for e in self.edge], dtype=torch.float64)
        rs = torch.tensor([e[1] for e in self.edge], dtype=torch.float64)
        x = h.clamp(float(hs[0]), float(hs[-1]))
        j = (torch.searchsorted(hs, x.contiguous(), right=True) - 1).clamp(0, max(len(hs) - 2, 0))
        if len(hs) == 1:
            return torch.full_like(h, float(rs[0])).clamp(max=self.r_max)
        w = (x - hs[j]) / (hs[j + 1] - hs[j])
        return (rs[j] + w * (rs[j + 1] - rs[j])).clamp(max=self.r_max)

    def from_unit(self, u_r: torch.Tensor, u_h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(r, h) [m] of unit-square draws ``u_r, u_h: (...,)``: h uniform in [h_min, h_max], then r uniform
        in [r_min, the edge at that h] (without an edge: the paper's box, computed as ``r_max`` alone)."""
        h = self.h_min + (self.h_max - self.h_min) * u_h
        r_max = self.r_edge(h).to(h) if self.edge else self.r_max
        return self.r_min + (r_max - self.r_min) * u_r, h

    def contains(self, tau: torch.Tensor) -> torch.Tensor:
        """Which targets ``tau: (..., 3)`` [m] lie in the space: a bool tensor (...,)."""
        r = torch.linalg.vector_norm(tau[..., :2], dim=-1).double()
        h = tau[..., 2].double()
        tol = self.tolerance
        return ((r >= self.r_min - tol) & (r <= self.r_edge(h) + tol)
                & (h >= self.h_min - tol) & (h <= self.h_max + tol))

    def describe(self) -> str:
        """The served space in words, e.g. for an error message."""
        text = f"r in [{self.r_min}, {self.r_max}] m, h in [{self.h_min}, {self.h_max}] m, any theta"
        if self.edge:
            pts = ", ".join(f"{r:g} m at h = {h:g}" for h, r in self.edge)
            text += f"; r at most the reach edge ({pts}; linear between)"
            if self.binding:
                text += f", where {self.binding} binds"
        return text

    def check(self, tau: torch.Tensor) -> torch.Tensor:
        """Raise ``ValueError`` unless every target ``tau: (..., 3) [m]`` lies in the task space."""
        tau = ballistics.check_vec3(tau, "tau")
        ok = self.contains(tau)
        if not bool(ok.all()):
            i = int(torch.nonzero(~ok.reshape(-1))[0])
            r = float(torch.linalg.vector_norm(tau[..., :2], dim=-1).reshape(-1)[i])
            h = float(tau[..., 2].reshape(-1)[i])
            beyond = ""
            if self.edge and self.r_min <= r <= self.r_max and self.h_min <= h <= self.h_max:
                beyond = (f" (beyond the reach edge: {float(self.r_edge(torch.tensor(h))):.3g} m at this "
                          f"height{', where ' + self.binding + ' binds' if self.binding else ''})")
            raise ValueError(f"target outside the task space: r = {r:.4g} m, h = {h:.4g} m{beyond}; "
                             f"served: {self.describe()}")
        return tau


@dataclass(frozen=True)
class Limits:
    """The limits a robot's controller enforces (nominal unless built by ``with_margin``).

    Per-joint tuples hold one value per joint. ``None`` means that the robot has no such
    limit and its constraint rows are absent (``throw_task.row_layout``).
    """

    q_min: tuple  # [rad]
    q_max: tuple  # [rad]
    dq_max: tuple  # [rad/s] constant velocity maxima
    ddq_max: tuple  # [rad/s^2]
    dddq_max: tuple  # [rad/s^3]
    torque_max: tuple  # [N m]
    v_max: float  # [m/s] linear speed of ``cartesian_point``
    cartesian_point: str  # "wrist" (origin of DH frame 7), "flange" or "tcp"
    w_max: float | None = None  # [rad/s] angular speed of the hand; None: not limited
    # The position-based velocity rule of libfranka >= 0.10 (joint_velocity_limits.cpp):
    # dq <= min(dq_max, max(0, -offset + sqrt(2 decel (q_max - q)))), mirrored at q_min.
    dq_offset: tuple | None = None  # [rad/s]
    dq_decel: tuple | None = None  # [rad/s^2]
    # [N m/s] recorded, not a row: it binds commanded torques (torque control, libfranka's
    # controller_torque_discontinuity), not the joint positions this project streams.
    torque_rate_max: tuple | None = None
    min_self_distance: float = 0.0  # [m] minimum signed capsule distance over checked pairs
    min_floor_clearance: float = 0.0  # [m] lowest capsule surface (link3..hand) above z = 0

    def __post_init__(self):
        dof = len(self.q_min)
        for name in ("q_max", "dq_max", "ddq_max", "dddq_max", "torque_max", "dq_offset", "dq_decel",
                     "torque_rate_max"):
            value = getattr(self, name)
            if value is not None and len(value) != dof:
                raise ValueError(f"Limits.{name} needs {dof} values (one per joint, like q_min), "
                                 f"got {len(value)}")
        if any(lo >= hi for lo, hi in zip(self.q_min, self.q_max)):
            raise ValueError("Limits: every q_min must be below its q_max")
        if self.cartesian_point not in CARTESIAN_POINTS:
            raise ValueError(f"Limits.cartesian_point={self.cartesian_point!r}; "
                             f"accepted: {', '.join(CARTESIAN_POINTS)}")
        if (self.dq_offset is None) != (self.dq_decel is None):
            raise ValueError("Limits: the position-based velocity rule needs both dq_offset and dq_decel")

    @property
    def dof(self) -> int:
        """Number of joints."""
        return len(self.q_min)

    @property
    def position_based_velocity(self) -> bool:
        """Whether the velocity limit depends on the position (the FR3's rule)."""
        return self.dq_offset is not None

    def with_margin(self, margin: SafetyMargin | None = None) -> Limits:
        """Limits shrunk by ``margin`` (default ``SafetyMargin()``), for solvers."""
        m = SafetyMargin() if margin is None else margin
        k = 1.0 - m.rate
        kv = 1.0 - (m.rate if m.velocity is None else m.velocity)
        kc = 1.0 - (m.rate if m.cartesian is None else m.cartesian)

        def scaled(x, f=k):
            return None if x is None else tuple(f * v for v in x)

        return replace(
            self,
            q_min=tuple(x + m.position for x in self.q_min),
            q_max=tuple(x - m.position for x in self.q_max),
            dq_max=scaled(self.dq_max, kv),
            ddq_max=scaled(self.ddq_max),
            dddq_max=scaled(self.dddq_max),
            torque_max=scaled(self.torque_max),
            dq_decel=scaled(self.dq_decel, kv),
            torque_rate_max=scaled(self.torque_rate_max),
            v_max=kc * self.v_max,
            w_max=None if self.w_max is None else k * self.w_max,
            min_self_distance=self.min_self_distance + m.distance,
            min_floor_clearance=self.min_floor_clearance + m.distance,
        )

    def tensor(self, name: str, like: torch.Tensor) -> torch.Tensor:
        """Field ``name`` as a tensor with the dtype and device of ``like``."""
        return torch.as_tensor(getattr(self, name), dtype=like.dtype, device=like.device)

    def velocity_bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The velocity limits at positions ``q: (..., dof) [rad]``: ``(lower, upper)`` [rad/s],
        float64 numpy. Constant ``-+dq_max`` unless the position-based rule applies."""
        q = np.asarray(q, dtype=np.float64)
        dq_max = np.asarray(self.dq_max)
        if not self.position_based_velocity:
            return np.broadcast_to(-dq_max, q.shape), np.broadcast_to(dq_max, q.shape)
        off, dec = np.asarray(self.dq_offset), np.asarray(self.dq_decel)

        def envelope(room):
            return np.minimum(dq_max, np.maximum(0.0, -off + np.sqrt(2.0 * dec * np.maximum(room, 0.0))))

        return -envelope(q - np.asarray(self.q_min)), envelope(np.asarray(self.q_max) - q)


@dataclass(frozen=True)
class ArmModel:
    """Kinematic and inertial parameters of a 7-joint Franka arm with its hand (SPEC sections 1, 3, 4).

    Modified DH per joint, then the flange, hand and TCP offsets; link inertials in the DH link
    frames; the hand as a rigid load on the flange; the self-collision capsules.
    """

    dh_a: tuple  # [m]
    dh_d: tuple  # [m]
    dh_alpha: tuple  # [rad]
    flange_d: float  # [m] frame 7 -> flange along z
    hand_yaw: float  # [rad] flange -> hand about z
    tcp_d: float  # [m] hand -> TCP along z (libfranka F_T_EE)
    mass: tuple  # [kg] links 1-7
    com: tuple  # [m] in the link frame
    inertia: tuple  # [kg m^2] about the COM, (Ixx, Ixy, Ixz, Iyy, Iyz, Izz)
    hand_mass: float  # [kg] Franka Hand as a rigid load
    hand_com: tuple  # [m] in the hand frame
    hand_inertia: tuple  # [kg m^2] about its COM
    capsules: tuple  # (name, frame, radius [m], A (3,) [m], B (3,) [m]) in the frame
    checked_link_pairs: tuple  # (link, link): every capsule of one against every capsule of the other
    floor_capsules: tuple  # capsule names that must stay above z = 0
    gravity: float = spec.GRAVITY  # [m/s^2] along -z of the world

    def __post_init__(self):
        if len(self.dh_a) != 7 or len(self.dh_d) != 7 or len(self.dh_alpha) != 7:
            raise ValueError("ArmModel: robot.py models 7-joint arms; the DH table needs 7 rows")
        for name in ("mass", "com", "inertia"):
            if len(getattr(self, name)) != 7:
                raise ValueError(f"ArmModel.{name} needs one entry per link 1-7")

    @property
    def dof(self) -> int:
        """Number of joints (7)."""
        return len(self.dh_a)

    def link7_with_hand(self) -> tuple[float, np.ndarray, np.ndarray]:
        """Composite inertial parameters of link 7 plus the rigid hand load.

        Returns ``(mass [kg], com (3,) [m, frame 7], inertia (3, 3) [kg m^2 about that com,
        frame-7 axes])`` by the parallel-axis theorem, in float64.
        """
        m7, c7, I7 = self.mass[6], np.array(self.com[6]), inertia_matrix(self.inertia[6])
        c, s = math.cos(self.hand_yaw), math.sin(self.hand_yaw)
        R_7_hand = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        c_h = np.array([0.0, 0.0, self.flange_d]) + R_7_hand @ np.array(self.hand_com)
        I_h = R_7_hand @ inertia_matrix(self.hand_inertia) @ R_7_hand.T
        m = m7 + self.hand_mass
        c_tot = (m7 * c7 + self.hand_mass * c_h) / m
        inertia = np.zeros((3, 3))
        for mi, ci, Ii in ((m7, c7, I7), (self.hand_mass, c_h, I_h)):
            r = ci - c_tot
            inertia += Ii + mi * (r @ r * np.eye(3) - np.outer(r, r))
        return m, c_tot, inertia


def inertia_matrix(six: tuple) -> np.ndarray:
    """(Ixx, Ixy, Ixz, Iyy, Iyz, Izz) -> symmetric (3, 3)."""
    xx, xy, xz, yy, yz, zz = six
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]], dtype=np.float64)


@dataclass(frozen=True)
class RobotDescription:
    """One robot as data: its name, arm model, the limits its controller enforces, its ready pose.

    Everything that plans, checks or judges takes one of these (``robots.PANDA``,
    ``robots.FR3``); every artefact built for it records :attr:`name` and :meth:`fingerprint`.
    """

    name: str  # "panda", "fr3": what checkpoints, datasets, kernels and logs record
    model: ArmModel
    limits: Limits  # nominal: what the judge holds a throw to
    ready: tuple  # [rad] the common start configuration
    joint_names: tuple  # names in /joint_states
    # The measured end-effector (TCP) speed above which the stock arm's safety controller
    # aborts with cartesian_velocity_violation [m/s]; None where nothing is known.
    stock_tcp_speed: float | None = None
    stock_tcp_speed_source: str = ""  # where that number comes from, and how sure it is
    notes: str = ""  # what a user should know about these limits
    task_space: TaskSpace = TaskSpace()  # the targets it serves (a measurement, not in the fingerprint)
    margin: SafetyMargin = SafetyMargin()  # what its solvers plan within (throw_task.solver_limits)

    def __post_init__(self):
        dof = self.model.dof
        if self.limits.dof != dof or len(self.ready) != dof or len(self.joint_names) != dof:
            raise ValueError(f"RobotDescription {self.name!r}: limits, ready pose and joint names need "
                             f"{dof} joints like the arm model")

    @property
    def dof(self) -> int:
        """Number of joints."""
        return self.model.dof

    def fingerprint(self) -> str:
        """12 hex digits of SHA-256 over the name, arm model and limits (not the notes): two
        descriptions with equal fingerprints plan and judge alike."""
        text = repr((self.name, self.model, self.limits, self.ready, self.joint_names))
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def with_limits(self, **changes: object) -> RobotDescription:
        """The same robot with some limit fields replaced (e.g. ``v_max=2.0``)."""
        return replace(self, limits=replace(self.limits, **changes))
