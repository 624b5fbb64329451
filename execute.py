"""Run a plan log on a Franka arm through libfranka: pre-check, approach, the 1 kHz throw, the record.

The same command runs a log on a real FR3 and on the simulator (``python simenv.py serve``)::

    python execute.py runs/plan.mcap --robot-ip 127.0.0.1        # franka-sim on this machine
    python execute.py runs/plan.mcap --robot-ip 172.16.0.2       # a real FR3 (its FCI address)
    python execute.py runs/plan.mcap --robot-ip 127.0.0.1 --no-precheck   # let the robot judge
    python execute.py runs/plan.mcap --robot-ip 127.0.0.1 --feedforward TM.json   # tracking.py's model

What it does (SPEC section 7, 8, 9):

1. **Pre-check, before any motion.** The log is judged against the connected robot's nominal
   limits as its controller will see the stream (``replay_checks.robot_ready_checks``: the rate,
   rest at both ends, backward-differenced velocity with the FR3's position-based rule,
   acceleration and jerk; plus the joint range, the logged torques and the analytic TCP speed
   against the arm's cap on the measured TCP speed). A plan made for another robot is refused
   (exit 4); a limit broken is refused naming the joint, the limit and the time (exit 1).
2. **The approach.** From where the arm stands to the log's first configuration, rest to rest,
   jerk-limited and time-synchronised by Ruckig within ``--approach-scale`` of the margined
   limits; the sampled approach is held to the same controller checks before it is sent.
3. **The throw.** The log's positions, one per 1 kHz cycle, through joint position control
   (``start_joint_position_control``, joint impedance). The sample sent follows the robot's own
   clock: a lost cycle advances it, as libfranka's examples do. The loop runs under SCHED_FIFO
   where the OS allows it (``--scheduling``), as libfranka's own loop does on a real-time kernel.
   The gripper's open command (``Gripper.move``, which blocks) is sent at the plan's
   ``open_command_time`` by a process of its own (:func:`_gripper_main`: the bindings hold the GIL
   while a gripper call blocks), which also polls the gripper's width. With ``--feedforward MODEL``
   (``tracking.py``) the command is the plan corrected for the controller's tracking lag, so that
   the arm, not the command, follows the plan (:func:`with_feedforward`; checked before any motion).
4. **The record.** An execution log (``execlog.py``): the plan's records copied, plus
   ``/measured_joint_states`` at every cycle and ``/measured_gripper``. The plan log is never
   changed. Judge it with ``python replay.py OUT``: the measured trajectory's tracking error and
   its landing from the measured release state.
5. **A reflex** (libfranka's ``ControlException``) is reported with the robot's error name, the
   cycle and the sample; nothing more is sent (exit 5). **Ctrl-C** brings the arm to rest along
   a jerk-limited stop (Ruckig, velocity target 0) streamed through libfranka, then ends the
   motion (exit 130); it never abandons the loop with the arm moving.

The arm's EE frame is set to the Franka Hand's TCP (``set_EE``) when the robot reports a bare
flange (franka-sim; a real arm whose Desk knows the hand already reports it), so that the speed
its safety controller watches is the TCP's.

Robots: the FR3 through ``pylibfranka`` (libfranka 0.21). The Panda needs libfranka 0.9.x, which
PyPI ``panda-python`` bundles (``panda_py.libfranka``); where it is installed, the Panda is driven
through the same streaming code. No public simulator speaks the Panda's protocol, so that path
is untested here.

Exit codes: 0 the throw ran to its end; 1 the pre-check refused the log; 2 bad input (file,
arguments); 4 the log is for another robot; 5 the robot aborted the motion (a reflex; its name is
printed); 7 no connection to the robot (or its gripper); 130 stopped by Ctrl-C.

Units rad, rad/s, m, s, N m; the timeline is the plan log's.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import importlib
import math
import os
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

import execlog
import robot
import robots
import throw_task as tt
import tracking
from planlog import Log, LogError, read_log
from replay_checks import CheckResult, joint_check, position_check, robot_ready_checks

RATE = 1000.0  # [Hz] the control rate
BALL_WIDTH = 0.04  # [m] the fingers' width holding the ball (its diameter, planlog.BALL_RADIUS x 2)
# The SCHED_FIFO priority of the control loop's thread while it streams (``--scheduling fifo``), as
# libfranka runs its own loop on a real-time kernel; below simenv.REALTIME_PRIORITY (80), so that a
# simulator on the same host, which stands for the robot, is served first.
CONTROL_PRIORITY = 70
OPEN_WIDTH = 0.08  # [m] the Franka Hand fully open
GRIPPER_SPEED = 0.1  # [m/s] the Franka Hand's fastest
OPEN_NOTICE = 0.1  # [s] the gripper process learns the open command's host time this far ahead
OPEN_QUIET = 0.04  # [s] ... and stops polling this long before it (a poll blocks up to ~17 ms)
SETTLE = 0.5  # [s] standing at the first configuration before the throw, and at the end after it
LOST_WINDOW = 50  # [cycles] the window before a reflex in which lost cycles are counted and reported
EXIT_OK, EXIT_PRECHECK, EXIT_INPUT, EXIT_ROBOT, EXIT_REFLEX, EXIT_CONNECT, EXIT_STOPPED = (
    0,
    1,
    2,
    4,
    5,
    7,
    130,
)


# --------------------------------------------------------------------------------------
# Before any motion
# --------------------------------------------------------------------------------------
def precheck(log: Log, description: robot.RobotDescription) -> list[CheckResult]:
    """The checks of ``log`` against the nominal limits of ``description`` (the connected robot), as its
    controller will see the stream. Each failed one names the joint, the limit and the time."""
    import torch

    limits, names = description.limits, description.joint_names
    checks = [position_check(log.q, limits, log.t, names)]
    checks += robot_ready_checks(log.t, log.q, log.dq, log.ddq, description)
    checks.append(
        joint_check(
            "logged torque", log.effort, limits.torque_max, log.t, names, "N m", "the log's effort column"
        )
    )
    if description.stock_tcp_speed is not None:
        q = torch.tensor(log.q)
        J = robot.jacobian(q, description.model, "tcp")[:, :3]
        speed = torch.linalg.vector_norm(torch.einsum("lij,lj->li", J, torch.tensor(log.dq)), dim=-1).numpy()
        k = int(np.argmax(speed))
        checks.append(
            CheckResult(
                "tcp speed",
                bool(speed[k] <= description.stock_tcp_speed),
                float(speed[k]),
                float(description.stock_tcp_speed),
                "<=",
                "m/s",
                float(log.t[k]),
                "tcp",
                "the arm's cap on the measured TCP speed (a reflex above it)",
            )
        )
    return checks


def describe_failures(checks: list[CheckResult]) -> list[str]:
    """One line per failed check: name, worst value, limit, where and when."""
    out = []
    for c in checks:
        if not c.ok:
            when = f" at {c.time:.3f} s" if c.time is not None else ""
            out.append(
                f"{c.name}: {c.worst:.4g} {c.unit} against {c.sense} {c.limit:.4g} {c.unit}{when}, {c.where}"
            )
    return out


# --------------------------------------------------------------------------------------
# The approach and the command stream
# --------------------------------------------------------------------------------------
def approach(
    q_from: np.ndarray, q_to: np.ndarray, description: robot.RobotDescription, scale: float = 0.3
) -> np.ndarray:
    """Rest-to-rest, jerk-limited positions ``(A, J)`` [rad] at 1 kHz from ``q_from: (J,)`` to ``q_to: (J,)``
    (Ruckig, all joints synchronised) within ``scale`` x the robot's margined velocity, acceleration
    and jerk limits; the first row is ``q_from``, the last ``q_to``."""
    from ruckig import InputParameter, Result, Ruckig, Trajectory

    if not 0.0 < scale <= 1.0:
        raise ValueError(f"the approach scale must be in (0, 1], got {scale}")
    limits = tt.solver_limits(description)
    dof = description.dof
    otg, inp, traj = Ruckig(dof), InputParameter(dof), Trajectory(dof)
    inp.current_position, inp.target_position = list(map(float, q_from)), list(map(float, q_to))
    inp.current_velocity = inp.current_acceleration = [0.0] * dof
    inp.target_velocity = inp.target_acceleration = [0.0] * dof
    inp.max_velocity = list(scale * np.asarray(limits.dq_max))
    inp.max_acceleration = list(scale * np.asarray(limits.ddq_max))
    inp.max_jerk = list(scale * np.asarray(limits.dddq_max))
    result = otg.calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise ValueError(
            f"Ruckig found no approach from {np.round(q_from, 4)} to {np.round(q_to, 4)}: {result}"
        )
    n = int(math.ceil(traj.duration * RATE))
    q = np.array([traj.at_time(k / RATE)[0] for k in range(n)] + [list(q_to)], dtype=np.float64)
    q[0], q[-1] = q_from, q_to
    return q


def stop_trajectory(
    q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, description: robot.RobotDescription
) -> np.ndarray:
    """Positions ``(S, J)`` [rad] at 1 kHz that bring the commanded state (``q, dq, ddq: (J,)``) to rest
    as fast as the margined velocity, acceleration and jerk limits allow (Ruckig, velocity control)."""
    from ruckig import ControlInterface, InputParameter, Ruckig, Trajectory

    limits = tt.solver_limits(description)
    dof = description.dof
    otg, inp, traj = Ruckig(dof), InputParameter(dof), Trajectory(dof)
    inp.control_interface = ControlInterface.Velocity
    inp.current_position, inp.current_velocity = list(map(float, q)), list(map(float, dq))
    inp.current_acceleration = list(
        map(float, np.clip(ddq, -np.asarray(limits.ddq_max), np.asarray(limits.ddq_max)))
    )
    inp.target_velocity = inp.target_acceleration = [0.0] * dof
    inp.max_velocity = list(limits.dq_max)
    inp.max_acceleration, inp.max_jerk = list(limits.ddq_max), list(limits.dddq_max)
    otg.calculate(inp, traj)
    n = int(math.ceil(traj.duration * RATE)) + 1
    return np.array([traj.at_time(k / RATE)[0] for k in range(1, n + 1)], dtype=np.float64)


def stop_after(cmd: np.ndarray, j: int, description: robot.RobotDescription) -> np.ndarray:
    """:func:`stop_trajectory` from row ``j`` of the commands ``cmd: (N, J)`` [rad] at 1 kHz: the
    commanded velocity and acceleration there by central differences (the stream is known ahead),
    so that the stop continues the command with no step in the acceleration the robot differences
    from it. Backward differences lag by half a cycle in velocity and a cycle in acceleration: a stop
    begun from them halves the commanded acceleration in one cycle, a jerk of a / (2 ms), which at
    10 rad/s^2 is the FR3's whole 5000 rad/s^3 (``joint_motion_generator_acceleration_discontinuity``)."""
    dof = cmd.shape[1]
    if 1 <= j < cmd.shape[0] - 1:
        v = (cmd[j + 1] - cmd[j - 1]) * (0.5 * RATE)
        a = (cmd[j + 1] - 2 * cmd[j] + cmd[j - 1]) * RATE**2
    elif j >= 1:  # the last row: nothing ahead
        v = (cmd[j] - cmd[j - 1]) * RATE
        a = (cmd[j] - 2 * cmd[j - 1] + cmd[j - 2]) * RATE**2 if j >= 2 else np.zeros(dof)
    else:
        v, a = np.zeros(dof), np.zeros(dof)
    return stop_trajectory(cmd[j], v, a, description)


@dataclass
class Stream:
    """The whole command of one run: ``q: (N, J)`` [rad], one row per 1 kHz cycle."""

    q: np.ndarray
    throw_start: int  # row of the log's first sample
    throw_samples: int  # L, the log's samples
    open_row: int | None  # row at which the gripper's open command goes out (None: no gripper command)

    def phase(self, k: int) -> str:
        """Where row ``k`` lies: approach, throw (with its plan sample and time) or settle."""
        if k < self.throw_start:
            return f"approach or settling, cycle row {k} of the stream, before the throw"
        j = k - self.throw_start
        if j < self.throw_samples:
            return f"throw sample {j} (t = {j / RATE:.3f} s on the plan's timeline)"
        return f"after the throw ({(j - self.throw_samples + 1) / RATE:.3f} s into the final stand)"


def command_stream(
    log: Log, q_start: np.ndarray, description: robot.RobotDescription, approach_scale: float = 0.3
) -> Stream:
    """Approach from ``q_start: (J,)``, stand :data:`SETTLE`, the log, stand :data:`SETTLE`."""
    a = approach(q_start, log.q[0], description, approach_scale)
    settle = int(SETTLE * RATE)
    q = np.concatenate([a, np.repeat(log.q[:1], settle, 0), log.q, np.repeat(log.q[-1:], settle, 0)])
    start = a.shape[0] + settle
    pm = log.plans[-1]
    open_time = pm.open_command_time if pm.open_command_time is not None else pm.release_time
    return Stream(
        q=q, throw_start=start, throw_samples=log.q.shape[0], open_row=start + int(round(open_time * RATE))
    )


def _controller_failures(q: np.ndarray, description: robot.RobotDescription,
                         joint_range: bool = True) -> list[str]:
    """The controller's checks of the stream ``q: (N, J)`` (velocity, acceleration, jerk by backward
    differences; the joint range with ``joint_range``) that fail; its ends are the rest states it
    was built between."""
    t = np.arange(q.shape[0]) / RATE
    ready = robot_ready_checks(t, q, np.gradient(q, 1 / RATE, axis=0), np.zeros_like(q), description)
    checks = [c for c in ready if c.name.startswith("controller")]
    if joint_range:
        checks.append(position_check(q, description.limits, t, description.joint_names))
    return describe_failures(checks)


def with_feedforward(
    s: Stream, tm: tracking.TrackingModel, description: robot.RobotDescription, halvings: int = 8
) -> tuple[Stream, list[str], float, np.ndarray]:
    """``s`` with its command corrected by the tracking model ``tm`` (``tracking.compensate``: the
    controller then follows the plan), blended in over the stream's first half second (the
    approach's slow start, or the stand before the throw) and out over the final stand.

    A plan at its limits leaves the correction no room on some joint (the servo's lag is made up
    with acceleration the robot refuses): there the correction is scaled by the largest factor in
    [0, 1] that keeps the joint's checks (``halvings`` bisection steps), and that joint follows the
    plan less well. Returns the stream, the checks of the final command that still fail (empty:
    none), the largest correction [rad] and the factor per joint ``(J,)``."""
    full = tracking.compensate(tm, s.q, description.model, taper=int(SETTLE * RATE))
    delta = full - s.q
    J = delta.shape[1]
    scale = np.ones(J)
    if _controller_failures(full, description):
        for j in range(J):
            def ok(f: float, j: int = j) -> bool:
                q = s.q.copy()
                q[:, j] += f * delta[:, j]
                return not _controller_failures(q, description)

            if ok(1.0):
                continue
            lo, hi = 0.0, 1.0
            for _ in range(halvings):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if ok(mid) else (lo, mid)
            scale[j] = lo
    q = s.q + delta * scale
    failed = _controller_failures(q, description)
    return dataclasses.replace(s, q=q), failed, float(np.abs(q - s.q).max()), scale


# --------------------------------------------------------------------------------------
# The robot
# --------------------------------------------------------------------------------------
class Backend:
    """The libfranka binding of one robot: ``pylibfranka`` (FR3, libfranka 0.21) or ``panda_py.libfranka``
    (Panda, libfranka 0.9.2). Its attributes are the binding's own classes."""

    def __init__(self, description: robot.RobotDescription) -> None:
        self.name = description.name
        if description.name == "fr3":
            import pylibfranka as lib

            self.lib, self.version = lib, _version("pylibfranka")
        elif description.name == "panda":
            try:
                from panda_py import libfranka as lib  # type: ignore[import-not-found]
            except ImportError:
                raise ImportError(
                    "the Panda needs libfranka 0.9.x: pip install panda-python (it bundles "
                    "panda_py.libfranka); pylibfranka speaks only to the FR3"
                ) from None
            self.lib, self.version = lib, _version("panda-python")
        else:
            raise ValueError(f"no libfranka binding known for the {description.name}")
        # panda_py.libfranka raises every libfranka error as a RuntimeError ("libfranka: ...").
        self.ControlException = getattr(self.lib, "ControlException", RuntimeError)

    def connect(self, ip: str, realtime: bool) -> object:
        """A connected ``Robot`` (``realtime``: demand a real-time kernel, as libfranka does by default)."""
        cfg = self.lib.RealtimeConfig.kEnforce if realtime else self.lib.RealtimeConfig.kIgnore
        return self.lib.Robot(ip, cfg)

    def gripper(self, ip: str) -> object:
        return self.lib.Gripper(ip)

    def joint_positions(self, q: list, finished: bool = False) -> object:
        cmd = self.lib.JointPositions(q)
        if finished:
            cmd.motion_finished = True
        return cmd

    def run(self, arm: object, step: Callable, finished: Callable[[], bool]) -> None:
        """Joint position control (joint impedance) until ``finished()``: each cycle, ``step(state, period)``
        gives the command. pylibfranka: ``readOnce`` / ``writeOnce``; panda_py.libfranka: its callback
        loop, with libfranka's rate limiter and low-pass filter off (the stream is sent as it is, as
        pylibfranka's ``writeOnce`` sends it)."""
        if self.name == "fr3":
            ctrl = arm.start_joint_position_control(self.lib.ControllerMode.JointImpedance)
            while not finished():
                ctrl.writeOnce(step(*ctrl.readOnce()))
        else:
            arm.control_joint_position(
                step,
                controller_mode=self.lib.ControllerMode.kJointImpedance,
                limit_rate=False,
                cutoff_frequency=1000.0,
            )

    def set_ee(self, arm: object, F_T_EE: list) -> None:
        """Set the EE frame (pylibfranka ``set_EE``, panda_py ``set_ee``)."""
        (arm.set_EE if hasattr(arm, "set_EE") else arm.set_ee)(F_T_EE)


def _version(dist: str) -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def tcp_transform(model: robot.ArmModel) -> list:
    """The flange -> TCP transform of the Franka Hand as libfranka's ``F_T_EE``: 16 floats, column-major."""
    c, s = math.cos(model.hand_yaw), math.sin(model.hand_yaw)
    m = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, model.tcp_d], [0, 0, 0, 1.0]])
    return m.T.reshape(-1).tolist()


def error_names(exc: BaseException, state: object | None) -> list[str]:
    """The robot's error names of a reflex: from libfranka's message (``[name, ...]``) and, where the
    robot state could still be read, its ``last_motion_errors``."""
    names = []
    for group in re.findall(r"\[([^\]]*)\]", str(exc)):
        names += [n.strip().strip("\"'") for n in group.split(",") if n.strip().strip("\"'")]
    errors = getattr(state, "last_motion_errors", None)
    if errors is not None:
        for n in dir(errors):
            if not n.startswith("_") and getattr(errors, n) is True and n not in names:
                names.append(n)
    return names


# --------------------------------------------------------------------------------------
# The gripper
# --------------------------------------------------------------------------------------
def _gripper_main(
    binding: str, ip: str, open_at: object, go: object, done: object, ready: object, results: object
) -> None:
    """The gripper process: close on the ball, poll the width, open the hand when ``go`` is set.

    It is a process, not a thread, because the libfranka bindings hold the GIL while a gripper call
    blocks (measured: 32 ms pauses of a Python loop beside ``read_once``, which waits for the
    gripper's next state at about 60 Hz), which would cost the 1 kHz loop its cycles. For the same
    reason it stops polling :data:`OPEN_QUIET` before the open command is due and then waits for
    ``go``, which the control loop sets in the cycle the robot's clock reaches the command's row:
    ``open_at`` (shared, ``time.perf_counter``, a clock both processes share) is the loop's estimate
    of when that is, set :data:`OPEN_NOTICE` ahead (a simulator slower than real time makes it early,
    which only lengthens the quiet).
    """
    widths, error = [], ""
    try:
        lib = importlib.import_module(binding)
        g = lib.Gripper(ip)
        g.move(BALL_WIDTH, GRIPPER_SPEED)
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        results.put(
            {"widths": [], "opened_at": None, "error": f"{type(exc).__name__}: {exc}", "ready": False}
        )
        ready.set()
        return
    ready.set()
    opened_at = None
    while not done.is_set():
        at = open_at.value
        if opened_at is None and at > 0 and time.perf_counter() > at - OPEN_QUIET:
            while not go.value and not done.is_set():
                time.sleep(0.0002)
            if done.is_set():
                break
            opened_at = time.perf_counter()
            try:
                g.move(OPEN_WIDTH, GRIPPER_SPEED)
            except Exception as exc:  # noqa: BLE001
                error = f"{type(exc).__name__}: {exc}"
            continue
        try:
            widths.append((time.perf_counter(), float(g.read_once().width)))
        except Exception as exc:  # noqa: BLE001
            error = error or f"{type(exc).__name__}: {exc}"
            break
    results.put({"widths": widths, "opened_at": opened_at, "error": error, "ready": True})


class GripperProcess:
    """The Franka Hand in a process of its own (:func:`_gripper_main`): :meth:`start` closes it on the
    ball, :meth:`open` (called from the control loop, returns at once) sends the open command,
    :meth:`close` collects what it measured."""

    def __init__(self, backend: Backend, ip: str) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._open_at, self._go = ctx.Value("d", 0.0, lock=False), ctx.Value("b", 0, lock=False)
        self._done, self._ready, self._results = ctx.Event(), ctx.Event(), ctx.Queue()
        self._proc = ctx.Process(
            target=_gripper_main,
            args=(backend.lib.__name__, ip, self._open_at, self._go, self._done, self._ready, self._results),
            daemon=True,
        )
        self.widths: list = []  # (host clock [s], width [m])
        self.opened_at: float | None = None  # host clock when the open command went out
        self.error = ""

    def start(self, timeout: float = 30.0) -> None:
        """Connect and close on the ball; ``RuntimeError`` naming the problem when that fails."""
        self._proc.start()
        if not self._ready.wait(timeout):
            self._proc.kill()
            raise RuntimeError(f"the gripper did not answer within {timeout:.0f} s")
        if not self._results.empty():
            res = self._results.get()
            if not res["ready"]:
                raise RuntimeError(res["error"])

    def expect(self, host_time: float) -> None:
        """The open command is due near ``host_time`` [s] of ``time.perf_counter``: stop polling before it."""
        if self._open_at.value == 0.0:
            self._open_at.value = host_time

    def open(self) -> None:
        """Send the open command now (returns at once)."""
        self._go.value = 1

    def close(self) -> None:
        self._done.set()
        try:
            res = self._results.get(timeout=10.0)
            self.widths, self.opened_at, self.error = res["widths"], res["opened_at"], res["error"]
        except Exception as exc:  # noqa: BLE001
            self.error = f"no answer from the gripper process: {exc}"
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()


# --------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------
@dataclass
class Run:
    """What happened in one run of a :class:`Stream`."""

    outcome: str = "completed"  # completed, reflex, stopped, failed
    errors: list = field(default_factory=list)  # the robot's error names
    message: str = ""
    row: int = -1  # stream row of the last cycle
    cycles: int = 0  # cycles received
    rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (C,) stream row per cycle
    host: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (C,) [s] host clock at each cycle
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # (C, J) measured
    dq: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    tau_J: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    q_d: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    q_c: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    success_rate: float = 1.0  # the lowest control_command_success_rate the robot reported in the throw
    scheduling: str = "normal"  # how the control loop's thread was scheduled ("SCHED_FIFO 70", "normal: why")


class _Fifo:
    """``with _Fifo(priority) as f``: the calling thread under SCHED_FIFO at ``priority`` for the block,
    where the OS allows it (root, CAP_SYS_NICE or an rtprio limit), and back to its policy after.
    ``f.scheduling`` says which it got; ``priority`` None keeps the thread as it is."""

    def __init__(self, priority: int | None) -> None:
        self.priority, self.scheduling, self._old = priority, "normal: --scheduling normal", None

    def __enter__(self) -> _Fifo:
        if self.priority is None:
            return self
        if not hasattr(os, "sched_setscheduler"):
            self.scheduling = "normal: this OS has no SCHED_FIFO through os.sched_setscheduler"
            return self
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
        except PermissionError:
            self.scheduling = "normal: SCHED_FIFO not permitted (needs root, CAP_SYS_NICE or an rtprio limit)"
            return self
        self._old, self.scheduling = old, f"SCHED_FIFO {self.priority}"
        return self

    def __exit__(self, *exc: object) -> None:
        if self._old is not None:
            os.sched_setscheduler(0, self._old[0], self._old[1])


class _Interrupt:
    """Ctrl-C sets :attr:`requested`; the loop then stops the arm itself."""

    def __init__(self) -> None:
        self.requested = False
        self._old = None

    def __enter__(self) -> _Interrupt:
        def handler(signum, frame):  # noqa: ARG001
            self.requested = True

        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def stream(
    backend: Backend,
    arm: object,
    s: Stream,
    description: robot.RobotDescription,
    gripper: GripperProcess | None = None,
    interrupt: _Interrupt | None = None,
    priority: int | None = CONTROL_PRIORITY,
) -> Run:
    """Send ``s`` to ``arm`` one row per cycle, the row following the robot's clock; record every cycle.
    The loop's thread runs under SCHED_FIFO at ``priority`` where the OS allows (None: as it is)."""
    n = s.q.shape[0]
    cap = n + 20_000
    dof = description.dof
    rows, host = np.zeros(cap, dtype=np.int64), np.zeros(cap)
    rec = {k: np.zeros((cap, dof)) for k in ("q", "dq", "tau_J", "q_d", "q_c")}
    run = Run()
    st = {"cmd": s.q, "k": 0, "c": 0, "finished": False, "stop": None, "success": 1.0}

    def step(state: object, period: object) -> object:
        """One cycle: the row the robot's clock has reached, recorded, and its command."""
        st["k"] += int(round(period.to_sec() * RATE))
        k, c, cmd = st["k"], st["c"], st["cmd"]
        if interrupt is not None and interrupt.requested and st["stop"] is None:
            j = min(max(k - 1, 0), cmd.shape[0] - 1)  # the last row sent
            st["stop"] = stop_after(cmd, j, description)
            cmd = st["cmd"] = np.concatenate([cmd[: j + 1], st["stop"]])
            run.outcome = "stopped"
        row = min(k, cmd.shape[0] - 1)
        st["finished"] = row == cmd.shape[0] - 1
        q_c = cmd[row]
        if c < cap:
            rows[c], host[c] = row, time.perf_counter()
            rec["q"][c], rec["dq"][c], rec["tau_J"][c], rec["q_d"][c] = (
                state.q,
                state.dq,
                state.tau_J,
                state.q_d,
            )
            rec["q_c"][c] = q_c
            if s.throw_start <= row < s.throw_start + s.throw_samples:
                st["success"] = min(st["success"], float(state.control_command_success_rate))
        st["c"] = c + 1
        if gripper is not None and s.open_row is not None and st["stop"] is None:
            if row >= s.open_row:
                gripper.open()
            elif row >= s.open_row - int(OPEN_NOTICE * RATE):
                gripper.expect(host[min(c, cap - 1)] + (s.open_row - row) / RATE)
        run.row = row
        return backend.joint_positions(q_c.tolist(), st["finished"])

    gc_was = gc.isenabled()
    gc.disable()  # a collection pause inside the loop is a lost cycle
    try:
        with _Fifo(priority) as fifo:
            run.scheduling = fifo.scheduling
            backend.run(arm, step, lambda: st["finished"])
    except backend.ControlException as exc:
        state = None
        try:
            state = arm.read_once()
        except Exception:  # noqa: BLE001 - the error is what matters
            pass
        run.outcome, run.errors, run.message = "reflex", error_names(exc, state), str(exc)
    finally:
        if gc_was:
            gc.enable()
    c, success = st["c"], st["success"]
    c = min(c, cap)
    run.cycles, run.rows, run.host = c, rows[:c], host[:c]
    run.q, run.dq, run.tau_J, run.q_d, run.q_c = (rec[x][:c] for x in ("q", "dq", "tau_J", "q_d", "q_c"))
    run.success_rate = success
    return run


def lost_before(rows: np.ndarray, window: int = LOST_WINDOW) -> int:
    """Cycles the robot's clock advanced with no answer from us in the last ``window`` rows of a run
    (``rows: (C,)``, the stream row of each cycle). The robot extrapolates such a cycle at constant
    acceleration; the stream resumed after a burst of them is differenced against that extrapolation,
    and a throw's jerk then reads as a motion-generator discontinuity (docs/NOTES.md sections 17, 29)."""
    if rows.size < 2:
        return 0
    recent = rows[rows >= rows[-1] - window]
    return max(int(recent[-1] - recent[0]) + 1 - int(np.unique(recent).size), 0)


def execution_of(
    run: Run, s: Stream, log: Log, gripper: GripperProcess | None, info: dict
) -> execlog.Execution:
    """The throw's cycles of ``run`` on the plan's timeline (robot time since the throw's first row)."""
    sel = (run.rows >= s.throw_start) & (run.rows < s.throw_start + s.throw_samples)
    sel &= np.concatenate([[True], np.diff(run.rows) > 0]) if run.rows.size else sel
    t = (run.rows[sel] - s.throw_start) / RATE
    gt, gw = np.zeros(0), np.zeros(0)
    if gripper is not None and gripper.widths and sel.any():
        hw = np.array(gripper.widths)
        ht, rt = run.host[sel], t
        keep = (hw[:, 0] >= ht[0]) & (hw[:, 0] <= ht[-1])
        gt, gw = np.interp(hw[keep, 0], ht, rt), hw[keep, 1]
        if gripper.opened_at is not None:
            info["gripper_command_time"] = f"{float(np.interp(gripper.opened_at, ht, rt)):.4f}"
    return execlog.Execution(
        t=t,
        q=run.q[sel],
        dq=run.dq[sel],
        tau_J=run.tau_J[sel],
        q_d=run.q_d[sel],
        q_c=run.q_c[sel],
        joint_names=log.joint_names,
        gripper_t=gt,
        gripper_width=gw,
        info=info,
        host_t=run.host[sel],
    )


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
def _default_out(path: str) -> str:
    root, ext = os.path.splitext(path)
    return f"{root}.exec{ext or '.mcap'}"


def main(argv: list[str] | None = None) -> int:
    """``python execute.py LOG --robot-ip HOST``; returns the exit code (module docstring)."""
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="exit codes: 0 ran to the end, 1 pre-check refused, 2 bad input, 4 another "
        "robot's plan, 5 reflex (named), 7 no connection, 130 Ctrl-C",
    )
    ap.add_argument("log", help="a plan log (plan.py --out)")
    ap.add_argument("--robot-ip", required=True, help="the arm's FCI address (127.0.0.1 for franka-sim)")
    ap.add_argument(
        "--robot",
        default="fr3",
        choices=tuple(robots.DESCRIPTIONS),
        help="the connected robot (default fr3: libfranka >= 0.10 speaks only to the FR3)",
    )
    ap.add_argument("--out", default=None, help="the execution log (default LOG with .exec.mcap)")
    ap.add_argument(
        "--no-precheck",
        action="store_true",
        help="send the log even if it is another robot's or breaks a limit (the robot judges)",
    )
    ap.add_argument("--no-gripper", action="store_true", help="do not command the gripper")
    ap.add_argument(
        "--approach-scale",
        type=float,
        default=0.3,
        help="fraction of the margined limits for the approach (0, 1]",
    )
    ap.add_argument(
        "--realtime",
        choices=("auto", "enforce", "ignore"),
        default="auto",
        help="libfranka's real-time check; auto: ignore on a loopback address (the simulator)",
    )
    ap.add_argument(
        "--scheduling",
        choices=("fifo", "normal"),
        default="fifo",
        help=f"fifo: the control loop under SCHED_FIFO {CONTROL_PRIORITY} where the OS allows (else normal, "
        "and the record says why)",
    )
    ap.add_argument(
        "--feedforward",
        default=None,
        metavar="MODEL",
        help="a tracking model of this robot's controller (tracking.py identify): send the command under "
        "which it follows the plan; that command is checked before any motion against the controller's "
        "velocity, acceleration and jerk limits and the joint range",
    )
    ap.add_argument("--json", action="store_true", help="one JSON summary on stdout")
    args = ap.parse_args(argv)

    def say(msg: str) -> None:
        print(f"execute.py: {msg}", file=sys.stderr if args.json else sys.stdout, flush=True)

    try:
        log = read_log(args.log)
    except (OSError, LogError) as exc:
        print(f"execute.py: {exc}", file=sys.stderr)
        return EXIT_INPUT
    description = robots.get(args.robot)
    feedforward = None
    if args.feedforward is not None:
        try:
            feedforward = tracking.load(args.feedforward, description.name)
        except ValueError as exc:
            print(f"execute.py: --feedforward: {exc}", file=sys.stderr)
            return EXIT_INPUT
    if log.robot != description.name:
        msg = (
            f"{args.log} is a plan for the {log.robot}; the connected robot is the {description.name}. "
            f"Plan for it (plan.py --checkpoint of a {description.name} model)."
        )
        if not args.no_precheck:
            print(f"execute.py: refused before any motion: {msg}", file=sys.stderr)
            return EXIT_ROBOT
        say(f"pre-check overridden (--no-precheck): {msg}")
    checks = precheck(log, description)
    failed = describe_failures(checks)
    if failed and not args.no_precheck:
        print(
            f"execute.py: refused before any motion: {args.log} breaks the {description.name}'s limits:\n  "
            + "\n  ".join(failed),
            file=sys.stderr,
        )
        return EXIT_PRECHECK
    if failed:
        say("pre-check overridden (--no-precheck); the robot will judge: " + "; ".join(failed))
    out = args.out or _default_out(args.log)
    realtime = args.realtime == "enforce" or (
        args.realtime == "auto" and not args.robot_ip.startswith("127.")
    )
    try:
        backend = Backend(description)
        arm = backend.connect(args.robot_ip, realtime)
        state0 = arm.read_once()
    except Exception as exc:  # noqa: BLE001 - libfranka's NetworkException and others
        print(
            f"execute.py: no connection to the {description.name} at {args.robot_ip}: "
            f"{type(exc).__name__}: {exc}",
            file=sys.stderr,
        )
        return EXIT_CONNECT
    info = {
        "robot_ip": args.robot_ip,
        "robot": description.name,
        "binding": f"{backend.name}:{backend.version}",
        "plan_log": os.path.abspath(args.log),
        "precheck": "overridden" if failed else "passed",
        "precheck_failures": "; ".join(failed),
    }
    if np.allclose(np.array(state0.F_T_EE).reshape(-1), np.eye(4).reshape(-1), atol=1e-9):
        backend.set_ee(arm, tcp_transform(description.model))
        info["ee_frame"] = "set to the Franka Hand's TCP (set_EE)"
    else:
        info["ee_frame"] = "as the robot reports it (F_T_EE not identity: a hand is configured)"
    q0 = np.array(state0.q, dtype=np.float64)
    info["start_q"] = " ".join(f"{x:.6f}" for x in q0)  # where the arm stood before the approach
    try:
        s = command_stream(log, q0, description, args.approach_scale)
    except ValueError as exc:
        print(f"execute.py: {exc}", file=sys.stderr)
        return EXIT_INPUT
    # The controller's differences of the approach (between the two joint configurations it joins).
    a_failed = _controller_failures(s.q[: s.throw_start], description, joint_range=False)
    if a_failed:
        print("execute.py: the approach breaks a limit (a bug): " + "; ".join(a_failed), file=sys.stderr)
        return EXIT_PRECHECK
    info["approach_s"] = f"{s.throw_start / RATE - SETTLE:.3f}"
    if feedforward is not None:
        s, ff_failed, correction, scale = with_feedforward(s, feedforward, description)
        if ff_failed and args.no_precheck:  # the plan itself may break them: the robot judges
            say("pre-check overridden (--no-precheck) for the feedforward's command: " + "; ".join(ff_failed))
        elif ff_failed:
            print(
                f"execute.py: refused before any motion: with the feedforward of {args.feedforward} the "
                f"command breaks the {description.name}'s limits (run without --feedforward, or with a "
                "model identified on this robot):\n  " + "\n  ".join(ff_failed),
                file=sys.stderr,
            )
            return EXIT_PRECHECK
        info["feedforward"] = os.path.abspath(args.feedforward)
        info["feedforward_max_mrad"] = f"{1e3 * correction:.3f}"
        info["feedforward_scale"] = " ".join(f"{f:.3f}" for f in scale)
        scaled = "" if scale.min() == 1.0 else (
            "; scaled to stay within the limits on " + ", ".join(
                f"{description.joint_names[j]} ({scale[j]:.2f})" for j in np.flatnonzero(scale < 1.0)))
        say(f"feedforward {args.feedforward}: the command differs from the plan by at most "
            f"{1e3 * correction:.1f} mrad{scaled}")
    say(
        f"{description.name} at {args.robot_ip}: approach {s.throw_start / RATE - SETTLE:.2f} s from "
        f"{np.round(q0, 3).tolist()}, then the throw ({log.t[-1]:.2f} s, release at "
        f"{log.plans[-1].release_time:.3f} s)"
    )
    gripper = None if args.no_gripper else GripperProcess(backend, args.robot_ip)
    if gripper is not None:
        try:
            gripper.start()
        except RuntimeError as exc:
            print(
                f"execute.py: the gripper at {args.robot_ip} did not close on the ball: {exc}",
                file=sys.stderr,
            )
            return EXIT_CONNECT
    with _Interrupt() as interrupt:
        run = stream(backend, arm, s, description, gripper, interrupt,
                     CONTROL_PRIORITY if args.scheduling == "fifo" else None)
    if gripper is not None:
        gripper.close()
        if gripper.error:
            info["gripper_error"] = gripper.error
    expected = run.row + 1
    lost = max(expected - run.cycles, 0)
    lost_recent = lost_before(run.rows) if run.outcome == "reflex" else 0
    info.update(
        {
            "outcome": run.outcome,
            "errors": ",".join(run.errors),
            "message": run.message,
            "cycles": str(run.cycles),
            "stream_rows": str(s.q.shape[0]),
            "last_row": str(run.row),
            "lost_cycles": str(lost),
            "lost_before_abort": str(lost_recent),
            "where": s.phase(run.row) if run.row >= 0 else "before the first cycle",
            "throw_start_row": str(s.throw_start),
            "min_command_success_rate": f"{run.success_rate:.4f}",
            "scheduling": run.scheduling,
            "open_command_time": f"{log.plans[-1].open_command_time}",
        }
    )
    ex = execution_of(run, s, log, gripper, info)
    parted = ex.fingers_parted()
    info["fingers_parted_time"] = "" if parted is None else f"{parted:.4f}"
    ex.info = info
    execlog.write_execution_log(args.log, out, ex)
    if run.outcome == "reflex":
        print(
            f"execute.py: the robot aborted the motion: {', '.join(run.errors) or run.message} at cycle "
            f"{run.cycles}, {s.phase(run.row)}"
            f"{f', {lost_recent} cycles lost in the {LOST_WINDOW} ms before it' if lost_recent else ''}; "
            f"nothing more was sent. Record: {out}",
            file=sys.stderr,
        )
        code = EXIT_REFLEX
    elif run.outcome == "stopped":
        say(f"stopped by Ctrl-C at {s.phase(run.row)}; the arm was brought to rest. Record: {out}")
        code = EXIT_STOPPED
    else:
        err = np.abs(ex.q - ex.q_c).max() if ex.q.size else float("nan")
        say(
            f"ran to the end: {run.cycles} cycles, {lost} lost, tracking within {1e3 * err:.1f} mrad"
            f"{'' if parted is None else f', fingers parted at {parted:.3f} s'}. Record: {out} "
            f"(judge it: python replay.py {out})"
        )
        code = EXIT_OK
    if args.json:
        import json

        print(json.dumps({"exit": code, "out": out, **info}))
    return code


if __name__ == "__main__":
    raise SystemExit(main())
