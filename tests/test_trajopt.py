"""trajopt.py: the eq. (2) curve against finite differences, Adam against an independent landing check,
and the dense check following the limits of the robot description it is given."""

import dataclasses
import math

import numpy as np
import pytest
import torch

import robot
import robots
import throw_task as tt
import trajopt
import trajopt_scipy
from conftest import independent_landing_error

CURVE = trajopt.CurveConfig()
PANDA = robots.PANDA
LIMITS = tt.solver_limits(PANDA)  # what every solver judges a Panda throw against
ARM = PANDA.model


def random_params(n: int, seed: int) -> trajopt.CurveParams:
    g = torch.Generator().manual_seed(seed)
    p = trajopt.initial_params(n, seed=seed, limits=LIMITS, dtype=torch.float64)
    w = 0.3 * torch.randn(n, CURVE.n_bases, 7, generator=g, dtype=torch.float64)
    return trajopt.CurveParams(p.q0, p.qT, w, p.eta)


# ------------------------------------------------------------------------------- curve
def test_curve_meets_its_boundary_conditions():
    p = random_params(5, seed=0)
    st = trajopt.evaluate(p, torch.tensor([0.0, CURVE.horizon], dtype=torch.float64))
    torch.testing.assert_close(st.q[:, 0], p.q0)
    torch.testing.assert_close(st.q[:, 1], p.qT)
    assert st.dq.abs().max() < 1e-12  # at rest at both ends
    assert st.ddq.abs().max() > 1e-2  # eq. (2): its acceleration steps at the ends


def test_c2_curve_meets_position_velocity_and_acceleration_at_both_ends():
    curve = trajopt.CurveConfig(form="c2")
    p = random_params(5, seed=0)
    st = trajopt.evaluate(p, torch.tensor([0.0, CURVE.horizon], dtype=torch.float64), curve)
    torch.testing.assert_close(st.q[:, 0], p.q0)
    torch.testing.assert_close(st.q[:, 1], p.qT)
    assert st.dq.abs().max() < 1e-12 and st.ddq.abs().max() < 1e-12
    assert st.dddq.abs().max() > 1e-3  # a true rest-to-rest curve still has an end jerk


def test_unknown_curve_form_is_refused_naming_the_accepted_ones():
    with pytest.raises(ValueError, match="eq2, c2"):
        trajopt.CurveConfig(form="cubic")


@pytest.mark.parametrize("form", trajopt.CURVE_FORMS)
def test_curve_derivatives_match_central_finite_differences(form):
    curve = trajopt.CurveConfig(form=form)
    p = random_params(3, seed=1)
    t = torch.linspace(0.3, 4.7, 23, dtype=torch.float64)
    h = 1e-5
    st, plus, minus = (trajopt.evaluate(p, x, curve) for x in (t, t + h, t - h))
    for lower, higher in (("q", "dq"), ("dq", "ddq"), ("ddq", "dddq")):
        fd = (getattr(plus, lower) - getattr(minus, lower)) / (2 * h)
        exact = getattr(st, higher)
        assert (fd - exact).abs().max() <= 1e-5 * (1 + exact.abs().max()), higher


def test_curve_evaluates_per_problem_times_like_shared_times():
    p = random_params(4, seed=2)
    t = torch.linspace(0, 5, 9, dtype=torch.float64)
    shared = trajopt.evaluate(p, t)
    per = trajopt.evaluate(p, t.expand(4, 9))
    torch.testing.assert_close(shared.dddq, per.dddq)
    q_eta, dq_eta = trajopt.release(p)
    for i in range(4):
        one = trajopt.evaluate(p[i:i + 1], p.eta[i:i + 1])
        torch.testing.assert_close(q_eta[i], one.q[0, 0])
        torch.testing.assert_close(dq_eta[i], one.dq[0, 0])


def test_initialisation_is_the_papers_and_reproducible():
    a, b, c = (trajopt.initial_params(32, seed=s, limits=LIMITS) for s in (7, 7, 8))
    torch.testing.assert_close(a.q0, b.q0)
    assert not torch.allclose(a.q0, c.q0)
    assert bool((a.w == 0).all()) and bool((a.eta == 2.0).all())
    for q in (a.q0, a.qT):
        assert bool((q > torch.tensor(LIMITS.q_min)).all()) and bool((q < torch.tensor(LIMITS.q_max)).all())


@pytest.mark.parametrize("description", [robots.PANDA, robots.FR3], ids=lambda d: d.name)
def test_initialisation_draws_inside_the_joint_range_of_the_robot_it_is_given(description):
    lim = tt.solver_limits(description)
    p = trajopt.initial_params(500, seed=0, limits=lim, dtype=torch.float64)
    assert p.q0.shape == (500, description.dof) and p.w.shape == (500, CURVE.n_bases, description.dof)
    lo, hi = torch.tensor(lim.q_min, dtype=torch.float64), torch.tensor(lim.q_max, dtype=torch.float64)
    for q in (p.q0, p.qT):
        assert bool(((q > lo) & (q < hi)).all())
    # the FR3's joint 6 range, [0.5409, 4.5205] rad, is not the Panda's [-0.0175, 3.7525]: the draws follow it
    span = float(p.q0[:, 5].max() - p.q0[:, 5].min())
    assert span > 0.8 * (hi[5] - lo[5])


def test_packing_round_trips_and_infers_the_number_of_joints():
    p = random_params(3, seed=5)
    x = p.pack()
    assert x.shape == (3, (CURVE.n_bases + 2) * 7 + 1)
    back = trajopt.CurveParams.unpack(x, CURVE.n_bases)
    for name in ("q0", "qT", "w", "eta"):
        assert torch.equal(getattr(back, name), getattr(p, name)), name
    with pytest.raises(ValueError, match="columns"):
        trajopt.CurveParams.unpack(x[:, 1:], CURVE.n_bases)


# ------------------------------------------------------------------------------- validity
@pytest.mark.slow
def test_dense_check_rejects_a_limit_broken_only_between_coarse_samples():
    # One basis on joint 7 makes a smooth acceleration bump; scale it so that its peak is 1 %
    # over the margined limit, and put 100 coarse samples so that the peak falls between two.
    base = trajopt.CurveParams(torch.zeros(1, 7, dtype=torch.float64), torch.zeros(1, 7, dtype=torch.float64),
                               torch.zeros(1, CURVE.n_bases, 7, dtype=torch.float64),
                               torch.tensor([2.0], dtype=torch.float64))
    q_home = torch.tensor([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8], dtype=torch.float64)
    base.q0[:] = q_home
    base.qT[:] = q_home
    base.w[0, 9, 6] = 1.0
    fine = torch.linspace(0, 5, 200_001, dtype=torch.float64)
    ddq = trajopt.evaluate(base, fine).ddq[0, :, 6].abs()
    limit = LIMITS.ddq_max[6]
    base.w[0, 9, 6] = 1.01 * limit / float(ddq.max())
    t_peak = float(fine[trajopt.evaluate(base, fine).ddq[0, :, 6].abs().argmax()])
    spacing = 5.0 / 100
    coarse = torch.tensor([t_peak + (k + 0.5) * spacing for k in range(-50, 50)], dtype=torch.float64)
    coarse = coarse[(coarse >= 0) & (coarse <= 5)]
    st = trajopt.evaluate(base, coarse)
    sat = tt.satisfaction(st.q, st.dq, st.ddq, st.dddq, LIMITS, ARM)
    assert bool(sat.all[0]), "the coarse samples should miss the violation"
    check = trajopt.dense_check(base, torch.tensor([[1.5, 0.0, 0.1]], dtype=torch.float64), LIMITS, ARM)
    assert not bool(check.valid[0])
    categories = tt.row_layout(LIMITS).categories
    jal = check.worst[0, categories.index("JAL")]
    assert 0 < float(jal) < 0.02
    others = [i for i, c in enumerate(categories) if c not in ("JAL", "JTL")]
    assert bool((check.worst[0, others] <= 0).all())
    with pytest.raises(ValueError, match="at least 1,000"):
        trajopt.dense_check(base, torch.tensor([[1.5, 0.0, 0.1]]), LIMITS, ARM, n_points=100)


def _shipped_throw(dataset, i: int) -> tuple[trajopt.CurveParams, torch.Tensor]:
    fields = (dataset.q0, dataset.qT, dataset.w, dataset.eta)
    params = trajopt.CurveParams(*(x[i:i + 1].double() for x in fields))
    return params, dataset.tau[i:i + 1].double()


def test_changing_one_limit_of_the_description_changes_what_the_dense_check_accepts(dataset):
    """A shipped (valid) Panda throw against the Panda with joint j's acceleration limit set around the
    throw's own peak, found by central differences of q on a fine grid (not the closed-form ddq)."""
    params, tau = _shipped_throw(dataset, 0)
    h = 1e-4
    t = torch.arange(0.0, CURVE.horizon + h / 2, h, dtype=torch.float64)
    q = trajopt.evaluate(params, t).q[0].numpy()
    ddq_fd = np.abs(q[2:] - 2 * q[1:-1] + q[:-2]) / h ** 2  # (L - 2, 7)
    peak = ddq_fd.max(0)
    j = int(np.argmax(peak / np.asarray(PANDA.limits.ddq_max)))  # the joint nearest its limit
    rate = robot.SafetyMargin().rate  # the solvers' margin: they hold ddq to (1 - rate) ddq_max
    verdicts = {}
    for factor in (0.95, 1.05):  # the margined limit 5 % under / over the throw's peak
        ddq_max = list(PANDA.limits.ddq_max)
        ddq_max[j] = factor * float(peak[j]) / (1 - rate)
        edited = PANDA.with_limits(ddq_max=tuple(ddq_max))
        lim = tt.solver_limits(edited)
        check = trajopt.dense_check(params, tau, lim, edited.model)
        worst = dict(zip(tt.row_layout(lim).categories, check.worst[0].tolist()))
        verdicts[factor] = (bool(check.valid[0]), worst)
    assert verdicts[0.95][0] is False and verdicts[0.95][1]["JAL"] > 0
    assert all(v <= 0 for c, v in verdicts[0.95][1].items() if c != "JAL")  # nothing else broke
    assert verdicts[1.05][0] is True and verdicts[1.05][1]["JAL"] <= 0
    # and the unedited description accepts it, as the dataset filter did
    assert bool(trajopt.dense_check(params, tau, LIMITS, ARM).valid[0])


# ------------------------------------------------------------------------------- Adam
@pytest.fixture(scope="module")
def adam_solution():
    tau = torch.tensor([[1.3, 0.0, 0.1]]).expand(12, 3)
    res = trajopt.adam(tau, trajopt.initial_params(12, seed=3, limits=LIMITS), PANDA,
                       trajopt.AdamConfig(max_iters=800))
    return tau, res


@pytest.mark.slow
def test_short_adam_run_converges_to_a_valid_throw(adam_solution):
    tau, res = adam_solution
    assert int(res.converged.sum()) >= 6, res.history
    ok = res.converged
    params = res.params[ok]
    nominal = trajopt.dense_check(params, tau[ok].double(), PANDA.limits, ARM, n_points=2001)
    assert bool(nominal.valid.all())  # valid against the margined limits implies the nominal ones
    q_eta, dq_eta = trajopt.release(params)
    for i in range(int(ok.sum())):
        err = independent_landing_error(q_eta[i].double().numpy(), dq_eta[i].double().numpy(),
                                        tau[0].double().numpy())
        assert err < 0.01
    assert bool((res.iterations[ok] < 800).all())


@pytest.mark.slow
def test_converged_problems_leave_the_batch(adam_solution):
    _, res = adam_solution
    ok = res.converged
    # Converged problems stop at their own iteration; the stragglers ran to the cap.
    assert int(res.iterations[ok].unique().numel()) > 1
    assert bool((res.iterations[~ok] == 800).all())
    active = [a for _, a, _ in res.history]
    assert active == sorted(active, reverse=True)


@pytest.mark.slow
def test_slsqp_baseline_accepts_an_already_valid_throw(adam_solution):
    tau, res = adam_solution
    i = int(torch.nonzero(res.converged)[0])
    init = trajopt.CurveParams.unpack(res.params[i:i + 1].pack().double(), CURVE.n_bases)
    out = trajopt_scipy.scipy_solve(tau[0].double(), init, PANDA,
                              trajopt_scipy.ScipyConfig(method="SLSQP", max_iters=5, time_limit=60))
    assert out.converged, out.message
    assert out.error < 0.01


@pytest.mark.slow
def test_cobyla_baseline_stops_within_its_budget_and_reports_honestly():
    tau = torch.tensor([1.5, 0.0, 0.1], dtype=torch.float64)
    init = trajopt.initial_params(1, seed=4, limits=LIMITS, dtype=torch.float64)
    cfg = trajopt_scipy.ScipyConfig(method="COBYLA", max_iters=200, time_limit=20)
    out = trajopt_scipy.scipy_solve(tau, init, PANDA, cfg)
    assert out.seconds < 30
    # Judge the result independently of scipy_solve's own dense check: the landing from FK and
    # the Jacobian in closed form, the limits on 4,001 points instead of 1,001.
    q_eta, dq_eta = trajopt.release(out.params)
    p = robot.forward_kinematics(q_eta[0], ARM).frame("tcp")[1].numpy()
    v = (robot.jacobian(q_eta[0], ARM, "tcp")[:3] @ dq_eta[0]).numpy()
    err, reaches = _landing_or_surrogate(p, v, tau.numpy())
    assert out.error == pytest.approx(err, abs=1e-9)  # the reported error is the landing error (or surrogate)
    st = trajopt.evaluate(out.params, torch.linspace(0.0, CURVE.horizon, 4001, dtype=torch.float64))
    sat = tt.satisfaction(st.q[0], st.dq[0], st.ddq[0], st.dddq[0], LIMITS, ARM)
    holds = all(bool(sat[c]) for c in sat.categories)
    inside = 0 < float(out.params.eta[0]) < CURVE.horizon
    assert out.converged == (reaches and err < 0.01 and holds and inside)
    with pytest.raises(ValueError, match="SLSQP, COBYLA"):
        trajopt_scipy.scipy_solve(tau, init, PANDA, trajopt_scipy.ScipyConfig(method="BFGS"))


def _landing_or_surrogate(p: np.ndarray, v: np.ndarray, target: np.ndarray) -> tuple[float, bool]:
    """Written out from SPEC section 8: the ball from p, v (3,) comes down through z = h at
    t = (v_z + sqrt(D)) / g, D = v_z^2 + 2 g (p_z - h), if D >= 0 and t > 0; the error is then the
    distance there to the target. Otherwise the documented surrogate: the point at max(0, v_z / g)
    (the apex, or the release). Returns (error [m], whether it comes down through h)."""
    g, h = 9.81, float(target[2])
    D = v[2] ** 2 + 2 * g * (p[2] - h)
    t_cross = (v[2] + math.sqrt(D)) / g if D >= 0 else -1.0
    crosses = D >= 0 and t_cross > 0
    t = max(0.0, t_cross if D >= 0 else v[2] / g)
    point = p + v * t - np.array([0.0, 0.0, 0.5 * g * t * t])
    return float(np.linalg.norm(point - target)), crosses


def test_the_window_term_adds_the_landing_errors_at_the_offset_releases():
    # J + penalty as before, plus window_weight x mean over eta -+ offsets of the squared landing
    # error of a ball released there, each from the curve evaluated at that instant.
    init = trajopt.initial_params(3, seed=4, limits=LIMITS)
    tau = torch.tensor([[1.5, 0.0, 0.1], [1.2, 0.3, 0.0], [1.9, -0.2, 0.3]])
    t = torch.linspace(0.1, 4.9, 40)
    plain_cfg = trajopt.AdamConfig()
    cfg = dataclasses.replace(plain_cfg, window_offsets=(0.005, 0.01), window_weight=2.0)
    curve = trajopt.CurveConfig()
    plain, _, _ = trajopt.penalised_loss(init, tau, t, LIMITS, ARM, plain_cfg, curve)
    windowed, _, _ = trajopt.penalised_loss(init, tau, t, LIMITS, ARM, cfg, curve)
    errs = []
    for d in (-0.01, -0.005, 0.005, 0.01):
        st = trajopt.evaluate(init, init.eta[:, None] + d, curve)
        e, _ = tt.task_error(st.q[:, 0], st.dq[:, 0], tau, ARM, task_space=None)
        errs.append(e ** 2)
    torch.testing.assert_close(windowed - plain, 2.0 * torch.stack(errs, 1).mean(1), rtol=1e-5, atol=1e-7)
