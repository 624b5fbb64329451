"""``bench/timings.py``: one run's figures read back from a ``bench/plan.py --out`` file, each target
judged against its bound, and a file of anything else refused by name."""

import importlib.util
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# a bench/plan.py --out file as it writes one (its rows cut to the columns read)
RUN = """Measured by `python bench/plan.py --trials 200 --modes aot --serve-requests 600` (...).

| | p50 | p99 | max | target | calls | notes |
|---|---|---|---|---|---|---|
| planning to the chosen candidate (plan_ms), aot | 4.7 | 8.0 | 12.3 | - | 200 | no feasible plan: 0 |
| planning to a checked throw (the call, timed outside), aot | {plan} | 16.0 | 20.0 | p50 <= 15 | 200 | x |
| re-targeting (the call, timed outside), aot | 14.2 | 19.1 | {remax} | - | 1 | kept the current plan: {kept}
| re-targeting as its Replan.ms reports it, aot | 99.0 | 99.0 | 99.0 | - | 200 | the whole call |
| --serve answer (client side) | 22.9 | 35.2 | 39.9 | p50 <= 25, p99 <= 50 | 600 | 600 requests |

load average {load} before, 0.83 after (1 min); CPU AMD EPYC, 2 CPUs, AVX-512; host reference (median ms, \
bench.common.host_reference): GEMM 2.17 before, 2.90 after; 64 MB sweep 3.76 before, 4.72 after; Python loop \
2.07 before, 2.28 after
"""


@pytest.fixture(scope="module")
def timings():
    spec = importlib.util.spec_from_file_location("bench_timings", os.path.join(ROOT, "bench", "timings.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclass looks its module up
    spec.loader.exec_module(mod)
    yield mod
    del sys.modules[spec.name]


def _write(tmp_path, name, **fields):
    values = {"plan": 12.3, "remax": 27.8, "kept": 3, "load": 0.47, **fields}
    path = tmp_path / f"{name}.md"
    path.write_text(RUN.format(**values))
    return str(path)


def test_a_runs_figures_and_host_reference_are_read_from_its_own_rows(timings, tmp_path):
    r = timings.read_run(_write(tmp_path, "plan_timing_x_0601"))
    assert r.name == "plan_timing_x_0601" and r.load == 0.47 and r.idle and r.kept == 3
    assert r.figures["planning"] == {"p50": 12.3, "p99": 16.0, "max": 20.0}
    # the call timed outside, not the row below it that the planner reports
    assert r.figures["retarget"] == {"p50": 14.2, "p99": 19.1, "max": 27.8}
    assert r.figures["serve"] == {"p50": 22.9, "p99": 35.2, "max": 39.9}
    assert r.host["gemm"] == {"before": 2.17, "after": 2.90} and r.host["python"]["after"] == 2.28
    assert all(r.met(k) for k in timings.ROWS)


def test_each_target_is_missed_past_its_own_bound_and_a_busy_run_is_not_idle(timings, tmp_path):
    assert not timings.read_run(_write(tmp_path, "a", plan=15.1)).met("planning")
    assert timings.read_run(_write(tmp_path, "b", plan=15.0)).met("planning")
    assert not timings.read_run(_write(tmp_path, "c", remax=50.1)).met("retarget")
    assert not timings.read_run(_write(tmp_path, "d", kept=4)).met("retarget")
    assert "(**4**)" in timings.table([timings.read_run(_write(tmp_path, "d", kept=4))])
    assert not timings.read_run(_write(tmp_path, "e", load=0.5)).idle
    runs = [timings.read_run(_write(tmp_path, n, **f))
            for n, f in (("f", {}), ("g", {"plan": 30.0}), ("h", {"load": 0.9}))]
    text = "\n".join(timings.summary(runs))
    assert "2 idle runs (load < 0.5 at the start) of 3" in text
    assert "every target in the same run: 1 of 2" in text
    assert "not idle: not counted" in timings.table(runs)


def test_the_aot_modes_rows_are_read_where_the_eager_modes_come_first(timings, tmp_path):
    eager = ("| planning to a checked throw (the call, timed outside), eager | 40.0 | 60.0 | 70.0 | x |\n"
             "| re-targeting (the call, timed outside), eager | 50.0 | 70.0 | 80.0 | x | 200 | "
             "kept the current plan: 9 |\n")
    rule = "|---|---|---|---|---|---|---|\n"
    path = tmp_path / "both.md"
    path.write_text(RUN.format(plan=12.3, remax=27.8, kept=3, load=0.47).replace(rule, rule + eager))
    r = timings.read_run(str(path))
    assert r.figures["planning"]["p50"] == 12.3 and r.figures["retarget"]["max"] == 27.8 and r.kept == 3


def test_a_file_that_is_not_a_timing_run_is_refused_by_name(timings, tmp_path):
    path = tmp_path / "notes.md"
    path.write_text("# some notes\n| a | 1 | 2 | 3 |\n")
    with pytest.raises(ValueError, match="notes.md.*planning to a checked throw"):
        timings.read_run(str(path))
    assert timings.main(["--runs", "no_such_dir/*.md", "--out", str(tmp_path / "x")]) == 2
    silent = tmp_path / "silent.md"  # a re-targeting row that does not say how many kept their plan
    text = RUN.format(plan=12.3, remax=27.8, kept=3, load=0.47)
    silent.write_text(text.replace("kept the current plan: 3", "-"))
    with pytest.raises(ValueError, match="silent.md.*kept the current plan"):
        timings.read_run(str(silent))
