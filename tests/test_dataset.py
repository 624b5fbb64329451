"""The shipped datasets (data/throws.pt, and data/heldout_*.pt that no model trains on): every
task covered, throws valid by independent checks, nothing shared between them; and the robot a
dataset records (old files are the Panda's), which collection and training check."""


import dataclasses
import os

import numpy as np
import pytest
import torch
from conftest import DATA, ROOT, independent_landing_error

import collect
import robots
import throw_task as tt
import trajopt

PANDA = robots.PANDA


def test_shipped_dataset_covers_every_seen_task_with_at_least_30_throws(dataset):
    torch.testing.assert_close(dataset.tasks, tt.seen_tasks(torch.float32))
    counts = torch.bincount(dataset.task_index, minlength=40)
    assert bool((counts >= 30).all()), counts
    torch.testing.assert_close(counts, dataset.valid)
    assert bool((dataset.valid <= dataset.attempts).all())


@pytest.mark.slow
def test_shipped_throws_pass_a_denser_check_and_land_within_1_cm(dataset):
    g = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(dataset), generator=g)[:150]
    params = trajopt.CurveParams(*(x[idx].double() for x in (dataset.q0, dataset.qT, dataset.w, dataset.eta)))
    tau = dataset.tau[idx].double()
    check = trajopt.dense_check(params, tau, tt.solver_limits(PANDA), PANDA.model, n_points=4001)
    assert bool(check.valid.all()), check.worst[~check.valid]
    q_eta, dq_eta = trajopt.release(params)
    for i in range(0, 150, 10):
        err = independent_landing_error(q_eta[i].numpy(), dq_eta[i].numpy(), tau[i].numpy())
        assert err < 0.0101
    # and against the nominal limits every category holds with room to spare
    nominal = trajopt.dense_check(params, tau, PANDA.limits, PANDA.model, n_points=1001)
    assert float(nominal.worst.max()) < 0
    assert np.all(dataset.eta.numpy() > 0) and np.all(dataset.eta.numpy() < 5)


@pytest.mark.parametrize("name, grid", [("heldout_seen.pt", "seen"), ("heldout_unseen.pt", "unseen")])
def test_held_out_datasets_share_no_throw_with_the_training_data(dataset, name, grid):
    held = trajopt.ThrowDataset.load(os.path.join(ROOT, "data", name))
    assert held.config["collect"]["seed"] != dataset.config["collect"]["seed"]
    assert held.config["collect"]["tasks"] == grid and len(held) >= 200
    # no held-out throw is (to 1e-4 rad) one of the training throws
    d = torch.cdist(held.q0.double(), dataset.q0.double()).min(1).values
    assert float(d.min()) > 1e-4
    assert float(held.error.max()) < 0.01  # valid throws, as the training ones


def test_the_shipped_dataset_records_no_robot_and_reads_as_the_pandas(dataset):
    blob = torch.load(DATA, map_location="cpu", weights_only=True)
    assert "robot" not in blob  # collected before datasets recorded their robot
    assert dataset.robot == "panda" and dataset.robot_fingerprint == "" and dataset.robot_note == ""
    again = trajopt.ThrowDataset.load(DATA, PANDA)  # asked for the Panda: accepted, no note
    assert again.robot == "panda" and again.robot_note == ""


def test_a_dataset_asked_for_another_robot_is_refused_naming_both():
    with pytest.raises(ValueError, match=r"throws\.pt holds throws of the panda; asked for the fr3"):
        trajopt.ThrowDataset.load(DATA, robots.FR3)


def test_a_saved_dataset_records_its_robot_and_its_fingerprint(dataset, tmp_path):
    fr3 = dataclasses.replace(dataset.rows(torch.arange(5)), robot="fr3",
                              robot_fingerprint=robots.FR3.fingerprint())
    path = str(tmp_path / "fr3.pt")
    fr3.save(path)
    blob = torch.load(path, map_location="cpu", weights_only=True)
    assert blob["robot"] == {"name": "fr3", "fingerprint": robots.FR3.fingerprint()}
    again = trajopt.ThrowDataset.load(path, robots.FR3)
    assert (again.robot, again.robot_fingerprint, again.robot_note) == ("fr3", robots.FR3.fingerprint(), "")
    assert again.digest() == fr3.digest() and len(again) == 5
    with pytest.raises(ValueError, match="holds throws of the fr3; asked for the panda"):
        trajopt.ThrowDataset.load(path, PANDA)
    # an edited description (a limit changed since the collection) loads, with a note naming both prints
    edited = robots.FR3.with_limits(v_max=2.5)
    noted = trajopt.ThrowDataset.load(path, edited)
    assert robots.FR3.fingerprint() in noted.robot_note and edited.fingerprint() in noted.robot_note
    with pytest.raises(ValueError, match="cannot join throws of fr3 and panda"):
        trajopt.ThrowDataset.join([dataset.rows(torch.arange(2)), fr3], config={})


def test_collection_refuses_units_or_a_dataset_of_another_robot_naming_both(dataset, tmp_path):
    """Units of the Panda in a workdir, then the FR3 collected into it: refused before any optimisation."""
    units = tmp_path / "units"
    units.mkdir()
    one_task = dataset.rows(torch.nonzero(dataset.task_index == 0).flatten())
    panda_unit = dataclasses.replace(one_task, robot="panda", robot_fingerprint=PANDA.fingerprint())
    panda_unit.save(str(units / "task_00.pt"))
    fr3 = collect.CollectConfig(robot="fr3", first_tasks=1, compiled=False)
    refused = "holds throws of the panda; this collection is for the fr3"
    with pytest.raises(ValueError, match="task_00.pt " + refused):
        collect.collect(fr3, str(tmp_path), log=lambda *a, **k: None)
    edited = dataclasses.replace(panda_unit, robot_fingerprint="0" * 12)  # the Panda, before a limit changed
    edited.save(str(units / "task_00.pt"))
    panda = dataclasses.replace(fr3, robot="panda")
    with pytest.raises(ValueError, match="another version of the panda's description"):
        collect.pending(panda, str(tmp_path))
    # merging the FR3's units over a file of the Panda's throws is refused, naming both
    fr3_unit = dataclasses.replace(one_task, robot="fr3", robot_fingerprint=robots.FR3.fingerprint(),
                                   config={**one_task.config, "collect": dataclasses.asdict(fr3)})
    fr3_unit.save(str(units / "task_00.pt"))
    out = tmp_path / "throws.pt"
    panda_unit.save(str(out))
    with pytest.raises(ValueError, match="throws.pt " + refused):
        collect.merge(fr3, str(tmp_path), str(out), log=lambda *a, **k: None)
    merged = collect.merge(fr3, str(tmp_path), str(tmp_path / "fr3.pt"), log=lambda *a, **k: None)
    assert merged.robot == "fr3"
    assert trajopt.ThrowDataset.load(str(tmp_path / "fr3.pt"), robots.FR3).robot == "fr3"
