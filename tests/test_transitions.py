"""transitions.py: Ruckig's transitions in closed form against Ruckig and finite differences, and the
replacement of a transition that breaks a limit outside Ruckig's model by a slower one."""

import dataclasses
import functools
import os

import numpy as np
import pytest
import torch

import robot
import robots
import throw_task as tt
import trajopt
import transitions
from conftest import ROOT

LIMITS = tt.solver_limits(robots.PANDA)
ARM = robots.PANDA.model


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
    lim = LIMITS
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
    lim = LIMITS
    fast = transitions.ruckig_transition(start, end, lim, 1.0)
    slow = transitions.ruckig_transition(start, end, lim, 0.35)

    def peak_torque(tr):
        t = np.arange(int(round(tr.duration * 1000)) + 1) / 1000.0
        st = tr.states(t)
        return robot.inverse_dynamics(st.q[0], st.dq[0], st.ddq[0], ARM).abs().amax(0)

    p_fast, p_slow = peak_torque(fast), peak_torque(slow)
    j = int(torch.argmax(p_fast / p_slow))
    assert float(p_fast[j]) > 1.05 * float(p_slow[j])
    torque_max = list(lim.torque_max)
    torque_max[j] = float(p_fast[j] + p_slow[j]) / 2  # between the two: the fast one breaks it
    tight = dataclasses.replace(lim, torque_max=tuple(torque_max))
    assert not transitions.transition_ok(fast, tight, ARM) and transitions.transition_ok(fast, lim, ARM)
    tr, tried = transitions.transition_into(start, end, tight, ARM,
                                            transitions.TransitionConfig(max_duration=10.0))
    assert tr is not None and tried >= 2 and min(tr.scale) < 0.99  # a slower one than the first
    assert transitions.transition_ok(tr, tight, ARM)
    with pytest.raises(TypeError, match="model must be a robot.ArmModel"):  # the signature before the robot
        transitions.transition_into(start, end, tight, transitions.TransitionConfig())


def test_a_transition_is_checked_at_every_sample_once_and_a_break_between_the_first_samples_is_found(
        monkeypatch):
    """transition_ok checks every COARSE_EVERY-th sample first, then the rest: whichever single
    1 kHz sample breaks a row, the verdict is False, and a transition that holds has each of its
    samples evaluated exactly once; the verdict equals the rows of every sample at once."""
    start, end = _dataset_states(0, 1.0), _dataset_states(5, 1.0)
    tr = transitions.ruckig_transition(start, end, LIMITS, 1.0)
    n = int(round(tr.duration * 1000)) + 1
    every = tr.states(np.arange(n) / 1000.0)
    full = tt.constraint_vector(every.q, every.dq, every.ddq, every.dddq, LIMITS, ARM)
    assert transitions.transition_ok(tr, LIMITS, ARM) == bool(full.amax() <= 0) is True
    real = tt.constraint_vector
    seen = []

    def rows_breaking_at(bad):
        def rows(q, dq, ddq, dddq, *args, **kwargs):
            out = real(q, dq, ddq, dddq, *args, **kwargs)
            k = torch.round(torch.from_numpy(np.asarray(seen_times[-1])) * 1000).long()
            seen.extend(k.tolist())
            return torch.where((k == bad)[None, :, None], torch.ones_like(out), out)
        return rows

    seen_times = []
    states = tr.states

    def recording(t):
        seen_times.append(np.asarray(t))
        return states(t)

    monkeypatch.setattr(tr, "states", recording)
    for bad in (3, transitions.COARSE_EVERY, n - 2, n - 1, -1):  # -1: nothing breaks
        seen.clear()
        monkeypatch.setattr(tt, "constraint_vector", rows_breaking_at(bad))
        assert transitions.transition_ok(tr, LIMITS, ARM) is (bad == -1), bad
        if bad == -1:
            assert sorted(seen) == list(range(n))  # each sample once
        elif bad % transitions.COARSE_EVERY == 0 or bad == n - 1:
            assert len(seen) <= n // transitions.COARSE_EVERY + 2  # found among the first samples


def test_a_transition_through_a_report_is_reported_whole_once_and_keeps_every_samples_own_report():
    """With a report (here the eager function the kernels compile), a closed-form transition is
    reported in one call of all its samples, whether it holds or where it breaks; what it keeps at
    each sample is that sample's own report, its states the closed form's. A profile Ruckig
    evaluates sample by sample has its coarse samples reported first, a break among them ending the
    check there."""
    start, end = _dataset_states(0, 1.0), _dataset_states(5, 1.0)
    tr = transitions.ruckig_transition(start, end, LIMITS, 1.0)
    n = int(round(tr.duration * 1000)) + 1
    every = tr.states(np.arange(n) / 1000.0)
    cols = [x[0].T.contiguous() for x in (every.q, every.dq, every.ddq, every.dddq)]
    want = tt.state_report_rows(*cols, LIMITS, robots.PANDA.limits, ARM)
    assert bool(want[0].amax() <= 0)  # it holds
    calls = []

    def report(*states, bad=None, ref=cols):
        calls.append(states[0].shape[1])
        out = tt.state_report_rows(*states, LIMITS, robots.PANDA.limits, ARM)
        if bad is not None:  # break a row at the sample whose q is sample bad's
            hit = (states[0] == ref[0][:, bad:bad + 1]).all(0)
            out = (torch.where(hit[None], torch.ones_like(out[0]), out[0]), *out[1:])
        return out

    coarse = len(range(0, n, transitions.COARSE_EVERY)) + ((n - 1) % transitions.COARSE_EVERY != 0)
    assert tr._exact  # the closed form
    assert transitions.transition_ok(tr, LIMITS, ARM, report=report) and calls == [n]
    kept = tr.checked
    assert kept is not None and kept.report is report
    for got, state in zip((kept.q, kept.dq, kept.ddq, kept.dddq), (every.q, every.dq, every.ddq, every.dddq)):
        assert torch.equal(got, state[0])
    assert torch.equal(kept.worst, want[0].amax(0)) and torch.equal(kept.nominal, want[1].T)
    assert torch.equal(kept.torque, want[2].T) and torch.equal(kept.tcp_speed, want[3])
    for bad in (transitions.COARSE_EVERY, n - 1, 3):
        calls.clear()
        tr.checked = None
        assert transitions.transition_ok(tr, LIMITS, ARM, report=lambda *s, b=bad: report(*s, bad=b)) is False
        assert calls == [n] and tr.checked is None, bad
    # the state handed over to, as one more column of the same call: its own report, kept apart, and
    # outside the verdict (here a state beyond every limit: the transition still holds)
    calls.clear()
    tr.checked = None
    far = trajopt.States(*(x[:, -1:] * 10.0 for x in (every.q, every.dq, every.ddq, every.dddq)))
    assert transitions.transition_ok(tr, LIMITS, ARM, report=report, handover=far) and calls == [n + 1]
    h = tr.checked.handover
    twice = [torch.cat([x[0].T, x[0].T], 1) for x in (far.q, far.dq, far.ddq, far.dddq)]
    alone = tt.state_report_rows(*twice, LIMITS, robots.PANDA.limits, ARM)
    assert float(h.worst[0]) > 0 and torch.equal(h.worst, alone[0].amax(0)[:1])
    assert torch.equal(h.q, far.q[0]) and torch.equal(h.torque, alone[2].T[:1])
    assert torch.equal(tr.checked.worst, want[0].amax(0))  # the transition's own samples as before
    tr._exact = False  # as Ruckig's own evaluation: the coarse samples first
    try:
        slow = tr.states(np.arange(n) / 1000.0)  # its states as Ruckig evaluates them
        ref = [x[0].T.contiguous() for x in (slow.q, slow.dq, slow.ddq, slow.dddq)]
        for bad, reported in ((transitions.COARSE_EVERY, [coarse]), (n - 1, [coarse]), (3, [coarse, n]),
                              (None, [coarse, n])):
            calls.clear()
            tr.checked = None
            held = transitions.transition_ok(tr, LIMITS, ARM,
                                             report=lambda *s, b=bad: report(*s, bad=b, ref=ref))
            assert held is (bad is None) and calls == reported, bad
            assert (tr.checked is not None) is held
        worst = tt.state_report_rows(*ref, LIMITS, robots.PANDA.limits, ARM)[0].amax(0)
        assert torch.equal(tr.checked.worst, worst)  # the last try held: each sample's own report
    finally:
        tr._exact = True


def test_ruckig_transition_states_in_closed_form_equal_ruckigs_own_evaluation():
    rng = np.random.default_rng(3)
    lim = LIMITS

    def state(scale: float) -> transitions.Boundary:
        return transitions.Boundary(*(torch.tensor(rng.normal(size=(1, 7)) * s, dtype=torch.float64)
                                      for s in (0.5, scale, 4 * scale)))

    pairs = [(state(1.0), state(0.3)) for _ in range(20)]  # starts that may exceed the scaled limits: braking
    computed = [transitions.ruckig_transition(a, b, lim, 0.35) for a, b in pairs]
    found = [tr for tr in computed if tr is not None]
    assert len(found) >= 10
    for tr in found:
        t = np.linspace(0.0, tr.duration, 777)
        st = tr.states(t)
        ref = np.array([[*tr.trajectory.at_time(float(x))] for x in t])  # (L, 3, 7)
        for k, x in enumerate((st.q, st.dq, st.ddq)):
            np.testing.assert_allclose(x[0].numpy(), ref[:, k], atol=1e-9, rtol=0)


def test_an_fr3_transition_is_checked_against_its_position_based_velocity_envelope():
    """Ruckig knows the FR3's constant dq_max only: near a joint's end the position-based envelope
    (SPEC section 9, written out here) is tighter, and transition_ok must see it."""
    fr3 = robots.FR3
    lim = tt.solver_limits(fr3)
    q_end = np.array(fr3.ready, dtype=np.float64)
    q_end[0] = lim.q_max[0] - 0.05  # joint 1 ends 5 cm of radians from its margined maximum
    q_start = q_end.copy()
    q_start[0] -= 1.0
    zero = torch.zeros(1, 7, dtype=torch.float64)
    start = transitions.Boundary(torch.tensor(q_start)[None], zero, zero)
    end = transitions.Boundary(torch.tensor(q_end)[None], zero, zero)
    tr = transitions.ruckig_transition(start, end, lim, 1.0)
    assert tr is not None and tr.dof == 7
    n = int(round(tr.duration * 1000)) + 1
    st = tr.states(np.arange(n) / 1000.0)
    q, dq = st.q[0, :, 0].numpy(), st.dq[0, :, 0].numpy()
    # libfranka's rule at the margined limits: dq <= min(dq_max, max(0, -offset + sqrt(2 decel (q_max - q))))
    room = np.maximum(lim.q_max[0] - q, 0.0)
    envelope = -lim.dq_offset[0] + np.sqrt(2 * lim.dq_decel[0] * room)
    upper = np.minimum(lim.dq_max[0], np.maximum(0.0, envelope))
    breaks = bool((dq > upper + 1e-12).any())
    assert breaks  # a time-optimal approach at full speed outruns the envelope near the end
    assert transitions.transition_ok(tr, lim, fr3.model) is False
    # the same motion judged with the Panda's rows (no position-based rule) passes the velocity rows
    rows = tt.constraint_vector(st.q, st.dq, st.ddq, st.dddq, lim, fr3.model)[0]
    pvl = rows[:, tt.row_layout(lim).slice("PVL")]
    assert float(pvl.max()) > 0 and float(rows[:, tt.row_layout(lim).slice("JVL")].max()) <= 1e-9


def test_a_slower_transition_into_a_fast_state_keeps_what_its_ends_need_and_no_more():
    """A plan's state at its switch is often faster than a scaled limit: at half the velocity and
    acceleration limits Ruckig alone would find no way to reach it. The scaled limits are raised, per
    joint, to what the two ends need: the transition reaches the state, and at every 1 kHz sample each
    joint stays within max(scale x limit, its ends' own) and within the limit."""
    data = _dataset()
    i = 5
    eta = float(data.eta[i])
    start = _dataset_states(0, 1.0)
    end = _dataset_states(i, eta - 0.06)  # winding up into the release
    lim, scale = LIMITS, 0.5
    v, a = (torch.tensor(x, dtype=torch.float64) for x in (lim.dq_max, lim.ddq_max))
    assert bool((end.dq[0].abs() > scale * v).any()) and bool((end.ddq[0].abs() > scale * a).any())
    tr = transitions.ruckig_transition(start, end, lim, (scale, scale))
    assert tr is not None
    ends = tr.states(np.array([0.0, tr.duration]))
    for got, want in ((ends.q, end.q), (ends.dq, end.dq), (ends.ddq, end.ddq)):
        assert float((got[0, 1] - want[0]).abs().max()) < 1e-9
    st = tr.states(np.arange(int(round(tr.duration * 1000)) + 1) / 1000.0)
    for x, limit, s, b in ((st.dq, v, scale, (start.dq, end.dq)), (st.ddq, a, scale, (start.ddq, end.ddq))):
        allowed = torch.maximum(s * limit, torch.maximum(b[0][0].abs(), b[1][0].abs()) * (1 + 1e-3))
        assert bool((x[0].abs() <= torch.minimum(allowed, limit) * (1 + 1e-9)).all())
    # and it is slower than the full-limit transition where the ends leave room
    full = transitions.ruckig_transition(start, end, lim, 1.0)
    assert full is not None and tr.duration > full.duration


def test_a_slower_try_as_long_as_one_that_broke_a_row_is_not_checked_again(monkeypatch):
    """Where the velocity does not set the pace, the (1, 0.7) and (0.7, 0.7) scales give transitions
    of the same duration: the same motion. With every transition breaking a row (a torque limit no
    motion holds), each duration is checked once: as many checks as distinct durations, fewer than
    the scales, and no transition found. Two FR3 throws of its dataset, one winding up."""
    data = trajopt.ThrowDataset.load(os.path.join(ROOT, "data", "throws_fr3.pt"))
    lim = tt.solver_limits(robots.FR3)

    def state(i: int, t: float) -> transitions.Boundary:
        params = trajopt.CurveParams(*(x[i:i + 1].double() for x in (data.q0, data.qT, data.w, data.eta)))
        st = trajopt.evaluate(params, torch.tensor([t], dtype=torch.float64), data.curve)
        return transitions.Boundary(st.q[:, 0], st.dq[:, 0], st.ddq[:, 0])

    start, end = state(0, 1.0), state(25, float(data.eta[25]) - 0.06)
    cfg = transitions.TransitionConfig(max_duration=10.0)
    tries = [transitions.ruckig_transition(start, end, lim, s) for s in cfg.scales]
    distinct = len({round(tr.duration * 1000) for tr in tries if tr is not None})
    assert distinct < sum(tr is not None for tr in tries)
    tight = dataclasses.replace(lim, torque_max=tuple(0.01 * x for x in lim.torque_max))
    checked = []
    ok = transitions.transition_ok

    def counted(tr, *a, **kw):
        checked.append(round(tr.duration * 1000))
        return ok(tr, *a, **kw)

    monkeypatch.setattr(transitions, "transition_ok", counted)
    tr, tried = transitions.transition_into(start, end, tight, robots.FR3.model, cfg)
    assert tr is None and tried == len(cfg.scales)
    assert len(checked) == distinct == len(set(checked))
