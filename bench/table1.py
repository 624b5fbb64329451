"""The paper's Table I on this machine, with the figures of its Sec. IV (Fig. 6, 7, 8).

Rows: TO (Adam), TO (SLSQP), TO (COBYLA), MMP, MMFP, DMMFP, DMMFP + TMO, DMMFP + TMO + RS.
A second group, reconstruction, runs dataset throws through each autoencoder alone (DMMP
before and after TMO, the discrete one of MMP / MMFP): every 5th training throw and every
throw of the held-out datasets (``--heldout``; ``data/heldout_{seen,unseen}.pt``, seed 1,
which no model trained on), with the landing error's median and its shares under 4 cm and 1 cm.
Columns: SR, Error and the per-category satisfaction (JL .. COL, + FLR, + All: every category)
on the seen and the unseen grid, # Traj and Time. The paper's row is printed under each measured row.

How each row is judged (``throw_task.throw_metrics``, nominal limits, success = the ball
comes down through z = h within 4 cm of the target):
- TO rows: one optimisation per problem from the paper's initialisation (seed = problem
  index), its final curve judged at 1,001 points with the curve's exact derivatives. They run
  on fewer problems than the learned rows (SLSQP and COBYLA take minutes each), in
  ``--workers`` processes of one thread each. Time = wall time per problem.
- MMP, MMFP (discrete-time decoders): 100 samples per task, judged on their own L-point grid,
  velocities and higher derivatives by finite differences on it, q(eta) and dq(eta)
  linearly interpolated (as their users would). Time = sample 100 + decode.
- DMMFP (before TMO), DMMFP + TMO: 100 samples per task, judged at 1,001 points with the
  decoder's exact derivatives. Time = sample 100 + decode on the 100-point check grid.
- DMMFP + TMO + RS: the samples rejection sampling kept (``planner.Planner``; 100 check points and
  the 1 kHz samples about each release, margined limits), judged as above. # Traj = kept per task
  (mean). Time = ``Planner.plan``, the user's call, timed from outside (sample, decode, check, the
  float64 1 kHz check of every candidate tried); a task where it finds no feasible plan is counted
  as a failed task.

Run:
    python bench/table1.py               # the full table + figures, ~35-45 min on 2 cores
    python bench/table1.py --figures     # only the figures (a minute)
    python bench/table1.py --quick --dmmp ... --out-dir /tmp/t1   # tiny budgets (the tests)

Writes ``<out-dir>/table1.md`` (with the reconstruction group), ``table1.csv``,
``fig6_dataset.png``, ``fig7_profile.png``, ``fig8_throws.png`` (out-dir: results/).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import baselines  # noqa: E402
import checkpoint_io  # noqa: E402
from planner import NoFeasiblePlan, Planner, PlannerConfig  # noqa: E402
import dmmp  # noqa: E402
import ballistics  # noqa: E402
import robot  # noqa: E402
import robots  # noqa: E402
import throw_task as tt  # noqa: E402
import trajopt  # noqa: E402
import trajopt_scipy  # noqa: E402

COLS = ("SR", "Error", "JL", "JVL", "JAL", "JJL", "CVL", "JTL", "COL", "FLR", "All")
ROWS = ("TO (Adam)", "TO (SLSQP)", "TO (COBYLA)", "MMP", "MMFP", "DMMFP", "DMMFP + TMO", "DMMFP + TMO + RS")
# The paper's Table I (seen, unseen: SR, Error, JL, JVL, JAL, JJL, CVL, JTL, COL; # Traj; Time).
PAPER = {
    "TO (Adam)": ((97, 0.01, 100, 100, 100, 100, 100, 100, 100), (100, 0.01) + (100,) * 7, "1", "10-100 s"),
    "TO (SLSQP)": ((33, 0.01) + (100,) * 7, (100, 0.01) + (100,) * 7, "1", "10-3000 s"),
    "TO (COBYLA)": ((66, 0.01) + (100,) * 7, (100, 0.01) + (100,) * 7, "1", "100-1000 s"),
    "MMP": ((1.05, 0.53, 0.95, 0, 0, 0, 0, 0, 92.6), (0.81, 0.53, 96.4, 0, 0, 0, 0, 0, 94.4),
            "100", "0.003 s"),
    "MMFP": ((77.4, 0.05, 97.7, 0, 0, 0, 0, 0, 99.0), (15.0, 0.15, 0, 0, 0, 0, 0, 0, 99.3), "100", "0.011 s"),
    "DMMFP": ((17.5, 0.18, 99.2, 72.5, 25.9, 100, 89.5, 64.7, 98.6),
              (4.96, 0.26, 99.4, 79.5, 32.7, 100, 93.1, 87.4, 98.4), "100", "0.012 s"),
    "DMMFP + TMO": ((95.8, 0.01, 100, 93.0, 99.9, 100, 99.9, 100, 100),
                    (94.1, 0.02, 100, 80, 98.2, 100, 100, 100, 100), "100", "0.012 s"),
    "DMMFP + TMO + RS": ((100, 0.01) + (100,) * 7, (100, 0.01) + (100,) * 7, "91", "0.227 s"),
}


# --------------------------------------------------------------------------------------
# Trajectory-optimisation rows
# --------------------------------------------------------------------------------------
def solve_problem(job: dict) -> dict:
    """One TO problem (``job``: solver, grid, tau, seed, max_iters, cap) -> plain judged values.

    Runs in a worker process with one torch thread (or inline with ``--workers 1``).
    """
    torch.set_num_threads(1)
    tau = torch.tensor(job["tau"], dtype=torch.float64)
    desc = robots.get(job["robot"])
    limits = tt.solver_limits(desc)
    if job["solver"] == "Adam":
        init = trajopt.initial_params(1, seed=job["seed"], limits=limits)
        cfg = trajopt.AdamConfig(max_iters=job["max_iters"])
        res = trajopt.adam(tau.reshape(1, 3).float(), init, desc, cfg)
        params, seconds = res.params, float(res.seconds[0])
    else:
        init = trajopt.initial_params(1, seed=job["seed"], limits=limits, dtype=torch.float64)
        cfg = trajopt_scipy.ScipyConfig(method=job["solver"], max_iters=job["max_iters"],
                                        time_limit=job["cap"])
        out = trajopt_scipy.scipy_solve(tau, init, desc, cfg)
        params, seconds = out.params, out.seconds
    params = trajopt.CurveParams(*(x.double() for x in (params.q0, params.qT, params.w, params.eta)))
    with torch.no_grad():
        st = trajopt.evaluate(params, trajopt.dense_times(1001, dtype=torch.float64))
        q_eta, dq_eta = trajopt.release(params)
        m = tt.throw_metrics(st.q, st.dq, st.ddq, st.dddq, q_eta, dq_eta, tau, desc.limits, desc.model)
    return {**job, "seconds": seconds, "error": float(m.error[0]), "crosses": bool(m.crosses[0]),
            "success": bool(m.success[0]), "ok": m.ok[0].tolist()}


def _as_metrics(results: list[dict]) -> tt.ThrowMetrics:
    """The judged values of solved jobs (:func:`solve_problem`) as one batch of metrics."""
    categories = tt.row_layout(robots.get(results[0]["robot"]).limits).categories
    return tt.ThrowMetrics(error=torch.tensor([r["error"] for r in results], dtype=torch.float64),
                           crosses=torch.tensor([r["crosses"] for r in results]),
                           success=torch.tensor([r["success"] for r in results]),
                           ok=torch.tensor([r["ok"] for r in results],
                                           dtype=torch.bool).reshape(-1, len(categories)),
                           categories=categories)


def to_jobs(grids: dict, counts: dict, max_iters: dict, caps: dict, robot_name: str) -> list[dict]:
    """The TO problems for the robot ``robot_name``: ``counts[solver] = (seen, unseen)`` tasks spread
    evenly over each grid."""
    jobs = []
    for solver, per_grid in counts.items():
        for (grid, tasks), k in zip(grids.items(), per_grid):
            idx = torch.linspace(0, tasks.shape[0] - 1, k).round().long().unique() if k else []
            for i in idx:
                jobs.append({"robot": robot_name, "solver": solver, "grid": grid, "task": int(i),
                             "tau": tasks[int(i)].tolist(),
                             "seed": int(i), "max_iters": max_iters[solver], "cap": caps.get(solver, 0.0)})
    return jobs


def run_to(jobs: list[dict], workers: int, log=print) -> list[dict]:
    """Solve every job, the slowest solvers first; prints one line per finished problem."""
    order = {"COBYLA": 0, "SLSQP": 1, "Adam": 2}
    jobs = sorted(jobs, key=lambda j: order[j["solver"]])
    out = []

    def report(r):
        out.append(r)
        log(f"  TO {len(out):3d}/{len(jobs)} {r['solver']:6s} {r['grid']:6s} tau=({r['tau'][0]:.2f}, "
            f"{r['tau'][2]:.2f}) {r['seconds']:7.1f} s  error {r['error']:.3f} m  "
            f"{'success' if r['success'] else 'fail'}", flush=True)

    if workers <= 1:
        for j in jobs:
            report(solve_problem(j))
    else:
        import multiprocessing as mp
        import signal

        # A SIGTERM (kill, a scheduler's timeout) must not leave the workers running on: turn it
        # into SystemExit, so that the pool's context manager terminates them.
        previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
        try:
            with mp.get_context("spawn").Pool(workers) as pool:
                for r in pool.imap_unordered(solve_problem, jobs):
                    report(r)
        finally:
            signal.signal(signal.SIGTERM, previous)
    return out


def window_rows(planner, grids: dict, samples: int, seed: int) -> list[str]:
    """The release windows of the DMMFP + TMO + RS throws, per grid: the share of kept throws whose
    window (min(early, late), ``Planner.measure_windows``) covers -+10 ms, and its median."""
    margin = 100 * planner.config.window_margin
    lines = ["", "Release windows of the DMMFP + TMO + RS throws (each kept throw's min(early, late) on its "
             f"own trajectory, margin {margin:.1f} cm, 0.5 ms steps, searched to 25 ms):",
             "", "| grid | kept throws | covering -+10 ms | median window |", "|---|---|---|---|"]
    for grid, tasks in grids.items():
        widths = []
        for i, tau in enumerate(tasks):
            plan = planner.select(tau, samples, torch.Generator().manual_seed(seed * 1000 + i),
                                  exhaustive=True)
            if plan.n_kept:
                widths += (planner.measure_windows(plan.z, plan.eta, tau, plan.theta).amin(1) * 1e3).tolist()
        if widths:
            share = 100.0 * sum(w >= 10.0 - 1e-9 for w in widths) / len(widths)
            lines.append(f"| {grid} | {len(widths)} | {share:.1f} % | {statistics.median(widths):.2f} ms |")
    return lines + [""]


# --------------------------------------------------------------------------------------
# Learned rows
# --------------------------------------------------------------------------------------
def judge_discrete(model: baselines.DiscreteMMP, z: torch.Tensor, tau: torch.Tensor) -> tt.ThrowMetrics:
    """MMP / MMFP throws ``z: (B, m)`` on their own grid, finite-difference derivatives."""
    with torch.no_grad():
        d = model.decoder(z)
        q_eta, dq_eta = model.decoder.release(d)
        return tt.throw_metrics(d.q, d.dq, d.ddq, d.dddq, q_eta, dq_eta, tau, model.robot.limits,
                                model.robot.model)


def judge_dmmp(model: dmmp.DMMP, z: torch.Tensor, tau: torch.Tensor,
               t_dense: torch.Tensor) -> tt.ThrowMetrics:
    """DMMP throws ``z: (B, m)`` on ``t_dense: (L,)`` with exact derivatives."""
    with torch.no_grad():
        d = model.decoder(z, t_dense)
        rel = model.decoder.at_times(z, d.eta[:, None])
        return tt.throw_metrics(d.q, d.dq, d.ddq, d.dddq, rel.q[:, 0], rel.dq[:, 0], tau, model.robot.limits,
                                model.robot.model)


def learned_rows(models: dict, planner, grids: dict, samples: int, seed: int, log=print,
                 failed_tasks: dict | None = None) -> dict:
    """{(row, grid): (metrics list, times [ms], # traj per task)} of the learned rows; ``failed_tasks``
    (grid -> task indices), when given, gets the tasks where ``Planner.plan`` found no feasible plan."""
    out = {}
    t_dense = torch.linspace(0, planner.model.cfg.horizon, 1001)
    for grid, tasks in grids.items():
        for name, model in models.items():
            parts, ms = [], []
            cache = dmmp.BasisCache(model.decoder, planner.t) if isinstance(model, dmmp.DMMP) else None
            for i, tau in enumerate(tasks):
                g = torch.Generator().manual_seed(seed * 1000 + i)
                with torch.no_grad():
                    t0 = time.perf_counter()
                    if cache is None:
                        z = model.sample(tau, samples, g)
                        model.decoder(z)
                    else:
                        z = model.flow.sample(dmmp.DMMP.condition(tau[None]).expand(samples, 2), generator=g)
                        cache.decode(model.decoder, z)
                    ms.append(1e3 * (time.perf_counter() - t0))
                parts.append(judge_dmmp(model, z, tau, t_dense) if cache is not None
                             else judge_discrete(model, z, tau))
            out[(name, grid)] = (parts, ms, [samples] * len(tasks))
            log(f"  {name:12s} {grid:6s} SR {tt.summarise(parts)['SR']:5.1f} %", flush=True)
        parts, ms, kept, failed = [], [], [], []
        for i, tau in enumerate(tasks):
            plan = planner.select(tau, samples, torch.Generator().manual_seed(seed * 1000 + i),
                                  exhaustive=True)
            kept.append(plan.n_kept)
            if plan.n_kept:
                parts.append(judge_dmmp(planner.model, plan.z, tau, t_dense))
            # the time is the user's call, Planner.plan (its float64 check included), timed from outside;
            # a task with no feasible plan is a failed task, not one fewer in the denominator
            t0 = time.perf_counter()
            try:
                planner.plan(tau, samples, generator=torch.Generator().manual_seed(seed * 1000 + i))
            except NoFeasiblePlan:
                failed.append(i)
            ms.append(1e3 * (time.perf_counter() - t0))
        out[("DMMFP + TMO + RS", grid)] = (parts, ms, kept)
        if failed_tasks is not None:
            failed_tasks[grid] = failed
        log(f"  DMMFP + TMO + RS {grid:6s} kept mean {statistics.mean(kept):.1f}, min {min(kept)}; "
            f"Planner.plan failed on {len(failed)} of {len(tasks)} tasks", flush=True)
    return out


# --------------------------------------------------------------------------------------
# Reconstruction: the autoencoders alone
# --------------------------------------------------------------------------------------
RECON_COLS = ("n", "median [cm]", "< 4 cm", "< 1 cm")


def _landing(model, z: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """Landing error (B,) [m] of latents ``z: (B, m)`` against ``tau: (B, 3)`` (``train.landing_error``,
    as the table judges each model), inf where the ball never comes down through the target height."""
    import train

    err, crosses = train.landing_error(model, z, tau)
    return torch.where(crosses, err, torch.full_like(err, math.inf))


def autoencoded_landing(model, data: trajopt.ThrowDataset, batch: int = 512) -> torch.Tensor:
    """Landing error (N,) [m] of every throw of ``data``, encoded, decoded and released at its
    decoded release time (inf where the ball never comes down through the target height)."""
    import train

    ds = train.dataset_states(data, model.cfg.encoder_points, "cpu")
    out = []
    with torch.no_grad():
        for rows in torch.arange(len(data)).split(batch):
            out.append(_landing(model, model.encoder(ds.q[rows], ds.eta[rows]), data.tau[rows]))
    return torch.cat(out)


REFINE_STEPS = 300  # Adam steps on the latents of :func:`refined_landing`
REFINE_LR = 1e-2


def refined_landing(model, data: trajopt.ThrowDataset, steps: int = REFINE_STEPS, lr: float = REFINE_LR,
                    release_weight: float = 100.0) -> torch.Tensor:
    """Landing error (N,) [m] of every throw of ``data`` projected onto the decoder's manifold:
    from its encoded latent, ``steps`` Adam steps on the latents alone (the networks frozen)
    minimise the fit's own loss against the throw (``train.reconstruction_objective``: eq. (3)
    plus ``release_weight`` x its landing error^2), then the decoded throw is released. Against
    :func:`autoencoded_landing` it separates what the manifold can represent from what the
    encoder finds."""
    import train

    cfg = dataclasses.replace(train.FitConfig(), release_weight=release_weight)
    objective = train.reconstruction_objective(model, cfg)
    ds = train.dataset_states(data, model.cfg.encoder_points, "cpu")
    idx = torch.arange(len(data))
    with torch.no_grad():
        z0 = model.encoder(ds.q, ds.eta)
    z = z0.clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    for _ in range(steps):
        (z.grad,) = torch.autograd.grad(objective(z, idx, ds), [z])
        opt.step()
    with torch.no_grad():
        return _landing(model, z.detach(), data.tau)


def landing_summary(err: torch.Tensor) -> tuple[float, float, float]:
    """Landing errors ``err: (N,)`` [m] -> (median [m], share within 4 cm, share within 1 cm)."""
    return (float(err.median()), float((err < tt.SUCCESS_TOLERANCE).float().mean()),
            float((err < 0.01).float().mean()))


def reconstruction_rows(autoencoders: dict, datasets: dict, refine: tuple = (),
                        refine_steps: int = REFINE_STEPS) -> dict:
    """{(model, data): {n, median [cm], < 4 cm, < 1 cm}} of :func:`autoencoded_landing`; and for
    each model named in ``refine``, on each held-out dataset (a name starting "held out"), a row
    ``(model + ", latent refined", data)`` of :func:`refined_landing`."""
    out = {}

    def row(err, n):
        median, within4, within1 = landing_summary(err)
        return {"n": n, "median [cm]": 100 * median, "< 4 cm": 100 * within4, "< 1 cm": 100 * within1}

    for data_name, data in datasets.items():
        for name, model in autoencoders.items():
            out[(name, data_name)] = row(autoencoded_landing(model, data), len(data))
            if name in refine and data_name.startswith("held out"):
                out[(f"{name}, latent refined", data_name)] = row(refined_landing(model, data, refine_steps),
                                                                  len(data))
    return out


def reconstruction_table(rows: dict, refine_steps: int = REFINE_STEPS) -> list[str]:
    lines = ["### Reconstruction: dataset throws through each autoencoder", "",
             "| autoencoder | throws | " + " | ".join(RECON_COLS) + " |",
             "|---|---|" + "---|" * len(RECON_COLS)]
    for (name, data_name), r in rows.items():
        lines.append(f"| {name} | {data_name} | {r['n']} | {r['median [cm]']:.2f} | {r['< 4 cm']:.1f} % | "
                     f"{r['< 1 cm']:.1f} % |")
    return lines + ["", "Each throw is encoded, decoded and released at its decoded release time; the "
                    "error is where the ball comes down against the throw's own target (the dataset's throws "
                    "land within 1 cm of it). Success needs < 4 cm. *Latent refined*: the encoded latent "
                    f"then {refine_steps} Adam steps on the latent alone (the networks frozen) on the fit's "
                    "own loss against the throw (eq. (3) + 100 x landing error^2): what the manifold can "
                    "represent, against what the encoder finds.", ""]


def reconstruction_data(train_path: str, heldout: list[str], quick: bool) -> dict:
    """{name: dataset}: every 5th training throw (every 50th with ``quick``) and each held-out file."""
    data = trajopt.ThrowDataset.load(train_path)
    rows = torch.arange(0, len(data), 50 if quick else 5)
    sets = {f"training (every {50 if quick else 5}th)": data.rows(rows)}
    for path in heldout:
        if not os.path.exists(path):
            print(f"table1: no held-out dataset at {path}, its reconstruction rows are left out; make it "
                  "with `python train.py collect --seed 1 --runs-per-task 8 --no-compile --out PATH`",
                  flush=True)
        else:
            held = trajopt.ThrowDataset.load(path)
            sets[f"held out: {os.path.basename(path)}"] = held.rows(torch.arange(0, len(held), 5)) \
                if quick else held
    return sets


# --------------------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------------------
def _fmt(c: str, v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3f}" if c == "Error" else f"{v:.1f}"


def _time_text(seconds: list[float]) -> str:
    if not seconds:
        return "-"
    med = statistics.median(seconds)
    if med >= 1.0:
        return f"{med:.1f} s ({min(seconds):.1f}-{max(seconds):.1f})"
    return f"{1e3 * med:.1f} ms"


def build_table(measured: dict, counts: dict) -> tuple[list[str], list[dict]]:
    """Markdown lines and CSV rows. ``measured[(row, grid)] = (summary dict, seconds list, traj text)``."""
    lines, rows = [], []
    for grid, k in (("seen", 0), ("unseen", 1)):
        lines += [f"### {grid.capitalize()} tasks", "",
                  "| method | | n | " + " | ".join(COLS) + " | # Traj | Time |",
                  "|---|---|---|" + "---|" * (len(COLS) + 2)]
        for name in ROWS:
            if (name, grid) not in measured:
                continue
            summary, seconds, traj = measured[(name, grid)]
            lines.append(f"| {name} | measured | {summary.get('n', 0)} | "
                         + " | ".join(_fmt(c, summary.get(c)) for c in COLS)
                         + f" | {traj} | {_time_text(seconds)} |")
            paper = PAPER[name]
            cells = [f"*{v:g}*" for v in paper[k]] + ["-"] * (len(COLS) - len(paper[k]))
            lines.append("| | *paper* | | " + " | ".join(cells) + f" | *{paper[2]}* | *{paper[3]}* |")
            rows.append({"method": name, "grid": grid, "n": summary.get("n", 0),
                         **{c: summary.get(c, "") for c in COLS}, "traj": traj,
                         "time_median_s": statistics.median(seconds) if seconds else "",
                         **{f"paper_{c}": v for c, v in zip(COLS, paper[k])}})
        lines.append("")
    return lines, rows


# --------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_dataset(data: trajopt.ThrowDataset, path: str) -> None:
    """Fig. 6: valid trajectories per task and their mean release time, against r, one line per h."""
    plt = _plt()
    fig, (ax_n, ax_eta) = plt.subplots(1, 2, figsize=(10, 3.6))
    tasks = data.tasks
    for h in sorted(set(round(float(x), 3) for x in tasks[:, 2])):
        sel = [i for i in range(tasks.shape[0]) if abs(float(tasks[i, 2]) - h) < 1e-6]
        r = [float(tasks[i, 0]) for i in sel]
        ax_n.plot(r, [int(data.valid[i]) for i in sel], "o-", label=f"h = {h:g} m")
        eta = [data.eta[data.task_index == i] for i in sel]
        mean = [float(e.mean()) if e.numel() else float("nan") for e in eta]
        sd = [float(e.std()) if e.numel() > 1 else 0.0 for e in eta]
        ax_eta.errorbar(r, mean, yerr=sd, fmt="o-", capsize=2, label=f"h = {h:g} m")
    attempts = int(data.attempts.max())
    ax_n.set(xlabel="r [m]", ylabel=f"valid throws (of {attempts} runs)", title="training data per task",
             ylim=(0, 1.05 * attempts))
    ax_eta.set(xlabel="r [m]", ylabel="release time eta [s] (mean, sd)", title="release times")
    ax_n.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _tcp(q: torch.Tensor, model: robot.ArmModel,
         dq: torch.Tensor | None = None) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """TCP position (..., 3) [m] of ``q: (..., 7)``, and its velocity when ``dq`` is given."""
    kin = robot.forward_kinematics(q, model)
    p = kin.frame("tcp")[1]
    return p if dq is None else (p, robot.frame_velocity(kin, dq, "tcp")[0])


def figure_throws(planner, targets: list, path: str, seed: int = 0, per_target: int = 8,
                  max_batches: int = 10) -> None:
    """Fig. 8: kept throws for several targets, side view (x, z) of the TCP path, the release
    point, and the ball's flight to the target height (batches of 100 samples are drawn until
    ``per_target`` are kept, at most ``max_batches``)."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(targets), figsize=(4.2 * len(targets), 4), squeeze=False)
    t = torch.linspace(0, planner.model.cfg.horizon, 251)
    for ax, target in zip(axes[0], targets):
        tau = torch.tensor(target, dtype=torch.float32)
        kept, drawn = [], 0
        for s in range(seed, seed + max_batches):  # batches of 100 until per_target throws are kept
            plan = planner.select(tau, 100, torch.Generator().manual_seed(s), exhaustive=True)
            drawn += 100
            kept += [(plan.z[k:k + 1], plan.eta[k:k + 1]) for k in range(plan.n_kept)]
            if len(kept) >= per_target:
                break
        for z, eta in kept[:per_target]:
            d = planner.trajectory(z, t, plan.theta)
            p = _tcp(d.q[0], planner.robot.model).numpy()
            before = t.numpy() <= float(eta)
            ax.plot(p[before, 0], p[before, 2], color="0.55", lw=0.8)
            ax.plot(p[~before, 0], p[~before, 2], color="tab:red", alpha=0.25, lw=0.8)
            rel = planner.trajectory(z, eta, plan.theta)
            pr, vr = _tcp(rel.q[0, 0], planner.robot.model, rel.dq[0, 0])
            cross = ballistics.crossing(pr, vr, float(tau[2]))
            ball = ballistics.path(pr, vr, torch.linspace(0, float(cross.time), 50)).numpy()
            ax.plot(ball[:, 0], ball[:, 2], "--", color="tab:blue", lw=0.7)
            ax.plot(float(pr[0]), float(pr[2]), "o", color="darkred", ms=4)
        ax.plot(float(tau[0]), float(tau[2]), "s", color="k", ms=9, mfc="none")
        ax.set_title(f"tau = ({target[0]:g}, {target[1]:g}, {target[2]:g}): {min(per_target, len(kept))} "
                     f"shown, {len(kept)} of {drawn} kept", fontsize=9)
        ax.set(xlabel="x [m]", ylabel="z [m]", aspect="equal")
        ax.set_ylim(-0.05, None)
    fig.suptitle("DMMFP + TMO + RS: TCP paths (grey before, red after the release), release points, "
                 "ball flights")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_profile(planner, targets: list, path: str, seeds: int = 10) -> str:
    """Fig. 7: one kept throw's q, dq, ddq, torque, Cartesian speeds and self-distance against the
    nominal limits (red), the release in blue. Tries ``targets`` in order; returns a caption."""
    plt = _plt()
    caption, z, theta, tau = None, None, 0.0, None
    for target in targets:
        tau = torch.tensor(target, dtype=torch.float32)
        for s in range(seeds):
            plan = planner.select(tau, 100, torch.Generator().manual_seed(s))
            if plan.feasible:
                z, theta = plan.z[plan.chosen:plan.chosen + 1], plan.theta
                caption = f"a kept throw for tau = {tuple(target)} (seed {s})"
                break
        if z is not None:
            break
    if z is None:  # no kept sample anywhere: show the best raw sample, and say so
        tau = torch.tensor(targets[0], dtype=torch.float32)
        zs = planner.sample(tau, 100, torch.Generator().manual_seed(0))
        d = planner.cache.decode(planner.model.decoder, zs)
        err, _ = planner.model.decoder.landing_error(zs, d.eta, tau, planner.robot.model)
        z = zs[int(err.argmin()):int(err.argmin()) + 1]
        caption = f"NOT feasible: no sample was kept for {tuple(targets[0])}; the smallest-error one"
    t = planner.t_dense
    d = planner.trajectory(z, t, theta)
    q, dq, ddq = d.q[0], d.dq[0], d.ddq[0]
    with torch.no_grad():
        lim = planner.robot.limits
        point = {"wrist": "link7", "flange": "flange", "tcp": "tcp"}[lim.cartesian_point]
        sc = robot.state_checks(q.T.contiguous(), dq.T.contiguous(), ddq.T.contiguous(), point,
                                planner.robot.model)
        _, v_tcp = _tcp(q, planner.robot.model, dq)
    tn, eta = t.numpy(), float(d.eta[0])
    def sym(b):
        return [-x for x in b], list(b)

    panels = [("q [rad]", q, (lim.q_min, lim.q_max)), ("dq [rad/s]", dq, sym(lim.dq_max)),
              ("ddq [rad/s^2]", ddq, sym(lim.ddq_max)), ("torque [N m]", sc.torque.T, sym(lim.torque_max))]
    fig, axes = plt.subplots(7, 1, figsize=(8, 14), sharex=True)
    for ax, (label, y, (lo, hi)) in zip(axes, panels):
        for j in range(7):
            ax.plot(tn, y[:, j].numpy(), lw=0.9, label=f"J{j + 1}")
        for b in set(lo) | set(hi):
            ax.axhline(b, color="red", lw=0.5)
        ax.set_ylabel(label)
    axes[0].legend(ncol=7, fontsize=6, loc="upper right")
    axes[4].plot(tn, torch.linalg.vector_norm(sc.w_hand, dim=0).numpy(), color="k", lw=0.9)
    if lim.w_max is not None:
        axes[4].axhline(lim.w_max, color="red", lw=0.5)
    axes[4].set_ylabel("hand |w| [rad/s]")
    axes[5].plot(tn, torch.linalg.vector_norm(sc.v_point, dim=0).numpy(), color="k", lw=0.9,
                 label=f"{lim.cartesian_point} (limited)")
    if lim.cartesian_point != "tcp":
        axes[5].plot(tn, torch.linalg.vector_norm(v_tcp, dim=-1).numpy(), color="0.5", lw=0.9, ls="--",
                     label="TCP (no limit)")
    axes[5].axhline(lim.v_max, color="red", lw=0.5)
    axes[5].set_ylabel("|v| [m/s]")
    axes[5].legend(fontsize=7)
    axes[6].plot(tn, sc.self_distance.numpy(), color="k", lw=0.9)
    axes[6].axhline(lim.min_self_distance, color="red", lw=0.5)
    axes[6].set(ylabel="min capsule\ndistance [m]", xlabel="t [s]")
    for ax in axes:
        ax.axvline(eta, color="blue", lw=0.8)
    fig.suptitle(f"DMMFP + TMO + RS: {caption}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return caption


def figures(planner, data_path: str, out_dir: str, quick: bool, log=print) -> None:
    figure_dataset(trajopt.ThrowDataset.load(data_path), os.path.join(out_dir, "fig6_dataset.png"))
    targets = [(1.2, 0.0, 0.0), (2.0, 0.0, 0.3)] if quick else \
        [(1.1, 0.0, 0.0), (1.4, 0.0, 0.1), (1.7, 0.0, 0.2), (2.0, 0.0, 0.3)]
    figure_throws(planner, targets, os.path.join(out_dir, "fig8_throws.png"))
    caption = figure_profile(planner, [(2.0, 0.0, 0.3), (1.9, 0.0, 0.3), (1.8, 0.0, 0.2)],
                             os.path.join(out_dir, "fig7_profile.png"), seeds=2 if quick else 10)
    log(f"figures: fig6_dataset.png, fig8_throws.png, fig7_profile.png ({caption}) in {out_dir}")


# --------------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dmmp", default=os.path.join("checkpoints", "dmmp.pt"), help="DMMFP + TMO")
    ap.add_argument("--dmmp-flow", default=os.path.join("checkpoints", "dmmp_flow.pt"),
                    help="DMMFP (before TMO)")
    ap.add_argument("--mmp", default=os.path.join("checkpoints", "mmp.pt"))
    ap.add_argument("--mmfp", default=os.path.join("checkpoints", "mmfp.pt"))
    ap.add_argument("--data", default=os.path.join("data", "throws.pt"),
                    help="the training dataset (Fig. 6, reconstruction rows)")
    ap.add_argument("--heldout", nargs="*", default=[os.path.join("data", "heldout_seen.pt"),
                                                      os.path.join("data", "heldout_unseen.pt")],
                    help="throw datasets no model trained on, for the reconstruction rows")
    ap.add_argument("--out-dir", default="results")
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2, help="processes for the TO rows (one thread each)")
    ap.add_argument("--adam", type=int, nargs=2, default=(40, 27), metavar=("SEEN", "UNSEEN"),
                    help="TO (Adam) problems per grid")
    ap.add_argument("--slsqp", type=int, nargs=2, default=(3, 3), metavar=("SEEN", "UNSEEN"))
    ap.add_argument("--cobyla", type=int, nargs=2, default=(2, 2), metavar=("SEEN", "UNSEEN"))
    ap.add_argument("--cap", type=float, default=600.0, help="wall-clock cap per SLSQP / COBYLA problem [s]")
    ap.add_argument("--flow-steps", type=int, default=10,
                    help="Euler steps of the RS planner's latent ODE (default 10, the paper's ds = 0.1, "
                         "as the DMMFP rows sample; the planner's own default is PlannerConfig.flow_steps)")
    ap.add_argument("--no-compile", action="store_true", help="run the RS planner's check eagerly")
    ap.add_argument("--figures", action="store_true", help="only the figures")
    ap.add_argument("--quick", action="store_true", help="tiny budgets: 2 tasks per grid, 10 samples, "
                    "1 short TO problem per solver and grid (for the tests)")
    args = ap.parse_args(argv)
    for name in ("dmmp", "dmmp_flow", "mmp", "mmfp"):
        if not os.path.exists(getattr(args, name)):
            print(f"table1.py: no checkpoint at {getattr(args, name)} (--{name.replace('_', '-')}); train it "
                  "with `python train.py` (DMMP) or `python train.py --model mmp|mmfp`", file=sys.stderr)
            return 2
    if args.samples < 1 or args.workers < 1 or args.cap <= 0 or args.flow_steps < 1:
        print("table1.py: --samples, --workers and --flow-steps must be >= 1, --cap > 0", file=sys.stderr)
        return 2
    os.makedirs(args.out_dir, exist_ok=True)
    try:
        model, _ = checkpoint_io.load_checkpoint(args.dmmp)
        models = {"MMP": checkpoint_io.load_checkpoint(args.mmp, kinds=("mmp",))[0],
                  "MMFP": checkpoint_io.load_checkpoint(args.mmfp, kinds=("mmfp",))[0],
                  "DMMFP": checkpoint_io.load_checkpoint(args.dmmp_flow)[0], "DMMFP + TMO": model}
    except ValueError as exc:
        print(f"table1.py: {exc}", file=sys.stderr)
        return 2
    planner = Planner(model, PlannerConfig(compiled=not args.no_compile and not args.quick,
                                           flow_steps=args.flow_steps))
    planner.select(tt.seen_tasks(torch.float32)[0], args.samples, torch.Generator().manual_seed(0))  # warm-up
    if args.figures:
        figures(planner, args.data, args.out_dir, args.quick)
        return 0
    start = time.perf_counter()
    grids = {"seen": tt.seen_tasks(torch.float32), "unseen": tt.unseen_tasks(torch.float32)}
    if args.quick:
        grids = {g: t[[0, -1]] for g, t in grids.items()}
        counts = {"Adam": (1, 1), "SLSQP": (1, 1), "COBYLA": (1, 1)}
        max_iters = {"Adam": 30, "SLSQP": 3, "COBYLA": 200}
        caps = {"SLSQP": 5.0, "COBYLA": 5.0}
        args.samples = min(args.samples, 10)
    else:
        counts = {"Adam": tuple(args.adam), "SLSQP": tuple(args.slsqp), "COBYLA": tuple(args.cobyla)}
        max_iters = {"Adam": trajopt.AdamConfig().max_iters, "SLSQP": 1000, "COBYLA": 100000}
        caps = {"SLSQP": args.cap, "COBYLA": args.cap}
    jobs = to_jobs(grids, counts, max_iters, caps, model.robot.name)
    print(f"table1: TO rows ({len(jobs)} problems, {args.workers} workers)", flush=True)
    to_results = run_to(jobs, args.workers)
    measured = {}
    for solver in counts:
        for grid in grids:
            sel = [r for r in to_results if r["solver"] == solver and r["grid"] == grid]
            if sel:
                measured[(f"TO ({solver})", grid)] = (tt.summarise([_as_metrics(sel)]),
                                                      [r["seconds"] for r in sel], "1")
    print("table1: learned rows", flush=True)
    failed_tasks = {}
    for key, (parts, ms, kept) in learned_rows(models, planner, grids, args.samples, args.seed,
                                               failed_tasks=failed_tasks).items():
        rs = key[0].endswith("RS")
        traj = f"{statistics.mean(kept):.1f} (min {min(kept)})" if rs else str(args.samples)
        measured[key] = (tt.summarise(parts), [x / 1e3 for x in ms], traj)
    lines, rows = build_table(measured, counts)
    print("table1: reconstruction rows", flush=True)
    refine_steps = 20 if args.quick else REFINE_STEPS
    recon = reconstruction_rows({"DMMP (before TMO)": models["DMMFP"], "DMMP + TMO": model,
                                 "discrete (MMP / MMFP)": models["MMFP"]},
                                reconstruction_data(args.data, args.heldout, args.quick),
                                refine=("DMMP (before TMO)", "discrete (MMP / MMFP)"),
                                refine_steps=refine_steps)
    lines += reconstruction_table(recon, refine_steps)
    lines += window_rows(planner, grids, args.samples, args.seed)
    adam_s = [r["seconds"] for r in to_results if r["solver"] == "Adam"]
    plan_s = [s for g in grids for s in measured[("DMMFP + TMO + RS", g)][1]]
    n_to = {s: sum(1 for r in to_results if r["solver"] == s) for s in counts}
    notes = [
        f"Measured by `python bench/table1.py {' '.join(argv if argv is not None else sys.argv[1:])}` in "
        f"{(time.perf_counter() - start) / 60:.1f} min (2-core CPU, torch {torch.__version__}); "
        f"{args.samples} samples per task for the learned rows, "
        f"{len(grids['seen'])} seen and {len(grids['unseen'])} unseen tasks.",
        "",
        "Tasks where Planner.plan found no feasible plan (failures): " + "; ".join(
            f"{g} {len(failed_tasks.get(g, []))} of {len(grids[g])}" for g in grids) + ".",
        "",
        f"Planning (DMMFP + TMO + RS, Planner.plan timed from outside) median "
        f"{1e3 * statistics.median(plan_s):.1f} ms beside "
        f"one TO (Adam) in the same run, median {statistics.median(adam_s):.2f} s: "
        f"{statistics.median(adam_s) / statistics.median(plan_s):.0f}x.",
        "",
        "Notes:",
        f"- TO rows: one run per problem from the paper's initialisation; problems per solver "
        f"{', '.join(f'{s} {n}' for s, n in n_to.items())}, spread over both grids; SLSQP / COBYLA capped "
        f"at {caps['SLSQP']:g} s of wall time each, {args.workers} worker process(es) of one thread.",
        "- MMP and MMFP decode the trajectory at their L grid times only: their velocities, accelerations, "
        "jerks (and the torques and Cartesian speeds that use them) are finite differences on that grid, "
        "q(eta) and dq(eta) interpolated linearly; they are judged at those L times. DMMFP rows are judged "
        "at 1,001 times with exact derivatives.",
        "- MMP: one Gaussian mixture per seen task (components and covariance regularisation chosen on "
        "held-out latents); an unseen task takes the mixture of its nearest seen task.",
        "- FLR (floor clearance) is this project's extra category, All the share of throws that satisfy "
        "every category at once; the paper has neither column.",
        "- Italic rows: the paper's Table I (RTX 3090 for the learned rows; its # Traj for RS is the "
        "number kept).",
    ]
    text = "\n".join(lines + notes)
    print(text)
    with open(os.path.join(args.out_dir, "table1.md"), "w") as f:
        f.write("# Table I on this machine\n\n" + text + "\n")
    with open(os.path.join(args.out_dir, "table1.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    figures(planner, args.data, args.out_dir, args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
