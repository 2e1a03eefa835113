"""Fitting the slope term's absorption length (issue 15): synthetic blow-off cavities and the simulator."""

import math

import numpy as np
import pytest

from cavityplan import DepthModel, fit_depth_model
from cavityplan.fitting import fit_absorption_length, fit_absorption_lengths_pooled


def blowoff_cavities(rng, ell, cos_list, *, energy_rms=0.05, noise_mm=0.004, n=660, log_ratio=None):
    """Tuples of cavities under a blow-off law d = ell ln(A e_i cos_i P(s)) (0 below threshold).

    P: super-Gaussian core plus halo (not a tansig); e_i: shot-to-shot energy factor.
    """
    s_all, d_all, g_all, c_all = [], [], [], []
    for i, c in enumerate(cos_list):
        e = 1.0 + energy_rms * rng.standard_normal()
        s = rng.uniform(0.0, 1.0, n)
        p = 0.8 * np.exp(-2 * (s / 0.45) ** 3) + 0.2 * np.exp(-2 * s**2 / 0.85**2)
        ratio = math.exp(0.5 / ell if log_ratio is None else log_ratio) * e * c * p
        d = np.where(ratio > 1, ell * np.log(np.maximum(ratio, 1.0)), 0.0) + noise_mm * rng.standard_normal(n)
        s_all.append(s), d_all.append(d), g_all.append(np.full(n, i)), c_all.append(np.full(n, c))
    return (np.concatenate(a) for a in (s_all, d_all, g_all, c_all))


@pytest.mark.parametrize("l_true", [0.12, 0.25])
def test_calibration_tilts_recover_a_known_absorption_length(l_true):
    rng = np.random.default_rng(11)
    cos_list = np.cos(np.radians(np.linspace(30, 60, 12)))
    s, d, g, c = blowoff_cavities(rng, l_true, cos_list)
    m = fit_depth_model(s, d, 3, groups=g, cos_theta=c, seed=0, restarts=2)
    est = m.fit_info_["slope"]
    assert m.absorption_length_mm == est["absorption_length_mm"] > 0
    assert est["n_cavities"] == 12 and est["dof"] == 10
    # within its stated uncertainty (3 standard errors), and the uncertainty is useful
    assert abs(est["raw_mm"] - l_true) <= 3 * est["se_mm"], est
    assert est["se_mm"] < 0.3 * l_true, est
    # the refitted f is the normal-incidence profile: a cavity at 50 degrees is predicted
    # better by depth_on_surface than by the flat f
    s1, d1, _, c1 = blowoff_cavities(np.random.default_rng(5), l_true, [math.cos(math.radians(50))], energy_rms=0.0, noise_mm=0.0)
    core = d1 > 0.1
    err_slope = np.abs(m.depth_on_surface(s1, c1)[0] - d1)[core].mean()
    flat = fit_depth_model(s, d, 3, seed=0, restarts=2)
    err_flat = np.abs(flat(s1) - d1)[core].mean()
    assert err_slope < 0.5 * err_flat, (err_slope, err_flat)


def test_ordinary_tilts_give_a_wide_uncertainty_that_still_covers():
    # galvo tilts 5-30 degrees: ln cos spreads ~0.04, so the standard error is large
    rng = np.random.default_rng(12)
    cos_list = np.cos(np.radians([5, 12, 18, 24, 28, 30]))
    s, d, g, c = blowoff_cavities(rng, 0.2, cos_list)
    m = fit_depth_model(s, d, 1, groups=g, cos_theta=c, seed=0, restarts=2)
    est = m.fit_info_["slope"]
    assert abs(est["raw_mm"] - 0.2) <= 3 * est["se_mm"]
    assert est["se_mm"] > 0.05  # honest: an ordinary set pins l down poorly


def test_slope_fit_errors_name_the_argument():
    rng = np.random.default_rng(1)
    s, d, g, c = blowoff_cavities(rng, 0.2, [1.0, 0.8, 0.6])
    with pytest.raises(ValueError, match="groups"):
        fit_depth_model(s, d, 1, cos_theta=c)
    with pytest.raises(ValueError, match="cos_theta"):
        fit_depth_model(s, d, 1, groups=g, cos_theta=c[:-1])
    with pytest.raises(ValueError, match="cos_theta"):
        fit_depth_model(s, d, 1, groups=g, cos_theta=np.full_like(c, 0.9))  # no spread
    m = DepthModel.fit(s, d, 1, seed=0, restarts=1)
    bad = c.copy()
    bad[0] = 0.5
    with pytest.raises(ValueError, match="cos_theta.*varying"):
        fit_absorption_length(m, s, d, g, bad)
    with pytest.raises(ValueError, match="groups.*three"):
        fit_absorption_length(m, s[g < 2], d[g < 2], g[g < 2], c[g < 2])


def test_calibration_family_meets_the_surface_at_30_to_60_degrees():
    from cavityplan.simulate import simulate_cavity
    from cavityplan.simulate.dataset import ScanSettings
    from cavityplan.simulate.families import family_settings

    st = family_settings("calibration", ScanSettings())
    for i in (1, 4):
        t = simulate_cavity("agar-1.5-mid", i, seed=3, family="calibration", settings=st).truth
        inc = math.degrees(math.acos(-float(np.asarray(t.incident_vector) @ t.pre_surface.normal)))
        assert 30.0 <= inc <= 60.0, inc
        assert t.depth_map.max() > 0.2


def test_pooled_ordinary_tilts_recover_known_absorption_lengths_within_their_uncertainty():
    # nine settings of one laser (l 0.11-0.32 mm, the same ln(peak/threshold) = 3.2), six
    # cavities each at galvo tilts 5-30 degrees: per setting l is noise, pooled it is not
    rng = np.random.default_rng(21)
    ls = np.linspace(0.11, 0.32, 9)
    sets, own = {}, []
    for k, ell in enumerate(ls):
        cos_list = np.cos(np.radians(rng.uniform(5, 30, 6)))
        s, d, g, c = blowoff_cavities(rng, ell, cos_list, n=300, log_ratio=3.2)
        m = fit_depth_model(s, d, 3, groups=g, seed=0, restarts=2)
        sets[f"set{k}"] = (m, s, d, g, c)
        own.append(fit_absorption_length(m, s, d, g, c)["se_mm"] / ell)
    est = fit_absorption_lengths_pooled(sets)
    assert est["n_settings"] == 9 and est["n_cavities"] == 54 and est["dof"] == 44
    assert abs(est["lambda_raw"] - 1 / 3.2) <= 3 * est["lambda_se"], est["lambda_raw"]
    for k, ell in enumerate(ls):
        e = est["settings"][f"set{k}"]
        assert abs(e["raw_mm"] - ell) <= 3 * e["se_mm"] + 0.05 * ell, (k, e["raw_mm"], ell, e["se_mm"])
        assert e["absorption_length_mm"] == max(e["raw_mm"], 0.0)
    # the pooled standard error is a fraction of a single setting's
    assert est["lambda_se"] * 3.2 < 0.5 * float(np.median(own)), (est["lambda_se"] * 3.2, own)


def test_pooled_fit_errors_name_the_setting():
    rng = np.random.default_rng(2)
    s, d, g, c = blowoff_cavities(rng, 0.2, [1.0, 0.9, 0.8], n=200)
    m = fit_depth_model(s, d, 1, seed=0, restarts=1)
    with pytest.raises(ValueError, match="sets"):
        fit_absorption_lengths_pooled({})
    with pytest.raises(ValueError, match=r"sets\['b'\]: needs at least two cavities"):
        fit_absorption_lengths_pooled({"a": (m, s, d, g, c), "b": (m, s[g == 0], d[g == 0], g[g == 0], c[g == 0])})
    with pytest.raises(ValueError, match=r"sets\['a'\]: cos_theta"):
        fit_absorption_lengths_pooled({"a": (m, s, d, g, np.full_like(c, 2.0))})
    with pytest.raises(ValueError, match=r"sets\['a'\]: expected"):
        fit_absorption_lengths_pooled({"a": (m, s, d)})
    with pytest.raises(ValueError, match="incidences"):
        fit_absorption_lengths_pooled({"a": (m, s, d, g, np.full_like(c, 0.9))})


def test_reference_physics_cuts_l_ln_cos_less_on_a_tilted_plane():
    # the study's second physics (experiments.slope.reference_fire): on the plane z = a x the
    # central-difference normal is exact, so the cut at the axis is l ln(cos theta) shallower
    from cavityplan.experiments.slope import REFERENCE_SETTINGS, flat_phantom, reference_fire

    flat = flat_phantom(1.2, 0.02)
    X, _ = flat.grid()
    tilted = flat.with_z(0.3 * X)
    c = [[0.0, 0.0, 0.0]]
    a = reference_fire(flat, c, "ref-b-mid", seed=4)
    b = reference_fire(tilted, c, "ref-b-mid", seed=4)
    i = j = flat.z.shape[0] // 2
    ell = REFERENCE_SETTINGS["ref-b-mid"][0]
    cut_flat, cut_tilted = flat.z[i, j] - a.z[i, j], tilted.z[i, j] - b.z[i, j]
    assert cut_flat > 0.3
    assert cut_tilted - cut_flat == pytest.approx(ell * math.log(1 / math.sqrt(1.09)), abs=1e-12)
    np.testing.assert_array_equal(reference_fire(flat, c, "ref-b-mid", seed=4).z, a.z)  # seeded
