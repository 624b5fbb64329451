"""franka-sim's own servo and physics, offline and in lockstep, on the command a plan log streams.

On franka-sim the measured joint velocity is sometimes kicked 0.3-1 rad/s off the command's (the
simulator's "kick", docs/NOTES.md sections 17, 19-21), and where the command is near the
position-based envelope the safety controller answers ``joint_velocity_violation``. This
benchmark separates what is sent from how the server runs it. It builds each log's whole command
as ``execute.py`` does (the Ruckig approach from franka-sim's start pose, the stand, the 1 kHz
throw, the final stand; with ``--feedforward`` the tracking model's correction,
``execute.with_feedforward``), then steps
franka-sim's own ``MujocoFrankaSim`` (its MJCF, its POSITION servo ``KP e + KD (dq_c - dq)``, its
``PositionFeedforward``) exactly once per command row, in franka-sim's venv, with no server, no
network and no clock. ``--beat P`` makes a share P of the physics steps see no new target for
``--hold N`` steps, and the next one the latest (N = 1: the ``[0, 2]`` beat of two 1 kHz clocks
that franka-sim's ``PositionFeedforward`` describes; from N = 3 its commanded velocity drops to
zero, and the servo brakes with ``KD dq``). ``--early P`` makes a share P of the steps see the
next row before their own, and the step after none: the ``[2, 0]`` beat, which the step count does
not catch (the first step differences two rows over one step, 2x the velocity, and the second
holds it), and which the execution log's ``q_d`` cannot show (the state is published before the
step reads its target).

Reported per log: the largest gap |dq - dq(q)| per joint, where dq(q) is the central difference of
the positions over 2 ms, and the cycles where some joint's gap exceeds 0.15 rad/s; with
``--execution EXEC`` (an ``execute.py`` execution log of the same plan) the same from what the
server measured, side by side.

Run (the simulator's env first: ``python simenv.py build``)::

    python bench/servo_lockstep.py runs/bench_execute/target_024.mcap \
        --execution runs/bench_execute/target_024.exec.mcap \
        --feedforward checkpoints/tracking_fr3_franka_sim.json
    python bench/servo_lockstep.py LOG [LOG ...] --beat 0.1
    python bench/servo_lockstep.py --executions runs/bench_execute   # the measured side of every run
    python bench/servo_lockstep.py --executions DIR_A DIR_B --plot results/fig_kick_fr3.png

Units: rad, rad/s, s.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

CHATTER = 0.15  # [rad/s] a gap |dq - dq(q)| above this counts as a chattering cycle
KICKED = 0.3  # [rad/s] a velocity |dq - dq_command| above this counts as a kicked cycle
DT = 0.001  # [s] franka-sim's physics step and the command's period


def gaps(t: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """|dq - dq(q)| ``(N - 2, J)`` [rad/s] at the inner samples of ``t: (N,)``, ``q, dq: (N, J)``: the
    reported velocity against the central difference of the positions."""
    v = (q[2:] - q[:-2]) / (t[2:] - t[:-2])[:, None]
    return np.abs(dq[1:-1] - v)


def stalls(q_d: np.ndarray, q_c: np.ndarray, shortest: int = 3) -> list[tuple[int, int]]:
    """Runs of at least ``shortest`` cycles where the target the server reports, ``q_d: (N, J)``
    [rad], stays the same while the command sent, ``q_c: (N, J)``, moves: ``(first cycle, length)``
    each. franka-sim's ``PositionFeedforward`` drops its commanded velocity to zero after 3 steps
    with no new target, and its servo then brakes with ``KD dq``."""
    held = np.all(q_d[1:] == q_d[:-1], axis=1) & np.any(q_c[1:] != q_c[:-1], axis=1)
    edges = np.diff(np.concatenate([[0], held.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(a) + 1, int(b - a)) for a, b in zip(starts, ends) if b - a >= shortest]


def kick(t: np.ndarray, dq: np.ndarray, q_c: np.ndarray, trim: int = 5) -> np.ndarray:
    """|dq - dq_c| ``(N - 2 trim,)`` [rad/s], the largest over the joints: the measured velocity
    ``dq: (N, J)`` against the velocity of the command sent, ``q_c: (N, J)`` (central differences
    over ``t: (N,)``), without the first and last ``trim`` cycles. A kick of the servo shows here;
    the commanded velocity is what the servo should follow."""
    v = np.gradient(q_c, t, axis=0)
    return np.abs(dq - v)[trim:dq.shape[0] - trim].max(1)


def summary(g: np.ndarray) -> dict:
    """The largest gap per joint and the chattering cycles of ``gaps``' output ``g: (N, J)``."""
    return {"max_gap": [round(float(x), 4) for x in g.max(0)], "cycles": int((g.max(1) > CHATTER).sum())}


# --------------------------------------------------------------------------------------
# The child: runs in franka-sim's venv (numpy, mujoco, franka_sim; none of this project's modules)
# --------------------------------------------------------------------------------------
def child_start_pose() -> None:
    from franka_sim.mujoco_franka_sim import ARM_INITIAL_Q

    print(json.dumps([float(x) for x in ARM_INITIAL_Q]))


def child_run(path: str, beat: float, hold: int, early: float, seed: int) -> None:
    import mujoco
    from franka_sim.mujoco_franka_sim import MujocoFrankaSim

    q_cmd = np.load(path)["q"]
    sim = MujocoFrankaSim(enable_hand=False)
    sim.dt = DT
    sim.initialize_simulation()
    sim.data.qpos[sim.arm_qpos_adr] = q_cmd[0]
    sim.data.qvel[:] = 0.0
    sim._position_feedforward.reset(q_cmd[0])
    sim.update_joint_positions(q_cmd[0])
    mujoco.mj_forward(sim.model, sim.data)
    for _ in range(200):  # settle at the first row
        sim.step(1)
    rng = np.random.default_rng(seed)
    N = q_cmd.shape[0]
    Q, DQ = np.zeros((N, 7)), np.zeros((N, 7))
    held = 0  # steps still to run on an old target
    ahead = False  # the last step ran on the next row already
    for i in range(N):
        if held:
            held -= 1
        elif ahead:
            ahead = False  # this step's own row arrived early: it sees no new target
        elif beat > 0 and i + hold < N and rng.random() < beat:
            held = hold - 1  # this step and hold - 1 more see no new target; the next, the latest
        elif early > 0 and i + 1 < N and rng.random() < early:
            ahead = True  # the next row arrives before this step reads its target: two at once
            sim.update_joint_positions(q_cmd[i + 1])
        else:
            sim.update_joint_positions(q_cmd[i])
        sim._apply_control()
        mujoco.mj_step(sim.model, sim.data)
        Q[i] = sim.data.qpos[sim.arm_qpos_adr]
        DQ[i] = sim.data.qvel[sim.arm_dofs_idx]
    t = np.arange(N) * DT
    g = gaps(t, Q, DQ)
    out = summary(g)
    out["tracking_max"] = float(np.abs(Q - q_cmd).max())
    out["velocity_error_max"] = float(kick(t, DQ, q_cmd, trim=0).max())
    print(json.dumps(out))


# --------------------------------------------------------------------------------------
# The bench: builds the command in this project's env, runs the child in franka-sim's
# --------------------------------------------------------------------------------------
def _child(python: str, *args: str) -> dict | list:
    env = {**os.environ, "FR3_MJCF": str(_layout().mjcf), "PYTHONPATH": ""}
    r = subprocess.run([python, os.path.abspath(__file__), *args], capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"franka-sim's venv failed ({' '.join(args)}):\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _project() -> None:
    """This project's modules importable (the bench runs from the repository's root or bench/)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if root not in sys.path:
        sys.path.insert(0, root)


def _layout():
    _project()
    import simenv

    return simenv.layout()


def plot_kicks(kicks: dict, path: str, threshold: float = KICKED) -> None:
    """Each folder's runs sorted by their largest ``|dq - dq_command|`` (``kicks``: folder -> (R,)
    [rad/s]), to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for folder, k in kicks.items():
        k = np.sort(k)[::-1]
        above = int((k > threshold).sum())
        ax.step(np.arange(1, k.size + 1), k, where="mid", label=f"{folder} ({above} above {threshold})")
    ax.axhline(threshold, color="k", lw=0.8, ls="--")
    ax.set_xlabel("runs, by their largest kick")
    ax.set_ylabel("largest |dq - dq_command| of the run [rad/s]")
    ax.set_title("franka-sim: the measured velocity against the command's")
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"plot: {path}")


def measured(ex, threshold: float = KICKED) -> dict:
    """What one execution log ``ex`` (``execlog.Execution``) measured: its largest ``|dq - dq_command|``
    (:func:`kick`) [rad/s] and the cycles above ``threshold``, its largest gap against the positions
    (:func:`gaps`) and the cycles above :data:`CHATTER`, and the cycles where the reported target
    stood still while the command moved (:func:`stalls`)."""
    k, g = kick(ex.t, ex.dq, ex.q_c), gaps(ex.t, ex.q, ex.dq).max(1)
    return {"kick": float(k.max()), "kicked": int((k > threshold).sum()), "gap": float(g.max()),
            "chattered": int((g > CHATTER).sum()), "held": sum(n for _, n in stalls(ex.q_d, ex.q_c, 1))}


def measured_side(folder: str, threshold: float = KICKED) -> tuple[int, np.ndarray]:
    """Over every execution log in ``folder``: :func:`measured`, summed up. Returns the exit code and
    each run's largest kick ``(R,)`` [rad/s]."""
    import glob

    _project()
    import execlog

    rows = []
    for path in sorted(glob.glob(os.path.join(folder, "*.exec.mcap"))):
        ex = execlog.read_execution(path)
        if ex is not None and ex.t.shape[0] >= 20:
            rows.append(measured(ex, threshold))
    if not rows:
        print(f"servo_lockstep: no execution logs with measured joint states in {folder}", file=sys.stderr)
        return 2, np.zeros(0)
    k, g = np.array([r["kick"] for r in rows]), np.array([r["gap"] for r in rows])
    print(f"{folder}: {len(rows)} execution logs")
    print(f"  |dq - dq_command|, the largest of each run [rad/s]: median {np.median(k):.3f}, 90 % "
          f"{np.quantile(k, 0.9):.3f}, max {k.max():.3f}; runs with a cycle above {threshold}: "
          f"{sum(r['kicked'] > 0 for r in rows)} ({sum(r['kicked'] for r in rows)} cycles)")
    print(f"  |dq - dq(q)|, the largest of each run [rad/s]: median {np.median(g):.3f}, max {g.max():.3f}; "
          f"runs with a cycle above {CHATTER}: {sum(r['chattered'] > 0 for r in rows)}")
    print("  cycles where the reported target stood still while the command moved: "
          f"{sum(r['held'] for r in rows)}")
    return 0, k


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="*", help="plan logs (.mcap)")
    p.add_argument("--executions", metavar="DIR", nargs="+",
                   help="only the measured side: every *.exec.mcap in each DIR (bench/execute.py --workdir)")
    p.add_argument("--plot", metavar="PNG", help="with --executions: each DIR's runs, by their largest kick")
    p.add_argument("--execution", action="append", default=[],
                   help="an execution log of the same plan (one per log, in order; repeatable)")
    p.add_argument("--feedforward", metavar="MODEL", help="stream the tracking model's correction too")
    p.add_argument("--beat", type=float, default=0.0, help="share of physics steps that see no new target")
    p.add_argument("--hold", type=int, default=1,
                   help="physics steps a beat runs on the old target (1: the [0, 2] beat; franka-sim's "
                        "feedforward drops to zero from the third)")
    p.add_argument("--early", type=float, default=0.0,
                   help="share of physics steps that see the next row already and then none (a [2, 0] beat)")
    p.add_argument("--seed", type=int, default=0, help="seed of the beats")
    p.add_argument("--child", nargs=1, help=argparse.SUPPRESS)
    p.add_argument("--child-start-pose", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child_start_pose:
        child_start_pose()
        return 0
    if a.child:
        child_run(a.child[0], a.beat, a.hold, a.early, a.seed)
        return 0
    if a.executions:
        kicks = {}
        for folder in a.executions:
            code, kicks[folder] = measured_side(folder)
            if code:
                return code
        if a.plot:
            plot_kicks(kicks, a.plot)
        return 0
    if not a.logs:
        p.error("give at least one plan log, or --executions DIR")
    if a.execution and len(a.execution) != len(a.logs):
        p.error(f"--execution: {len(a.execution)} given for {len(a.logs)} logs; give one per log or none")
    if not 0.0 <= a.beat < 1.0:
        p.error(f"--beat must be in [0, 1), got {a.beat}")
    if not 0.0 <= a.early < 1.0:
        p.error(f"--early must be in [0, 1), got {a.early}")
    if a.hold < 1:
        p.error(f"--hold must be at least 1 step, got {a.hold}")

    layout = _layout()
    import simenv

    problem = simenv.check(layout.root)
    if problem is not None:
        print(f"servo_lockstep: franka-sim's env is not ready: {problem}", file=sys.stderr)
        return 2
    import execlog
    import execute
    import planlog
    import robots
    import tracking

    description = robots.get("fr3")
    tm = tracking.load(a.feedforward, "fr3") if a.feedforward else None
    start = np.asarray(_child(str(layout.python), "--child-start-pose"))
    print(f"franka-sim lockstep, {'with' if tm else 'without'} the feedforward, beat {a.beat} "
          f"holding {a.hold}, early {a.early}: "
          f"largest |dq - dq(q)| per joint [rad/s], cycles above {CHATTER} rad/s")
    for k, path in enumerate(a.logs):
        log = planlog.read_log(path)
        s = execute.command_stream(log, start, description)
        if tm is not None:
            s = execute.with_feedforward(s, tm, description)[0]
        with tempfile.TemporaryDirectory() as tmp:
            npz = os.path.join(tmp, "stream.npz")
            np.savez(npz, q=s.q)
            r = _child(str(layout.python), "--child", npz, "--beat", str(a.beat), "--hold", str(a.hold),
                       "--early", str(a.early), "--seed", str(a.seed))
        print(f"{path}: lockstep {r['max_gap']}, {r['cycles']} cycles; "
              f"largest |q - q_command| {1e3 * r['tracking_max']:.1f} mrad, "
              f"|dq - dq_command| {r['velocity_error_max']:.3f} rad/s")
        if a.execution:
            ex = execlog.read_execution(a.execution[k])
            if ex is None:
                print(f"  {a.execution[k]}: no measured joint states")
                continue
            m = measured(ex)
            print(f"  {a.execution[k]}, on the server: |dq - dq_command| {m['kick']:.3f} rad/s "
                  f"({m['kicked']} cycles above {KICKED}), |dq - dq(q)| {m['gap']:.3f} "
                  f"({m['chattered']} cycles above {CHATTER}), the reported target standing while the "
                  f"command moved: {m['held']} cycles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
