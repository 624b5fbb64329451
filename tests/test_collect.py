"""train.py collect / merge: sharding, resuming, and the dataset file format."""

import os

import pytest
import torch

import train
import trajopt

TINY = train.CollectConfig(runs_per_task=4, max_iters=60, first_tasks=3, compiled=False)


def _quiet(*_args, **_kwargs):
    pass


def _assert_same(a: trajopt.ThrowDataset, b: trajopt.ThrowDataset) -> None:
    for name in ("q0", "qT", "w", "eta", "tau", "task_index", "run_index", "iterations", "error",
                 "tasks", "attempts", "valid"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0, msg=name)


pytestmark = pytest.mark.slow  # every test here runs trajectory optimisation


@pytest.fixture(scope="module")
def unsharded(tmp_path_factory):
    work = tmp_path_factory.mktemp("one")
    train.collect(TINY, str(work), (0, 1), log=_quiet)
    return train.merge(TINY, str(work), str(work / "throws.pt"), log=_quiet), work


def test_shards_merged_equal_one_unsharded_run(unsharded, tmp_path):
    one, _ = unsharded
    for i in range(2):
        owned = train.collect(TINY, str(tmp_path), (i, 2), log=_quiet)
        assert owned == [k for k in range(3) if k % 2 == i]
    merged = train.merge(TINY, str(tmp_path), str(tmp_path / "throws.pt"), log=_quiet)
    _assert_same(one, merged)
    assert len(one) > 0  # the comparison is about real throws
    assert one.tasks.shape == (3, 3) and int(one.attempts.sum()) == 12


def test_merged_file_round_trips_with_its_format_version(unsharded):
    data, work = unsharded
    again = trajopt.ThrowDataset.load(str(work / "throws.pt"))
    _assert_same(data, again)
    assert again.config["collect"]["runs_per_task"] == 4
    blob = torch.load(str(work / "throws.pt"), weights_only=True)
    assert blob["format_version"] == trajopt.DATASET_VERSION


def test_collect_resumes_without_redoing_finished_tasks(unsharded, tmp_path):
    _, work = unsharded
    units = work / "units"
    stamp = os.path.getmtime(units / "task_00.pt")
    os.remove(units / "task_02.pt")
    lines = []
    train.collect(TINY, str(work), (0, 1), log=lambda *a, **k: lines.append(" ".join(map(str, a))))
    assert "2 already done" in lines[0]
    assert os.path.getmtime(units / "task_00.pt") == stamp
    assert (units / "task_02.pt").exists()


def test_resume_with_other_settings_is_refused(unsharded):
    _, work = unsharded
    with pytest.raises(ValueError, match="Use the same settings"):
        other = train.CollectConfig(runs_per_task=5, max_iters=60, first_tasks=3, compiled=False)
        train.collect(other, str(work), log=_quiet)


def test_merge_names_the_missing_tasks(tmp_path):
    train.collect(TINY, str(tmp_path), (0, 3), log=_quiet)
    with pytest.raises(ValueError, match=r"tasks \[1, 2\]"):
        train.merge(TINY, str(tmp_path), str(tmp_path / "x.pt"), log=_quiet)


def test_corrupt_or_wrong_version_dataset_gets_a_clear_error(unsharded, tmp_path):
    data, work = unsharded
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


def test_command_line_rejects_a_bad_shard(capsys):
    with pytest.raises(SystemExit):
        train.main(["collect", "--shard", "3/2"])
    assert "need 0 <= i < n" in capsys.readouterr().err
