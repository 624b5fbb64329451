"""Where a model releases its throws, against the throws it was fitted on.

For a checkpoint and a dataset of its robot: the release state of
- the dataset's throws (trajectory optimisation, each at its own release time eta),
- their reconstructions (encode, decode, released at the decoded eta_hat: what TMO starts from),
- 200 samples of the model's flow per task (the planner's sampler, 5 Euler steps, seed 0),
as medians per task: the release time, the TCP's height, its horizontal reach from the base
axis, its speed and the elevation angle of its velocity; and, over the whole dataset, how far
the decoded release time is from the data's, |eta_hat - eta|. A model whose decoded release
times all sit at one value has lost the data's release modes, whatever its landings.

A plot (``--plot``): the release height against the reach for the three, one panel per task.

Run:
    python bench/release_modes.py --checkpoint checkpoints/dmmp_fr3.pt --data data/throws_fr3.pt \\
        --out results/release_modes_fr3 --plot results/fig_release_modes_fr3.png
    python bench/release_modes.py --checkpoint checkpoints/dmmp.pt --data data/throws.pt \\
        --tasks 1.5 0.1 2.0 0.3
Writes OUT.md (and prints it). Units m, s, m/s, degrees; the TCP in the robot's base frame.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import checkpoint_io  # noqa: E402
import dmmp  # noqa: E402
import throw_task as tt  # noqa: E402
import trajopt  # noqa: E402
import train_loop  # noqa: E402
from planner import Planner, PlannerConfig  # noqa: E402

from bench.common import publish  # noqa: E402

SAMPLES = 200


def geometry(q: torch.Tensor, dq: torch.Tensor, model: object) -> dict:
    """Release geometry of ``q, dq: (B, 7)`` at the TCP: each (B,)."""
    p, v = tt.release_state(q.double(), dq.double(), model)
    return {"height": p[:, 2], "reach": p[:, :2].norm(dim=-1), "speed": v.norm(dim=-1),
            "angle": torch.rad2deg(torch.atan2(v[:, 2], v[:, :2].norm(dim=-1)))}


def medians(g: dict, eta: torch.Tensor) -> str:
    cells = [f"{float(eta.median()):.2f}"]
    cells += [f"{float(g[k].median()):.2f}" for k in ("height", "reach", "speed")]
    return " | ".join(cells + [f"{float(g['angle'].median()):.0f}"])


def main(argv: list | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True, help="a throw dataset of the checkpoint's robot")
    ap.add_argument("--tasks", type=float, nargs="+", default=None, metavar="R H",
                    help="(r, h) pairs [m] of the dataset's tasks (default: its three farthest at h = 0 and "
                         "its farthest at the largest h)")
    ap.add_argument("--out", default=None, help="OUT.md (default results/release_modes_<robot>)")
    ap.add_argument("--plot", default=None, help="a PNG of release height against reach per task")
    args = ap.parse_args(argv)
    model, _ = checkpoint_io.load_checkpoint(args.checkpoint)
    data = trajopt.ThrowDataset.load(args.data)
    if data.robot != model.robot.name:
        print(f"bench/release_modes.py: {args.data} holds throws of the {data.robot}, {args.checkpoint} is "
              f"the {model.robot.name}'s", file=sys.stderr)
        return 2
    arm = model.robot.model
    r_all, h_all = data.tau[:, :2].norm(dim=-1), data.tau[:, 2]
    if args.tasks is None:
        tasks = sorted({(round(float(t[:2].norm()), 3), round(float(t[2]), 3)) for t in data.tasks})
        flat = sorted([t for t in tasks if t[1] == 0.0])[-3:]
        high = max(t[1] for t in tasks)
        tasks = flat + [max([t for t in tasks if t[1] == high])]
    else:
        if len(args.tasks) % 2:
            ap.error("--tasks takes (r, h) pairs")
        tasks = list(zip(args.tasks[::2], args.tasks[1::2]))

    ds = train_loop.dataset_states(data, model.cfg.encoder_points, "cpu")
    decoder = model.decoder
    planner = Planner(model, PlannerConfig())
    sampler = planner.sampler
    with torch.no_grad():
        z = model.encoder(ds.q, ds.eta)
        eta_hat = decoder.release_time(z)
        q_hat, dq_hat = dmmp.decode_between_rows(sampler.dense_cache, decoder, z, eta_hat)
    q_data, dq_data = trajopt.release(data.params, data.curve)
    g_data, g_hat = geometry(q_data, dq_data, arm), geometry(q_hat, dq_hat, arm)
    gap = (eta_hat - data.eta).abs()
    command = " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"Measured by `python bench/release_modes.py {command}` ({len(data)} throws of the "
             f"{data.robot}; {SAMPLES} flow samples per task, seed 0).", "",
             f"Over the dataset: |eta_hat - eta| median {float(gap.median()):.3f} s, 90 % "
             f"{float(gap.quantile(0.9)):.3f} s; eta spread (std) {float(data.eta.std()):.3f} s in the data, "
             f"{float(eta_hat.std()):.3f} s decoded.", "",
             "| (r, h) [m] | release of | n | eta [s] | height [m] | reach [m] | speed [m/s] | angle [deg] |",
             "|---|---|---|---|---|---|---|---|"]
    panels = []
    for r, h in tasks:
        rows = torch.nonzero(((r_all - r).abs() < 1e-3) & ((h_all - h).abs() < 1e-3)).flatten()
        tau = tt.task_from_polar(torch.tensor(r), torch.tensor(0.0), torch.tensor(h)).float()
        with torch.no_grad():
            zs = sampler.sample(tau, SAMPLES, torch.Generator().manual_seed(0))
            eta_s = decoder.release_time(zs)
            q_s, dq_s = dmmp.decode_between_rows(sampler.dense_cache, decoder, zs, eta_s)
        g_s = geometry(q_s, dq_s, arm)
        sub = {k: v[rows] for k, v in g_data.items()}
        sub_hat = {k: v[rows] for k, v in g_hat.items()}
        for name, g, eta, n in (("data (TO)", sub, data.eta[rows], len(rows)),
                                ("its reconstructions", sub_hat, eta_hat[rows], len(rows)),
                                ("flow samples", g_s, eta_s, SAMPLES)):
            if n:
                lines.append(f"| ({r:g}, {h:g}) | {name} | {n} | {medians(g, eta)} |")
        panels.append(((r, h), sub, sub_hat, g_s))
    publish("\n".join(lines), (args.out or os.path.join("results", f"release_modes_{data.robot}")) + ".md")
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.6), sharex=True, sharey=True,
                                 squeeze=False)
        for ax, ((r, h), sub, sub_hat, g_s) in zip(axes[0], panels):
            for g, label, style in ((sub, "data (TO)", dict(c="k", s=10)),
                                    (sub_hat, "reconstructed", dict(c="tab:orange", s=10, marker="x")),
                                    (g_s, "flow samples", dict(c="tab:blue", s=6, alpha=0.5))):
                ax.scatter(g["reach"].numpy(), g["height"].numpy(), label=label, **style)
            ax.set_title(f"r = {r:g} m, h = {h:g} m")
            ax.set_xlabel("release reach from the base axis [m]")
        axes[0][0].set_ylabel("release height [m]")
        axes[0][0].legend(fontsize=8)
        fig.suptitle(f"{os.path.basename(args.checkpoint)}: where its throws are released")
        fig.tight_layout()
        os.makedirs(os.path.dirname(args.plot) or ".", exist_ok=True)
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
