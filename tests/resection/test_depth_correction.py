"""The closed loop's depth correction (issue 12): per-setting depth gains estimated from what
fired shots removed, shrunk toward the uncalibrated model (``estimate_depth_gains``)."""

import numpy as np
import pytest

import cavityplan
from cavityplan import DepthModel, HeightMap
from cavityplan.resection import DepthCorrection, estimate_depth_gains, scale_depth_model

SMALL = dict(w1=[-2.5], b1=[0.3], w2=[1.1], b2=0.05, s_range=[0.0, 0.5], d_range=[-0.02, 0.2])
WIDE = dict(w1=[-1.8], b1=[0.2], w2=[1.0], b2=0.0, s_range=[0.0, 0.8], d_range=[-0.01, 0.12])


def _plane(half=1.2, step=0.04):
    g = np.round(np.arange(-half, half + step / 2, step), 10)
    return HeightMap(g, g, np.zeros((g.size, g.size)), source="plane")


def test_scale_depth_model_scales_every_depth_including_the_slope_term():
    m = DepthModel(**SMALL).with_slope_term(absorption_length_mm=0.15)
    s = np.linspace(0, 0.6, 31)
    cos = np.linspace(0.3, 1.0, 31)
    d0, ds0, dc0 = m.depth_on_surface(s, cos)
    for g in (0.6, 1.0, 1.37):
        sm = scale_depth_model(m, g)
        d, ds, dc = sm.depth_on_surface(s, cos)
        np.testing.assert_allclose(d, g * d0, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(ds, g * ds0, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(dc, g * dc0, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="gain"):
        scale_depth_model(m, 0.0)
    with pytest.raises(ValueError, match="gain"):
        scale_depth_model(m, float("nan"))
    with pytest.raises(TypeError, match="model"):
        scale_depth_model("m.json", 1.0)


def _observed(surf, shots, models, gains, offset=0.0, noise=0.0, seed=0, holes=0.0):
    true = cavityplan.predict_shots(surf, shots, [scale_depth_model(m, g) for m, g in zip(models, gains)])
    rng = np.random.default_rng(seed)
    z = true.z + offset + noise * rng.standard_normal(true.z.shape)
    if holes:
        z[rng.random(z.shape) < holes] = np.nan
    return true.with_z(z)


def test_gains_recovered_from_a_synthetic_observed_removal():
    surf = _plane()
    models = [DepthModel(**SMALL), DepthModel(**WIDE), DepthModel(**SMALL)]
    shots = [([-0.4, 0.0, 0.0], [0, 0, -1], 0), ([0.2, 0.1, 0.0], [0, 0, -1], 1), ([0.5, -0.3, 0.0], [0, 0, -1], 0), ([-0.1, 0.4, 0.0], [0, 0, -1], 1)]
    after = _observed(surf, shots, models, [1.3, 0.8, 1.0], offset=0.004, noise=0.002, holes=0.05)
    est = estimate_depth_gains([(surf, after, shots)], models, prior_shots=0.0)
    assert isinstance(est, DepthCorrection)
    np.testing.assert_allclose(est.gains[:2], [1.3, 0.8], atol=5e-3)
    assert est.gains[2] == 1.0 and est.shots.tolist() == [2, 2, 0]  # not fired: left alone
    assert est.offsets_mm[0] == pytest.approx(0.004, abs=5e-4)
    assert est.rms_after_mm < est.rms_before_mm
    # the prior shrinks toward 1 by about n / (n + prior_shots) (n = 2 shots per setting; less
    # where overlapping shots and the offset share the information)
    shr = estimate_depth_gains([(surf, after, shots)], models, prior_shots=2.0)
    frac = (shr.gains[:2] - 1.0) / (np.array([1.3, 0.8]) - 1.0)
    assert np.all((frac > 0.3) & (frac <= 0.5 + 1e-9)), frac
    # more rounds, more evidence: less shrinkage
    shots2 = [([0.0, -0.5, 0.0], [0, 0, -1], 0), ([0.6, 0.5, 0.0], [0, 0, -1], 1)]
    after2 = _observed(after.with_z(np.nan_to_num(after.z)), shots2, models, [1.3, 0.8, 1.0], seed=1)
    two = estimate_depth_gains([(surf, after, shots), (after.with_z(np.nan_to_num(after.z)), after2, shots2)], models, prior_shots=2.0)
    assert abs(two.gains[0] - 1.3) < abs(shr.gains[0] - 1.3) and abs(two.gains[1] - 0.8) < abs(shr.gains[1] - 0.8)


def test_gain_with_a_slope_term_and_overlapping_shots():
    surf = _plane()
    m = DepthModel(**SMALL).with_slope_term(absorption_length_mm=0.1)
    shots = [([x, 0.0, 0.0], [0, 0, -1], 0) for x in (-0.2, 0.0, 0.2, 0.1)]
    after = _observed(surf, shots, [m], [0.75])
    est = estimate_depth_gains([(surf, after, shots)], [m], prior_shots=0.0)
    assert est.gains[0] == pytest.approx(0.75, abs=5e-3)


def test_gain_bounds_and_bad_input():
    surf = _plane()
    m = DepthModel(**SMALL)
    shots = [([0.0, 0.0, 0.0], [0, 0, -1], 0)]
    after = _observed(surf, shots, [m], [3.0])
    assert estimate_depth_gains([(surf, after, shots)], [m], prior_shots=0.0).gains[0] == 2.0
    # no observation at all: the uncalibrated models
    assert estimate_depth_gains([], [m]).gains.tolist() == [1.0]
    with pytest.raises(ValueError, match="models"):
        estimate_depth_gains([(surf, after, shots)], [])
    with pytest.raises(ValueError, match="prior_shots"):
        estimate_depth_gains([(surf, after, shots)], [m], prior_shots=-1.0)
    with pytest.raises(ValueError, match="bounds"):
        estimate_depth_gains([(surf, after, shots)], [m], bounds=(1.2, 2.0))
    with pytest.raises(ValueError, match=r"rounds\[0\]"):
        estimate_depth_gains([(surf, after)], [m])
    with pytest.raises(ValueError, match=r"shots\[0\].model"):
        estimate_depth_gains([(surf, after, [([0, 0, 0], [0, 0, -1], 3)])], [m])


@pytest.mark.slow
def test_closed_loop_with_a_mis_scaled_model_beats_feed_forward(tmp_path):
    """A model fitted on one simulated shot, then scaled by 1.4 (it predicts cuts 40 % too deep):
    feed-forward undercuts; the closed loop's correction learns a gain < 1 and recovers more than
    the closed loop without it (seeded: deterministic)."""
    import json

    from cavityplan import fit_depth_model
    from cavityplan.experiments import resection as study
    from cavityplan.simulate import SimShot, fire_shots

    g = np.round(np.arange(-1.0, 1.0 + 0.02, 0.04), 10)
    flat = HeightMap(g, g, np.zeros((g.size, g.size)))
    X, Y = flat.grid()
    shot = fire_shots(flat, [SimShot([0, 0, 0], [0, 0, -1], "agar-2.5-low")], seed=11)
    model = scale_depth_model(fit_depth_model(np.hypot(X, Y).ravel(), -shot.post.z.ravel(), hidden=1), 1.4)
    g = np.round(np.arange(-2.0, 2.0 + 0.025, 0.05), 10)
    surf = HeightMap(g, g, np.zeros((g.size, g.size)))
    X, Y = surf.grid()
    d = tmp_path / "cases" / "pocket-000"
    surf.save(d / "surface.npz")
    surf.with_z(np.where((np.abs(X) < 1.0) & (np.abs(Y) < 0.7), -0.5, 0.0)).save(d / "target.npz")
    surf.with_z(np.where(X > 0.6, -0.45, np.nan)).save(d / "floor.npz")
    (d / "case.json").write_text(json.dumps({"name": "pocket-000", "tissue": "agar-2.5%", "settings": ["agar-2.5-low"]}))
    case = study.read_cases(tmp_path / "cases")[0]
    st = study.StudySettings(max_shots=12, shots_per_round=2, max_rounds=3, floor_margin_mm=0.05, cli_timing=False, scan_lateral_mm=0.04, scan_bscan_mm=0.08)
    rec = {}
    for m in ("ff", "cl-raw", "cl"):
        rec[m] = study.run_method(m, case, [model], ["agar-2.5-low"], st, seed=3, out_dir=tmp_path / m, scan_seed=3)[0]
    gains = [c["gains"][0] for c in rec["cl"]["depth_corrections"]]
    assert gains and all(gn < 0.95 for gn in gains), gains
    assert rec["cl"]["dice"] > rec["cl-raw"]["dice"] > rec["ff"]["dice"], {m: r["dice"] for m, r in rec.items()}
    assert rec["cl"]["dice"] > rec["ff"]["dice"] + 0.05
