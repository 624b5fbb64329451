"""The shipped datasets (data/throws.pt, and data/heldout_*.pt that no model trains on): every
task covered, throws valid by independent checks, nothing shared between them."""


import os

import numpy as np
import pytest
import torch
from conftest import ROOT, independent_landing_error

import robot
import throw_task as tt
import trajopt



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
    check = trajopt.dense_check(params, tau, tt.solver_limits(), n_points=4001)
    assert bool(check.valid.all()), check.worst[~check.valid]
    q_eta, dq_eta = trajopt.release(params)
    for i in range(0, 150, 10):
        err = independent_landing_error(q_eta[i].numpy(), dq_eta[i].numpy(), tau[i].numpy())
        assert err < 0.0101
    # and against the nominal limits every category holds with room to spare
    nominal = trajopt.dense_check(params, tau, robot.PandaLimits(), n_points=1001)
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
