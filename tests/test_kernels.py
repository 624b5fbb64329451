"""kernels.py: the AOTInductor packages equal the eager functions they compile, are refused when
stale or missing (the planner then runs eager and says so), and run a planner from its first call."""

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest
import torch
from conftest import random_configurations

import kernels
import plan
import planner as pl
import robot
import throw_task as tt


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Both packages built once, in a child process, into a temporary folder (about a minute)."""
    folder = str(tmp_path_factory.mktemp("kernels"))
    manifest = kernels.build(folder)
    assert manifest["fingerprint"] == kernels.fingerprint()
    return folder


def _states(n: int, dtype, seed: int):
    rng = np.random.default_rng(seed)
    q = random_configurations(n, seed=seed)
    rest = [rng.uniform(-1, 1, (n, 7)) * s for s in (2.5, 12.0, 9000.0)]
    return [torch.tensor(x, dtype=dtype).T.contiguous() for x in (q, *rest)]


@pytest.mark.slow
def test_compiled_kernels_equal_the_eager_functions_for_any_number_of_states(built):
    k, why = kernels.load(built)
    assert why is None and k is not None
    limits, nominal = tt.solver_limits(), robot.PandaLimits()
    for n in (2, 37, 5001, 10000):
        s32 = _states(n, torch.float32, n)
        torch.testing.assert_close(k.rows32(*s32), tt.constraint_rows(*s32, limits), rtol=1e-5, atol=2e-5)
        s64 = _states(n, torch.float64, n + 1)
        rows, worst, torque = k.report64(*s64)
        want = tt.state_report_rows(*s64, limits, nominal)
        torch.testing.assert_close(rows, want[0], rtol=0, atol=1e-10)
        torch.testing.assert_close(worst, want[1], rtol=0, atol=1e-10)
        torch.testing.assert_close(torque, want[2], rtol=0, atol=1e-9)
        # and the torques are the rigid-body inverse dynamics, not merely the eager code's
        ref = robot.inverse_dynamics(*(x.T for x in s64[:3]))
        torch.testing.assert_close(torque.T, ref, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_a_planner_with_the_kernels_plans_what_the_eager_planner_plans(built):
    import checkpoint_io
    from conftest import CHECKPOINT

    model, _ = checkpoint_io.load_checkpoint(CHECKPOINT)
    k, _ = kernels.load(built)
    fast, slow = pl.Planner(model, kernels=k), pl.Planner(model)
    assert fast.kernel_names() == {"rejection_check": "aot", "executed_check": "aot"}
    assert slow.kernel_names() == {"rejection_check": "eager", "executed_check": "eager"}
    tau = pl.target(1.6, 0.2, 0.3)
    a, b = fast.plan(tau, seed=4), slow.plan(tau, seed=4)
    assert a.schedule.n_feasible == b.schedule.n_feasible
    np.testing.assert_array_equal(a.q, b.q)  # the same candidate, decoded by the same float64 decoder
    np.testing.assert_allclose(a.effort, b.effort, rtol=0, atol=1e-9)
    assert a.margins == pytest.approx(dict(b.margins), abs=1e-10)


def test_the_fingerprint_changes_with_the_limits_it_compiles_in():
    base = kernels.fingerprint()
    assert kernels.fingerprint() == base  # deterministic
    wider = dataclasses.replace(tt.solver_limits(), v_max=tt.solver_limits().v_max + 0.1)
    assert kernels.fingerprint(limits=wider) != base
    assert kernels.fingerprint(nominal=dataclasses.replace(robot.PandaLimits(), w_max=3.0)) != base


@pytest.mark.slow
def test_stale_incomplete_or_missing_packages_are_refused_with_one_line(built, tmp_path):
    k, why = kernels.load(str(tmp_path / "nothing"))
    assert k is None and "no compiled kernels" in why and "python plan.py --warm-up" in why
    stale = str(tmp_path / "stale")
    shutil.copytree(built, stale)
    path = os.path.join(stale, kernels.MANIFEST)
    with open(path) as f:
        manifest = json.load(f)
    manifest["fingerprint"] = "0" * 64  # as if built from other constraint code or limits
    with open(path, "w") as f:
        json.dump(manifest, f)
    k, why = kernels.load(stale)
    assert k is None and "stale" in why and "--warm-up" in why and "\n" not in why
    partial = str(tmp_path / "partial")
    shutil.copytree(built, partial)
    os.remove(os.path.join(partial, kernels.FILES["report64"]))
    k, why = kernels.load(partial)
    assert k is None and "incomplete" in why and "report64.pt2" in why


@pytest.mark.slow
def test_the_cli_runs_the_packages_from_its_first_answer_and_eager_on_request(built, tmp_path, capsys):
    out = str(tmp_path / "a.mcap")
    assert plan.main(["--target", "1.4", "0.1", "--json", "--out", out, "--kernels-dir", built]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["kernels"] == {"rejection_check": "aot", "executed_check": "aot"}
    assert captured.err == ""
    args = ["--target", "1.4", "0.1", "--json", "--out", out, "--kernels-dir", built, "--eager"]
    assert plan.main(args) == 0
    eager = {"rejection_check": "eager", "executed_check": "eager"}
    assert json.loads(capsys.readouterr().out)["kernels"] == eager
