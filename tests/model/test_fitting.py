"""DepthModel.fit: Levenberg-Marquardt against scipy, weight recovery, early stopping, bad input."""

import numpy as np
import pytest
from reference import depth_ref
from scipy.optimize import least_squares

from cavityplan import DepthModel
from cavityplan.fitting import (
    LMSettings,
    levenberg_marquardt,
    net_forward,
    net_jacobian,
    nguyen_widrow,
    unpack,
)

TIGHT = LMSettings(min_grad=1e-14, epochs=2000)


def _noisy(rng, n=800, noise=0.02):
    s = rng.uniform(0.0, 1.3, n)
    d = 0.45 * np.exp(-((s / 0.55) ** 2)) + rng.normal(0.0, noise, n)
    return s, d


def _renormalised(params, s_range, d_range):
    """The true network's weights expressed in other mapminmax bounds (same function)."""
    a_t, b_t = params["s_range"]
    a_f, b_f = s_range
    alpha = (b_f - a_f) / (b_t - a_t)
    beta = (a_f + (b_f - a_f) / 2 - a_t) * 2 / (b_t - a_t) - 1
    dt = params["d_range"][1] - params["d_range"][0]
    df = d_range[1] - d_range[0]
    gamma = dt / df
    delta = (params["d_range"][0] - d_range[0]) * 2 / df + gamma - 1
    w1, b1, w2 = (np.asarray(params[k]) for k in ("w1", "b1", "w2"))
    return w1 * alpha, b1 + w1 * beta, w2 * gamma, gamma * params["b2"] + delta


def test_net_jacobian_matches_central_differences(rng):
    for hidden in (1, 3, 6):
        theta = rng.normal(size=3 * hidden + 1)
        x = rng.uniform(-1, 1, 40)
        _, jac = net_jacobian(theta, x, hidden)
        h = 1e-6
        for j in range(theta.size):
            e = np.zeros_like(theta)
            e[j] = h
            fd = (net_forward(theta + e, x, hidden) - net_forward(theta - e, x, hidden)) / (2 * h)
            np.testing.assert_allclose(jac[:, j], fd, rtol=1e-7, atol=1e-9)


def test_nguyen_widrow_magnitudes_and_spread(rng):
    theta = nguyen_widrow(4, rng)
    w1, b1, w2, b2 = unpack(theta, 4)
    np.testing.assert_allclose(np.abs(w1), 2 * 0.7 * 4)
    np.testing.assert_allclose(np.abs(b1), 2 * 0.7 * 4 * np.abs(np.linspace(-1, 1, 4)))
    assert np.all(np.abs(w2) <= 1) and abs(b2) <= 1
    w1, b1, _, _ = unpack(nguyen_widrow(1, rng), 1)
    assert abs(w1[0]) == pytest.approx(1.4) and abs(b1[0]) <= 1.4


def _scipy_lm(x, t, hidden, theta0):
    return least_squares(
        lambda th: net_forward(th, x, hidden) - t,
        theta0,
        jac=lambda th: net_jacobian(th, x, hidden)[1],
        method="lm",
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
        max_nfev=20000,
    )


def _normalised(s, d):
    return (s - s.min()) / np.ptp(s) * 2 - 1, (d - d.min()) / np.ptp(d) * 2 - 1


@pytest.mark.parametrize("case", range(3))
def test_lm_reaches_the_same_optimum_as_scipy_lm_from_the_same_start(case):
    rng = np.random.default_rng(100 + case)
    s, d = _noisy(rng, noise=[0.005, 0.02, 0.06][case])
    x, t = _normalised(s, d)
    theta0 = nguyen_widrow(1, np.random.default_rng(case))
    ours = levenberg_marquardt(theta0, x, t, 1, settings=TIGHT)
    peer = _scipy_lm(x, t, 1, theta0)
    assert peer.success
    cost_ours = np.mean((net_forward(ours.theta, x, 1) - t) ** 2)
    assert cost_ours == pytest.approx(np.mean(peer.fun**2), rel=1e-10)
    sign = np.sign(ours.theta[0] * peer.x[0])  # (w1, b1, w2) -> -(w1, b1, w2) is the same function
    np.testing.assert_allclose(ours.theta * np.array([sign, sign, sign, 1.0]), peer.x, rtol=1e-6, atol=1e-7)
    # LM only accepts improving steps: the training curve never goes up.
    assert np.all(np.diff(ours.train_mse) <= 0)


@pytest.mark.parametrize("hidden", [2, 3])
def test_lm_optimum_is_a_minimum_scipy_lm_cannot_improve(hidden):
    # For H > 1 the landscape has several minima, and two LM variants from one start may pick
    # different ones; so here scipy starts at our optimum and must find nothing better nearby.
    rng = np.random.default_rng(7)
    true = DepthModel([-2.0, 3.0, 1.0][:hidden], [0.5, -1.0, 0.2][:hidden], [1.2, 0.4, -0.3][:hidden], 0.1, [0, 1.5], [0, 0.6])
    s = rng.uniform(0.0, 1.5, 800)
    d = true(s) + rng.normal(0.0, 0.005, 800)
    x, t = _normalised(s, d)
    ours = levenberg_marquardt(nguyen_widrow(hidden, np.random.default_rng(0)), x, t, hidden, settings=TIGHT)
    peer = _scipy_lm(x, t, hidden, ours.theta)
    cost_ours = np.mean((net_forward(ours.theta, x, hidden) - t) ** 2)
    assert np.mean(peer.fun**2) == pytest.approx(cost_ours, rel=1e-10)
    xs = np.linspace(-1, 1, 101)
    np.testing.assert_allclose(net_forward(ours.theta, xs, hidden), net_forward(peer.x, xs, hidden), atol=1e-7)


def test_fit_recovers_known_weights_from_noise_free_tuples(rng):
    true = DepthModel([-2.0], [0.5], [1.2], 0.1, [0.0, 1.5], [0.0, 0.6])
    s = rng.uniform(0.05, 1.4, 500)
    d = true(s)
    m = DepthModel.fit(s, d, 1, seed=3, settings=TIGHT)
    w1, b1, w2, b2 = _renormalised(true.params(), m.s_range, m.d_range)
    sign = np.sign(m.w1[0] * w1[0])
    np.testing.assert_allclose(sign * m.w1, w1, rtol=1e-7)
    np.testing.assert_allclose(sign * m.b1, b1, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(sign * m.w2, w2, rtol=1e-7)
    assert m.b2 == pytest.approx(b2, rel=1e-7, abs=1e-9)
    grid = np.linspace(0.0, 1.5, 200)
    np.testing.assert_allclose(m(grid), true(grid), atol=1e-9)


def test_fit_recovers_a_three_unit_function_from_noise_free_tuples(rng):
    true = DepthModel([-2.0, 1.0, 3.0], [0.5, -0.3, 0.2], [1.2, 0.4, -0.3], 0.1, [0.0, 1.5], [0.0, 0.6])
    s = rng.uniform(0.05, 1.4, 500)
    m = DepthModel.fit(s, true(s), 3, seed=0, restarts=5, settings=TIGHT)
    grid = np.linspace(0.05, 1.4, 200)
    np.testing.assert_allclose(m(grid), true(grid), atol=1e-7)


def test_fitted_model_in_core_matches_the_training_network(rng):
    s, d = _noisy(rng, 300)
    m = DepthModel.fit(s, d, 3, seed=1)
    np.testing.assert_allclose(m(s), depth_ref(m.params(), s), rtol=1e-12, atol=1e-14)


def test_validation_early_stopping_keeps_the_best_epoch(rng):
    s, d = _noisy(rng, 600, noise=0.05)
    m = DepthModel.fit(s, d, 6, seed=2, restarts=3, max_fail=6)
    info = m.fit_info_
    assert info["n_train"] + info["n_val"] == 600 and info["n_val"] == 120
    val = np.asarray(info["val_mse_mm2"])
    assert len(val) == info["epochs"] + 1 == len(info["train_mse_mm2"])
    assert info["best_epoch"] == int(np.argmin(val))
    if info["stop_reason"] == "validation stop":
        assert info["epochs"] == info["best_epoch"] + 6
        assert np.all(val[info["best_epoch"] + 1 :] >= val[info["best_epoch"]])
    # The chosen restart has the lowest validation error, and the model holds its best-epoch weights.
    runs = info["restarts"]
    assert len(runs) == 3
    chosen = runs[info["chosen_restart"]]
    assert chosen["val_mse_mm2"] == min(r["val_mse_mm2"] for r in runs)
    assert chosen["val_mse_mm2"] == pytest.approx(val[info["best_epoch"]], rel=1e-9)


def test_early_stopping_triggers_with_patience(rng):
    # Pure noise: validation cannot keep improving, so the patience rule ends training.
    s = rng.uniform(0, 1, 400)
    d = rng.normal(0, 1, 400)
    m = DepthModel.fit(s, d, 6, seed=0, restarts=1, max_fail=2)
    info = m.fit_info_
    assert info["stop_reason"] == "validation stop"
    assert info["epochs"] == info["best_epoch"] + 2


def test_epoch_cap_holds_for_every_run_and_the_total_is_counted(rng):
    # A limit is a promise: epochs caps each restart's run, the total is at most epochs x restarts,
    # and each run says that the cap is what ended it.
    s, d = _noisy(rng, 400)
    m = DepthModel.fit(s, d, 3, seed=0, restarts=3, epochs=4, max_fail=100)
    info = m.fit_info_
    assert all(run["epochs"] <= 4 for run in info["restarts"])
    assert info["epochs_total"] == sum(run["epochs"] for run in info["restarts"]) <= 4 * 3
    assert {run["stop_reason"] for run in info["restarts"]} == {"max epochs"}


def test_fit_is_deterministic_given_the_seed(rng):
    s, d = _noisy(rng, 400)
    a = DepthModel.fit(s, d, 3, seed=5)
    b = DepthModel.fit(s, d, 3, seed=5)
    c = DepthModel.fit(s, d, 3, seed=6)
    assert a.params() == b.params()
    assert a.fit_info_ == b.fit_info_
    assert a.params() != c.params()


def test_fit_info_survives_save_and_load(tmp_path, rng):
    s, d = _noisy(rng, 300)
    m = DepthModel.fit(s, d, 1)
    path = m.save(tmp_path / "m.json")
    back = DepthModel.load(path)
    assert back.params() == m.params()
    assert back.fit_info_["best_epoch"] == m.fit_info_["best_epoch"]
    assert back.fit_info_["train_mse_mm2"] == m.fit_info_["train_mse_mm2"]


def test_fit_without_validation_trains_to_convergence(rng):
    s, d = _noisy(rng, 300)
    m = DepthModel.fit(s, d, 1, val_fraction=0.0, settings=TIGHT)
    assert m.fit_info_["n_val"] == 0 and m.fit_info_["val_mse_mm2"] == []
    assert m.fit_info_["stop_reason"] in ("min gradient", "mu max")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"s": [0.1, np.nan] + [0.5] * 20, "d": [0.1] * 22}, r"s: contains a non-finite value \(nan\) at index \(1,\)"),
        ({"d": [0.1, np.inf] + [0.5] * 20}, r"d: contains a non-finite"),
        ({"d": [0.1] * 21}, r"d: expected \(22,\) to match s, got \(21,\)"),
        ({"s": np.linspace(0, 1, 7), "d": np.linspace(0, 1, 7)}, r"s: too few tuples for H = 1: need at least 8, got 7"),
        ({"d": [0.3] * 22}, r"d: all training values equal"),
        ({"s": [[0.1, 0.2]] * 22}, r"s: expected 1-D"),
        ({"hidden": 0}, r"hidden: expected an integer >= 1"),
        ({"val_fraction": 0.6}, r"val_fraction: expected a value in \[0, 0.5\)"),
        ({"restarts": 0}, r"restarts: expected an integer >= 1"),
        ({"groups": [1] * 22}, r"groups: training data must come from at least two cavities, got 1 \(\[1\]\)"),
        ({"groups": [1, 3] * 10}, r"groups: expected \(22,\) to match s"),
    ],
)
def test_fit_rejects_bad_input(kwargs, match):
    args = {"s": np.linspace(0, 1, 22), "d": np.linspace(0.5, 0, 22), "hidden": 1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        DepthModel.fit(args.pop("s"), args.pop("d"), **args)


def test_lm_settings_are_validated():
    with pytest.raises(ValueError, match=r"LMSettings.mu_inc: expected a finite value > 1"):
        LMSettings(mu_inc=0.5)
    with pytest.raises(ValueError, match=r"LMSettings.epochs"):
        LMSettings(epochs=0)


def test_robust_fit_drops_a_failed_cavity_that_pulls_the_plain_fit(rng):
    true = DepthModel([3.0], [1.0], [-1.0], 0.0, [0.0, 1.0], [0.0, 0.5])
    s = rng.uniform(0.0, 1.0, 1980)
    d = true(s) + rng.normal(0.0, 0.01, s.size)
    groups = np.repeat([1, 3, 5], 660)
    lost = (groups == 5) & (s < 0.8)
    d[lost] = 0.15 + rng.normal(0.0, 0.005, lost.sum())  # a reconstruction that lost the floor
    grid = np.linspace(0.0, 1.0, 101)
    plain = DepthModel.fit(s, d, 1, groups=groups)
    robust = DepthModel.fit(s, d, 1, groups=groups, robust=True)
    err_plain = np.max(np.abs(plain(grid) - true(grid)))
    err_robust = np.max(np.abs(robust(grid) - true(grid)))
    assert err_plain > 0.05 and err_robust < 0.02
    info = robust.fit_info_["robust"]
    assert info["dropped"] >= int(((groups == 5) & (s < 0.5)).sum()) and info["rounds"]
    assert "robust" not in plain.fit_info_
    with pytest.raises(ValueError, match="trim_k"):
        DepthModel.fit(s, d, 1, robust=True, trim_k=0)
