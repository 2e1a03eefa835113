"""Composed prediction of shot sequences (cavityplan.predict_shots) and the resection planner."""

import numpy as np
import pytest

import cavityplan
from cavityplan import DepthModel, HeightMap, predict_shots
from cavityplan.resection import reach_radius


def crater_model(depth=0.15, width=0.9):
    """A tansig crater: f(0) = depth, f -> 0 beyond about 0.55 * width (mm)."""
    w1, b1 = 6.0, 2.0
    t0 = np.tanh(b1 - w1)
    alpha = 2.0 / (1.0 - t0)
    return DepthModel([w1], [b1], [-alpha], alpha - 1.0, [0.0, width], [0.0, depth])


def plane(n=101, h=0.02, z0=0.0):
    x = (np.arange(n) - n // 2) * h
    return HeightMap(x, x.copy(), np.full((n, n), z0))


def test_one_vertical_shot_is_the_model_within_its_reach():
    m = crater_model()
    s0 = plane(z0=0.3)
    out = predict_shots(s0, [([0.1, -0.2, 0.3], [0, 0, -1], 0)], [m])
    X, Y = s0.grid()
    s = np.hypot(X - 0.1, Y + 0.2)
    R = reach_radius(m)
    want = np.where(s < R, 0.3 - m(s), 0.3)
    assert np.max(np.abs(out.z - want)) < 1e-14
    assert 0.3 < R < 1.0 and abs(float(m(np.array(R)))) <= 1.5e-4
    assert out.same_grid(s0)


def test_vertical_shots_add_without_slope_term_and_plan_dicts_are_read():
    m1, m2 = crater_model(), crater_model(0.08, 0.6)
    s0 = plane()
    shots = [([0.0, 0.0, 0.0], [0, 0, -1], 0), ([0.3, 0.1, -0.1], [0, 0, -1], 1), ([-0.2, 0.3, 0.0], [0, 0, -1], 0)]
    out = predict_shots(s0, shots, [m1, m2])
    X, Y = s0.grid()
    want = np.zeros_like(X)
    for (c, _, k) in shots:
        mm = (m1, m2)[k]
        s = np.hypot(X - c[0], Y - c[1])
        want -= np.where(s < reach_radius(mm), mm(s), 0.0)
    assert np.max(np.abs(out.z - want)) < 1e-13
    plan = {"shots": [{"center_mm": c, "incident_vector": v, "model": k} for c, v, k in shots]}
    assert np.array_equal(predict_shots(s0, plan, [m1, m2]).z, out.z)


def test_tilted_shot_moves_points_along_the_beam():
    # Reference: numpy moves the nodes p -> p + f(s) v and interpolates the moved cloud linearly.
    from scipy.interpolate import griddata

    m = crater_model()
    s0 = plane(81, 0.025)
    t = np.radians(25.0)
    v = np.array([np.sin(t), 0.0, -np.cos(t)])
    out = predict_shots(s0, [([0.0, 0.0, 0.0], v, 0)], [m])
    X, Y = s0.grid()
    P = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    e = P - 0.0
    u = e - (e @ v)[:, None] * v
    s = np.linalg.norm(u, axis=1)
    d = np.where(s < reach_radius(m), m(s), 0.0)
    Q = P + d[:, None] * v
    ref = griddata(Q[:, :2], Q[:, 2], (X, Y), method="linear")
    ok = np.isfinite(ref)
    assert ok.mean() > 0.95
    assert np.nanmax(np.abs(out.z[ok] - ref[ok])) < 2e-3
    assert np.min(out.z) == pytest.approx(-0.15 * np.cos(t), abs=5e-3)


def test_bad_input_is_named():
    m = crater_model()
    s0 = plane(21)
    with pytest.raises(ValueError, match="models"):
        predict_shots(s0, [], [])
    with pytest.raises(TypeError, match=r"models\[0\]"):
        predict_shots(s0, [], ["m.json"])
    with pytest.raises(ValueError, match=r"shots\[0\].model"):
        predict_shots(s0, [([0, 0, 0], [0, 0, -1], 2)], [m])
    with pytest.raises(ValueError, match=r"shots\[1\].incident_vector"):
        predict_shots(s0, [([0, 0, 0], [0, 0, -1], 0), ([0, 0, 0], [0, 0, 1], 0)], [m])
    with pytest.raises(ValueError, match=r"shots\[0\].center_mm"):
        predict_shots(s0, [([0, np.nan, 0], [0, 0, -1], 0)], [m])
    with pytest.raises(ValueError, match=r"shots\[0\].incident_vector: zero-length"):
        predict_shots(s0, [([0, 0, 0], [0, 0, 0], 0)], [m])
    assert np.array_equal(predict_shots(s0, [], [m]).z, s0.z)
    assert "predict_shots" in cavityplan.__all__


# -- the planner -------------------------------------------------------------------------------

from cavityplan import plan_resection, resection_metrics  # noqa: E402


def _field(n=81, h=0.025):
    return plane(n, h, z0=0.1)


def _exact_target(s0, models):
    shots = [([0.0, 0.0, 0.1], [0, 0, -1], 0), ([0.3, 0.15, 0.1], [0, 0, -1], 0), ([-0.25, 0.2, 0.1], [0, 0, -1], 1), ([0.05, -0.4, 0.1], [0, 0, -1], 1)]
    return predict_shots(s0, shots, models)


def test_plan_recovers_a_target_made_by_the_model_and_metrics_match():
    models = [crater_model(), crater_model(0.08, 0.6)]
    s0 = _field()
    target = _exact_target(s0, models)
    p = plan_resection(s0, target, models)
    assert p.success, p.message
    assert p.metrics.dice >= 0.99
    # Predicted metrics are resection_metrics on the predicted surface, which is predict_shots of the plan.
    again = predict_shots(s0, p.shots, models)
    assert np.max(np.abs(again.z - p.predicted.z)) < 1e-12
    assert p.metrics.to_dict() == resection_metrics(s0, again, target).to_dict()
    assert p.to_dict()["predicted"] == p.metrics.to_dict()
    # The core reports where its time went; the phases are disjoint parts of the run.
    assert set(p.phase_s) == {"insertion", "compose", "evaluate", "normal_equations", "qp"}
    assert all(v >= 0 for v in p.phase_s.values()) and sum(p.phase_s.values()) <= p.time_s
    assert p.to_dict()["planner"]["phase_s"] == p.phase_s


def test_floor_is_never_crossed_and_what_lies_below_it_is_reported(tmp_path):
    models = [crater_model()]
    s0 = _field()
    X, Y = s0.grid()
    target = s0.with_z(np.where((np.abs(X) < 0.5) & (np.abs(Y) < 0.5), 0.1 - 0.2, np.nan))
    floor = s0.with_z(np.where(X < 0, 0.1 - 0.08, np.nan))
    p = plan_resection(s0, target, models, floor=floor, floor_margin_mm=0.01, floor_margin_rel=0.0)
    assert len(p.shots) > 0
    f = floor.z
    has = np.isfinite(f)
    assert np.min(p.predicted.z[has] - f[has]) >= 0.01 - 1e-12
    assert p.metrics.floor_violation_mm3 == 0.0
    want = np.sum(np.isfinite(target.z) & has) * 0.13 * s0.cell_area
    assert p.unreachable_mm3 == pytest.approx(want, rel=1e-9)
    assert p.floor_margin_mm == 0.01 and p.margin_source.startswith("set by the caller")
    # The plan file: the spec's keys, models by name and file, no silent overwrite.
    out = p.save(tmp_path / "plan.json")
    import json

    d = json.loads(out.read_text())
    assert d["format"] == "cavityplan-resection-plan" and d["version"] == 1
    assert set(d["predicted"]) == {"dice", "jaccard", "removed_mm3", "target_mm3", "overcut_mm3", "undercut_mm3", "floor_violation_mm3", "max_violation_depth_mm", "min_floor_clearance_mm"}
    assert d["shots"] == p.shots
    with pytest.raises(FileExistsError):
        p.save(out)


def test_relative_floor_margin_keeps_a_deeper_cut_above_the_floor():
    # floor_margin_rel: at a floor node the plan keeps floor + margin + rel x (its cut there), so
    # the same shots fired (1 + rel) x deeper (vertical shots without a slope term: the cut
    # scales exactly) still keep the fixed margin; the fixed margin alone does not.
    from cavityplan.resection import effective_floor, scale_depth_model

    models = [crater_model(), crater_model(0.08, 0.6)]
    s0 = _field()
    X, Y = s0.grid()
    target = s0.with_z(np.where((np.abs(X) < 0.5) & (np.abs(Y) < 0.5), 0.1 - 0.2, np.nan))
    floor = s0.with_z(np.where(X < 0, 0.1 - 0.12, np.nan))
    m, rel = 0.01, 0.25
    has = np.isfinite(floor.z)
    # the relative rule alone (the lateral part, tests/resection/test_floor_lateral.py, off)
    p = plan_resection(s0, target, models, floor=floor, floor_margin_mm=m, floor_margin_rel=rel, floor_margin_lateral_mm=0.0)
    assert len(p.shots) > 0 and p.success, p.message
    cut = s0.z - p.predicted.z
    assert np.min(p.predicted.z[has] - floor.z[has] - m - rel * cut[has]) >= -1e-12
    assert np.max(cut[has]) > 0.05  # the plan does cut over the floor
    deeper = predict_shots(s0, p.shots, [scale_depth_model(mo, 1.0 + rel) for mo in models])
    assert np.min(deeper.z[has] - floor.z[has]) >= m - 1e-9
    p0 = plan_resection(s0, target, models, floor=floor, floor_margin_mm=m, floor_margin_rel=0.0)
    deeper0 = predict_shots(s0, p0.shots, [scale_depth_model(mo, 1.0 + rel) for mo in models])
    assert np.min(deeper0.z[has] - floor.z[has]) < m - 0.005
    # What is left: the target below z - (z - floor - m) / (1 + rel), in closed form.
    want = np.sum(np.isfinite(target.z) & has) * (0.2 - (0.12 - m) / (1 + rel)) * s0.cell_area
    assert p.unreachable_mm3 == pytest.approx(want, rel=1e-9)
    assert p.floor_margin_mm == m and p.floor_margin_rel == rel and "depth cut" in p.margin_source
    assert p.to_dict()["planner"]["floor_margin_rel"] == rel
    # The rule itself: unknown floor stays unknown, a node at or below floor + margin (or of
    # unknown height) gets floor + margin, rel = 0 is the fixed margin.
    z = np.array([1.0, 1.0, 0.2, np.nan, 1.0])
    f = np.array([0.0, np.nan, 0.5, 0.0, 0.9])
    e = effective_floor(z, f, 0.1, 0.5)
    assert e[0] == pytest.approx(1.0 - 0.9 / 1.5) and np.isnan(e[1])
    assert e[2] == pytest.approx(0.6) and e[3] == pytest.approx(0.1) and e[4] == pytest.approx(1.0)
    assert np.allclose(effective_floor(z, f, 0.1, 0.0), f + 0.1, equal_nan=True)
    for bad in (-0.1, float("nan"), True, "0.1"):
        with pytest.raises(ValueError, match="floor_margin_rel"):
            plan_resection(s0, target, models, floor=floor, floor_margin_rel=bad)


def test_margin_is_derived_from_the_models_measured_error():
    m = crater_model()
    m.fit_info_ = {"val_mse_mm2": [0.01, 0.0004, 0.0009]}
    s0 = _field(41)
    target = s0.with_z(np.full(s0.shape, 0.0))
    p = plan_resection(s0, target, [m], floor=s0.with_z(np.full(s0.shape, -0.5)), max_shots=1)
    assert p.floor_margin_mm == pytest.approx(2 * 0.02)
    assert "validation RMSE" in p.margin_source
    # The relative part: 2 x RMSE over the depth at the axis (0.15 mm for this crater).
    assert p.floor_margin_rel == pytest.approx(2 * 0.02 / 0.15, rel=1e-6)
    assert "relative to their depth" in p.margin_source
    # Without a measured error: the fallback.
    q = plan_resection(s0, target, [crater_model()], floor=s0.with_z(np.full(s0.shape, -0.5)), max_shots=1)
    assert q.floor_margin_rel == cavityplan.resection.FLOOR_MARGIN_REL and "fallback" in q.margin_source


def test_bad_input_gives_clear_errors_or_the_empty_plan(tmp_path):
    m = crater_model()
    s0 = _field(41)
    with pytest.raises(ValueError, match="models"):
        plan_resection(s0, s0, [])
    bad = tmp_path / "not-a-model.json"
    bad.write_text('{"format": "something-else"}')
    with pytest.raises(ValueError, match="not-a-model.json"):
        plan_resection(s0, s0, [bad])
    with pytest.raises(ValueError, match="target"):
        plan_resection(s0, s0.with_z(np.full(s0.shape, np.nan)), [m])
    far = HeightMap(s0.x + 10.0, s0.y, s0.z)
    with pytest.raises(ValueError, match="no overlap"):
        plan_resection(s0, far, [m])
    with pytest.raises(ValueError, match="surface"):
        plan_resection(s0.with_z(np.full(s0.shape, np.nan)), s0, [m])
    with pytest.raises(ValueError, match="max_tilt_deg"):
        plan_resection(s0, s0.with_z(s0.z - 0.1), [m], max_tilt_deg=80)
    p = plan_resection(s0, s0.with_z(s0.z + 0.3), [m])
    assert p.shots == [] and p.success and p.status == "nothing_to_remove"


def test_cli_resect_writes_the_plan_and_refuses_to_overwrite(tmp_path, capsys):
    from cavityplan.cli import main

    models = [crater_model(), crater_model(0.08, 0.6)]
    s0 = _field(61)
    target = _exact_target(s0, models)
    paths = []
    for k, m in enumerate(models):
        paths.append(m.save(tmp_path / f"agar-{k}-H1.json"))
    s0.save(tmp_path / "s.npz")
    target.save(tmp_path / "t.npz")
    argv = ["resect", "--surface", str(tmp_path / "s.npz"), "--target", str(tmp_path / "t.npz"), "--model", str(paths[0]), "--model", str(paths[1]), "--out", str(tmp_path / "plan.json")]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "predicted:" in text and "dice" in text
    import json

    d = json.loads((tmp_path / "plan.json").read_text())
    assert [e["name"] for e in d["models"]] == ["agar-0", "agar-1"]
    assert d["predicted"]["dice"] >= 0.99
    assert main(argv) == 2
    assert "exists" in capsys.readouterr().err
    assert main(argv + ["--overwrite"]) == 0
    assert d["planner"]["floor_margin_rel"] == 0.1  # the fallback (these models carry no fit)
    assert main(argv + ["--overwrite", "--floor-margin-rel", "0.3"]) == 0
    assert json.loads((tmp_path / "plan.json").read_text())["planner"]["floor_margin_rel"] == 0.3
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(argv + ["--overwrite", "--floor-margin-rel", "-1"])
    assert "--floor-margin-rel" in capsys.readouterr().err


def test_tilted_plan_keeps_the_tilt_limit_the_floor_and_its_own_prediction():
    models = [crater_model()]
    s0 = _field(61)
    X, Y = s0.grid()
    target = s0.with_z(np.where((np.abs(X) < 0.35) & (np.abs(Y) < 0.3), 0.1 - 0.12, np.nan))
    floor = s0.with_z(np.where(X > 0.2, 0.1 - 0.1, np.nan))
    p = plan_resection(s0, target, models, floor=floor, floor_margin_mm=0.01, max_tilt_deg=20.0, max_shots=6)
    assert len(p.shots) > 0
    tilts = [np.degrees(np.arccos(-s["incident_vector"][2])) for s in p.shots]
    assert max(tilts) <= 20.0 + 1e-9
    again = predict_shots(s0, p.shots, models)
    ok = np.isfinite(again.z)
    assert np.array_equal(ok, np.isfinite(p.predicted.z))
    assert np.max(np.abs(again.z[ok] - p.predicted.z[ok])) < 1e-9
    has = np.isfinite(floor.z) & ok
    assert np.min(p.predicted.z[has] - floor.z[has]) >= 0.01 - 1e-9
    assert p.metrics.dice > 0.5


def test_scan_noise_over_a_target_equal_to_the_surface_is_not_cut():
    rng = np.random.default_rng(3)
    s0 = _field(61)
    noisy = s0.with_z(s0.z + rng.normal(0.0, 0.003, s0.shape))
    p = plan_resection(noisy, s0, [crater_model()])
    assert p.shots == [] and p.status == "nothing_to_remove"


def test_floor_guard_holds_the_flat_depth_bound_with_a_slope_term():
    # With a slope term the cut on a crater's wall is predicted shallower (l ln cos <= 0); a
    # vertical plan under a floor must keep floor + margin even if the slope term cut nothing
    # less: predict_shots with the flat model (l = 0) of the same shots stays above it too.
    # On a plane tilted by 0.5 every vertical shot lands at cos theta = 0.894: the slope-aware
    # cut is l ln cos = 0.011 mm shallower than f everywhere.
    flat = crater_model(0.15, 0.9)
    sloped = flat.with_slope_term(absorption_length_mm=0.1)
    f0 = _field()
    X, Y = f0.grid()
    s0 = f0.with_z(0.1 + 0.5 * X)
    target = s0.with_z(np.where((np.abs(X) < 0.5) & (np.abs(Y) < 0.4), s0.z - 0.25, np.nan))
    floor = s0.with_z(np.where(X > 0.0, s0.z - 0.2, np.nan))
    margin = 0.02
    p = plan_resection(s0, target, [sloped], floor=floor, floor_margin_mm=margin)
    assert len(p.shots) > 0 and p.success, p.message
    has = np.isfinite(floor.z)
    slack = {}
    for name, m in (("sloped", sloped), ("flat", flat)):
        z = predict_shots(s0, p.shots, [m]).z
        slack[name] = np.min(z[has] - floor.z[has])
        assert slack[name] >= margin - 1e-9, (name, slack)
    # The guard is what held the floor: the slope-aware prediction alone keeps more than needed.
    assert slack["sloped"] > margin + 0.005, slack


def test_lookahead_keeps_the_floor_never_raises_the_cost_and_is_checked():
    """Look-ahead insertions (``lookahead``): a shot that does not pay alone is inserted, the plan
    refined, and kept only if the cost then drops; the plain run's cost is never beaten upward,
    the floor plus margin holds in prediction, the count is reported, bad values are named."""
    models = [crater_model(0.15, 0.9)]
    s0 = _field()
    X, Y = s0.grid()
    floor = s0.with_z(np.where(X < -0.2, 0.1 - 0.12, np.nan))
    kept = 0
    for half, depth in (((0.4, 0.8), 0.2), ((0.6, 0.45), 0.3)):
        target = s0.with_z(np.where((np.abs(X) < half[0]) & (np.abs(Y) < half[1]), 0.1 - depth, np.nan))
        p0 = plan_resection(s0, target, models, floor_margin_mm=0.01)
        p1 = plan_resection(s0, target, models, floor_margin_mm=0.01, lookahead=2)
        assert p0.lookaheads == 0 and p1.success
        assert p1.cost <= p0.cost + 1e-12
        kept += p1.lookaheads > 0
        pf = plan_resection(s0, target, models, floor=floor, floor_margin_mm=0.01, lookahead=2)
        has = np.isfinite(floor.z)
        assert np.min(pf.predicted.z[has] - floor.z[has]) >= 0.01 - 1e-12
        assert pf.to_dict()["planner"]["lookaheads"] == pf.lookaheads
    assert kept >= 1
    with pytest.raises(ValueError, match="lookahead"):
        plan_resection(s0, s0.with_z(s0.z - 0.1), models, lookahead=-1)


def test_cli_resect_lookahead_and_reseat_passes_reach_the_planner(tmp_path, capsys):
    """``--lookahead`` and ``--reseat-passes`` give the plan of ``plan_resection(lookahead=,
    reseat_passes=)`` (a full-size well case where both change the plan: one look-ahead shot
    kept, two re-seatings); bad counts are refused with the option named."""
    import json
    from pathlib import Path

    from cavityplan.cli import main
    from cavityplan.simulate.resection_cases import resection_case

    data = Path(__file__).parent / "data" / "plan_equality"
    c = resection_case("well", seed=2)
    files = [str(data / f"{s}-H1.json") for s in c["case"]["settings"]]
    c["surface"].save(tmp_path / "s.npz")
    c["target"].save(tmp_path / "t.npz")
    argv = ["resect", "--surface", str(tmp_path / "s.npz"), "--target", str(tmp_path / "t.npz")] + [a for f in files for a in ("--model", f)]
    api = plan_resection(c["surface"], c["target"], files, lookahead=1, reseat_passes=1)
    plain = plan_resection(c["surface"], c["target"], files)
    assert api.lookaheads >= 1 and api.reseats >= 1 and len(api.shots) != len(plain.shots)
    assert main(argv + ["--lookahead", "1", "--reseat-passes", "1", "--out", str(tmp_path / "p.json")]) == 0
    d = json.loads((tmp_path / "p.json").read_text())
    assert [s["center_mm"] for s in d["shots"]] == [s["center_mm"] for s in api.shots]
    assert d["planner"]["lookaheads"] == api.lookaheads and d["planner"]["reseats"] == api.reseats
    capsys.readouterr()
    for opt, bad in (("--lookahead", "-1"), ("--lookahead", "1.5"), ("--reseat-passes", "x")):
        with pytest.raises(SystemExit):
            main(argv + [opt, bad, "--out", str(tmp_path / "q.json")])
        assert opt in capsys.readouterr().err
