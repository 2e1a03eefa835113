"""Tests of the projected Gauss-Newton planner (issue 4's Must-show list)."""

import numpy as np
import pytest

import cavityplan
from cavityplan import (
    DepthModel,
    PlanConstraints,
    PlanSettings,
    PlanStatus,
    cavity_jacobian,
    plan,
    plan_many,
    predict_cavity,
)
from cavityplan.experiments import table2 as t2
from cavityplan.planning import default_bounds

MODELS = t2.reference_models()
PRE = t2.default_surface(0)


def target(model, x, pre=PRE):
    return predict_cavity(pre, x[:3], x[3:], model).points


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def rows_from(lower, upper, ineq=None):
    """Numpy copy of the planner's inequality rows G X <= h (user rows first, then bounds)."""
    g, h = [], []
    if ineq is not None:
        a, b = ineq
        for r, bb in zip(np.atleast_2d(a), np.atleast_1d(b)):
            g.append(r)
            h.append(-bb)
    for i in range(6):
        if np.isfinite(lower[i]):
            r = np.zeros(6)
            r[i] = -1
            g.append(r)
            h.append(-lower[i])
        if np.isfinite(upper[i]):
            r = np.zeros(6)
            r[i] = 1
            g.append(r)
            h.append(upper[i])
    return np.array(g), np.array(h)


def violation(x, lower, upper, ineq=None, z=0.0):
    g, h = rows_from(lower, upper, ineq)
    return max(abs(x[2] - z), float(np.max(g @ x - h, initial=0.0)))


# --------------------------------------------------------------------------- Table II


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("protocol", ["paper", "stress"])
def test_table2_protocols_all_cases_succeed(name, protocol):
    res = t2.run_protocol(MODELS[name], protocol, seed=0)
    s = res.summary
    assert s["cases"] == 225
    assert s["successes"] == 225, (name, protocol, s["statuses"])
    assert s["false_success"] == 0
    assert s["max_constraint_violation"] <= 1e-10
    assert all(r["status"] == "converged" for r in res.records)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("protocol", ["paper", "stress"])
def test_table2_unit_mode(name, protocol):
    s = t2.run_protocol(MODELS[name], protocol, seed=0, mode="unit").summary
    assert s["successes"] == 225 and s["false_success"] == 0


def test_protocol_cases_follow_the_spec():
    x_gt, x0, meta = t2.cases("paper", seed=3)
    assert x_gt.shape == x0.shape == (225, 6)
    np.testing.assert_allclose(np.linalg.norm(x_gt[:, 3:], axis=1), 1.0)
    assert np.all(np.abs(x0[:, :2]) <= 0.5) and np.all(x0[:, 2] == 0.0)
    assert len({m["theta_gt"] for m in meta}) == 25
    assert {m["offset"] for m in meta} == {(a, b) for a in (-15.0, 0.0, 15.0) for b in (-15.0, 0.0, 15.0)}
    # the untilted truth lies on the paper's bound v_z >= -1
    assert np.any(np.all(x_gt[:, 3:] == [0.0, 0.0, -1.0], axis=1))
    _, xs, _ = t2.cases("stress", seed=3)
    assert np.abs(xs[:, :2]).max() > 0.5
    with pytest.raises(ValueError, match="protocol"):
        t2.cases("nope")


def test_reference_models_are_craters_of_different_shapes():
    for name, m in MODELS.items():
        assert m(np.array([0.0]))[0] > 0.1, name
        assert abs(m(np.array([3.0]))[0]) < 1e-3, name
    assert {m.hidden for m in MODELS.values()} == {1, 3, 6}


# --------------------------------------------------------------------------- the QP step


def _dense_kkt_step(model, pre, tg, x, lam, lower, upper, ineq, du):
    """Independent numpy solution of the damped GN QP given the active set read off du."""
    J = cavity_jacobian(pre, x[:3], x[3:], model).reshape(-1, 6)
    r = (predict_cavity(pre, x[:3], x[3:], model).points - tg).ravel()
    H = J.T @ J + lam * np.eye(6)
    g = J.T @ r
    G, h = rows_from(lower, upper, ineq)
    E = np.array([[0, 0, 1.0, 0, 0, 0]])  # p_c,z fixed: dz = 0
    slack = h - G @ x
    act = np.where(np.abs(G @ du - slack) <= 1e-9)[0]
    A = np.vstack([E, G[act]])
    b = np.concatenate([[0.0], slack[act]])
    k = A.shape[0]
    K = np.block([[H, A.T], [A, np.zeros((k, k))]])
    sol = np.linalg.solve(K, np.concatenate([-g, b]))
    return sol[:6], sol[6 + 1 :], act, G, slack


@pytest.mark.parametrize("case", ["bound", "general"])
def test_qp_step_equals_dense_kkt_solution(case):
    model = MODELS["slp_medium_deep"]
    # the target needs v_z = -1.2, outside the box: the step must stop at v_z = -1
    x_gt = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -1.2])
    tg = target(model, x_gt)
    lower, upper = default_bounds(PRE)
    x = np.array([0.2, -0.1, 0.0, 0.1, -0.1, -0.95])
    ineq = None
    if case == "general":
        # v_x + v_y <= 0.15 (a general linear limit) and p_c,x - p_c,y <= 0.31
        ineq = (np.array([[0, 0, 0, 1.0, 1.0, 0], [1.0, -1.0, 0, 0, 0, 0]]), np.array([-0.15, -0.31]))
        x = np.array([0.2, -0.1, 0.0, 0.1, 0.0, -0.9])
    a, b = ineq if ineq is not None else (np.zeros((0, 6)), np.zeros(0))
    lam = 0.5
    d = cavityplan._core.damped_step(
        PRE, tg, model._net, x, lower, upper, np.array([[0, 0, -1.0, 0, 0, 0]]), np.array([0.0]), a, b, lam
    )
    du = d["du"]
    assert d["kind"] == "polished" and len(d["active"]) >= 1
    ref, mult, act, G, slack = _dense_kkt_step(model, PRE, tg, x, lam, lower, upper, ineq, du)
    assert len(act) == len(d["active"])
    np.testing.assert_allclose(du, ref, rtol=1e-9, atol=1e-12)
    # KKT: primal feasible, multipliers >= 0 -> the unique minimiser of the strictly convex QP
    assert np.all(G @ du - slack <= 1e-12)
    assert np.all(mult >= -1e-10)


def test_unconstrained_step_needs_no_qp():
    model = MODELS["slp_medium_deep"]
    x_gt = np.concatenate([[0, 0, 0], t2.rotation(15, -15) @ [0, 0, -1.0]])
    tg = target(model, x_gt)
    lower, upper = default_bounds(PRE)
    x = x_gt + np.array([0.05, -0.03, 0.0, 0.02, 0.01, 0.03])
    d = cavityplan._core.damped_step(
        PRE, tg, model._net, x, lower, upper, np.array([[0, 0, -1.0, 0, 0, 0]]), np.array([0.0]),
        np.zeros((0, 6)), np.zeros(0), 1e-3,
    )  # fmt: skip
    assert d["kind"] == "unconstrained" and d["active"] == []
    ref, _, act, _, _ = _dense_kkt_step(model, PRE, tg, x, 1e-3, lower, upper, None, d["du"])
    assert len(act) == 0
    np.testing.assert_allclose(d["du"], ref, rtol=1e-9, atol=1e-13)


# --------------------------------------------------------------------------- feasibility, convergence


@pytest.mark.parametrize("mode", ["free", "unit"])
def test_every_iterate_is_feasible(mode):
    model = MODELS["mlp3_narrow_deep"]
    ineq = (np.array([[0, 0, 0, 1.0, -1.0, 0], [0, 1.0, 0, 0, 0, 0.5]]), np.array([-0.3, -0.4]))
    cb = (np.array([-1.0, -0.8, -np.inf]), np.array([0.9, 1.0, np.inf]))
    for x_gt, x0 in [
        (np.concatenate([[0, 0, 0], t2.rotation(30, 15) @ [0, 0, -1.0]]), np.array([1.5, -1.2, 0.0, 0.3, 0.3, -1.2])),
        (np.array([0.0, 0.0, 0.0, 0.0, 0.0, -1.0]), np.array([0.8, 0.9, 0.0, 0.5, -0.5, -0.7])),
    ]:
        tg = target(model, x_gt)
        r = plan(PRE, tg, model, x0, center_bounds=cb, inequalities=ineq, mode=mode, trace=True)
        its = r["iterates"]
        assert its.shape[0] >= 3
        lower = np.concatenate([cb[0], [-1, -1, -1]])
        upper = np.concatenate([cb[1], [1, 1, 1]])
        for x in its:
            assert violation(x, lower, upper, ineq) <= 1e-10
            if mode == "unit":
                assert abs(np.linalg.norm(x[3:]) - 1) <= 1e-12
        assert violation(r.x, lower, upper, ineq) <= 1e-10
        assert r.constraint_violation <= 1e-10


@pytest.mark.parametrize("name", ["slp_wide_deep", "mlp3_narrow_deep", "mlp6_two_stage"])
def test_zero_residual_converges_quadratically(name):
    """Measured (errors |X_k - X_gt|): slp_wide_deep 4.3e-1, 1.5e-1, 1.5e-2, 1.5e-4, 1.7e-8, 2.1e-16;
    e_{k+1} / e_k^2 stays within 0.2 .. 7 for the three models (docs/planner.md)."""
    model = MODELS[name]
    x_gt = np.concatenate([[0.0, 0.0, 0.0], t2.rotation(15, 30) @ [0, 0, -1.0]])
    tg = target(model, x_gt)
    x0 = np.concatenate([[0.3, -0.2, 0.0], t2.rotation(5, 20) @ [0, 0, -1.0]])
    r = plan(PRE, tg, model, x0, coarse=False, recover=False, trace=True)
    assert r.success
    e = np.linalg.norm(r["iterates"] - x_gt, axis=1)
    # the local rate: e_{k+1} <= C e_k^2 once e_k < 1e-2 (C ~ curvature / smallest GN eigenvalue)
    tail = [(a, b) for a, b in zip(e[:-1], e[1:]) if a < 5e-2 and b > 1e-15]
    assert len(tail) >= 2
    assert all(b <= 10.0 * a * a for a, b in tail), list(zip(e[:-1], e[1:]))
    assert e[-1] <= 1e-12


# --------------------------------------------------------------------------- infeasible, plateau, noise


def test_lower_above_upper_is_infeasible():
    model = MODELS["slp_medium_deep"]
    tg = target(model, np.array([0, 0, 0, 0, 0, -1.0]))
    r = plan(PRE, tg, model, [0, 0, 0, 0, 0, -1.0], center_bounds=([1.0, -2, -np.inf], [-1.0, 2, np.inf]))
    assert r.status == PlanStatus.INFEASIBLE and not r.success
    assert "lower bound 1 exceeds upper bound -1 on p_c,x" in r.message
    assert np.all(np.isnan(r.x))


def test_equality_outside_bounds_is_infeasible():
    model = MODELS["slp_medium_deep"]
    tg = target(model, np.array([0, 0, 0, 0, 0, -1.0]))
    r = plan(PRE, tg, model, [0, 0, 0, 0, 0, -1.0], center_z=5.0, center_bounds=([-2, -2, -1.0], [2, 2, 1.0]))
    assert r.status == PlanStatus.INFEASIBLE
    assert "p_c,z = 5 outside its bounds [-1, 1]" in r.message


def test_contradictory_general_inequalities_are_infeasible():
    model = MODELS["slp_medium_deep"]
    tg = target(model, np.array([0, 0, 0, 0, 0, -1.0]))
    # v_x + v_y >= 0.5 and v_x + v_y <= 0.2
    ineq = (np.array([[0, 0, 0, -1.0, -1.0, 0], [0, 0, 0, 1.0, 1.0, 0]]), np.array([0.5, -0.2]))
    r = plan(PRE, tg, model, [0, 0, 0, 0, 0, -1.0], inequalities=ineq)
    assert r.status == PlanStatus.INFEASIBLE
    assert "infeasible constraints" in r.message


def test_plateau_is_reported_honestly_without_recovery():
    model = MODELS["slp_narrow_shallow"]
    x_gt = np.array([0, 0, 0, 0, 0, -1.0])
    tg = target(model, x_gt)
    # crater started in the box corner, off the cloud (radius 1.5 mm): no gradient reaches it
    x0 = np.array([2.0, 2.0, 0.0, 0.0, 0.0, -1.0])
    r = plan(PRE, tg, model, x0, recover=False)
    assert r.status == PlanStatus.PLATEAU and not r.success
    assert "plateau" in r.message and "recovery off" in r.message
    assert r.cost >= 0.5 * r.flat_cost
    r2 = plan(PRE, tg, model, x0, recover=True)
    assert r2.success and r2.restarts >= 1
    assert np.linalg.norm(r2.x - x_gt) <= 1e-8


def test_collapsed_direction_is_a_plateau():
    model = MODELS["slp_medium_deep"]
    x_gt = np.array([0, 0, 0, 0, 0, -1.0])
    tg = target(model, x_gt)
    # |v_c| bounded to [0, 0.01]: the best feasible cut is almost no cut at all
    r = plan(PRE, tg, model, [0, 0, 0, 0, 0, -0.005], direction_bounds=([-0.01] * 3, [0.01] * 3), recover=False)
    assert r.status == PlanStatus.PLATEAU and not r.success


def test_noisy_targets_report_residual_and_distance():
    model = MODELS["slp_medium_deep"]
    rep = t2.noise_report(model, levels=(0.0, 0.005, 0.02), n_gt=2)
    assert [r["level"] for r in rep] == [0.0, 0.005, 0.02]
    assert rep[0]["converged"] == rep[0]["cases"] and rep[0]["max_error"] <= 1e-8
    for r in rep[1:]:
        assert r["converged"] == r["cases"]
        # residual ~ sqrt(3) sigma (noise per coordinate), distance grows with the noise
        assert 0.7 * np.sqrt(3) * r["level"] < r["median_rms_residual"] < 1.3 * np.sqrt(3) * r["level"]
        assert r["max_violation"] <= 1e-10
    assert rep[1]["median_error"] < rep[2]["median_error"] < 0.05


def test_start_outside_bounds_is_projected_first():
    model = MODELS["mlp6_v_shape"]
    x_gt = np.concatenate([[0, 0, 0], t2.rotation(-15, 15) @ [0, 0, -1.0]])
    tg = target(model, x_gt)
    r = plan(PRE, tg, model, [3.5, -0.2, 0.0, 0.4, 0.1, -1.5], trace=True)
    first = r["iterates"][0]
    lower, upper = default_bounds(PRE)
    np.testing.assert_allclose(first, [upper[0], -0.2, 0.0, 0.4, 0.1, -1.0], atol=1e-12)
    assert r.success and np.linalg.norm(r.x - x_gt) <= 1e-8


def test_unit_mode_keeps_a_unit_direction():
    model = MODELS["mlp3_flat_bottom"]
    x_gt = np.concatenate([[0, 0, 0], t2.rotation(30, -30) @ [0, 0, -1.0]])
    tg = target(model, x_gt)
    r = plan(PRE, tg, model, [0.2, 0.1, 0.0, 0.0, 0.0, -2.0], mode="unit")
    assert r.success
    assert abs(np.linalg.norm(r.direction) - 1) <= 1e-12
    assert np.linalg.norm(r.x - x_gt) <= 1e-8


# --------------------------------------------------------------------------- API


def test_result_fields_and_types():
    model = MODELS["slp_medium_deep"]
    x_gt = np.array([0, 0, 0, 0, 0, -1.0])
    r = plan(PRE, target(model, x_gt), model, [0.1, 0.1, 0, 0.1, 0, -1])
    for k in ("x", "success", "status", "message", "nit", "nfev", "cost", "grad_norm", "constraint_violation"):
        assert k in r
    assert r.x.shape == (6,) and r.center.shape == (3,) and r.direction.shape == (3,)
    assert r.status == PlanStatus.CONVERGED and r.success and r.status_code == 0
    assert r.cost < 1e-20 and r.grad_norm < 1e-6 and r.nit >= 1


def test_plan_many_matches_plan():
    model = MODELS["mlp3_wide_shallow"]
    x_gt, x0, _ = t2.cases("paper", seed=1)
    idx = [0, 40, 112, 200]
    tg = np.stack([target(model, x_gt[i]) for i in idx])
    many = plan_many(PRE, tg, model, x0[idx])
    for i, r in zip(idx, many):
        one = plan(PRE, target(model, x_gt[i]), model, x0[i])
        np.testing.assert_array_equal(one.x, r.x)
        assert one.nit == r.nit
    with pytest.raises(ValueError, match="batch size"):
        plan_many(PRE, tg, model, x0[:3])


def test_center_z_choices():
    model = MODELS["slp_medium_deep"]
    x_gt = np.array([0, 0, 0.1, 0, 0, -1.0])
    tg = target(model, x_gt)
    r = plan(PRE, tg, model, [0.1, 0, 0.1, 0, 0, -1])  # None: fixed at x0's z = 0.1
    assert r.success and r.x[2] == 0.1
    r = plan(PRE, tg, model, [0.1, 0, 0.3, 0, 0, -1], center_z=0.1)
    assert r.success and abs(r.x[2] - 0.1) <= 1e-12
    r = plan(PRE, tg, model, [0.1, 0, 0.0, 0, 0, -1], equality=([0, 0, -1.0, 0, 0, 0], [0.1]))
    assert r.success and abs(r.x[2] - 0.1) <= 1e-12
    with pytest.raises(ValueError, match="center_z"):
        plan(PRE, tg, model, [0, 0, 0, 0, 0, -1], center_z="fixed")


def test_bad_input_names_the_argument():
    model = MODELS["slp_medium_deep"]
    tg = target(model, np.array([0, 0, 0, 0, 0, -1.0]))
    with pytest.raises(ValueError, match="targets"):
        plan(PRE, tg[:10], model, [0, 0, 0, 0, 0, -1])
    with pytest.raises(ValueError, match="x0"):
        plan(PRE, tg, model, [0, 0, 0, 0, -1])
    with pytest.raises(ValueError, match="x0"):
        plan(PRE, tg, model, [0, 0, 0, 0, np.nan, -1])
    with pytest.raises(ValueError, match="mode"):
        plan(PRE, tg, model, [0, 0, 0, 0, 0, -1], mode="sphere")
    with pytest.raises(ValueError, match="tol"):
        plan(PRE, tg, model, [0, 0, 0, 0, 0, -1], tol=-1)
    with pytest.raises(ValueError, match="max_iter"):
        plan(PRE, tg, model, [0, 0, 0, 0, 0, -1], max_iter=0)
    with pytest.raises(ValueError, match="center_bounds"):
        plan(PRE, tg, model, [0, 0, 0, 0, 0, -1], center_bounds=([0, 0], [1, 1]))
    with pytest.raises(ValueError, match="inequalities"):
        plan(PRE, tg, model, [0, 0, 0, 0, 0, -1], inequalities=(np.zeros((1, 5)), [0.0]))
    with pytest.raises(ValueError, match="equality"):
        plan(PRE, tg, model, [0, 0, 0, 0, 0, -1], mode="unit", equality=([0, 0, 0, 0, 0, 1.0], [1.0]))
    with pytest.raises(TypeError, match="model"):
        plan(PRE, tg, "model", [0, 0, 0, 0, 0, -1])


def test_deterministic():
    a = t2.run_protocol(MODELS["mlp6_two_stage"], "stress", seed=4)
    b = t2.run_protocol(MODELS["mlp6_two_stage"], "stress", seed=4)
    assert [r["x"].tolist() for r in a.records] == [r["x"].tolist() for r in b.records]


def test_depth_model_type_is_used():
    assert isinstance(MODELS["slp_medium_deep"], DepthModel)


def test_clarabel_steps_are_used_when_a_bound_binds():
    # the untilted truth (0, 0, -1) lies on v_z >= -1: some steps must go through the QP
    s = t2.run_protocol(MODELS["slp_medium_deep"], "paper", seed=0).summary
    assert s["cases_with_qp"] >= 1 and s["successes"] == 225


def test_free_center_z_lands_on_the_beam_axis():
    # without the equality the problem is flat along the beam axis: any centre on it is a solution
    model = MODELS["slp_medium_deep"]
    x_gt = np.concatenate([[0, 0, 0], t2.rotation(15, -15) @ [0, 0, -1.0]])
    r = plan(PRE, target(model, x_gt), model, [0.2, 0.1, 0.3, 0.1, 0.1, -0.9], center_z="free")
    assert r.success and r.cost < 1e-16
    v = x_gt[3:]
    a = r.center - x_gt[:3]
    assert np.linalg.norm(a - (a @ v) / (v @ v) * v) < 1e-8
    np.testing.assert_allclose(r.direction, v, atol=1e-8)


# --- issue 13: limits that hold, argument names (classes 1 and 8) ---------------------------


def _hostile_plateau_problem():
    """Random targets the model cannot cut: every run creeps along the no-crater plateau."""
    rng = np.random.default_rng(11)
    model = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    g = np.linspace(-1.5, 1.5, 16)
    xx, yy = np.meshgrid(g, g)
    pre = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    tg = pre + 0.1 * rng.standard_normal(pre.shape)
    return pre, tg, model, np.array([0.3, -0.2, 0.1, 0.5, -0.4, -0.6])


@pytest.mark.parametrize("max_iter", [100, 10**5, 2**40, 2**63 - 1])
def test_huge_max_iter_ends_and_says_what_stopped_it(max_iter):
    pre, tg, model, x0 = _hostile_plateau_problem()
    # max_iter limits the whole plan, max_iter_run one local run; huge values of both still end.
    r = plan(pre, tg, model, x0, max_iter=max_iter, max_iter_run=max_iter, max_restarts=2)
    assert not r.success
    assert r.nit <= min(max_iter, 2 * 3 * 10**6)  # coarse + fine per start, 3 starts
    assert r.status in (
        PlanStatus.PLATEAU,
        PlanStatus.NO_PROGRESS,
        PlanStatus.MAX_ITERATIONS,
        PlanStatus.STALLED,
    )
    r1 = plan(
        pre, tg, model, x0, max_iter=max_iter, max_iter_run=max_iter, recover=False, coarse=False
    )
    # Whatever the status, the message says what ended the run (the limit when it did).
    if r1.nit == max_iter:
        assert f"iteration limit {max_iter} reached (max_iter," in r1.message
    else:
        assert r1.nit < max_iter and "iteration limit" not in r1.message


@pytest.mark.parametrize("max_iter", [1, 7, 40, 150])
@pytest.mark.parametrize("recover", [False, True])
def test_max_iter_limits_the_whole_plan(max_iter, recover):
    # A limit is a promise: max_iter counts the iterations of every run (coarse and fine stage,
    # every restart) together; when it stops the plan, the status and the message say so.
    pre, tg, model, x0 = _hostile_plateau_problem()
    r = plan(pre, tg, model, x0, max_iter=max_iter, recover=recover, max_restarts=6)
    assert 1 <= r.nit <= max_iter
    if r.nit == max_iter and r.status == PlanStatus.MAX_ITERATIONS:
        assert f"iteration limit {max_iter} reached (max_iter, all runs" in r.message
    # Stopping early never counts as success, and the best run is reported with its status.
    assert not r.success


@pytest.mark.parametrize("max_iter_run", [1, 5, 30])
def test_max_iter_run_limits_each_local_run(max_iter_run):
    pre, tg, model, x0 = _hostile_plateau_problem()
    r = plan(pre, tg, model, x0, max_iter_run=max_iter_run, recover=False, coarse=False)
    # (this problem's runs end on the plateau; the message then says what ended the run)
    assert r.nit == max_iter_run and r.status in (PlanStatus.MAX_ITERATIONS, PlanStatus.PLATEAU)
    assert f"iteration limit {max_iter_run} reached (max_iter_run, one local run)" in r.message
    # With the coarse stage and restarts: at most 2 runs per start, (1 + 2) starts.
    r = plan(pre, tg, model, x0, max_iter_run=max_iter_run, max_restarts=2)
    assert r.nit <= 2 * 3 * max_iter_run


def test_no_progress_is_reported_as_such():
    pre, tg, model, x0 = _hostile_plateau_problem()
    # With the plateau test and the recovery off, what ends a creeping run is the
    # no-progress rule (the iteration limit is far away).
    r = plan(pre, tg, model, x0, max_iter=2**40, recover=False, coarse=False)
    assert r.status in (PlanStatus.NO_PROGRESS, PlanStatus.PLATEAU, PlanStatus.STALLED)
    assert not r.success and r.nit < 10**6


@pytest.mark.parametrize(
    "kw, arg",
    [
        ({"mode": None}, "mode"),
        ({"mode": "Unit"}, "mode"),
        ({"max_iter": 2**64}, "max_iter"),
        ({"max_iter": -1}, "max_iter"),
        ({"max_iter": 1.5}, "max_iter"),
        ({"max_restarts": 2**70}, "max_restarts"),
        ({"tol": "a"}, "tol"),
        ({"gtol": None}, "gtol"),
    ],
)
def test_bad_settings_name_the_argument(kw, arg):
    pre, tg, model, x0 = _hostile_plateau_problem()
    with pytest.raises(ValueError, match=arg):
        plan(pre, tg, model, x0, **kw)
    with pytest.raises(ValueError, match=arg):
        plan_many(pre, tg, model, x0, **kw)


# --- issue 13 class 3: scaling -----------------------------------------------------------


@pytest.mark.parametrize("scale", [1e-20, 1e-8, 1.0, 1e8, 1e20])
def test_constraint_rows_hold_whatever_their_scale(scale):
    # A row scaled by 1e-20 was silently ignored (its raw violation is always tiny) and one
    # scaled by 1e20 called infeasible; rows are normalised, so the same constraint holds.
    pre, model = PRE, DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    tg = predict_cavity(pre, [0.1, 0.0, 0.05], [0.1, 0.0, -1.0], model).points
    eq = (np.array([[0.0, 0.0, -1.0, 0.0, 0.0, 0.0]]) * scale, np.array([0.05]) * scale)
    ineq = (np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]]) * scale, np.array([-0.08]) * scale)  # x <= 0.08
    r = plan(pre, tg, model, [0, 0, 0.05, 0, 0, -1], equality=eq, inequalities=ineq)
    assert r.status != PlanStatus.INFEASIBLE
    assert abs(r.x[2] - 0.05) <= 1e-9 and r.x[0] <= 0.08 + 1e-9
    assert r.constraint_violation <= 1e-9


def test_unrepresentable_row_is_named():
    pre, model = PRE, DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    eq = (np.array([[0.0, 0.0, -1e-300, 0.0, 0.0, 0.0]]), np.array([1e300]))
    with pytest.raises(ValueError, match="equality: row 0 is badly scaled"):
        plan(pre, pre, model, [0, 0, 0, 0, 0, -1], equality=eq)


@pytest.mark.parametrize("shift", [1e3, 1e5, 1e6, 1e7])
def test_far_feasible_start_is_not_called_infeasible(shift):
    model = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    o = np.array([shift, 0.0, 0.0])
    pre = PRE + o
    tg = predict_cavity(pre, o + [0.1, 0.0, 0.0], [0.1, 0.0, -1.0], model).points
    r = plan(pre, tg, model, np.r_[o, 0, 0, -1])
    assert r.status != PlanStatus.INFEASIBLE, r.message


# --- issue 14: settings and constraints objects, the status enum, the result mapping -------


def test_keywords_and_objects_give_the_same_plan():
    model = MODELS["slp_medium_deep"]
    tg = target(model, np.array([0.1, 0.0, 0.0, 0.1, 0.0, -1.0]))
    lo, hi = default_bounds(PRE)
    kw_c = {
        "center_bounds": (lo[:3], hi[:3]),
        "direction_bounds": (lo[3:], hi[3:]),
        "inequalities": ([0, 0, 0, 0, 0, 1.0], 0.5),
        "center_z": 0.0,
    }
    kw_s = {"tol": 1e-11, "max_iter": 300, "max_iter_run": 80, "mode": "free", "max_restarts": 2}
    x0 = [0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
    a = plan(PRE, tg, model, x0, **kw_c, **kw_s)
    b = plan(PRE, tg, model, x0, constraints=PlanConstraints(**kw_c), settings=PlanSettings(**kw_s))
    c = plan(
        PRE,
        tg,
        model,
        x0,
        constraints=PlanConstraints(center_z=0.0).replace(**kw_c),
        settings=PlanSettings(**kw_s),
    )
    # a keyword changes a given object
    d = plan(PRE, tg, model, x0, constraints=PlanConstraints(**kw_c), settings=PlanSettings(tol=1.0), tol=1e-11, max_iter=300, max_iter_run=80, max_restarts=2)  # fmt: skip
    for r in (b, c, d):
        np.testing.assert_array_equal(a.x, r.x)
        assert a.nit == r.nit and a.status == r.status
    many = plan_many(
        PRE, tg[None], model, x0, constraints=PlanConstraints(**kw_c), settings=PlanSettings(**kw_s)
    )
    np.testing.assert_array_equal(many[0].x, a.x)


def test_settings_objects_validate_and_name_the_field():
    s = PlanSettings()
    assert s.max_iter == 1000 and s.max_iter_run == 100 and s.mode == "free" and s.recover is True
    assert set(s.to_dict()) == set(PlanSettings._fields)
    assert PlanSettings(max_iter=5) == PlanSettings().replace(max_iter=5) != s
    for kw, field in [
        ({"tol": 0.0}, "tol"),
        ({"mu0": -1.0}, "mu0"),
        ({"plateau_ratio": 1.5}, "plateau_ratio"),
        ({"max_iter_run": 0}, "max_iter_run"),
        ({"max_iter": True}, "max_iter"),
        ({"recover": "yes"}, "recover"),
        ({"mode": "Free"}, "mode"),
    ]:
        with pytest.raises(ValueError, match=field):
            PlanSettings(**kw)
    with pytest.raises(TypeError, match="unknown setting"):
        PlanSettings(max_iters=5)
    with pytest.raises(TypeError, match="unexpected keyword argument 'max_iters'"):
        plan(PRE, PRE, MODELS["slp_medium_deep"], [0, 0, 0, 0, 0, -1.0], max_iters=5)
    with pytest.raises(TypeError, match="settings"):
        plan(PRE, PRE, MODELS["slp_medium_deep"], [0, 0, 0, 0, 0, -1.0], settings={"tol": 1e-3})


def test_constraint_objects_check_rows_when_built():
    c = PlanConstraints(center_z="free", equality=([0, 0, -1.0, 0, 0, 0], 0.2))
    assert c.center_z == "free" and c.center_bounds is None
    a, b = c.equality
    assert a.shape == (1, 6) and b.shape == (1,) and b[0] == 0.2
    for kw, msg in [
        ({"equality": (np.zeros(6), 0.0)}, "equality: row 0 is all zeros"),
        ({"inequalities": (np.ones((2, 6)), [1.0])}, "inequalities b: expected"),
        ({"inequalities": (np.ones((1, 5)), [1.0])}, "inequalities A: expected"),
        ({"center_bounds": ([0, 0, np.nan], [1, 1, 1])}, "center_bounds lower: contains NaN"),
        ({"direction_bounds": [1, 2, 3]}, "direction_bounds: expected a"),
        ({"center_z": np.inf}, "center_z: must be finite"),
        ({"center_z": "fixed"}, "center_z: expected"),
        ({"equality": ([[0, 0, -1e-300, 0, 0, 0]], [1e300])}, "equality: row 0 is badly scaled"),
    ]:
        with pytest.raises(ValueError, match=msg):
            PlanConstraints(**kw)
    with pytest.raises(TypeError, match="center_bounds"):
        PlanConstraints(center_bounds=(["a", "b", "c"], [1, 1, 1]))


def test_status_is_an_int_enum_with_the_text_in_message():
    model = MODELS["slp_medium_deep"]
    r = plan(PRE, target(model, np.array([0, 0, 0, 0, 0, -1.0])), model, [0.1, 0.1, 0, 0.1, 0, -1])
    assert isinstance(r.status, PlanStatus) and r.status == 0 and r.status is PlanStatus.CONVERGED
    assert str(r.status) == "converged" and f"{r.status:>10s}" == " converged"
    assert r.status_code == int(r.status) and r.message.startswith("converged")
    lo, hi = default_bounds(PRE)
    lo[4] = 2.0
    r = plan(PRE, PRE, model, [0, 0, 0, 0, 0, -1.0], direction_bounds=(lo[3:], hi[3:]))
    assert r.status is PlanStatus.INFEASIBLE and r.status_code == 4 and "v_c,y" in r.message


def test_result_is_a_read_only_mapping():
    model = MODELS["slp_medium_deep"]
    r = plan(PRE, target(model, np.array([0, 0, 0, 0, 0, -1.0])), model, [0.1, 0.1, 0, 0.1, 0, -1])
    d = dict(r)
    assert list(d) == list(r.keys()) == list(r) and len(r) == len(d) == 14 and "iterates" not in r
    assert all(d[k] is r[k] or d[k] == r[k] for k in d)
    assert r["x"] is r.x and np.shares_memory(r.center, r.x) and r.get("nope", 3) == 3
    assert r.to_dict().keys() == d.keys() and [k for k, _ in r.items()] == list(d)
    with pytest.raises(KeyError):
        r["nope"]
    with pytest.raises(AttributeError):
        _ = r.iterates
    with pytest.raises(AttributeError):
        r.cost = 0.0
    assert "message" in repr(r) and "iterates" in plan(
        PRE, PRE, model, [0, 0, 0, 0, 0, -1.0], trace=True
    )
