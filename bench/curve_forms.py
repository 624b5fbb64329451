"""Should the data curve be C2? The paper's eq. (2) against the C2 variant, with numbers.

Measures:
- the shipped dataset's end states (eq. (2): zero velocity, an acceleration step at both ends);
- batched Adam (``trajopt.adam``, the collection settings) on a few seen tasks with each curve
  form: throws found per run, median iterations and wall time per task;
- the shipped model's autoencoded training throws: the decoder is at rest at both ends by
  construction, so its error against eq. (2)'s end acceleration sits in the 0.5 s end
  windows; that error and the one elsewhere, and the landing error of the reconstruction.

Run:
    python bench/curve_forms.py                 # 4 tasks x 64 runs per form, about 2 min
Writes results/curve_forms.md (and prints it).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import checkpoint_io  # noqa: E402

from bench.common import publish  # noqa: E402
import robots  # noqa: E402
import throw_task as tt  # noqa: E402
import train  # noqa: E402
import trajopt  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, nargs="+", default=[0, 13, 26, 39], help="seen-task indices")
    ap.add_argument("--runs", type=int, default=64)
    ap.add_argument("--checkpoint", default=os.path.join("checkpoints", "dmmp.pt"))
    ap.add_argument("--out", default=os.path.join("results", "curve_forms.md"))
    args = ap.parse_args(argv)
    data = trajopt.ThrowDataset.load(os.path.join(ROOT, "data", "throws.pt"))
    ends = trajopt.evaluate(data.params, torch.tensor([0.0, data.curve.horizon]), data.curve)
    a_end = ends.ddq.abs().amax(-1).flatten()
    cmd = " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"Measured by `python bench/curve_forms.py {cmd}`",
             "", f"Shipped dataset (eq. (2), {len(data)} throws): largest joint speed at t = 0 and T "
             f"{float(ends.dq.abs().max()):.1e} rad/s; largest joint acceleration there median "
             f"{float(a_end.median()):.2f}, max {float(a_end.max()):.2f} rad/s^2.", "",
             "| curve | tasks | throws found / runs | median iterations | wall time per task [s] |",
             "|---|---|---|---|---|"]
    tasks = tt.seen_tasks(torch.float32)
    for form in trajopt.CURVE_FORMS:
        curve = trajopt.CurveConfig(form=form)
        found, iters, secs = 0, [], []
        for i in args.tasks:
            cfg = trajopt.AdamConfig(max_iters=1500, compiled=False, seed=i)
            t0 = time.perf_counter()
            desc = robots.get(data.robot)
            init = trajopt.initial_params(args.runs, i, tt.solver_limits(desc), config=curve)
            res = trajopt.adam(tasks[i].expand(args.runs, 3), init, desc, cfg, curve=curve)
            secs.append(time.perf_counter() - t0)
            found += int(res.converged.sum())
            iters += res.iterations[res.converged].tolist()
            print(f"{form} task {i}: {int(res.converged.sum())}/{args.runs} in {secs[-1]:.1f} s", flush=True)
        med = statistics.median(iters) if iters else float("nan")
        lines.append(f"| {form} | {len(args.tasks)} | {found} / {len(args.tasks) * args.runs} | {med:.0f} | "
                     f"{statistics.median(secs):.1f} |")
    model, _ = checkpoint_io.load_checkpoint(args.checkpoint)
    ds = train.dataset_states(data, model.cfg.encoder_points, "cpu")
    every = torch.arange(0, len(data), 5)
    t = torch.linspace(0.0, model.cfg.horizon, 1001)
    with torch.no_grad():
        z = model.encoder(ds.q[every], ds.eta[every])
        d = model.decoder(z, t, order=2)
        st = trajopt.evaluate(data.params[every], t, data.curve)
        err, crosses = model.decoder.landing_error(z, d.eta, data.tau[every], model.robot.model)
    window = model.cfg.rest_window
    inside = (t < window) | (t > model.cfg.horizon - window)
    dd = (d.ddq - st.ddq).abs().amax(-1)  # (N, 1001)
    dv = (d.dq - st.dq).abs().amax(-1)
    lines += ["", f"Shipped model ({args.checkpoint}) on every 5th training throw ({len(every)}), decoded "
              "and released at its decoded release time:",
              "", "| | in the 0.5 s end windows | elsewhere |", "|---|---|---|",
              f"| joint acceleration error, median / max [rad/s^2] | {float(dd[:, inside].median()):.3f} / "
              f"{float(dd[:, inside].max()):.2f} | {float(dd[:, ~inside].median()):.3f} / "
              f"{float(dd[:, ~inside].max()):.2f} |",
              f"| joint velocity error, median / max [rad/s] | {float(dv[:, inside].median()):.4f} / "
              f"{float(dv[:, inside].max()):.3f} | {float(dv[:, ~inside].median()):.4f} / "
              f"{float(dv[:, ~inside].max()):.3f} |",
              "", f"Landing error of the autoencoded throws: median {float(err.median()):.4f} m, "
              f"{100 * float(((err < tt.SUCCESS_TOLERANCE) & crosses).float().mean()):.1f} % within 4 cm."]
    publish("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
