"""Every run of the online timing, side by side: how often each target held, and how the figures
follow the host's own speed.

``bench/plan.py --out results/plan_timing_<name>_<HHMM>.md`` writes one run: planning, re-targeting and
``--serve`` (p50 / p99 / max [ms]), the load average at its start and the host reference
(``bench.common.host_reference``: a GEMM, a 64 MB copy and a Python loop, timed before and after the
run). On a shared host the same code ran up to 2x slower at one hour than at another, and 1.6x
between runs three minutes apart, with no load of its own (docs/NOTES.md section 43), so one run says
little; this reads all of a name's runs, says which targets each met (the
targets of ``bench/plan.py``), and draws each run's medians against its host reference. Nothing is
measured here: it reads the runs' own files. A run that started at load >= 0.5 is listed, marked,
and not counted (a timing counts only on an idle machine).

Run:
    python bench/timings.py                                  # results/plan_timing_packed_*.md
    python bench/timings.py --runs 'results/plan_timing_fused_*.md' --out results/timings_fused
Writes <out>.md and <out>.png (default results/timings_packed).
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import os
import re
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The rows of a bench/plan.py table this reads (their names' start; the AOT mode's rows, each ending
# in ", aot", where a mode is named), and the targets (ms) they are held to: (statistic, bound) pairs
# over p50 / p99 / max
ROWS = {
    "planning": ("planning to a checked throw", (("p50", 15.0), ("p99", 25.0))),
    "retarget": ("re-targeting (the call, timed outside)", (("p50", 15.0), ("max", 50.0))),
    "serve": ("--serve answer (client side)", (("p50", 25.0), ("p99", 50.0))),
}
MODED = ("planning", "retarget")  # rows bench/plan.py writes once per mode (--modes)
STATS = ("p50", "p99", "max")
REFERENCE = "gemm"  # the host reference the runs are set against (bench.common.host_reference)
IDLE_LOAD = 0.5  # a run counts when the 1-min load average at its start is below this
MAX_KEPT = 3  # at most this many of 200 re-targets may keep the current plan


@dataclasses.dataclass
class Run:
    """One bench/plan.py run: ``name`` its file's stem; ``figures[row][stat]`` [ms]; ``load`` the 1-min
    load average at its start; ``host[bench][when]`` the host reference [ms] (bench in gemm / sweep /
    python, when in before / after); ``kept`` how many of the re-targets kept the current plan."""
    name: str
    figures: dict
    load: float
    host: dict
    kept: int

    @property
    def idle(self) -> bool:
        return self.load < IDLE_LOAD

    def met(self, row: str) -> bool:
        ok = all(self.figures[row][s] <= b for s, b in ROWS[row][1])
        if row == "retarget":
            ok = ok and self.kept <= MAX_KEPT
        return ok

    @property
    def met_all(self) -> bool:
        """Every target met in this run."""
        return all(self.met(row) for row in ROWS)


def _number(pattern: str, text: str, path: str) -> float:
    m = re.search(pattern, text)
    if m is None:
        raise ValueError(f"{path}: no match for {pattern!r}; is it a bench/plan.py --out file?")
    return float(m.group(1))


def read_run(path: str) -> Run:
    """The figures of one ``bench/plan.py --out`` file (raises ValueError, naming the file and what it
    lacks, on anything else)."""
    with open(path) as f:
        text = f.read()
    figures, kept = {}, None
    for key, (start, _) in ROWS.items():
        name = re.escape(start) + (r"[^|]*, aot " if key in MODED else r"[^|]*")
        m = re.search(r"^\| " + name + r"\| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \|(.*)$", text, re.M)
        if m is None:
            mode = " for the aot mode" if key in MODED else ""
            raise ValueError(f"{path}: no row starting {start!r}{mode} with p50 / p99 / max; is it a "
                             f"bench/plan.py --out file with --modes aot and --serve-requests?")
        figures[key] = dict(zip(STATS, map(float, m.groups()[:3])))
        if key == "retarget":  # how many kept their plan: in that row's notes
            k = re.search(r"kept the current plan: (\d+)", m.group(4))
            if k is None:
                raise ValueError(f"{path}: the aot re-targeting row does not say how many kept the "
                                 f"current plan")
            kept = int(k.group(1))
    load = _number(r"load average ([\d.]+) before", text, path)
    host = {}
    for key, label in (("gemm", "GEMM"), ("sweep", "64 MB sweep"), ("python", "Python loop")):
        m = re.search(re.escape(label) + r" ([\d.]+) before, ([\d.]+) after", text)
        if m is None:
            raise ValueError(f"{path}: no host reference {label!r} (before, after)")
        host[key] = {"before": float(m.group(1)), "after": float(m.group(2))}
    return Run(os.path.splitext(os.path.basename(path))[0], figures, load, host, kept)


def table(runs: list) -> str:
    """A markdown table of ``runs``, one row each, a target's figures in bold where it was missed."""
    head = ("| run | load | host: GEMM / Python loop before [ms] | planning p50 / p99 "
            "| re-target p50 / max (kept) | serve p50 / p99 | every target |")
    lines = [head, "|" + "---|" * 7]
    for r in runs:
        cells = []
        for row in ROWS:
            vals = " / ".join(f"**{r.figures[row][s]:.1f}**" if r.figures[row][s] > b
                              else f"{r.figures[row][s]:.1f}" for s, b in ROWS[row][1])
            if row == "retarget":
                vals += f" (**{r.kept}**)" if r.kept > MAX_KEPT else f" ({r.kept})"
            cells.append(vals)
        every = ("yes" if r.met_all else "no") if r.idle else "not idle: not counted"
        lines.append(f"| {r.name} | {r.load:.2f} | {r.host['gemm']['before']:.2f} / "
                     f"{r.host['python']['before']:.2f} | " + " | ".join(cells) + f" | {every} |")
    return "\n".join(lines)


def summary(runs: list) -> list:
    """Lines: per target, the idle runs that met it, and the range of its figures over them."""
    idle = [r for r in runs if r.idle]
    out = [f"{len(idle)} idle runs (load < {IDLE_LOAD} at the start) of {len(runs)}."]
    if not idle:
        return out
    for row, (start, targets) in ROWS.items():
        met = sum(r.met(row) for r in idle)
        spans = ", ".join(
            f"{s} {min(r.figures[row][s] for r in idle):.1f}-{max(r.figures[row][s] for r in idle):.1f} "
            f"(median {statistics.median(r.figures[row][s] for r in idle):.1f}; target <= {b:g})"
            for s, b in targets)
        out.append(f"- {start}: met in {met} of {len(idle)}; {spans}")
    both = sum(r.met_all for r in idle)
    out.append(f"- every target in the same run: {both} of {len(idle)}")
    # the host's speed, by the GEMM reference before the run (of the three references, the one that
    # followed the re-target's medians most closely on the EPYC, docs/NOTES.md section 43): the faster
    # half against the slower
    fast = sorted(idle, key=lambda r: r.host[REFERENCE]["before"])
    for label, part in (("faster", fast[: (len(fast) + 1) // 2]), ("slower", fast[(len(fast) + 1) // 2:])):
        if part:
            lo, hi = part[0].host[REFERENCE]["before"], part[-1].host[REFERENCE]["before"]
            p50 = statistics.median(r.figures["retarget"]["p50"] for r in part)
            out.append(f"- the {label} half by the GEMM reference before the run ({lo:.2f}-{hi:.2f} ms, "
                       f"{len(part)} runs): re-target p50 median {p50:.1f} ms; every target met in "
                       f"{sum(r.met_all for r in part)}")
    if len(idle) > 2:
        y = [r.figures["retarget"]["p50"] for r in idle]
        r_of = {b: [_pearson([r.host[b][w] for r in idle], y) for w in ("before", "after")]
                for b in ("gemm", "sweep", "python")}
        out.append("- the re-target's p50 against each host reference over the idle runs (Pearson r, "
                   "before / after the run): "
                   + ", ".join(f"{b} {x:.2f} / {a:.2f}" for b, (x, a) in r_of.items()))
    return out


def _pearson(x: list, y: list) -> float:
    """Pearson's r of ``x`` and ``y`` (NaN where either is constant)."""
    try:
        return statistics.correlation(x, y)
    except statistics.StatisticsError:
        return float("nan")


def figure(runs: list, path: str) -> None:
    """Each idle run's three medians against its host reference (the GEMM's, before the run), with
    the targets as dashed lines; a run marked x where it missed any target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idle = [r for r in runs if r.idle]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharex=True)
    for ax, row in zip(axes, ROWS):
        p50 = dict(ROWS[row][1])["p50"]
        for r in idle:
            ok = r.met_all
            ax.scatter(r.host[REFERENCE]["before"], r.figures[row]["p50"], marker="o" if ok else "x",
                       c="tab:green" if r.met(row) else "tab:red", s=28)
        ax.axhline(p50, ls="--", c="k", lw=0.8)
        ax.set_title(f"{ROWS[row][0]}: p50")
        ax.set_xlabel("host reference: GEMM before the run [ms]")
        ax.set_ylabel("ms")
    fig.suptitle(f"{len(idle)} idle runs of bench/plan.py (o: every target met in that run; "
                 "red: this target missed)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default="results/plan_timing_packed_*.md",
                    help="a glob of bench/plan.py --out files, relative to the repository "
                         "(default: %(default)s)")
    ap.add_argument("--out", default="results/timings_packed",
                    help="writes <out>.md and <out>.png (default: %(default)s)")
    args = ap.parse_args(argv)
    paths = sorted(glob.glob(os.path.join(ROOT, args.runs)))
    if not paths:
        print(f"bench/timings.py: no file matches --runs {args.runs!r} under {ROOT}", file=sys.stderr)
        return 2
    try:
        runs = [read_run(p) for p in paths]
    except ValueError as e:
        print(f"bench/timings.py: {e}", file=sys.stderr)
        return 2
    lines = summary(runs)
    out = os.path.join(ROOT, args.out)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    figure(runs, out + ".png")
    with open(out + ".md", "w") as f:
        f.write(f"Read by `python bench/timings.py --runs '{args.runs}' --out {args.out}` from {len(runs)} "
                f"files of `bench/plan.py --trials 200 --modes aot --serve-requests 600` (nothing timed "
                f"here). Times in ms; bold: a target missed. Figure: `{args.out}.png`.\n\n")
        f.write("\n".join(lines) + "\n\n" + table(runs) + "\n")
    print("\n".join(lines))
    print(f"wrote {args.out}.md and {args.out}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
