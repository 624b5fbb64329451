"""The release-tolerance lever of TMO: its weight against the windows, success and kept throws.

Each variant continues TMO from the same model (``--from``, ``checkpoints/dmmp_tmo.pt``, the
shipped model before step 4b) on the same data for ``--steps`` steps, as the pipeline's step 4b
does (``train_config.window_continuation``: the TMO run's final weights, task 100 x 300, constraints
1e4 x 300, no growth, lr 1e-4 after 100 warm-up steps), with ``TMOConfig.window_weight`` set to
the variant's value: the landing errors at eta -+ 5 and 10 ms enter the task loss at that
fraction of the task weight (``--limit``: only the offsets within 0.9 x W*(r, h) of the map).
The weight 0 variant is the control: the same continuation without the term. Each model is
then judged on the seen (and unseen) grid as ``bench/dmmp.py`` judges: 100 samples per task;
success rate of the raw samples (DMMFP + TMO); rejection sampling's kept count; the release
windows of the kept throws (share covering -+10 ms, median of min(early, late)); their landing
error at the planned instant.

Run:
    python bench/window_levers.py                          # weights 0, 1, 3; 1,500 steps each
    python bench/window_levers.py --weights 1 --limit results/window_limit_map.csv --no-baseline
    python bench/window_levers.py --weights 0 1 --steps 200 --grids seen   # a smoke run
Writes results/window_levers.md and .csv; each variant's model stays in runs/window_levers/.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench.common import publish, write_csv  # noqa: E402
from bench.dmmp import judge  # noqa: E402
import checkpoint_io  # noqa: E402
import dmmp  # noqa: E402
import planner as pl  # noqa: E402
import throw_task as tt  # noqa: E402
import train  # noqa: E402
import train_config  # noqa: E402
import trajopt  # noqa: E402


def evaluate(model: dmmp.DMMP, grids: dict, samples: int, seed: int) -> dict:
    """SR of raw samples, RS kept, windows and errors of the kept throws, per grid."""
    planner = pl.Planner(model)
    t_dense = torch.linspace(0, model.cfg.horizon, 1001)
    out = {}
    for grid, tasks in grids.items():
        parts, kept, widths, errors = [], [], [], []
        for i, tau in enumerate(tasks):
            g = torch.Generator().manual_seed(seed * 1000 + i)
            with torch.no_grad():
                z = model.flow.sample(dmmp.DMMP.condition(tau[None]).expand(samples, 2), generator=g)
            parts.append(judge(model, z, tau, t_dense))
            sel = planner.select(tau, samples, torch.Generator().manual_seed(seed * 1000 + i),
                                  exhaustive=True)
            kept.append(sel.n_kept)
            if sel.n_kept:
                widths += (planner.measure_windows(sel.z, sel.eta, tau, sel.theta).amin(1) * 1e3).tolist()
                errors += sel.error.tolist()
        sr = tt.summarise(parts)
        out[grid] = {"sr": sr["SR"], "kept_mean": statistics.mean(kept), "kept_min": min(kept),
                     "share_10ms": 100.0 * sum(w >= 10.0 - 1e-9 for w in widths) / max(1, len(widths)),
                     "window_p50_ms": statistics.median(widths) if widths else 0.0,
                     "error_p50_cm": 100.0 * statistics.median(errors) if errors else float("nan")}
    return out


def read_limit(path: str) -> tuple:
    """The (r [m], h [m], W* [s]) triples of a W* map CSV (``w_star_ms`` in ms)."""
    import csv

    with open(path) as f:
        return tuple((float(r["r"]), float(r["h"]), float(r["w_star_ms"]) / 1e3) for r in csv.DictReader(f))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="start", default=os.path.join("checkpoints", "dmmp_tmo.pt"),
                    help="the model to continue (default: the shipped model before step 4b)")
    ap.add_argument("--data", default=os.path.join("data", "throws.pt"))
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, 1.0, 3.0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--grids", nargs="+", default=["seen", "unseen"], choices=["seen", "unseen"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-baseline", action="store_true", help="skip the row of the model continued from")
    ap.add_argument("--limit", default=None, metavar="CSV",
                    help="W*(r, h) map (bench/window_limit.py's <out>_map.csv): the term only within reach")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--runs", default=os.path.join("runs", "window_levers"))
    ap.add_argument("--out", default=os.path.join("results", "window_levers"))
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    data = trajopt.ThrowDataset.load(args.data)
    all_grids = {"seen": tt.seen_tasks(torch.float32), "unseen": tt.unseen_tasks(torch.float32)}
    grids = {k: all_grids[k] for k in args.grids}
    rows = []
    variants = [] if args.no_baseline else [("shipped (no continuation)", None)]
    limit = read_limit(args.limit) if args.limit else ()
    tag = ", within W*" if limit else ""
    variants += [(f"weight {w:g}{tag}", w) for w in args.weights]
    for name, weight in variants:
        model, blob = checkpoint_io.load_checkpoint(args.start)
        seconds = 0.0
        if weight is not None:
            out_dir = os.path.join(args.runs, f"w{weight:g}_s{args.steps}" + ("_limit" if limit else ""))
            final = os.path.join(out_dir, "final.pt")
            if os.path.exists(final):  # resumable: a finished variant is loaded, not rerun
                model, _ = checkpoint_io.load_checkpoint(final)
            else:
                os.makedirs(out_dir, exist_ok=True)
                start = time.perf_counter()
                cfg = train_config.window_continuation(train.TMOConfig(), args.steps, weight, limit)
                model.train()
                # step 4b of the pipeline, with its seed (train.run_pipeline seeds stage k with seed + k)
                train.trajectory_manifold_optimisation(model, data, cfg, out_dir, seed=args.seed + 3,
                                                       stage="window")
                seconds = time.perf_counter() - start
                extra = {**blob.get("extra", {}), "window": dataclasses.asdict(cfg),
                         "window_seconds": seconds, "continued_from": args.start}
                checkpoint_io.save_checkpoint(final, model, stage="window", extra=extra)
        model.eval()
        res = evaluate(model, grids, args.samples, args.seed)
        for grid, r in res.items():
            rows.append({"variant": name, "grid": grid, "steps": 0 if weight is None else args.steps,
                         "train_s": round(seconds), **{k: round(v, 3) for k, v in r.items()}})
        for g, r in res.items():
            print(f"{name}, {g}: SR {r['sr']:.1f} %, kept {r['kept_mean']:.1f} (min {r['kept_min']}), "
                  f"+-10 ms {r['share_10ms']:.1f} %, window p50 {r['window_p50_ms']:.2f} ms", flush=True)
    write_csv(rows, args.out + ".csv")
    cmd = " ".join(["python bench/window_levers.py"] + list(sys.argv[1:] if argv is None else argv))
    lines = [f"Measured by `{cmd}` (TMO continued from {args.start}, {args.steps} steps per variant; "
             f"{args.samples} samples per task).", "",
             "| variant | grid | SR (TMO samples) | RS kept mean / min | kept covering +-10 ms "
             "| median window | median error at eta |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['grid']} | {r['sr']:.1f} % | {r['kept_mean']:.1f} / "
                     f"{r['kept_min']} | {r['share_10ms']:.1f} % | {r['window_p50_ms']:.2f} ms | "
                     f"{r['error_p50_cm']:.2f} cm |")
    publish("\n".join(lines), args.out + ".md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
