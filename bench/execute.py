"""Plans run on the simulated FR3: what the arm accepts, how it tracks, and where the ball lands.

For ``--targets`` targets drawn uniformly over the FR3's task space (``robots.FR3.task_space``:
(r, h) uniform over its area, up to its reach edge; theta uniform in [-``--theta-max``,
``--theta-max``] rad; seeded), it plans each with the model ``--checkpoint`` through
``planner.Planner.plan`` (n = ``--n``, seed = the target's index) and writes its plan log into
``--workdir`` with ``logwriter.write_plan_log``, as ``plan.py --out`` does. ``--logs DIR`` takes
the plan logs in DIR instead (every ``*.mcap`` but ``*.exec.mcap``); nothing is planned.
``--velocity-margin SHARE`` plans within the joint velocity limits shrunk by SHARE first, and within
the FR3's own margin where no candidate holds there (:class:`PlanMaker`); the report says which each
target got.

Then ONE franka-sim server (``simenv.server``: ``--enforce-motion-limits`` always, franka-sim's
``--enforce-comm-constraints`` with ``--comm``) serves every run: ``python execute.py LOG
--robot-ip 127.0.0.1 --json`` as a subprocess (pre-check, approach, the 1 kHz throw, the gripper's
open command), one after the other. Each execution log is judged by ``replay.replay`` (its
``execution``: ``replay_measured.judge_execution``, from the measured joint states alone), and the
landing is found again from the measured state at the release +-5 and +-10 ms
(``replay_measured.landing_at``): a gripper that opens that far off its command.

Counted: accepted (exit 0, the throw ran to its end), aborted by a reflex (by the robot's error
name), other failures (the pre-check refused, no connection, ...), landed (the ball released from
the measured state lands within 4 cm). Over the accepted runs: the tracking error |q - q_planned|
(max over the throw, and at the release), the measured release speed against the planned one,
and the landing for each gripper offset; over every run, the share of lost cycles, and the time the
hypervisor took the CPUs away (``/proc/stat``'s steal) in the runs that lost cycles and in the rest.

The simulator runs on this machine's CPU beside the client: its tracking is worse when another
job loads the cores. Its threads run under SCHED_FIFO (``simenv.REALTIME_PRIORITY``) and the client's
control loop just below it (``execute.py --scheduling fifo``), where the OS allows, as the robot's
controller has hardware of its own. On a host of two or more CPUs the simulator's threads are bound to
the last one and every client to the others (``simenv.Server(pin=True)``, ``simenv.leave_server_cpu``).
The scheduling each got, and the load average before and after and at each run, are in the report.

Run (franka-sim's own env first: ``python simenv.py build``; no other franka-sim server may run,
since libfranka only connects to port 1337)::

    python bench/execute.py                                 # 50 targets, checkpoints/dmmp_fr3.pt
    python bench/execute.py --targets 10 --seed 1
    python bench/execute.py --logs runs/mylogs --out /tmp/ex  # existing plan logs, results elsewhere
    python bench/execute.py --comm                          # abort after 20 lost cycles, as the FCI
    python bench/execute.py --fresh                         # redo the targets already in the .csv
    python bench/execute.py --velocity-margin 0.1 --workdir runs/vm --out /tmp/vm  # 10 % velocity headroom

``--sim-feedforward-per-command`` runs franka-sim with its position feedforward differenced per
command instead of per physics step (``simenv.run_patched_server``; docs/NOTES.md section 21): a
test of what kicks its measured velocity, not the judge, which is franka-sim as published.

Writes results/execute_fr3.md and .csv (``results/execute_fr3_comm.*`` with ``--comm``,
``..._patched.*`` with ``--sim-feedforward-per-command``), one row per
target; plan and execution logs in ``--workdir`` (default runs/bench_execute/). Resumable: a target
whose row is in the .csv is skipped (``--fresh`` redoes it). Exit 0 when every target has a row,
1 when some have none, 2 for bad arguments, a model that is not the FR3's, or a simulator that
cannot start (another franka-sim server running, its env not built).
Units: m, m/s, rad (mrad in the tables), s (ms for the gripper offsets).
"""

from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import json
import math
import os
import re
import statistics
import subprocess
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench.common import cpu_steal_seconds, load_average, load_note, publish, write_csv  # noqa: E402
import planlog  # noqa: E402
import robots  # noqa: E402
import simenv  # noqa: E402
import spec  # noqa: E402
import throw_task as tt  # noqa: E402

DEFAULT_CHECKPOINT = os.path.join("checkpoints", "dmmp_fr3.pt")
OFFSETS_MS = (-10, -5, 0, 5, 10)  # the gripper opens this far off its command
RUN_TIMEOUT = 600.0  # [s] for one execute.py run (approach, throw, settling: about 10 s)
COLUMNS = ("target", "r", "h", "theta", "plan_ok", "exit", "outcome", "errors", "lost_cycles", "cycles",
           "tracking_max_mrad", "tracking_release_mrad", "release_speed_planned", "release_speed_measured",
           "landing_planned_mm", "landing_measured_mm", "tcp_peak_planned", "tcp_peak_measured",
           *(f"landed_{'m' if o < 0 else 'p' if o > 0 else ''}{abs(o)}ms" for o in OFFSETS_MS),
           "comm", "load", "steal_ms", "scheduling", "feedforward", "velocity_margin_asked",
           "velocity_margin", "note")
FAILED = {1: "refused by the pre-check", 2: "bad input", 4: "another robot's plan", 7: "no connection",
          -1: "timed out"}  # execute.py's exit codes without a run (its docstring)
LANDED_AT = COLUMNS[COLUMNS.index("tcp_peak_measured") + 1: COLUMNS.index("comm")]


# --------------------------------------------------------------------------------------
# The targets and their plan logs
# --------------------------------------------------------------------------------------
def draw_targets(n: int, seed: int, theta_max: float, space: tt.TaskSpace) -> list[tuple]:
    """``n`` targets (r [m], h [m], theta [rad]): (r, h) uniform over ``space``'s area (rejection from its
    bounding box against ``space.contains``), theta uniform in [-theta_max, theta_max]. The first k of
    ``n`` are those of any other ``n`` with the same seed."""
    g = torch.Generator().manual_seed(seed)
    out = []
    while len(out) < n:
        a, b, c = torch.rand(3, generator=g, dtype=torch.float64).tolist()
        r = space.r_min + (space.r_max - space.r_min) * a
        h = space.h_min + (space.h_max - space.h_min) * b
        theta = theta_max * (2.0 * c - 1.0)
        if bool(space.contains(tt.task_from_polar(torch.tensor(r), torch.tensor(theta), torch.tensor(h)))):
            out.append((round(r, 4), round(h, 4), round(theta, 4)))
    return out


def logs_in(folder: str) -> list[tuple[str, str, tuple[float, float, float]]]:
    """(name, path, (r, h, theta)) of every plan log in ``folder`` (``*.mcap``, not ``*.exec.mcap``)."""
    out = []
    for f in sorted(os.listdir(folder)):
        if f.endswith(".mcap") and not f.endswith(".exec.mcap"):
            path = os.path.join(folder, f)
            tau = torch.tensor(planlog.read_log(path).plans[-1].target, dtype=torch.float64)
            r, theta, h = (float(x) for x in tt.polar_from_task(tau))
            out.append((f[: -len(".mcap")], path, (round(r, 4), round(h, 4), round(theta, 4))))
    return out


def own_velocity_margin(description: object) -> float:
    """The share by which ``description``'s own ``SafetyMargin`` shrinks its joint velocity limits (as
    ``Limits.with_margin`` reads it)."""
    m = description.margin
    return m.rate if m.velocity is None else m.velocity


def margin_note(asked: float, used: float) -> str:
    """The plan log's record of a ``--velocity-margin`` plan (in its command's argv)."""
    return f"velocity margin {asked!r}, planned within {used!r}"  # repr: read back exactly


def planned_margin(log: str) -> tuple[float | None, float | None]:
    """``(asked, used)``: the ``--velocity-margin`` a plan log of this bench was planned with, and the
    margin it was planned within (:func:`margin_note`); ``(None, None)`` for one planned without.
    Raises ``planlog.LogError`` for a file that is not a readable plan log."""
    argv = json.loads(planlog.read_log(log).metadata.get("command", {}).get("argv", "[]"))
    for a in argv:
        m = re.fullmatch(r"velocity margin (\S+), planned within (\S+)", str(a))
        if m:
            return float(m.group(1)), float(m.group(2))
    return None, None


class PlanMaker:
    """The model's planner, built on first use (loading the model and its kernels takes seconds).

    ``velocity_margin``: plan within the FR3's joint velocity limits (and the position-based
    envelope's deceleration) shrunk by this share first, and within its own ``SafetyMargin``
    where no candidate holds there (None: its own only): more room for what the simulator's servo
    adds to a commanded velocity (``docs/NOTES.md`` section 43 measures what a 10 % margin did: too
    little to decide a pass). The description's fingerprint does not hold the margin, so the plans
    are FR3 plans still; the compiled kernels hold it, so the wider margin plans eager.
    :attr:`last_margin` is the share the last plan was made within."""

    def __init__(self, checkpoint: str, n: int, velocity_margin: float | None = None):
        self.checkpoint, self.n, self.velocity_margin = checkpoint, n, velocity_margin
        self._planners = []  # [(velocity margin share, planner)], tried in order
        self._blob = None
        self.last_margin: float | None = None

    def _load(self) -> None:
        import copy

        import checkpoint_io
        import kernels
        import planner as pl

        model, self._blob = checkpoint_io.load_checkpoint(self.checkpoint)
        if model.robot.name != robots.FR3.name:
            raise ValueError(f"{self.checkpoint} was trained for the {model.robot.name}; this bench runs the "
                             f"FR3 (train one with `python train.py --robot fr3`)")
        own_share = own_velocity_margin(model.robot)
        if self.velocity_margin is not None and self.velocity_margin != own_share:
            wider = copy.copy(model)  # the same networks, another description
            wider.robot = dataclasses.replace(model.robot, margin=dataclasses.replace(
                model.robot.margin, velocity=self.velocity_margin))
            self._planners.append((self.velocity_margin, pl.Planner(wider, pl.PlannerConfig())))
            print(f"bench/execute.py: planning within a velocity margin of {self.velocity_margin:g} eager "
                  f"(the compiled kernels hold the FR3's own margins), then within its own {own_share:g} "
                  f"where no candidate holds", file=sys.stderr, flush=True)
        loaded, why = kernels.load(model.robot)
        if why:
            print(f"bench/execute.py: {why}", file=sys.stderr, flush=True)
        self._planners.append((own_share, pl.Planner(model, pl.PlannerConfig(), loaded)))

    def plan(self, target: tuple[float, float, float], seed: int, path: str) -> str:
        """Plan ``target`` (r, h, theta) and write its log to ``path``; "" when written, else why not."""
        import logwriter
        import planner as pl

        if not self._planners:
            self._load()
        r, h, theta = target
        self.last_margin, why = None, ""
        for margin, planner in self._planners:
            try:
                throw = planner.plan(pl.target(r, h, theta), self.n, seed=seed)
            except pl.BadInput as exc:
                return f"no plan: {exc}"
            except pl.NoFeasiblePlan as exc:
                why = f"no plan: {exc}"
                continue
            self.last_margin = margin
            argv = ("bench/execute.py", f"seed {seed}", *(
                () if self.velocity_margin is None else (margin_note(self.velocity_margin, margin),)))
            source = logwriter.LogSource.of_checkpoint(self.checkpoint, self._blob, argv)
            logwriter.write_plan_log(path, throw, source)
            return ""
        return why


# --------------------------------------------------------------------------------------
# One run on the simulator, judged
# --------------------------------------------------------------------------------------
def run_execute(log: str, out: str, feedforward: str | None = None) -> tuple[int, dict, str]:
    """``python execute.py LOG --robot-ip 127.0.0.1 --json --out OUT [--feedforward MODEL]``: (exit code,
    its JSON, what it said on stderr, in one line)."""
    cmd = [sys.executable, "execute.py", log, "--robot-ip", simenv.HOST, "--json", "--out", out]
    if feedforward:
        cmd += ["--feedforward", feedforward]
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=RUN_TIMEOUT,
                              stdin=subprocess.DEVNULL, preexec_fn=simenv.leave_server_cpu)
    except subprocess.TimeoutExpired:
        return -1, {}, f"execute.py did not finish within {RUN_TIMEOUT:.0f} s"
    doc = {}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("{"):
            try:
                doc = json.loads(line)
            except json.JSONDecodeError:
                pass
            break
    said = " ".join(s.strip() for s in proc.stderr.splitlines() if s.strip() and not s.startswith("pybullet"))
    return proc.returncode, doc, said[:400]


def judge(exec_path: str) -> tuple[object, dict]:
    """The :class:`replay_measured.ExecutionReport` of an execution log and the landing error [m] from the
    measured state at its release + each of :data:`OFFSETS_MS`."""
    import execlog
    import replay
    import replay_measured

    log = planlog.read_log(exec_path)
    report = replay.replay(log).execution
    ex, description = execlog.read_execution(exec_path), robots.get(log.robot)
    off = {o: replay_measured.landing_at(log, ex, description, report.release_time + o / 1e3)
           for o in OFFSETS_MS}
    return report, off


def _num(x: float | None, scale: float = 1.0, digits: int = 3) -> str:
    return "" if x is None or not math.isfinite(x) else f"{scale * x:.{digits}f}"


def execute_target(name: str, target: tuple, log: str, exec_path: str, comm: bool,
                   sim_scheduling: str, feedforward: str | None = None) -> dict:
    """The CSV row of one run of ``log`` on the simulator (scheduled ``sim_scheduling``), with the
    tracking model ``feedforward`` (``execute.py --feedforward``) where one is given."""
    r, h, theta = target
    row = dict.fromkeys(COLUMNS, "")
    row.update(target=name, r=r, h=h, theta=theta, plan_ok=1, comm=int(comm), load=f"{load_average():.2f}",
               feedforward=feedforward or "")
    steal0 = cpu_steal_seconds()
    code, doc, last = run_execute(log, exec_path, feedforward)
    steal1 = cpu_steal_seconds()
    if steal0 is not None and steal1 is not None:
        row["steal_ms"] = f"{1e3 * (steal1 - steal0):.0f}"  # the hypervisor's, over the whole run
    row.update({"exit": code, "outcome": doc.get("outcome", FAILED.get(code, "failed")),
                "errors": doc.get("errors", ""), "note": "" if code == 0 else last,
                "scheduling": f"sim {sim_scheduling}; client {doc.get('scheduling', 'unknown')}"})
    if not os.path.exists(exec_path) or code not in (0, 5, 130):
        return row  # refused before any motion (or no connection): no execution log
    try:
        rep, off = judge(exec_path)
    except Exception as exc:  # noqa: BLE001 - one bad log must not end the bench
        row["note"] = f"judging {exec_path} failed: {type(exc).__name__}: {exc}"
        return row
    tol = spec.SUCCESS_TOLERANCE
    row.update(outcome=rep.outcome, errors=rep.errors, lost_cycles=rep.lost_cycles, cycles=rep.cycles,
               tracking_max_mrad=_num(rep.tracking_max, 1e3, 2),
               tracking_release_mrad=_num(rep.tracking_release, 1e3, 2),
               release_speed_planned=_num(rep.planned_release_speed),
               release_speed_measured=_num(rep.release_speed),
               landing_planned_mm=_num(rep.planned_landing_error, 1e3, 1),
               landing_measured_mm=_num(rep.landing_error, 1e3, 1),
               tcp_peak_planned=_num(rep.planned_peak_tcp_speed), tcp_peak_measured=_num(rep.peak_tcp_speed))
    for col, o in zip(LANDED_AT, OFFSETS_MS):
        row[col] = int(off[o] < tol)
    return row


def describe_row(row: dict) -> str:
    """One progress line."""
    head = f"{row['target']} r={float(row['r']):.2f} h={float(row['h']):.2f} theta={float(row['theta']):+.2f}"
    if not int(row["plan_ok"]):
        return f"{head}: {row['note']}"
    text = f"{head}: exit {row['exit']} {row['outcome']}" + (f" ({row['errors']})" if row["errors"] else "")
    if row["tracking_max_mrad"] != "":
        text += (f", lost {row['lost_cycles']}/{row['cycles']}, tracking {row['tracking_max_mrad']} mrad "
                 f"({row['tracking_release_mrad'] or '-'} at release), release speed "
                 f"{row['release_speed_measured'] or '-'}/{row['release_speed_planned']} m/s, landing "
                 f"{row['landing_measured_mm'] or 'none'} mm (planned {row['landing_planned_mm']}), "
                 f"landed at {'/'.join(f'{o:+d}' for o in OFFSETS_MS)} ms: "
                 f"{' '.join(str(row[c]) for c in LANDED_AT)}")
    elif row["note"]:
        text += f": {row['note']}"
    return text + f", load {row['load']}"


# --------------------------------------------------------------------------------------
# The summary
# --------------------------------------------------------------------------------------
def _floats(rows: list[dict], key: str) -> list[float]:
    return [float(row[key]) for row in rows if str(row[key]) != ""]


def _med_max(xs: list[float], digits: int = 2) -> str:
    return f"{statistics.median(xs):.{digits}f} / {max(xs):.{digits}f}" if xs else "-"


def _pct(k: int, of: int) -> str:
    return f"{k} of {of} ({100.0 * k / of:.0f} %)" if of else f"{k} of 0"


def steal_split(rows: list[dict]) -> str:
    """The CPUs' hypervisor steal per run (``steal_ms``), median / max, over the runs that lost cycles and
    over those that lost none: whether lost cycles come with the host taking the vCPUs away."""
    measured = [row for row in rows if str(row.get("steal_ms", "")) != "" and str(row["lost_cycles"]) != ""]
    if not measured:
        return "not measured (no /proc/stat steal, or rows from before it was recorded)"
    lost = [row for row in measured if float(row["lost_cycles"]) > 0]
    clean = [row for row in measured if float(row["lost_cycles"]) == 0]
    return (f"{_med_max(_floats(lost, 'steal_ms'), 0)} ({len(lost)} runs); "
            f"{_med_max(_floats(clean, 'steal_ms'), 0)} ({len(clean)} runs)")


def summary(rows: list[dict], source: str, comm: bool, load0: float | None, load1: float | None) -> str:
    """The markdown report: the counts, the accepted runs' tracking, release and landings, per-target rows."""
    n = len(rows)
    planned = [row for row in rows if int(row["plan_ok"])]
    accepted = [row for row in planned if str(row["exit"]) == "0" and row["outcome"] == "completed"]
    reflex = [row for row in planned if row["outcome"] == "reflex"]
    others = [row for row in planned if row not in accepted and row not in reflex]
    names = collections.Counter(e for row in reflex for e in (row["errors"] or "unnamed").split(","))
    codes = collections.Counter(f"exit {row['exit']} {row['outcome']}".strip() for row in others)
    why_reflex = ", ".join(f"{k} {v}" for k, v in names.most_common())
    why_other = ", ".join(f"{k} ({v})" for k, v in codes.most_common())
    tol_mm = 1e3 * spec.SUCCESS_TOLERANCE
    landed = [row for row in planned if str(row["landing_measured_mm"]) != ""
              and float(row["landing_measured_mm"]) < tol_mm]
    speed_err = [abs(float(row["release_speed_measured"]) - float(row["release_speed_planned"]))
                 for row in accepted if str(row["release_speed_measured"]) != ""]
    lost, cycles = sum(_floats(planned, "lost_cycles")), sum(_floats(planned, "cycles"))
    ratio = [float(row["tcp_peak_measured"]) / float(row["tcp_peak_planned"]) for row in accepted
             if str(row["tcp_peak_measured"]) != "" and str(row["tcp_peak_planned"]) != ""]
    peak = _floats(accepted, "tcp_peak_measured")
    margins = collections.Counter(row["velocity_margin"] for row in planned if row.get("velocity_margin"))
    at_offset = " / ".join(str(sum(int(row[c]) for row in accepted if str(row[c]) != "")) for c in LANDED_AT)
    offsets = " / ".join(f"{o:+d}" for o in OFFSETS_MS)
    table = [
        ("targets", f"{n} ({len(planned)} with a plan log, {n - len(planned)} without a feasible plan)"),
        ("accepted (exit 0, ran to its end)", _pct(len(accepted), len(planned))),
        ("aborted by a reflex",
         f"{len(reflex)}" + (f": {why_reflex}" if reflex else "")),
        ("other failures",
         f"{len(others)}" + (f": {why_other}" if others else "")),
        *([("planned within a velocity margin of",
             ", ".join(f"{v}: {c}" for v, c in sorted(margins.items())))]
          if margins else []),
        (f"landed within {tol_mm / 10:g} cm (from the measured release state)",
         f"{_pct(len(landed), n)} targets ({sum(row in accepted for row in landed)} of them accepted runs)"),
        ("tracking max over the throw [mrad], median / max",
         _med_max(_floats(accepted, "tracking_max_mrad"))),
        ("tracking at the release [mrad], median / max",
         _med_max(_floats(accepted, "tracking_release_mrad"))),
        ("release speed error, abs(measured - planned) [m/s], median / max", _med_max(speed_err, 3)),
        ("peak measured TCP speed [m/s], median / max (the FR3's cap: 3.0)", _med_max(peak, 3)),
        ("peak measured / planned TCP speed, median / max (the planned margin: 3 %)", _med_max(ratio, 3)),
        ("lost cycles (sum lost / sum cycles)",
         f"{int(lost)} / {int(cycles)}" + (f" ({100.0 * lost / cycles:.3f} %)" if cycles else "")),
        (f"landed with the gripper off by {offsets} ms (of {len(accepted)} accepted)", at_offset),
        ("load average at the runs (1 min), median / max", _med_max(_floats(planned, "load"))),
        ("hypervisor steal over a run [ms, all CPUs], median / max: runs with lost cycles; without",
         steal_split(planned)),
        ("scheduling (the simulator's threads; the client's control loop)",
         "; ".join(f"{k} ({v})" for k, v in collections.Counter(
             row.get("scheduling") or "not recorded" for row in planned).most_common())),
    ]
    comm_flag = "--enforce-comm-constraints" if comm else "no --enforce-comm-constraints"
    lines = [f"Measured by `python bench/execute.py {' '.join(sys.argv[1:])}` ({source}; franka-sim "
             f"--enforce-motion-limits, {comm_flag}; execute.py through pylibfranka, the Franka Hand's open "
             "command at the plan's open_command_time). Tracking and release speed: over the accepted runs.",
             "", "| | |", "|---|---|", *(f"| {k} | {v} |" for k, v in table), "",
             "no run in this invocation (every row from the .csv)" if load0 is None
             else load_note(load0, load1) + " (this invocation's runs)", "",
             "| target | r [m] | h [m] | theta | exit | outcome | lost | tracking max / at release [mrad] | "
             "release speed planned / measured [m/s] | landing planned / measured [mm] | "
             f"landed at {offsets} ms | load |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        where = f"| {row['target']} | {row['r']} | {row['h']} | {row['theta']} |"
        if not int(row["plan_ok"]):
            lines.append(f"{where} - | no plan | | | | | | |")
            continue

        def pair(a: str, b: str) -> str:
            return f"{row[a] if str(row[a]) != '' else '-'} / {row[b] if str(row[b]) != '' else '-'}"

        outcome = row["outcome"] + (f" ({row['errors']})" if row["errors"] else "")
        landed_at = " ".join(str(row[c]) if str(row[c]) != "" else "-" for c in LANDED_AT)
        lines.append(f"{where} {row['exit']} | {outcome} | {row['lost_cycles']} | "
                     f"{pair('tracking_max_mrad', 'tracking_release_mrad')} | "
                     f"{pair('release_speed_planned', 'release_speed_measured')} | "
                     f"{pair('landing_planned_mm', 'landing_measured_mm')} | {landed_at} | {row['load']} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=50, help="targets drawn over the FR3's task space")
    ap.add_argument("--seed", type=int, default=0, help="seed of the targets")
    ap.add_argument("--theta-max", type=float, default=1.0, help="[rad] targets' azimuth in [-max, max]")
    ap.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT, help="the FR3 model that plans them")
    ap.add_argument("--n", type=int, default=100, help="candidates per plan")
    ap.add_argument("--velocity-margin", type=float, default=None, metavar="SHARE",
                    help="plan within the joint velocity limits shrunk by this share (0.03 <= SHARE < 1), "
                         "and within the FR3's own margin (0.03) where no candidate holds there (default: "
                         "its own)")
    ap.add_argument("--logs", default=None, metavar="DIR",
                    help="run the plan logs in DIR instead of planning")
    ap.add_argument("--workdir", default=os.path.join("runs", "bench_execute"),
                    help="plan logs and execution logs (default runs/bench_execute/)")
    ap.add_argument("--comm", action="store_true",
                    help="franka-sim --enforce-comm-constraints: abort after 20 lost cycles, as the FCI does")
    ap.add_argument("--out", default=None,
                    help="results prefix (default results/execute_fr3[_comm][_patched])")
    ap.add_argument("--fresh", action="store_true", help="redo the targets whose rows are in the .csv")
    ap.add_argument("--sim-feedforward-per-command", action="store_true",
                    help="franka-sim with its position feedforward differenced per command, not per "
                         "physics step (simenv.run_patched_server; a diagnosis of its velocity kick)")
    ap.add_argument("--feedforward", default=None, metavar="MODEL",
                    help="run each throw with this tracking model (execute.py --feedforward; tracking.py)")
    args = ap.parse_args(argv)
    if args.targets < 1 or args.n < 1 or not 0 <= args.theta_max <= math.pi:
        print("bench/execute.py: --targets and --n must be >= 1, --theta-max in [0, pi]", file=sys.stderr)
        return 2
    own = own_velocity_margin(robots.FR3)
    if args.velocity_margin is not None and not own <= args.velocity_margin < 1:
        print(f"bench/execute.py: --velocity-margin {args.velocity_margin:g}; accepted: a share in "
              f"[{own:g}, 1), no less than the FR3's own margin", file=sys.stderr)
        return 2
    if args.velocity_margin is not None and args.logs:
        print("bench/execute.py: --velocity-margin plans the targets, and --logs runs logs already planned; "
              "give one of them", file=sys.stderr)
        return 2
    os.chdir(ROOT)
    out = args.out or os.path.join("results", "execute_fr3" + ("_comm" if args.comm else "")
                                   + ("_patched" if args.sim_feedforward_per_command else ""))
    os.makedirs(args.workdir, exist_ok=True)
    tag = ".comm" if args.comm else ""

    if args.logs:  # (name, plan log, target)
        if not os.path.isdir(args.logs):
            print(f"bench/execute.py: --logs {args.logs} is not a folder of plan logs", file=sys.stderr)
            return 2
        todo = logs_in(args.logs)
        if not todo:
            print(f"bench/execute.py: no plan log (*.mcap) in {args.logs}", file=sys.stderr)
            return 2
        source = f"{len(todo)} plan logs from {args.logs}"
    else:
        targets = draw_targets(args.targets, args.seed, args.theta_max, robots.FR3.task_space)
        todo = [(f"target_{k:03d}", os.path.join(args.workdir, f"target_{k:03d}.mcap"), tau)
                for k, tau in enumerate(targets)]
        source = (f"{args.targets} targets uniform over the FR3's task space, theta in +-{args.theta_max:g} "
                  f"rad, seed {args.seed}, planned by {args.checkpoint} with n = {args.n}")
    if args.velocity_margin is not None:
        source += (f", within its joint velocity limits shrunk by {100 * args.velocity_margin:g} % (by its "
                   f"own margin where no candidate held)")
    if args.feedforward:
        source += f"; run with the feedforward of the tracking model {args.feedforward}"
    old = []
    if os.path.exists(out + ".csv") and not args.fresh:
        with open(out + ".csv", newline="") as f:
            old = list(csv.DictReader(f))
    wanted = {name for name, _, _ in todo}
    dropped = [row["target"] for row in old if row["target"] not in wanted]
    if dropped:
        print(f"bench/execute.py: {len(dropped)} rows of {out}.csv are not targets of this run and are "
              f"dropped ({', '.join(dropped[:5])}{', ...' if len(dropped) > 5 else ''})", flush=True)
    # a run with another feedforward (or none) than this one's is redone, not mixed in; a target
    # with no plan is one either way
    asked = "" if args.velocity_margin is None else f"{args.velocity_margin:g}"
    done = {row["target"]: row for row in old if row["target"] in wanted
            and (row.get("plan_ok") == "0" or (row.get("feedforward", "") == (args.feedforward or "")
                                               and row.get("velocity_margin_asked", "") == asked))}
    pending = [t for t in todo if t[0] not in done]
    if pending and simenv.port_in_use(simenv.COMMAND_PORT):
        print(f"bench/execute.py: cannot run the simulator: {simenv.busy_message(simenv.COMMAND_PORT)}",
              file=sys.stderr)
        return 2
    rows = dict(done)

    def save() -> None:
        ordered = [rows[name] for name, _, _ in todo if name in rows]
        if ordered:
            write_csv([{c: row.get(c, "") for c in COLUMNS} for row in ordered], out + ".csv")

    # Plan first, with the machine to itself: the simulator is not running yet.
    maker = None if args.logs else PlanMaker(args.checkpoint, args.n, args.velocity_margin)
    runs, margins = [], {}  # margins: the velocity margin each target was planned within (--velocity-margin)
    for k, (name, log, target) in enumerate(pending):
        reuse = maker is not None and not args.fresh and os.path.exists(log)
        if reuse:  # a log planned before, kept only when it was planned as this run asks
            try:
                was_asked, used = planned_margin(log)
            except planlog.LogError:  # unreadable: planned again
                was_asked, used = math.nan, None
            reuse = was_asked == args.velocity_margin
            margins[name] = used
        if maker is not None and not reuse:
            try:
                why = maker.plan(target, int(name.rsplit("_", 1)[-1]), log)
            except (FileNotFoundError, ValueError) as exc:
                print(f"bench/execute.py: {exc}", file=sys.stderr)
                return 2
            if why:
                row = dict.fromkeys(COLUMNS, "")
                row.update(target=name, r=target[0], h=target[1], theta=target[2], plan_ok=0,
                           comm=int(args.comm), velocity_margin_asked=asked, note=why)
                rows[name] = row
                print(f"[plan {k + 1}/{len(pending)}] {describe_row(row)}", flush=True)
                save()
                continue
            margins[name] = maker.last_margin
            print(f"[plan {k + 1}/{len(pending)}] {name}: planned, {log}"
                  + (f" (velocity margin {maker.last_margin:g})" if args.velocity_margin is not None else ""),
                  flush=True)
        runs.append((name, log, target))

    load0 = load1 = None
    if runs:
        print(f"bench/execute.py: starting franka-sim (comm constraints {'on' if args.comm else 'off'}); "
              f"{len(runs)} runs, load average {load_average():.2f}", flush=True)
        t0 = time.monotonic()
        try:
            with simenv.server(enforce_motion_limits=True, enforce_comm_constraints=args.comm,
                               feedforward_per_command=args.sim_feedforward_per_command) as sim:
                sim.scheduling += f", on {sim.cpus}"
                if args.sim_feedforward_per_command:
                    sim.scheduling += "; feedforward differenced per command (simenv.run_patched_server)"
                print(f"bench/execute.py: franka-sim ready, scheduled {sim.scheduling} (its log: "
                      f"{sim.log_path})", flush=True)
                load0 = load_average()
                for k, (name, log, target) in enumerate(runs):
                    exec_path = os.path.join(args.workdir, f"{name}{tag}.exec.mcap")
                    if os.path.exists(exec_path):
                        os.remove(exec_path)  # never judge a record of an earlier run
                    rows[name] = execute_target(name, target, log, exec_path, args.comm, sim.scheduling,
                                                 args.feedforward)
                    rows[name]["velocity_margin_asked"] = asked
                    if margins.get(name) is not None:
                        rows[name]["velocity_margin"] = f"{margins[name]:g}"
                    print(f"[run {k + 1}/{len(runs)}] {describe_row(rows[name])}", flush=True)
                    save()
                load1 = load_average()
        except simenv.SimEnvError as exc:
            print(f"bench/execute.py: {exc}", file=sys.stderr)
            return 2
        print(f"bench/execute.py: {len(runs)} runs in {(time.monotonic() - t0) / 60:.1f} min", flush=True)
    save()
    ordered = [rows[name] for name, _, _ in todo if name in rows]
    publish(summary(ordered, source, args.comm, load0, load1), out + ".md")
    return 0 if len(ordered) == len(todo) else 1


if __name__ == "__main__":
    raise SystemExit(main())
