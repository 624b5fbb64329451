"""DMMP on the seen and unseen task grids: the DMMFP, DMMFP + TMO and DMMFP + TMO + RS rows.

For every task it samples 100 latents, decodes them, and judges each throw on a dense grid
(1,001 points over [0, T]) against the nominal limits: success (landing error < 4 cm, the
ball coming down through the target height) and the per-category satisfaction of Table I.
The RS row judges the samples that rejection sampling kept (100 check points and the 1 kHz
samples about each release, margined limits), and counts how many it kept. It also times a
whole planning call (sample 100, decode, check, verify the chosen one densely) beside one
batched-Adam optimisation of the same task, in the same process.

Run:
    python bench/dmmp.py                                   # checkpoints/dmmp.pt (+ the pre-TMO one)
    python bench/dmmp.py --checkpoint runs/dmmp_quick/tmo.pt --before-tmo runs/dmmp_quick/flow.pt
    python bench/dmmp.py --robot fr3                       # checkpoints/dmmp_fr3.pt -> results/dmmp_fr3.md

``--draws K`` pools K draws per task in the DMMFP and DMMFP + TMO rows (the sampling seed alone moves
one draw's SR by up to 0.6 points at 99 %) and lists each draw's SR.

The grids are the paper's, cut to the robot's task space (``RobotDescription.task_space``: the
FR3's ends at its reach edge); a task where rejection sampling keeps nothing counts in the kept
minimum as 0. The RS row judges what rejection sampling keeps (``Planner.select``); the shipped
path is the throw ``Planner.plan`` returns (``Selection.throw``, one per task after its float64
1 kHz check), judged the same way, and a task with no feasible plan counts as a failed task.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import checkpoint_io  # noqa: E402

from planner import Planner, PlannerConfig  # noqa: E402

import dmmp  # noqa: E402
import robot  # noqa: E402
from bench.common import load_average, load_note, write_csv  # noqa: E402
import throw_task as tt  # noqa: E402
import trajopt  # noqa: E402


def judge(model: dmmp.DMMP, z: torch.Tensor, tau: torch.Tensor, t_dense: torch.Tensor) -> tt.ThrowMetrics:
    """Table I judgement (``throw_task.throw_metrics``) of decoded throws ``z: (B, m)`` for ``tau: (3,)``."""
    with torch.no_grad():
        d = model.decoder(z, t_dense)
        rel = model.decoder.at_times(z, d.eta[:, None])
        return tt.throw_metrics(d.q, d.dq, d.ddq, d.dddq, rel.q[:, 0], rel.dq[:, 0], tau, model.robot.limits,
                                model.robot.model)


def _where(tau: torch.Tensor) -> str:
    r, _, h = (float(x) for x in tt.polar_from_task(tau))
    return f"({r:.2f}, {h:.2f})"


def adam_time(tau: torch.Tensor, desc: robot.RobotDescription) -> float:
    """Wall time [s] of one batched-Adam optimisation of ``tau`` for ``desc`` until its first valid throw."""
    start = time.perf_counter()
    for seed in range(20):
        res = trajopt.adam(tau.reshape(1, 3).float(), trajopt.initial_params(1, seed, tt.solver_limits(desc)),
                           desc, trajopt.AdamConfig(max_iters=3000))
        if bool(res.converged[0]):
            break
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="panda", choices=("panda", "fr3"),
                    help="whose shipped model the defaults name (checkpoints/dmmp[_<robot>].pt)")
    ap.add_argument("--checkpoint", default=None, help="default checkpoints/dmmp[_<robot>].pt")
    ap.add_argument("--before-tmo", default=None,
                    help="the checkpoint after the flow stage, for the DMMFP row ('' to skip; default "
                         "checkpoints/dmmp[_<robot>]_flow.pt)")
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--draws", type=int, default=1,
                    help="the DMMFP and DMMFP + TMO rows pool this many draws of --samples latents per task, "
                         "seeded --seed, --seed + 1, ...; each draw's SR is listed beside the pool's "
                         "(default 1: one draw, as the RS row)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the rejection check")
    ap.add_argument("--temperature", type=float, default=1.0,
                    help="flow sampling temperature of the RS planner (1: the paper's sampler)")
    ap.add_argument("--flow-steps", type=int, default=PlannerConfig.flow_steps,
                    help="Euler steps of the latent ODE, every row (10: the paper's ds = 0.1)")
    ap.add_argument("--out", default=None, help="default results/dmmp[_<robot>].md")
    ap.add_argument("--no-adam", action="store_true",
                    help="skip the Adam TO timing of the first and last seen task (the ratio line)")
    args = ap.parse_args(argv)
    if args.draws < 1 or args.samples < 1:
        ap.error(f"--draws and --samples must be at least 1, got {args.draws} and {args.samples}")
    suffix = "" if args.robot == "panda" else f"_{args.robot}"
    args.checkpoint = args.checkpoint or os.path.join("checkpoints", f"dmmp{suffix}.pt")
    if args.before_tmo is None:
        args.before_tmo = os.path.join("checkpoints", f"dmmp{suffix}_flow.pt")
    args.out = args.out or os.path.join("results", f"dmmp{suffix}.md")
    load0 = load_average()
    print(f"bench/dmmp.py: load average {load0:.2f} at the start", flush=True)

    model, _ = checkpoint_io.load_checkpoint(args.checkpoint)
    rows_of = {"DMMFP + TMO": model}
    if args.before_tmo and os.path.exists(args.before_tmo):
        rows_of = {"DMMFP": checkpoint_io.load_checkpoint(args.before_tmo)[0], **rows_of}
    t_dense = torch.linspace(0, model.cfg.horizon, 1001)
    space = model.robot.task_space
    grids = {"seen": tt.seen_tasks(torch.float32, space), "unseen": tt.unseen_tasks(torch.float32, space)}
    n_seen, n_unseen = len(grids["seen"]), len(grids["unseen"])
    print(f"bench/dmmp.py: the {model.robot.name}'s model, {n_seen} seen and {n_unseen} unseen tasks inside "
          "its task space", flush=True)
    table, kept_all, plan_ms, adam_s, windows, per_task, shipped = {}, {}, [], [], {}, [], {}
    per_draw = {}  # (row, grid) -> the SR [%] of each draw
    try:
        config = PlannerConfig(compiled=args.compile, temperature=args.temperature,
                               flow_steps=args.flow_steps)
    except ValueError as exc:
        raise SystemExit(f"bench/dmmp.py: {exc}") from None
    planner = Planner(model, config)
    planner.select(grids["seen"][0], args.samples, torch.Generator().manual_seed(0))  # warm-up (and compile)
    for grid, tasks in grids.items():
        for name, m in rows_of.items():
            parts = []
            for d in range(args.draws):  # draw d of task i is seeded (seed + d) * 1000 + i
                drawn = []
                for i, tau in enumerate(tasks):
                    g = torch.Generator().manual_seed((args.seed + d) * 1000 + i)
                    with torch.no_grad():
                        z = m.flow.sample(dmmp.DMMP.condition(tau[None]).expand(args.samples, 2), generator=g,
                                          d_nu=1.0 / args.flow_steps)
                    drawn.append(judge(m, z, tau, t_dense))
                per_draw.setdefault((name, grid), []).append(tt.summarise(drawn)["SR"])
                parts += drawn
            table[(name, grid)] = tt.summarise(parts)
        parts, kept, widths = [], [], []
        ok, failures = 0, []  # the shipped path, below
        for i, tau in enumerate(tasks):
            plan = planner.select(tau, args.samples, torch.Generator().manual_seed(args.seed * 1000 + i),
                                  exhaustive=True)
            plan_ms.append(plan.ms["total"])
            kept.append(plan.n_kept)
            if plan.n_kept:
                parts.append(judge(model, plan.z, tau, t_dense))
                w = planner.measure_windows(plan.z, plan.eta, tau, plan.theta).amin(1) * 1e3  # (K,) [ms]
                widths += w.tolist()
                r, _, h = (float(x) for x in tt.polar_from_task(tau))
                per_task.append({"grid": grid, "r": round(r, 4), "h": round(h, 4), "kept": plan.n_kept,
                                 "window_p50_ms": round(float(w.median()), 2),
                                 "share_10ms": round(float((w >= 10.0 - 1e-9).double().mean()), 4)})
            # The shipped path: select's throw is what Planner.plan returns from rest (its float64
            # 1 kHz check included), judged like the rows above; a task with no feasible plan fails.
            if plan.throw is None:
                failures.append(f"{_where(tau)}: {plan.reason}")
                continue
            m = judge(model, plan.z[plan.chosen:plan.chosen + 1], tau, t_dense)
            if bool(m.success[0]):
                ok += 1
            else:
                failures.append(f"{_where(tau)}: its throw misses (error {float(m.error[0]):.3f} m)")
        windows[grid] = widths
        table[("DMMFP + TMO + RS", grid)] = tt.summarise(parts)
        kept_all[grid] = kept
        shipped[grid] = (ok, len(tasks), failures)
        print(f"{grid}: kept per task min {min(kept)}, mean {statistics.mean(kept):.1f} of {args.samples}",
              flush=True)
    for tau in () if args.no_adam else (grids["seen"][0], grids["seen"][-1]):
        adam_s.append(adam_time(tau, model.robot))

    cols = ["SR", "Error"] + list(tt.row_layout(model.robot.limits).categories)
    lines = ["| method | grid | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for (name, grid), r in table.items():
        if r["n"]:
            lines.append(f"| {name} | {grid} | " + " | ".join(
                f"{r[c]:.3f}" if c == "Error" else f"{r[c]:.1f}" for c in cols) + " |")
    lines += ["", "Release windows of the kept throws (DMMFP + TMO + RS; min(early, late) of each, on its "
              f"own trajectory, float64, 0.5 ms steps, margin {planner.config.window_margin * 100:.1f} cm, "
              "searched to 25 ms):", "", "| grid | kept throws | covering +-10 ms | median window |",
              "|---|---|---|---|"]
    for grid, w in windows.items():
        if w:
            share = 100.0 * sum(x >= 10.0 - 1e-9 for x in w) / len(w)
            lines.append(f"| {grid} | {len(w)} | {share:.1f} % | {statistics.median(w):.2f} ms |")
    write_csv(per_task, os.path.splitext(args.out)[0] + "_windows.csv")
    med = statistics.median(plan_ms)
    kept_text = "; ".join(f"{g} min {min(k)} mean {statistics.mean(k):.1f}, {sum(x == 0 for x in k)} of "
                          f"{len(k)} tasks with none kept" for g, k in kept_all.items())
    shipped_text = "; ".join(
        f"{g} {ok} of {n} tasks ({100.0 * ok / n:.1f} %)" + (f" (failed: {'; '.join(f)})" if f else "")
        for g, (ok, n, f) in shipped.items())
    summary = []
    if args.draws > 1:
        summary += ["", f"The DMMFP and DMMFP + TMO rows pool {args.draws} draws of {args.samples} latents "
                    f"per task (seeds {args.seed}..{args.seed + args.draws - 1}); the RS rows are one draw "
                    f"(seed {args.seed}). SR per draw:"]
        for (name, grid), srs in per_draw.items():
            n, p = table[(name, grid)]["n"], table[(name, grid)]["SR"] / 100.0
            se = 100.0 * (p * (1.0 - p) / n) ** 0.5
            summary.append(f"- {name}, {grid}: " + ", ".join(f"{x:.2f}" for x in srs)
                           + f" %; pooled {100.0 * p:.2f} % of {n} (binomial standard error {se:.2f} points; "
                           f"draws {min(srs):.2f}-{max(srs):.2f})")
    summary += [
        "", f"RS on the shipped path (Planner.plan, one throw per task, a task without a feasible plan a "
        f"failure): {shipped_text}",
        "", f"RS kept per task: {kept_text} (of {args.samples})",
        f"planning time (sample {args.samples}, decode, check, verify): median {med:.1f} ms over "
        f"{len(plan_ms)} calls; " + ("one Adam TO of the same tasks: "
                                     f"{', '.join(f'{s:.2f} s' for s in adam_s)}; "
                                     f"ratio {statistics.mean(adam_s) * 1e3 / med:.0f}x" if adam_s
                                     else "the Adam TO not timed (--no-adam)"),
        load_note(load0, load_average()),
    ]
    text = "\n".join(lines + summary)
    print(text)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        cmd = " ".join(["python bench/dmmp.py"] + list(sys.argv[1:] if argv is None else argv))
        f.write(f"Measured by `{cmd}`\n\n{text}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
