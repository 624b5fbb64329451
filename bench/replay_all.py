"""plan.py then replay.py for every task of both grids, random targets and re-targeted throws.

For each case it runs ``plan.main`` (n candidates, the shipped model) and then
``replay.main`` on the log it wrote, in this process (no start-up per case), and counts
the cases where both exit 0; replay's checks include the robot-ready group (at rest at both
ends, the 1 kHz controller's differences within the limits). Cases: the 40 seen and 27
unseen grid tasks (theta = 0), ``--random`` targets uniform in the task space with theta
uniform in [-1.5, 1.5] rad, and ``--retarget`` pairs of such targets with the box moving at
a log time uniform in [0.5, 1.5] s (a re-target that is refused or runs out of its budget
keeps the first plan; the table counts those).

Run:
    python bench/replay_all.py                      # n = 100, 20 random targets, 20 re-targets
    python bench/replay_all.py --n 300 --random 50
Writes results/replay_all.md and .csv (one row per target: exit codes, landing errors).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import statistics
import os
import sys
import tempfile

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import plan  # noqa: E402
from bench.common import publish, write_csv  # noqa: E402
import replay  # noqa: E402
import throw_task as tt  # noqa: E402


def targets(n_random: int, n_retarget: int, seed: int) -> list[tuple]:
    """(grid, r, h, theta, extra argv) per case."""
    out = []
    for name, grid in (("seen", tt.seen_tasks()), ("unseen", tt.unseen_tasks())):
        for tau in grid:
            r, th, h = (float(x) for x in tt.polar_from_task(tau))
            out.append((name, r, h, th, []))
    g = torch.Generator().manual_seed(seed)
    sp = tt.TaskSpace()

    def draw():
        u = torch.rand(3, generator=g, dtype=torch.float64)
        return (sp.r_min + (sp.r_max - sp.r_min) * float(u[0]),
                sp.h_min + (sp.h_max - sp.h_min) * float(u[1]), -1.5 + 3.0 * float(u[2]))

    for _ in range(n_random):
        out.append(("random", *draw(), []))
    for _ in range(n_retarget):
        r, h, th = draw()
        r2, h2, th2 = draw()
        at = 0.5 + float(torch.rand(1, generator=g, dtype=torch.float64))
        out.append(("retarget", r, h, th, ["--retarget", f"{r2:.6f}", f"{h2:.6f}", "--theta2", f"{th2:.6f}",
                                           "--at", f"{at:.3f}"]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--random", type=int, default=20)
    ap.add_argument("--retarget", type=int, default=20, help="re-targeted cases")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", default=plan.DEFAULT_CHECKPOINT)
    ap.add_argument("--out", default=os.path.join("results", "replay_all"))
    args = ap.parse_args(argv)
    rows = []
    todo = targets(args.random, args.retarget, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        for k, (grid, r, h, th, extra) in enumerate(todo):
            log = os.path.join(tmp, f"{k}.mcap")
            out, err = io.StringIO(), io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                rc_plan = plan.main(["--target", f"{r:.6f}", f"{h:.6f}", "--theta", f"{th:.6f}",
                                     "--n", str(args.n), "--seed", str(args.seed + k),
                                     "--checkpoint", args.checkpoint, "--json", "--out", log, *extra])
            row = {"grid": grid, "r": round(r, 4), "h": round(h, 4), "theta": round(th, 4),
                   "plan_exit": rc_plan, "n_kept": "", "predicted_error_m": "", "replay_exit": "",
                   "landing_error_m": "", "failed_checks": "", "switched": "", "window_early_ms": "",
                   "window_late_ms": ""}
            if rc_plan == 0:
                s = json.loads(out.getvalue())
                row.update(n_kept=s["n_kept"], predicted_error_m=round(s["predicted_error_m"], 4),
                           window_early_ms=round(s["release_window_ms"][0], 2),
                           window_late_ms=round(s["release_window_ms"][1], 2))
                if "replans" in s:
                    row["switched"] = all(rp["ok"] for rp in s["replans"])
                out2 = io.StringIO()
                with contextlib.redirect_stdout(out2), contextlib.redirect_stderr(io.StringIO()):
                    rc = replay.main([log, "--json"])
                rep = json.loads(out2.getvalue())
                row.update(replay_exit=rc, landing_error_m=round(rep["landing_error_m"], 4)
                           if rep.get("landing_error_m") is not None else "",
                           failed_checks=";".join(c["name"] for c in rep["checks"] if not c["ok"]))
            rows.append(row)
            ok = rc_plan == 0 and row["replay_exit"] == 0
            why = "" if ok else "FAIL " + (row["failed_checks"] or err.getvalue().strip()[:80])
            print(f"[{k + 1}/{len(todo)}] {grid} r={r:.3f} h={h:.3f} theta={th:+.3f}: plan {rc_plan}, "
                  f"replay {row['replay_exit']}, landing {row['landing_error_m']} {why}", flush=True)
    write_csv(rows, args.out + ".csv")
    lines = [f"Measured by `python bench/replay_all.py --n {args.n} --random {args.random} --retarget "
             f"{args.retarget}` (checkpoint {args.checkpoint})", "",
             "| targets | planned (exit 0) | replay passed | worst replayed landing [m] | "
             "no feasible plan (exit 3) | replay failed |", "|---|---|---|---|---|---|"]
    for grid in ("seen", "unseen", "random", "retarget", "all"):
        sel = [r for r in rows if grid == "all" or r["grid"] == grid]
        planned = [r for r in sel if r["plan_exit"] == 0]
        passed = [r for r in planned if r["replay_exit"] == 0]
        worst = max((r["landing_error_m"] for r in planned if r["landing_error_m"] != ""), default=math.nan)
        lines.append(f"| {grid} ({len(sel)}) | {len(planned)} | {len(passed)} | {worst:.4f} | "
                     f"{sum(r['plan_exit'] == 3 for r in sel)} | {len(planned) - len(passed)} |")
    moved = [r for r in rows if r["grid"] == "retarget" and r["plan_exit"] == 0]
    switched = sum(r["switched"] is True for r in moved)
    lines += ["", f"re-targeted cases that switched to the new target: {switched} "
              f"of {len(moved)} (the others kept the first plan: refused after the last safe switch point, "
              "or out of the time budget)"]
    windows = [min(r["window_early_ms"], r["window_late_ms"]) for r in rows if r["window_early_ms"] != ""]
    if windows:
        lines += ["release windows of the planned throws (min(early, late), checked by replay.py's PyBullet "
                  f"balls): {sum(w >= 10.0 - 1e-9 for w in windows)} of {len(windows)} cover +-10 ms; "
                  f"narrowest {min(windows):.2f} ms, median {statistics.median(windows):.2f} ms"]
    publish("\n".join(lines), args.out + ".md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
