"""The physical limit of the release window, W*(r, h): the widest window trajectory optimisation reaches.

For each of 12 tasks spanning the task space (r in {1.1, 1.4, 1.7, 2.0} m x h in {0, 0.15,
0.3} m, the four corners included), batched Adam (``trajopt.adam``, eq. (2)'s curve, every
margined constraint row) runs from ``--seeds`` initialisations per formulation:

- ``plain``: the collection's own problem (stops at the first valid throw), the baseline;
- ``w5-10``: J plus the squared landing errors at eta -+ 5 and 10 ms (weight 1), 1,500 iterations;
- ``w5-20``: the same at -+ 5, 10, 15 and 20 ms (weight 3), 1,500 iterations;
- ``w10-20-late``: -+ 10 and 20 ms (weight 10), with the initial release spread over 1.5-3.5 s.

Every valid throw (the dense 1,001-point check of the collection) is measured: its window
(``ballistics.release_window``'s definition with the planner's margin, on the float64 curve,
0.25 ms steps, searched to 50 ms). W*(r, h) is the widest min(early, late) over all of them. The
binding limit of the widest throw is the constraint category nearest its bound over the throw.

With ``--compare CKPT`` it runs no optimisation: it reads the map (``<out>_map.csv``) and
measures a model against it on the same 12 tasks (100 samples each, the kept throws' windows by
``Planner.measure_windows``): where W* >= 10 ms the target is >= 95 % of kept throws covering
-+10 ms; elsewhere the median kept window within 1 ms of W*.

Run:
    python bench/window_limit.py                 # 12 tasks x 20 seeds x 4 formulations (~20 min on 2 cores)
    python bench/window_limit.py --seeds 4 --iters 300   # a smoke run
    python bench/window_limit.py --compare checkpoints/dmmp.pt   # a model against the map
Writes results/window_limit.md, results/window_limit.csv and results/fig_window_limit.png
(``--compare``: results/window_vs_limit.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench.common import publish, write_csv  # noqa: E402
import ballistics  # noqa: E402
import planner as pl  # noqa: E402
import robot  # noqa: E402
import robots  # noqa: E402
import spec  # noqa: E402
import throw_task as tt  # noqa: E402
import trajopt  # noqa: E402

R_GRID = (1.1, 1.4, 1.7, 2.0)
H_GRID = (0.0, 0.15, 0.3)


def r_grid(desc: robot.RobotDescription) -> tuple:
    """The distances [m] of the map: :data:`R_GRID`, or for a robot whose task space ends at a reach edge,
    (r_min, the middle, the edge's nearest point), so that every task of the full (r, h) grid is one
    the robot can throw; farther targets read the map at its last r (``ballistics.window_limit_at``
    clamps)."""
    space = desc.task_space
    if not space.edge:
        return R_GRID
    edge = min(r for _, r in space.edge)
    return (space.r_min, round(0.5 * (space.r_min + edge), 3), edge)
FIELDS = ("q0", "qT", "w", "eta")  # of trajopt.CurveParams


def formulations(iters: int) -> dict:
    """name -> (AdamConfig, initial release time per seed: callable k -> eta [s])."""
    base = trajopt.AdamConfig(compiled=False)
    return {
        "plain": (base, lambda k: 2.0),
        "w5-10": (dataclasses.replace(base, max_iters=iters, window_offsets=(0.005, 0.010), window_weight=1.0,
                                      stop_when_valid=False), lambda k: 2.0),
        "w5-20": (dataclasses.replace(base, max_iters=iters, window_offsets=(0.005, 0.010, 0.015, 0.020),
                                      window_weight=3.0, stop_when_valid=False), lambda k: 2.0),
        "w10-20-late": (dataclasses.replace(base, max_iters=iters, window_offsets=(0.010, 0.020),
                                            window_weight=10.0, stop_when_valid=False),
                        lambda k: 1.5 + 2.0 * (k % 5) / 4),
    }


def curve_windows(params: trajopt.CurveParams, tau: torch.Tensor, margin: float, model: robot.ArmModel,
                  cap: float = 0.05, step: float = 2.5e-4) -> torch.Tensor:
    """(P, 2) [s] early, late of curves ``params`` (P problems) for targets ``tau: (P, 3)``, float64."""
    n = int(round(cap / step))
    off = torch.arange(-n, n + 1, dtype=torch.float64) * step
    p64 = trajopt.CurveParams(*(x.double() for x in (params.q0, params.qT, params.w, params.eta)))
    st = trajopt.evaluate(p64, p64.eta[:, None] + off)
    err, crosses = tt.task_error(st.q, st.dq, tau.double()[:, None, :].expand(-1, off.numel(), 3), model,
                                 task_space=None)
    return ballistics.grid_window(crosses & (err < spec.SUCCESS_TOLERANCE - margin), step)


def binding(params: trajopt.CurveParams, tau: torch.Tensor, desc: robot.RobotDescription) -> str:
    """The constraint category nearest its (margined) bound over one curve (P = 1), and its value."""
    t = trajopt.dense_times(1001, dtype=torch.float64)
    p64 = trajopt.CurveParams(*(x.double() for x in (params.q0, params.qT, params.w, params.eta)))
    st = trajopt.evaluate(p64, t)
    limits = tt.solver_limits(desc)
    worst = tt.category_worst(tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, limits, desc.model), limits)
    worst = worst.amax(1)[0]  # (categories,)
    k = int(torch.argmax(worst))
    return f"{tt.row_layout(limits).categories[k]} ({float(worst[k]):+.3f})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--iters", type=int, default=1500, help="iterations of the window formulations")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed-model", type=int, default=0, help="sampling seed of --compare")
    ap.add_argument("--out", default=None, help="default results/window_limit[_<robot>]")
    ap.add_argument("--robot", default="panda", choices=tuple(robots.DESCRIPTIONS),
                    help="whose limits (the FR3's map: --robot fr3, into results/window_limit_fr3*)")
    ap.add_argument("--compare", default=None, metavar="CKPT", help="measure this model against the map")
    args = ap.parse_args(argv)
    suffix = "" if args.robot == "panda" else f"_{args.robot}"
    args.out = args.out or os.path.join("results", "window_limit" + suffix)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.compare:
        return compare(args.compare, args.out, args.seed_model, argv)
    margin = pl.PlannerConfig().window_margin
    desc = robots.get(args.robot)
    tasks = [(r, h) for r in r_grid(desc) for h in H_GRID]
    tau = torch.stack([tt.task_from_polar(torch.tensor(r), torch.tensor(0.0), torch.tensor(h))
                       for r, h in tasks])
    P = len(tasks) * args.seeds
    tau_all = tau.repeat_interleave(args.seeds, 0).float()
    # task -> (W*, (early, late), formulation, the curve)
    best = {i: (0.0, None, "", None) for i in range(len(tasks))}
    rows = []
    for name, (cfg, eta0) in formulations(args.iters).items():
        start = time.perf_counter()
        init = [trajopt.initial_params(1, 1000 * i + k, tt.solver_limits(desc), eta=eta0(k))
                for i in range(len(tasks)) for k in range(args.seeds)]
        init = trajopt.CurveParams(*(torch.cat([getattr(x, f) for x in init]) for f in FIELDS))
        res = trajopt.adam(tau_all, init, desc, cfg)
        w = curve_windows(res.params, tau_all, margin, desc.model)  # (P, 2)
        for i in range(len(tasks)):
            sl = slice(i * args.seeds, (i + 1) * args.seeds)
            ok = res.converged[sl]
            widths = w[sl].amin(1)[ok]
            top = float(widths.max()) if ok.any() else 0.0
            rows.append({"formulation": name, "r": tasks[i][0], "h": tasks[i][1], "valid": int(ok.sum()),
                         "seeds": args.seeds, "window_max_ms": round(1e3 * top, 2),
                         "window_p50_ms": round(1e3 * float(widths.median()), 2) if ok.any() else ""})
            if ok.any() and top > best[i][0]:
                j = sl.start + int(torch.nonzero(ok)[int(torch.argmax(widths))])
                one = trajopt.CurveParams(*(getattr(res.params, f)[j:j + 1] for f in FIELDS))
                best[i] = (top, tuple(float(x) for x in w[j]), name, one)
        seconds = time.perf_counter() - start
        print(f"{name}: {int(res.converged.sum())}/{P} valid in {seconds:.0f} s", flush=True)
    table = ["| r [m] | h [m] | W* [ms] | early / late [ms] | formulation | binding limit (worst row) |",
             "|---|---|---|---|---|---|"]
    summary = []
    for i, (r, h) in enumerate(tasks):
        W, sides, name, one = best[i]
        bind = binding(one, tau[i:i + 1], desc) if one is not None else "-"
        sides_text = f"{1e3 * sides[0]:.2f} / {1e3 * sides[1]:.2f}" if sides else "-"
        table.append(f"| {r} | {h} | {1e3 * W:.2f} | {sides_text} | {name or '-'} | {bind} |")
        summary.append({"r": r, "h": h, "w_star_ms": round(1e3 * W, 2), "formulation": name, "binding": bind})
    write_csv(rows, args.out + ".csv")
    write_csv(summary, args.out + "_map.csv")
    cmd = " ".join(["python bench/window_limit.py"] + list(sys.argv[1:] if argv is None else argv))
    text = (f"Measured by `{cmd}` ({args.seeds} seeds per task and formulation; windows with the planner's "
            f"margin of {100 * margin:.1f} cm, 0.25 ms steps, searched to 50 ms).\n\n" + "\n".join(table))
    publish(text, args.out + ".md")
    figure(summary, args.out.replace("window_limit", "fig_window_limit") + ".png")
    return 0


def compare(checkpoint: str, out: str, seed: int, argv) -> int:
    """A model's kept windows on the map's tasks against W* (module docstring)."""
    import csv
    import statistics

    import checkpoint_io

    with open(out + "_map.csv") as f:
        limit = list(csv.DictReader(f))
    model, _ = checkpoint_io.load_checkpoint(checkpoint)
    planner = pl.Planner(model)
    cmd = " ".join(["python bench/window_limit.py"] + list(sys.argv[1:] if argv is None else argv))
    margin = 100 * planner.config.window_margin
    lines = [f"Measured by `{cmd}` (100 samples per task, the kept throws' windows, margin {margin:.1f} cm, "
             "0.5 ms steps, searched to 25 ms).", "",
             "| r [m] | h [m] | W* [ms] | kept | covering +-10 ms | median kept window [ms] | target | met |",
             "|---|---|---|---|---|---|---|---|"]
    met = 0
    for i, row in enumerate(limit):
        r, h, w_star = float(row["r"]), float(row["h"]), float(row["w_star_ms"])
        tau = tt.task_from_polar(torch.tensor(r), torch.tensor(0.0), torch.tensor(h)).float()
        sel = planner.select(tau, 100, torch.Generator().manual_seed(seed * 1000 + i), exhaustive=True)
        w = []
        if sel.n_kept:
            w = (planner.measure_windows(sel.z, sel.eta, tau, sel.theta).amin(1) * 1e3).tolist()
        share = 100.0 * sum(x >= 10.0 - 1e-9 for x in w) / max(1, len(w))
        med = statistics.median(w) if w else 0.0
        if w_star >= 10.0:
            target, ok = ">= 95 % cover +-10 ms", share >= 95.0
        else:
            target, ok = f"median within 1 ms of {w_star:.2f}", abs(med - w_star) <= 1.0
        met += ok
        lines.append(f"| {r} | {h} | {w_star:.2f} | {len(w)} | {share:.1f} % | {med:.2f} | {target} | "
                     f"{'yes' if ok else 'no'} |")
    lines += ["", f"{met} of {len(limit)} tasks meet their target ({checkpoint})."]
    publish("\n".join(lines), out.replace("window_limit", "window_vs_limit") + ".md")
    return 0


def figure(summary: list, path: str) -> None:
    """W*(r, h) as coloured squares over the task space, each labelled with its value [ms]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    r = [s["r"] for s in summary]
    h = [s["h"] for s in summary]
    w = [s["w_star_ms"] for s in summary]
    sc = ax.scatter(r, h, c=w, s=900, marker="s", cmap="viridis", vmin=0, vmax=max(20.0, max(w)))
    for x, y, v in zip(r, h, w):
        ax.annotate(f"{v:.1f}", (x, y), ha="center", va="center", color="w" if v < 12 else "k", fontsize=9)
    fig.colorbar(sc, ax=ax, label="W* = widest min(early, late) [ms]")
    ax.set_xlabel("box distance r [m]")
    ax.set_ylabel("box height h [m]")
    ax.set_xlim(0.95, 2.15)
    ax.set_ylim(-0.08, 0.38)
    ax.set_title("Widest release window trajectory optimisation reaches")
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    raise SystemExit(main())
