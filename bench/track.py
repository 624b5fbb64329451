"""A box that moves while the arm winds up: random tracks through plan.py's tracking, replayed.

Each track: the box starts uniformly in the task space (r, h, theta in [-1, 1] rad) and slides
in a straight line, in a random horizontal direction at 0.3-0.6 m/s, for 1 s, reported at
10 Hz (t = 0, 0.1, ..., 1.0 s; h stays). Tracks that leave the task space are redrawn. The
throw is planned for the first report and re-targeted by ``planner.Planner.track`` (the command line's
settings: one replan per report at most every 0.1 s, switch 0.1 s after it, each call bounded
by 0.1 s), the log written as ``plan.py`` writes it and replayed by ``replay.replay``.

Success = the ball lands in PyBullet within 4 cm of the box's final position, every replan took
<= ``REPLAN_TARGET_MS`` (50 ms; ``Replan.ms``, the whole replan with the float64 check of what it
would execute), and every check of the replay (robot-ready included) holds.

Run:
    python bench/track.py                  # 50 tracks
    python bench/track.py --tracks 10      # quicker
    python bench/track.py --rows64 --out runs/track_rows64   # the executed check all in float64, for an A/B
Writes results/track.md and results/track.csv (one row per track).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import statistics
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import checkpoint_io  # noqa: E402
import kernels  # noqa: E402

from planner import NoFeasiblePlan, Planner, PlannerConfig  # noqa: E402
from bench.common import host_reference, load_average, load_note, pct, publish, write_csv  # noqa: E402
import plan  # noqa: E402
import logwriter  # noqa: E402
import planlog  # noqa: E402
import replay  # noqa: E402
import throw_task as tt  # noqa: E402


def random_track(g: torch.Generator, duration: float = 1.0, rate: float = 10.0) -> list:
    """[(t, tau (3,))]: a straight slide at 0.3-0.6 m/s inside the task space."""
    sp = tt.TaskSpace()
    times = [k / rate for k in range(int(round(duration * rate)) + 1)]
    while True:
        u = torch.rand(5, generator=g, dtype=torch.float64).tolist()
        r0 = sp.r_min + (sp.r_max - sp.r_min) * u[0]
        h = sp.h_min + (sp.h_max - sp.h_min) * u[1]
        theta0 = -1.0 + 2.0 * u[2]
        speed, heading = 0.3 + 0.3 * u[3], 2 * math.pi * u[4]
        x0, y0 = r0 * math.cos(theta0), r0 * math.sin(theta0)
        out = []
        for t in times:
            x, y = x0 + speed * t * math.cos(heading), y0 + speed * t * math.sin(heading)
            r, theta = math.hypot(x, y), math.atan2(y, x)
            if not (sp.r_min <= r <= sp.r_max):
                break
            out.append((t, tt.task_from_polar(torch.tensor(r), torch.tensor(theta), torch.tensor(h)).float()))
        if len(out) == len(times):
            return out


REPLAN_TARGET_MS = 50.0  # [ms] every replan of a successful track, its float64 check included


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=50)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", default=plan.DEFAULT_CHECKPOINT)
    ap.add_argument("--kernels", choices=("aot", "compile", "eager"), default="aot",
                    help="as plan.py; aot (default) needs `python plan.py --warm-up` first and fails without")
    ap.add_argument("--budget-ms", type=float, default=PlannerConfig.budget_ms,
                    help="each replan's budget (PlannerConfig.budget_ms; track takes the smaller of it and "
                         "the switch delay)")
    ap.add_argument("--rows64", action="store_true",
                    help="the executed check's every state in float64 (PlannerConfig.check_rows32 False), "
                         "as before its float32 pass")
    ap.add_argument("--flow-steps", type=int, default=PlannerConfig.flow_steps,
                    help="Euler steps of the planner's latent ODE (PlannerConfig.flow_steps)")
    ap.add_argument("--out", default=os.path.join("results", "track"))
    args = ap.parse_args(argv)
    load0 = load_average()
    ref0 = host_reference()
    model, blob = checkpoint_io.load_checkpoint(args.checkpoint)
    loaded = None
    if args.kernels == "aot":
        loaded, why = kernels.load(model.robot)
        if loaded is None:  # asked for the compiled kernels: an eager run would answer another question
            raise SystemExit(f"bench/track.py: {why}")
    try:
        config = PlannerConfig(compiled=args.kernels == "compile", budget_ms=args.budget_ms,
                               check_rows32=not args.rows64, flow_steps=args.flow_steps)
    except ValueError as exc:
        raise SystemExit(f"bench/track.py: {exc}") from None
    planner = Planner(model, config, kernels=loaded)
    source = logwriter.LogSource.of_checkpoint(args.checkpoint, blob, ["bench/track.py"])
    planner.warm_up()
    g = torch.Generator().manual_seed(args.seed)
    rows, all_ms = [], []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.tracks):
            reports = random_track(g)
            final = reports[-1][1]
            req = plan.Request(tau=reports[0][1], n=args.n, seed=args.seed + k, reports=reports)
            row = {"track": k, "r0": 0.0, "r1": 0.0, "planned": False, "replans": 0, "kept": 0,
                   "switches": 0, "max_replan_ms": "", "replay_ok": "", "landing_vs_final_m": "",
                   "failed_checks": "", "success": False}
            r0, _, _ = tt.polar_from_task(reports[0][1])
            r1, _, _ = tt.polar_from_task(final)
            row.update(r0=round(float(r0), 3), r1=round(float(r1), 3))
            try:
                throw = plan.run_request(planner, req)
            except NoFeasiblePlan as exc:
                row["failed_checks"] = f"no plan: {exc}"
                rows.append(row)
                print(f"[{k + 1}/{args.tracks}] no feasible plan", flush=True)
                continue
            ms = [r.ms for r in throw.replans]
            all_ms += ms
            row.update(planned=True, replans=len(ms), kept=sum(not r.ok for r in throw.replans),
                       switches=len(throw.switch_times), max_replan_ms=round(max(ms), 1) if ms else 0.0)
            path = os.path.join(tmp, f"{k}.mcap")
            logwriter.write_plan_log(path, throw, source)
            with contextlib.redirect_stdout(io.StringIO()):
                report = replay.replay(planlog.read_log(path))
            landing = report.landing_point
            miss = (math.inf if landing is None
                    else math.hypot(landing[0] - float(final[0]), landing[1] - float(final[1])))
            row.update(replay_ok=report.ok, landing_vs_final_m=round(miss, 4),
                       failed_checks=";".join(c.name for c in report.failed))
            row["success"] = bool(report.ok and miss < tt.SUCCESS_TOLERANCE
                                  and (not ms or max(ms) <= REPLAN_TARGET_MS))
            rows.append(row)
            print(f"[{k + 1}/{args.tracks}] replans {row['replans']} (kept {row['kept']}), switches "
                  f"{row['switches']}, max {row['max_replan_ms']} ms, landing {miss:.3f} m from the final "
                  "box, "
                  f"replay {'ok' if report.ok else 'FAIL ' + row['failed_checks']}: "
                  f"{'success' if row['success'] else 'FAILED'}", flush=True)
    write_csv(rows, args.out + ".csv")
    n_ok = sum(r["success"] for r in rows)
    n_landed = sum(r["landing_vs_final_m"] != "" and r["landing_vs_final_m"] < tt.SUCCESS_TOLERANCE
                   for r in rows)
    planned = [r for r in rows if r["planned"]]
    cmd = " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"Measured by `python bench/track.py {cmd}` ({args.tracks} tracks, n = {args.n}, "
             f"{args.kernels} kernels, {torch.get_num_threads()} torch threads, replan budget "
             f"{min(args.budget_ms, 1e3 * planner.config.switch_delay):g} ms, "
             f"{(time.perf_counter() - start) / 60:.1f} min, checkpoint {args.checkpoint})", "",
             "| success | replay passed | landing within 4 cm of the final box | replans (kept the plan) | "
             "replan p50 / p99 / max [ms] | switches per track (median, max) |",
             "|---|---|---|---|---|---|",
             f"| {n_ok} / {len(rows)} ({100 * n_ok / len(rows):.0f} %) | "
             f"{sum(r['replay_ok'] is True for r in rows)} | "
             f"{n_landed} | "
             f"{sum(r['replans'] for r in rows)} ({sum(r['kept'] for r in rows)}) | "
             + (f"{statistics.median(all_ms):.1f} / {pct(all_ms, 0.99):.1f} / {max(all_ms):.1f} | " if all_ms
                else "- | ")
             + (f"{statistics.median(r['switches'] for r in planned):.0f}, "
                f"{max(r['switches'] for r in planned)} |" if planned else "- |")]
    note = load_note(load0, load_average(), reference=(ref0, host_reference()))
    publish("\n".join(lines + ["", note]), args.out + ".md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
