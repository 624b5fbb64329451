"""What limits the autoencoder's precision? Each lever fitted on the same data, side by side.

Every variant fits the DMMP autoencoder (step 2 only: ``train.fit_manifold``) on the shipped
dataset less a held-out tenth (throws whose run index ends in 9), then autoencodes every 5th
training throw and every held-out throw: encode, decode, release at the decoded release time,
and measure where the ball lands against the throw's target (``dmmp.Decoder.landing_error``).
The dataset's own throws land within 1 cm of their targets, so this is the precision of the
manifold alone, before any flow or TMO.

Levers (``--variants``, names below): fit steps, width and depth, latent size, the weight of
eq. (3) away from the release (``recon_floor``), and a loss on the landing error of the
reconstruction (``FitConfig.release_weight``).

Run:
    python bench/recon_levers.py                      # every variant at 15,000 fit steps, ~2 h here
    OMP_NUM_THREADS=1 python bench/recon_levers.py --variants base release100 --out results/recon_levers_a &
    OMP_NUM_THREADS=1 python bench/recon_levers.py --variants wide512 latent16 --out results/recon_levers_b
    # (two 1-thread processes use 2 cores better than one 2-thread process: 12-20 steps/s each)
Resumable: finished variants are read back from the CSV; a variant in progress resumes from
its partial checkpoint. Writes results/recon_levers.{csv,md} (and prints the table).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import dmmp  # noqa: E402
import robots  # noqa: E402
from bench.common import publish  # noqa: E402
from bench.table1 import autoencoded_landing, landing_summary  # noqa: E402
import train  # noqa: E402
import trajopt  # noqa: E402

# name -> (DMMPConfig overrides, FitConfig overrides, fit-steps multiplier). Every variant names
# its landing loss and clip, so that a row means the same whatever FitConfig's defaults are:
# eq. (3) alone (``EQ3``) for the levers measured against it, and the default preset's fit.
EQ3 = {"release_weight": 0.0, "grad_clip": 0.0}
VARIANTS = {
    "base": ({}, EQ3, 1),
    "steps2x": ({}, EQ3, 2),
    "release100": ({}, {**EQ3, "release_weight": 100.0}, 1),
    "release1000": ({}, {**EQ3, "release_weight": 1000.0}, 1),
    "release100_clip": ({}, {"release_weight": 100.0, "grad_clip": 1.0}, 1),
    "floor0.02": ({}, {**EQ3, "recon_floor": 0.02}, 1),
    "wide512": ({"width": 512}, EQ3, 1),
    "deep6": ({"depth": 6}, EQ3, 1),
    "latent16": ({"latent_dim": 16}, EQ3, 1),
    "latent64": ({"latent_dim": 64}, EQ3, 1),
}
FIELDS = ["variant", "fit_steps", "seconds", "train_median_m", "train_within_4cm", "train_within_1cm",
          "held_median_m", "held_within_4cm", "held_within_1cm"]


def split(data: trajopt.ThrowDataset, every: int = 10) -> tuple[torch.Tensor, torch.Tensor]:
    """Row indices (training, held out): a throw is held out when its run index is every-1 mod every."""
    held = data.run_index % every == every - 1
    return torch.nonzero(~held).flatten(), torch.nonzero(held).flatten()


def run_variant(name: str, steps: int, data, train_rows, held_rows, work: str, log) -> dict:
    model_over, fit_over, mult = VARIANTS[name]
    torch.manual_seed(0)
    model = dmmp.DMMP(dataclasses.replace(dmmp.DMMPConfig(), **model_over), robots.get(data.robot))
    cfg = dataclasses.replace(train.FitConfig(), steps=steps * mult, **fit_over)
    out = os.path.join(work, name)
    os.makedirs(out, exist_ok=True)
    t0 = time.perf_counter()
    train.fit_manifold(model, data.rows(train_rows), cfg, out, log=log, seed=0)
    seconds = time.perf_counter() - t0
    model.eval()
    tr = landing_summary(autoencoded_landing(model, data.rows(train_rows[::5])))
    he = landing_summary(autoencoded_landing(model, data.rows(held_rows)))
    return dict(zip(FIELDS, [name, cfg.steps, round(seconds), *tr, *he]))


def table(rows: list[dict], cmd: str) -> str:
    lines = [f"Measured by `python bench/recon_levers.py {cmd}` (DMMP autoencoder, step 2 only; every "
             "5th training throw and the held-out tenth, autoencoded and released at the decoded eta)", "",
             "| variant | fit steps | fit time [s] | train median [cm] | train < 4 cm | train < 1 cm | "
             "held-out median [cm] | held-out < 4 cm | held-out < 1 cm |", "|" + "---|" * 9]
    for r in rows:
        cells = [r["variant"], r["fit_steps"], r["seconds"]]
        for part in ("train", "held"):
            cells += [f"{100 * float(r[f'{part}_median_m']):.2f}",
                      f"{100 * float(r[f'{part}_within_4cm']):.1f} %",
                      f"{100 * float(r[f'{part}_within_1cm']):.1f} %"]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=15000, help="fit steps of a x1 variant")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--work", default=os.path.join(ROOT, "runs", "recon_levers"))
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "recon_levers"))
    args = ap.parse_args(argv)
    data = trajopt.ThrowDataset.load(os.path.join(ROOT, "data", "throws.pt"))
    train_rows, held_rows = split(data)
    csv_path = f"{args.out}.csv"
    done = {}
    if os.path.exists(csv_path):
        with open(csv_path) as f:
            done = {(r["variant"], int(r["fit_steps"])): r for r in csv.DictReader(f)}
    rows = []
    for name in args.variants:
        key = (name, args.steps * VARIANTS[name][2])
        if key in done:
            print(f"{name}: measured before", flush=True)
            rows.append(done[key])
            continue
        print(f"{name}: fitting {key[1]} steps on {len(train_rows)} throws ({len(held_rows)} held out)",
              flush=True)
        row = run_variant(name, args.steps, data, train_rows, held_rows,
                          os.path.join(args.work, f"{name}_{key[1]}"), print)
        rows.append(row)
        done[key] = row
        with open(csv_path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            w.writeheader()
            w.writerows(done.values())
        print(table(rows, " ".join(argv if argv is not None else sys.argv[1:])), flush=True)
    publish(table(rows, " ".join(argv if argv is not None else sys.argv[1:])), f"{args.out}.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
