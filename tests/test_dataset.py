"""The shipped dataset (data/throws.pt): every task covered, and its throws valid by independent checks."""


import numpy as np
import pytest
import torch
from conftest import independent_landing_error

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
