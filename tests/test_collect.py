"""train.py collect in this process: resuming, merging, the dataset file format, and the robot it
records."""

import dataclasses
import os

import pytest
import torch

import collect
import robots
import throw_task as tt
import train
import trajopt

TINY = collect.CollectConfig(robot="panda", runs_per_task=4, max_iters=60, first_tasks=3, compiled=False)


def _quiet(*_args, **_kwargs):
    pass


def _assert_same(a: trajopt.ThrowDataset, b: trajopt.ThrowDataset) -> None:
    for name in ("q0", "qT", "w", "eta", "tau", "task_index", "run_index", "iterations", "error",
                 "tasks", "attempts", "valid"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0, msg=name)


pytestmark = pytest.mark.slow  # every test here runs trajectory optimisation


@pytest.fixture(scope="module")
def one_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("one")
    collect.collect(TINY, str(work), log=_quiet)
    return collect.merge(TINY, str(work), str(work / "throws.pt"), log=_quiet), work


def test_collection_is_deterministic_and_its_digest_ignores_only_timings(one_run, tmp_path):
    one, _ = one_run
    collect.collect(TINY, str(tmp_path), log=_quiet)
    again = collect.merge(TINY, str(tmp_path), str(tmp_path / "throws.pt"), log=_quiet)
    _assert_same(one, again)
    assert len(one) > 0  # the comparison is about real throws
    assert one.tasks.shape == (3, 3) and int(one.attempts.sum()) == 12
    assert one.digest() == again.digest()
    assert not torch.equal(one.task_seconds, again.task_seconds)  # wall clock differs, digest does not
    moved = dataclasses.replace(one, w=one.w.clone())
    moved.w.view(-1)[0] = torch.nextafter(moved.w.view(-1)[0], torch.tensor(1.0))  # one ulp
    assert moved.digest() != one.digest()


def test_merged_file_round_trips_with_its_format_version(one_run):
    data, work = one_run
    again = trajopt.ThrowDataset.load(str(work / "throws.pt"))
    _assert_same(data, again)
    assert again.config["collect"]["runs_per_task"] == 4
    blob = torch.load(str(work / "throws.pt"), weights_only=True)
    assert blob["format_version"] == trajopt.DATASET_VERSION
    assert blob["robot"] == {"name": "panda", "fingerprint": robots.PANDA.fingerprint()}


def test_collect_resumes_without_redoing_finished_tasks(one_run, tmp_path):
    _, work = one_run
    units = work / "units"
    stamp = os.path.getmtime(units / "task_00.pt")
    os.remove(units / "task_02.pt")
    lines = []
    collect.collect(TINY, str(work), log=lambda *a, **k: lines.append(" ".join(map(str, a))))
    assert "2 already done" in lines[0]
    assert os.path.getmtime(units / "task_00.pt") == stamp
    assert (units / "task_02.pt").exists()


def test_resume_with_other_settings_is_refused(one_run):
    _, work = one_run
    with pytest.raises(ValueError, match="Use the same settings"):
        other = dataclasses.replace(TINY, runs_per_task=5)
        collect.collect(other, str(work), log=_quiet)


def test_merge_names_the_missing_tasks(one_run, tmp_path):
    _, work = one_run
    os.makedirs(tmp_path / "units")
    (tmp_path / "units" / "task_00.pt").write_bytes((work / "units" / "task_00.pt").read_bytes())
    with pytest.raises(ValueError, match=r"tasks \[1, 2\]"):
        collect.merge(TINY, str(tmp_path), str(tmp_path / "x.pt"), log=_quiet)


def test_corrupt_or_wrong_version_dataset_gets_a_clear_error(one_run, tmp_path):
    data, work = one_run
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a dataset at all")
    with pytest.raises(ValueError, match="not a readable DMMP throw dataset"):
        trajopt.ThrowDataset.load(str(garbage))
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((work / "throws.pt").read_bytes()[:2000])
    with pytest.raises(ValueError, match="not a readable"):
        trajopt.ThrowDataset.load(str(truncated))
    blob = torch.load(str(work / "throws.pt"), weights_only=True)
    blob["format_version"] = 99
    future = tmp_path / "future.pt"
    torch.save(blob, str(future))
    with pytest.raises(ValueError, match="version 99"):
        trajopt.ThrowDataset.load(str(future))
    torch.save({"weights": torch.zeros(3)}, str(tmp_path / "other.pt"))
    with pytest.raises(ValueError, match="not a DMMP throw dataset"):
        trajopt.ThrowDataset.load(str(tmp_path / "other.pt"))


def test_command_line_rejects_a_bad_cluster_address(capsys):
    assert train.main(["collect", "--cluster", "local:zero"]) == 2
    err = capsys.readouterr().err
    assert "'local:zero'" in err and "tcp://HOST:PORT" in err


def test_resuming_a_panda_collection_for_the_fr3_is_refused_naming_both(one_run):
    _, work = one_run
    with pytest.raises(ValueError, match="holds throws of the panda; this collection is for the fr3"):
        collect.collect(dataclasses.replace(TINY, robot="fr3"), str(work), log=_quiet)


def test_an_fr3_unit_is_optimised_against_the_fr3s_limits_and_records_the_fr3():
    cfg = dataclasses.replace(TINY, robot="fr3", runs_per_task=6, max_iters=300)
    unit = collect.collect_task(0, collect.task_grid(cfg)[0], cfg, log=_quiet)
    assert unit.robot == "fr3" and unit.robot_fingerprint == robots.FR3.fingerprint()
    assert len(unit) >= 1  # the near, low task is easy for the FR3 too
    # every kept throw holds the FR3's margined limits, its position-based velocity rows included, on a
    # grid of its own (4,001 points), and its joints stay inside the FR3's ranges (not the Panda's)
    lim = tt.solver_limits(robots.FR3)
    st = trajopt.evaluate(unit.params, torch.linspace(0.0, 5.0, 4001))
    sat = tt.satisfaction(st.q, st.dq, st.ddq, st.dddq, lim, robots.FR3.model)
    assert "PVL" in sat.categories and bool(sat.all.all())
    assert bool((st.q[..., 5] > lim.q_min[5]).all())  # the FR3's joint 6 starts at 0.5409 + 0.02 rad


def test_near_edge_keeps_only_the_tasks_within_that_distance_of_the_fr3s_reach_edge():
    cfg = collect.CollectConfig(robot="fr3", near_edge=0.08)
    tasks = collect.task_grid(cfg)
    picked = {(round(float(torch.linalg.vector_norm(tasks[i, :2])), 3), round(float(tasks[i, 2]), 3))
              for i in collect.task_indices(cfg)}
    # the edge is 1.75 m at h = 0, 1.6 at 0.15, 1.5 at 0.3, linear between (robots.FR3.task_space)
    assert picked == {(1.7, 0.0), (1.6, 0.1), (1.5, 0.2), (1.5, 0.3)}
    every = collect.task_indices(dataclasses.replace(cfg, near_edge=0.0))
    assert set(collect.task_indices(cfg)) < set(every) and len(every) == 23
    with pytest.raises(ValueError, match="panda's task space has no reach edge"):
        collect.task_indices(collect.CollectConfig(robot="panda", near_edge=0.08))


def _synthetic(tasks: list[list[float]], throws_per_task: list[int], attempts: int,
               seed: int) -> trajopt.ThrowDataset:
    g = torch.Generator().manual_seed(seed)
    m = sum(throws_per_task)
    task_index = torch.repeat_interleave(torch.arange(len(tasks)), torch.tensor(throws_per_task))
    run_index = torch.cat([torch.randperm(attempts, generator=g)[:k] for k in throws_per_task])
    t = torch.tensor(tasks)
    return trajopt.ThrowDataset(
        q0=torch.randn(m, 7, generator=g), qT=torch.randn(m, 7, generator=g),
        w=torch.randn(m, 20, 7, generator=g),
        eta=torch.rand(m, generator=g), tau=t[task_index], task_index=task_index, run_index=run_index,
        iterations=torch.randint(1, 100, (m,), generator=g), seconds=torch.rand(m, dtype=torch.float64),
        error=torch.rand(m), tasks=t, attempts=torch.full((len(tasks),), attempts),
        valid=torch.tensor(throws_per_task), task_seconds=torch.rand(len(tasks), dtype=torch.float64),
        config={"curve": dataclasses.asdict(trajopt.CurveConfig())}, robot="fr3",
        robot_fingerprint=robots.FR3.fingerprint())


def test_join_sums_a_shared_task_and_keeps_every_throw_with_a_distinct_run(tmp_path):
    base = _synthetic([[1.1, 0.0, 0.0], [1.7, 0.0, 0.0]], [5, 2], attempts=8, seed=0)
    extra = _synthetic([[1.7, 0.0, 0.0], [1.5, 0.0, 0.3]], [6, 3], attempts=10, seed=1)
    joined = trajopt.ThrowDataset.join([base, extra], {"curve": base.config["curve"]})
    assert len(joined) == 16 and joined.tasks.shape == (3, 3)
    expected = torch.tensor([[1.1, 0.0, 0.0], [1.7, 0.0, 0.0], [1.5, 0.0, 0.3]])
    torch.testing.assert_close(joined.tasks, expected)
    assert joined.attempts.tolist() == [8, 18, 10] and joined.valid.tolist() == [5, 8, 3]
    # every throw's tau is its task's row, and (task, run) pairs are unique: the supplement's runs count on
    torch.testing.assert_close(joined.tasks[joined.task_index], joined.tau)
    pairs = {(int(k), int(r)) for k, r in zip(joined.task_index, joined.run_index)}
    assert len(pairs) == len(joined)
    assert int(joined.run_index[joined.task_index == 1].min()) >= 0
    assert (joined.run_index[7:13] >= 8).all()  # the supplement's throws at (1.7, 0) after the base's 8 runs
    torch.testing.assert_close(joined.q0, torch.cat([base.q0, extra.q0]))
    path = str(tmp_path / "joined.pt")
    joined.save(path)
    assert trajopt.ThrowDataset.load(path, robots.FR3).digest() == joined.digest()


def test_join_refuses_another_robot_or_curve_and_an_output_that_is_an_input(tmp_path):
    base = _synthetic([[1.1, 0.0, 0.0]], [2], attempts=4, seed=0)
    panda = dataclasses.replace(base, robot="panda", robot_fingerprint=robots.PANDA.fingerprint())
    with pytest.raises(ValueError, match="cannot join throws of fr3 and panda"):
        trajopt.ThrowDataset.join([base, panda], {})
    c2 = dataclasses.replace(base, config={"curve": dataclasses.asdict(trajopt.CurveConfig(form="c2"))})
    with pytest.raises(ValueError, match="another curve"):
        trajopt.ThrowDataset.join([base, c2], {})
    path = str(tmp_path / "a.pt")
    base.save(path)
    assert train.main(["join", path, "--out", path]) == 2
    assert trajopt.ThrowDataset.load(path).digest() == base.digest()  # nothing overwritten
