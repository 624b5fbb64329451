"""An independent replay of a logged throw in headless PyBullet, judged against a robot's nominal limits.

The log format (writer, reader, schemas) is ``planlog.py``; this module only judges a log.
:func:`replay` checks it without the project's own kinematics and dynamics: PyBullet's stock
``panda.urdf`` drives the kinematics, link velocities, mesh distances and the flight of a
simulated ball (``replay_world.py``; the FR3 has the Panda's kinematics, so the same URDF
serves both robots), and ``calculateInverseDynamics`` on a URDF of the robot's own inertials
gives the torques. Every limit is that robot's nominal one, read from its description
(``robots.get(log.robot)``, or ``--robot NAME``), as the paper's evaluation (Sec. IV) judges;
the log is never trusted to say it is within limits. The checks themselves are
``replay_checks.py`` (its docstring lists them), the simulation ``replay_world.py``.

Usage::

    python replay.py runs/plan.mcap                      # table of checks; exit 0, 1 or 2
    python replay.py runs/plan.mcap --json               # exactly one JSON object on stdout
    python replay.py runs/plan.mcap --robot fr3          # judge it against the FR3's limits instead
    python replay.py runs/plan.mcap --plot fig7.png      # the paper's Fig. 7: trajectories vs limits
    python replay.py runs/plan.mcap --gui                # watch it (PyBullet GUI, real time)

    import replay, planlog, robots
    report = replay.replay(planlog.read_log("runs/plan.mcap"))        # the log's own robot
    report = replay.replay(log, description=robots.FR3)               # or another robot's limits

The robot: a log records the robot it was planned for; a log written before robots were
recorded is the Panda's (the report says so). ``--robot`` judges the same motion against
another robot's nominal limits, including the FR3's position-based velocity rule and its cap
on the measured TCP speed (the logged effort is still compared with the log's own robot's
inertials). The report also says whether the stock arm would accept the throw: the peak
measured TCP speed against ``RobotDescription.stock_tcp_speed`` (informational for the Panda,
whose judged limit is the paper's doubled wrist limit; for the FR3 it is the ``tcp speed``
check itself).

An execution log (``execute.py``'s record of a run on the arm, ``execlog.py``) is also judged from
what the robot measured (``replay_measured.py``): the run reached its end with no reflex, the
tracking error, and the ball's landing from the measured TCP state at the instant the fingers
parted (from the gripper's measured width; else at the planned release), beside the planned one.

Exit codes: 0 = the ball lands within ``spec.SUCCESS_TOLERANCE`` (0.04 m) and every check
holds; 1 = a check fails (the report says which, where and by how much: the joint, the limit
and the time); 2 = the file is missing, unreadable, truncated, not MCAP or not a plan log, its
robot is unknown, or the arguments are bad.

Units rad, m, s, N m; world frame = robot base, z up, gravity -z.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

import execlog
import replay_measured
import robot
import robots
import spec
from planlog import Log, LogError, read_log
from replay_checks import CheckResult, Report, ReplayConfig, Series, judge, robot_ready_checks, stock_arm
from replay_world import ReplayError, simulate

__all__ = ["CheckResult", "ReplayConfig", "ReplayError", "Report", "Series", "main", "plot", "replay",
           "robot_ready_checks"]


def log_robot(log: Log) -> robot.RobotDescription:
    """The description of the robot ``log`` was written for; ``ValueError`` naming the known ones."""
    try:
        return robots.get(log.robot)
    except ValueError as exc:
        raise ValueError(f"{log.path}: the log is for a robot this project does not describe "
                         f"({exc})") from None


def _robot_notes(log: Log, judged: robot.RobotDescription, own: robot.RobotDescription) -> tuple:
    """What the report says about how the robot was decided."""
    notes = [log.robot_note] if log.robot_note else []
    if judged.name != own.name:
        notes.append(f"judged as the {judged.name} (its nominal limits); the log was written for the "
                     f"{own.name}")
    elif log.robot_fingerprint and log.robot_fingerprint != judged.fingerprint():
        notes.append(f"the log records the {own.name}'s description as {log.robot_fingerprint}; the one "
                     f"judged against is {judged.fingerprint()} (a limit was changed since the log was "
                     "written)")
    return tuple(notes)


def replay(log: Log, gui: bool = False, config: ReplayConfig = ReplayConfig(),
           description: robot.RobotDescription | None = None) -> Report:
    """Replay ``log``'s last plan in PyBullet and check it against ``description``'s nominal limits.

    ``log.t: (L,)``, ``log.q .. log.effort: (L, J)``. ``description``: the robot to judge
    against; None = the log's own (``robots.get(log.robot)``). The arm follows the log at
    ``config.physics_rate`` (K ticks); see ``replay_world`` for what is simulated and
    :class:`ReplayConfig` for the tolerances. Returns a :class:`Report`; a failing throw is a
    report with failed checks, not an exception. ``ValueError`` if the log's robot is unknown.
    """
    own = log_robot(log)
    judged = own if description is None else description
    m = simulate(log, judged, own, gui, config)
    plan = log.plans[-1]
    error = None if m.landing is None else float(np.linalg.norm(m.landing[:2] - np.array(plan.target[:2])))
    t = log.t
    checks, executed = judge(log, m, judged, config), None
    ex = execlog.read_execution(log.path) if log.path and os.path.exists(log.path) else None
    if ex is not None:  # an execution log (execute.py): judge what the robot measured too
        executed = replay_measured.judge_execution(log, ex, judged, float(m.series.tcp_speed.max()))
        checks += replay_measured.execution_checks(executed, judged)
    return Report(file=log.path, checks=checks, landing_error_m=error, execution=executed,
                  landing_point=None if m.landing is None else tuple(float(x) for x in m.landing),
                  predicted_landing=tuple(plan.predicted_landing), release_time=plan.release_time,
                  duration=float(t[-1]), rate=(t.shape[0] - 1) / float(t[-1] - t[0]), pair_minima=m.pair_min,
                  series=m.series, robot=judged.name, robot_fingerprint=judged.fingerprint(),
                  log_robot=own.name, robot_notes=_robot_notes(log, judged, own),
                  stock_arm=stock_arm(judged, m.series))


# --------------------------------------------------------------------------------------
# Plot (the paper's Fig. 7)
# --------------------------------------------------------------------------------------
def plot(log: Log, report: Report, path: str, description: robot.RobotDescription | None = None) -> None:
    """Joint positions, velocities, accelerations, torques and Cartesian speeds over time,
    each normalised by its nominal limit (+-1 dashed), the release time marked; a PNG at ``path``.

    ``description``: the robot judged (None: ``robots.get(report.robot)``). The velocity is
    normalised by the constant ``dq_max`` (a position-based rule is stricter near the ends of
    the range; the report's checks hold it). Raises ``ImportError`` when matplotlib is missing.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = robots.get(report.robot) if description is None else description
    lim = d.limits
    lo, hi = np.array(lim.q_min), np.array(lim.q_max)
    panels = [
        ("position\n(q - mid) / half range", log.t, (log.q - 0.5 * (lo + hi)) / (0.5 * (hi - lo))),
        ("velocity / limit", log.t, log.dq / np.array(lim.dq_max)),
        ("acceleration / limit", log.t, log.ddq / np.array(lim.ddq_max)),
        ("torque / limit", log.t, report.series.torque / np.array(lim.torque_max)),
    ]
    fig, axes = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    for ax, (label, t, y) in zip(axes, panels):
        for j in range(d.dof):
            ax.plot(t, y[:, j], lw=1, label=f"J{j + 1}")
        ax.set_ylabel(label)
    s = report.series
    axes[4].plot(s.t, s.point_speed / lim.v_max, lw=1,
                 label=f"{lim.cartesian_point} speed / {lim.v_max:g} m/s")
    if lim.w_max is not None:
        axes[4].plot(s.t, s.hand_angular_speed / lim.w_max, lw=1,
                     label=f"hand angular speed / {lim.w_max:g} rad/s")
    axes[4].set_ylabel("Cartesian / limit")
    axes[4].legend(loc="upper right", fontsize=7)
    axes[0].legend(loc="upper right", ncol=d.dof, fontsize=7)
    for k, ax in enumerate(axes):
        for y in ((-1, 1) if k < 4 else (1,)):
            ax.axhline(y, color="k", ls="--", lw=0.8)
        ax.axvline(report.release_time, color="r", lw=0.8)
    axes[-1].set_xlabel("t [s] (red: release)")
    err = "no landing" if report.landing_error_m is None else f"landing error {report.landing_error_m:.3f} m"
    axes[0].set_title(f"{os.path.basename(report.file)} as the {d.name}: {err}, "
                      f"{'OK' if report.ok else 'FAIL'}")
    fig.tight_layout()
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
def _replay_quietly(log: Log, gui: bool, description: robot.RobotDescription | None) -> Report:
    """:func:`replay` with file descriptor 1 sent to stderr, so that nothing PyBullet prints from C
    can reach stdout, which ``--json`` keeps for the one JSON object."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        return replay(log, gui=gui, description=description)
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="replay.py", description="Check a DMMP plan log (.mcap) in PyBullet: "
                                 "limits, self-collision, floor, derivatives and where the ball lands. "
                                 f"Exit 0 = lands within {spec.SUCCESS_TOLERANCE:g} m and every check holds, "
                                 "1 = a check fails, 2 = unreadable file or bad arguments.")
    ap.add_argument("path", help="plan log written by plan.py (planlog.write_log)")
    ap.add_argument("--robot", choices=sorted(robots.DESCRIPTIONS), default=None,
                    help="judge against this robot's nominal limits (default: the robot the log names; "
                         "a log that names none is the panda's)")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    ap.add_argument("--gui", action="store_true", help="show the replay in PyBullet's GUI, in real time")
    ap.add_argument("--plot", metavar="PNG", help="write the paper's Fig. 7 for this log (needs matplotlib)")
    args = ap.parse_args(argv)
    try:
        log = read_log(args.path)
        log_robot(log)
    except (LogError, ValueError) as exc:
        print(f"replay.py: {exc}", file=sys.stderr)
        return 2
    description = None if args.robot is None else robots.get(args.robot)
    try:
        report = (_replay_quietly(log, args.gui, description) if args.json
                  else replay(log, gui=args.gui, description=description))
    except ReplayError as exc:
        print(f"replay.py: {exc}", file=sys.stderr)
        return 2
    if args.plot:
        try:
            plot(log, report, args.plot, description)
        except ImportError:
            print("replay.py: matplotlib is not installed; no plot written", file=sys.stderr)
        except OSError as exc:
            print(f"replay.py: cannot write the plot {args.plot}: {exc}", file=sys.stderr)
            return 2
        else:
            print(f"replay.py: wrote {args.plot}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(report.to_json(), allow_nan=False))
    else:
        print(report.table())
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
