"""transitions.py: Ruckig's transitions in closed form against Ruckig and finite differences, and the
replacement of a transition that breaks a limit outside Ruckig's model by a slower one."""

import dataclasses
import functools
import os

import numpy as np
import torch

import robot
import throw_task as tt
import trajopt
import transitions
from conftest import ROOT


@functools.lru_cache(maxsize=1)
def _dataset() -> trajopt.ThrowDataset:
    return trajopt.ThrowDataset.load(os.path.join(ROOT, "data", "throws.pt"))


def _dataset_states(i: int, t: float) -> transitions.Boundary:
    """(q, dq, ddq) of dataset throw ``i`` at time ``t`` [s], float64: each (1, 7)."""
    data = _dataset()
    params = trajopt.CurveParams(*(x[i:i + 1].double() for x in (data.q0, data.qT, data.w, data.eta)))
    st = trajopt.evaluate(params, torch.tensor([t], dtype=torch.float64), data.curve)
    return transitions.Boundary(st.q[:, 0], st.dq[:, 0], st.ddq[:, 0])


def test_ruckig_transition_meets_both_states_and_holds_the_rate_limits_at_1khz():
    start, end = _dataset_states(0, 1.0), _dataset_states(200, 1.5)  # two throws, both moving
    lim = tt.solver_limits()
    tr = transitions.ruckig_transition(start, end, lim)
    assert tr is not None and tr.duration > 0
    assert abs(tr.duration * 1000 - round(tr.duration * 1000)) < 1e-9  # on the 1 kHz grid
    ends = tr.states(np.array([0.0, tr.duration]))
    for got, want in ((ends.q, (start.q, end.q)), (ends.dq, (start.dq, end.dq)),
                      (ends.ddq, (start.ddq, end.ddq))):
        assert float((got[0, 0] - want[0][0]).abs().max()) < 1e-9
        assert float((got[0, 1] - want[1][0]).abs().max()) < 1e-9
    t = np.arange(int(round(tr.duration * 1000)) + 1) / 1000.0
    st = tr.states(t)
    for x, limit in ((st.dq, lim.dq_max), (st.ddq, lim.ddq_max), (st.dddq, lim.dddq_max)):
        assert bool((x[0].abs() <= torch.tensor(limit, dtype=torch.float64) * (1 + 1e-9)).all())
    # the jerk read from Ruckig's profiles is the derivative of its acceleration
    h = 1e-7
    mid = t[1:-1] + 3e-4  # off the 1 ms grid
    fd = (tr.states(mid + h).ddq - tr.states(mid - h).ddq) / (2 * h)
    close = (fd - tr.states(mid).dddq).abs() <= 1e-6 * max(lim.dddq_max)
    assert float(close.double().mean()) > 0.98  # all but the few samples within h of a phase switch


def test_a_transition_that_breaks_the_torque_limit_is_caught_and_replaced_by_a_slower_one():
    start, end = _dataset_states(0, 1.0), _dataset_states(5, 1.0)
    lim = tt.solver_limits()
    fast = transitions.ruckig_transition(start, end, lim, 1.0)
    slow = transitions.ruckig_transition(start, end, lim, 0.35)

    def peak_torque(tr):
        t = np.arange(int(round(tr.duration * 1000)) + 1) / 1000.0
        st = tr.states(t)
        return robot.inverse_dynamics(st.q[0], st.dq[0], st.ddq[0]).abs().amax(0)

    p_fast, p_slow = peak_torque(fast), peak_torque(slow)
    j = int(torch.argmax(p_fast / p_slow))
    assert float(p_fast[j]) > 1.05 * float(p_slow[j])
    torque_max = list(lim.torque_max)
    torque_max[j] = float(p_fast[j] + p_slow[j]) / 2  # between the two: the fast one breaks it
    tight = dataclasses.replace(lim, torque_max=tuple(torque_max))
    assert not transitions.transition_ok(fast, tight) and transitions.transition_ok(fast, lim)
    tr, tried = transitions.transition_into(start, end, tight,
                                            transitions.TransitionConfig(max_duration=10.0))
    assert tr is not None and tried >= 2 and tr.scale < 1.0
    assert transitions.transition_ok(tr, tight)


def test_ruckig_transition_states_in_closed_form_equal_ruckigs_own_evaluation():
    rng = np.random.default_rng(3)
    lim = tt.solver_limits()
    checked = 0
    for _ in range(20):
        def state(scale):
            return transitions.Boundary(*(torch.tensor(rng.normal(size=(1, 7)) * s, dtype=torch.float64)
                                   for s in (0.5, scale, 4 * scale)))
        start, end = state(1.0), state(0.3)  # a start that may exceed the scaled limits: braking
        tr = transitions.ruckig_transition(start, end, lim, 0.35)
        if tr is None:
            continue
        t = np.linspace(0.0, tr.duration, 777)
        st = tr.states(t)
        ref = np.array([[*tr.trajectory.at_time(float(x))] for x in t])  # (L, 3, 7)
        for k, x in enumerate((st.q, st.dq, st.ddq)):
            np.testing.assert_allclose(x[0].numpy(), ref[:, k], atol=1e-9, rtol=0)
        checked += 1
    assert checked >= 10
