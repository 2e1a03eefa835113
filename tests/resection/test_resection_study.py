"""The resection study's machinery (tiny case, a few shots) and the sampling-MPC peer.

The full study (``cavityplan resection-study OUT --quick``) is the slow test at the end.
"""

import json

import numpy as np
import pytest

import cavityplan
from cavityplan import DepthModel, HeightMap, resection_metrics
from cavityplan.experiments import resection as study

peer = study.load_peer()

# The peer and the study predict through cavityplan.predict_shots and plan with
# cavityplan.plan_resection (helper `planner`'s part of issue 12); until both are on the
# build these tests are skipped, not passed.
needs_prediction = pytest.mark.skipif(not hasattr(cavityplan, "predict_shots"), reason="cavityplan.predict_shots is not on this build yet")
needs_planner = pytest.mark.skipif(not hasattr(cavityplan, "plan_resection"), reason="cavityplan.plan_resection is not on this build yet")

# A small crater (radius ~0.45 mm, 0.2 mm deep at the centre) keeps the tiny case cheap.
SMALL = dict(w1=[-2.5], b1=[0.3], w2=[1.1], b2=0.05, s_range=[0.0, 0.5], d_range=[-0.02, 0.2])


def _plane(half=1.2, step=0.04):
    g = np.round(np.arange(-half, half + step / 2, step), 10)
    return HeightMap(g, g, np.zeros((g.size, g.size)), source="plane")


@needs_prediction
def test_rescan_gate_refuses_a_scan_that_shows_too_little_removal_and_keeps_deeper_readings():
    # One shot of SMALL (0.2 mm deep at its axis) fired on a plane; the gate at the default low
    # gain 0.5 and tolerance 0.1 mm refuses a node where the scan reads less than
    # 0.5 * 0.2 - 0.1 = 0 mm removed, i.e. a scan that shows the surface untouched or raised.
    m = DepthModel(**SMALL)
    before = _plane()
    shots = [([0.0, 0.0, 0.0], [0, 0, -1], 0)]
    predicted = cavityplan.predict_shots(before, shots, [m])
    removal = before.z - predicted.z
    axis = np.unravel_index(np.argmax(removal), removal.shape)
    assert removal[axis] > 0.19
    # a faithful scan (the prediction, plus 0.03 mm of noise) passes whole
    rng = np.random.default_rng(0)
    ok = predicted.with_z(predicted.z + rng.uniform(-0.03, 0.03, predicted.z.shape))
    g, n = cavityplan.resection.gate_rescan(ok, before, predicted)
    assert n == 0 and np.array_equal(g.z, ok.z)
    # a scan that cut twice as deep is kept (the loop is there to see it)
    deep = predicted.with_z(before.z - 2 * removal)
    assert cavityplan.resection.gate_rescan(deep, before, predicted)[1] == 0
    # a scan that reads the crater as untouched (a reflection line at the old surface)
    bad = before.with_z(before.z + 0.01)
    g, n = cavityplan.resection.gate_rescan(bad, before, predicted)
    refused = ~np.isfinite(g.z)
    assert refused[axis] and n == int(refused.sum())
    # exactly the nodes where the reading is above before - 0.5 removal + 0.1 mm
    np.testing.assert_array_equal(refused, bad.z > before.z - 0.5 * removal + 0.1)
    # a surface that rose by more than the tolerance far from any shot is refused too
    up = predicted.z.copy()
    assert removal[0, 0] == 0
    up[0, 0] += 0.2
    g, n = cavityplan.resection.gate_rescan(predicted.with_z(up), before, predicted)
    assert n == 1 and np.isnan(g.z[0, 0])
    # the floor guard of the fused map: the lower of scan and expectation on the floor only
    floor = before.with_z(np.where(np.abs(before.y)[:, None] < 0.2, -1.0, np.nan) + 0 * before.z)
    fused = cavityplan.resection.floor_safe_surface(bad, predicted, floor)
    on = np.isfinite(floor.z)
    np.testing.assert_array_equal(fused.z[on], np.minimum(bad.z, predicted.z)[on])
    np.testing.assert_array_equal(fused.z[~on], bad.z[~on])
    assert cavityplan.resection.floor_safe_surface(bad, predicted, None) is bad
    # bad input names the argument
    small = HeightMap(before.x[:-1], before.y, before.z[:, :-1])
    with pytest.raises(ValueError, match="seen: expected the grid of before"):
        cavityplan.resection.gate_rescan(small, before, predicted)
    with pytest.raises(ValueError, match="floor: expected the grid of measured"):
        cavityplan.resection.floor_safe_surface(bad, predicted, small)
    for kw in ({"low_gain": -1.0}, {"tol_mm": float("nan")}, {"low_gain": True}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            cavityplan.resection.gate_rescan(ok, before, predicted, **kw)


@needs_prediction
def test_peer_recovers_a_target_the_model_cut_and_keeps_off_the_floor():
    m = DepthModel(**SMALL)
    surf = _plane()
    shots = [([-0.3, 0.0, 0.0], [0, 0, -1], 0), ([0.3, 0.1, 0.0], [0, 0, -1], 0)]
    target = cavityplan.predict_shots(surf, shots, [m])
    # random search: 64 single-shot candidates per step find both craters (dice 0.96 measured)
    r = peer.plan_peer(
        surf, target, [m], settings=peer.PeerSettings(n_samples=64, horizon=1, max_shots=6), seed=1
    )
    assert r.predicted_metrics.dice > 0.9, r.predicted_metrics
    assert len(r.shots) <= 6 and r.status in ("converged", "max_shots", "nothing_to_remove")
    # a floor 0.12 mm down over x > 0 with a 0.03 mm margin: never crossed in prediction
    X, _ = surf.grid()
    floor = surf.with_z(np.where(X > 0, -0.12, np.nan))
    r = peer.plan_peer(
        surf,
        target,
        [m],
        floor=floor,
        settings=peer.PeerSettings(n_samples=16, horizon=2, max_shots=6, floor_margin_mm=0.03),
        seed=1,
    )
    pred = r.predicted.z
    assert np.all(pred[X > 0] >= -0.12 + 0.03 - 1e-9)
    assert r.predicted_metrics.floor_violation_mm3 == 0.0
    # the plan, refired through the same prediction, gives the same surface
    again = cavityplan.predict_shots(surf, r.shots, [m])
    np.testing.assert_allclose(again.z, pred, atol=1e-12)
    # deterministic per seed
    r2 = peer.plan_peer(
        surf,
        target,
        [m],
        floor=floor,
        settings=peer.PeerSettings(n_samples=16, horizon=2, max_shots=6, floor_margin_mm=0.03),
        seed=1,
    )
    assert [tuple(s[0]) for s in r2.shots] == [tuple(s[0]) for s in r.shots]


@needs_prediction
def test_peer_limits_and_bad_input():
    m = DepthModel(**SMALL)
    surf = _plane()
    X, Y = surf.grid()
    target = surf.with_z(np.where((np.abs(X) < 0.6) & (np.abs(Y) < 0.6), -0.4, 0.0))
    r = peer.plan_peer(
        surf, target, [m], settings=peer.PeerSettings(n_samples=8, horizon=2, max_shots=3), seed=0
    )
    assert len(r.shots) == 3 and r.status == "max_shots" and not r.success
    r = peer.plan_peer(
        surf, surf.with_z(surf.z + 0.1), [m], settings=peer.PeerSettings(max_shots=3), seed=0
    )
    assert r.shots == [] and r.status == "nothing_to_remove"
    with pytest.raises(ValueError, match="models"):
        peer.plan_peer(surf, target, [], seed=0)
    with pytest.raises(ValueError, match="n_samples"):
        peer.plan_peer(surf, target, [m], settings=peer.PeerSettings(n_samples=0), seed=0)
    z = surf.z.copy()
    z[3, 3] = np.nan
    with pytest.raises(ValueError, match="surface: .*NaN"):
        peer.plan_peer(surf.with_z(z), target, [m], seed=0)


@pytest.fixture(scope="module")
def tiny_case(tmp_path_factory):
    root = tmp_path_factory.mktemp("cases")
    d = root / "pocket-000"
    surf = _plane(half=1.0, step=0.05)
    X, Y = surf.grid()
    surf.save(d / "surface.npz")
    surf.with_z(np.where((np.abs(X) < 0.45) & (np.abs(Y) < 0.3), -0.35, 0.0)).save(d / "target.npz")
    surf.with_z(np.where(X > 0.25, -0.3, np.nan)).save(d / "floor.npz")
    (d / "case.json").write_text(
        json.dumps({"name": "pocket-000", "tissue": "agar-2.5%", "settings": ["agar-2.5-low"]})
    )
    mfile = root / "small.json"
    DepthModel(**SMALL).save(mfile)
    return root, mfile


@needs_planner
@needs_prediction
def test_study_machinery_on_a_tiny_case(tiny_case, tmp_path):
    cases, mfile = tiny_case
    st = study.StudySettings(
        max_shots=4,
        shots_per_round=2,
        max_rounds=2,
        peer_samples=4,
        peer_horizon=1,
        floor_margin_mm=0.05,
        cli_timing=False,
        scan_lateral_mm=0.04,
        scan_bscan_mm=0.08,
    )
    out = tmp_path / "study"
    rec = study.resection_study(
        out,
        cases=cases,
        seed=3,
        progress=False,
        settings=st,
        model_files={"agar-2.5-low": mfile},
        figures=False,
    )
    runs = {r["method"]: r for r in rec["runs"]}
    assert set(runs) == set(study.METHODS)
    case = study.read_cases(cases)[0]
    for m, r in runs.items():
        assert r["shots"] <= st.max_shots
        post = HeightMap.load(out / "runs" / "pocket-000" / m / "post.npz")
        # the recorded scores are resection_metrics on the simulated post surface
        ref = resection_metrics(case.surface, post, case.target, case.floor).to_dict()
        for k, v in ref.items():
            assert r[k] == pytest.approx(v, abs=1e-12), (m, k)
        assert len(r["plan_time_s"]) == r["rounds"] or r["shots"] == 0
    assert runs["cl"]["rounds"] <= st.max_rounds
    table = (out / "table.md").read_text()
    assert all(f"| pocket-000 | {m} |" in table for m in study.METHODS)
    # the per-case figure (drawn here for one protocol: matplotlib is the slow part)
    post = HeightMap.load(out / "runs" / "pocket-000" / "cl" / "post.npz")
    png = study.case_figure(case, {"cl": (post, post, runs["cl"])}, tmp_path / "fig.png")
    assert png.stat().st_size > 1000
    saved = json.loads((out / "study.json").read_text())
    assert saved["generator"] == study.GENERATOR and len(saved["runs"]) == len(study.METHODS)
    assert runs["cl"]["depth_corrections"] and not runs["cl-raw"]["depth_corrections"]
    # refuses to overwrite, and replaces only a previous study's outputs when asked
    with pytest.raises(FileExistsError, match="overwrite"):
        study.resection_study(
            out,
            cases=cases,
            seed=3,
            progress=False,
            settings=st,
            model_files={"agar-2.5-low": mfile},
        )
    other = tmp_path / "mine"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="refusing"):
        study.resection_study(
            other,
            cases=cases,
            seed=3,
            progress=False,
            settings=st,
            overwrite=True,
            model_files={"agar-2.5-low": mfile},
        )
    with pytest.raises(ValueError, match="model_files"):
        study.resection_study(
            tmp_path / "s2", cases=cases, seed=3, progress=False, settings=st, model_files={}
        )


@needs_planner
@needs_prediction
def test_study_is_deterministic_per_seed(tiny_case, tmp_path):
    cases, mfile = tiny_case
    st = study.StudySettings(
        max_shots=3,
        shots_per_round=2,
        max_rounds=2,
        peer_samples=3,
        peer_horizon=1,
        cli_timing=False,
        scan_lateral_mm=0.04,
        scan_bscan_mm=0.08,
    )
    recs = [
        study.resection_study(
            tmp_path / f"s{i}",
            cases=cases,
            seed=5,
            progress=False,
            settings=st,
            methods=("cl", "peer-ff"),
            figures=False,
            model_files={"agar-2.5-low": mfile},
        )
        for i in range(2)
    ]
    for a, b in zip(recs[0]["runs"], recs[1]["runs"]):
        assert {k: a[k] for k in ("dice", "overcut_mm3", "undercut_mm3", "shots")} == {
            k: b[k] for k in ("dice", "overcut_mm3", "undercut_mm3", "shots")
        }


@pytest.mark.slow
@needs_planner
@needs_prediction
def test_quick_study_end_to_end(tmp_path):
    """The whole quick study: generated cases, models fitted by reproduce, all four protocols."""
    rec = study.resection_study(tmp_path / "q", quick=True, seed=0, progress=False)
    assert rec["runs"] and all(r["shots"] <= rec["settings"]["max_shots"] for r in rec["runs"])
    assert (tmp_path / "q" / "table.md").is_file()


def test_study_folder_is_replaced_only_when_it_holds_a_previous_study(tmp_path):
    study._prepare(tmp_path / "new", overwrite=False)  # a new folder is made
    assert (tmp_path / "new").is_dir()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="exists and is not empty"):
        study._prepare(mine, overwrite=False)
    for marker in (None, "not json", json.dumps(["a list"]), json.dumps({"generator": "someone else"})):
        if marker is not None:
            (mine / study.MARKER).write_text(marker)
        with pytest.raises(FileExistsError, match="holds no study.json of a previous study"):
            study._prepare(mine, overwrite=True)
        assert (mine / "notes.txt").read_text() == "keep"
    prev = tmp_path / "prev"
    (prev / "runs" / "01-pocket").mkdir(parents=True)
    (prev / "figures").mkdir()
    (prev / "cases").mkdir()
    (prev / "table.md").write_text("old")
    (prev / study.MARKER).write_text(json.dumps({"generator": study.GENERATOR}))
    study._prepare(prev, overwrite=True)
    # the study's own outputs go, the cached cases stay
    assert sorted(p.name for p in prev.iterdir()) == ["cases"]


@needs_planner
@needs_prediction
def test_residual_rounds_and_planner_options_of_the_protocol(tiny_case, tmp_path):
    """``residual_rounds``: after the main rounds (here one) the closed loop rescans and plans
    again with ``residual_overcut_weight``, firing that plan whole; the shot limit holds; the
    feed-forward protocol never has one; bad protocol values are named."""
    cases, mfile = tiny_case
    case = study.read_cases(cases)[0]
    models = [DepthModel.load(mfile)]
    base = dict(max_shots=6, shots_per_round=1, max_rounds=1, floor_margin_mm=0.05, cli_timing=False, scan_lateral_mm=0.04, scan_bscan_mm=0.08)
    st = study.StudySettings(**base, residual_rounds=1, residual_overcut_weight=0.5, lookahead=1)
    rec, _, _ = study.run_method("cl-raw", case, models, case.settings, st, seed=3, out_dir=tmp_path / "a")
    assert rec["shots"] <= st.max_shots
    assert rec["rounds"] <= st.max_rounds + st.residual_rounds
    flags = [p.get("residual", False) for p in rec["plans"]]
    assert flags[0] is False and (len(flags) == 1 or flags[1:] == [True])
    # the first round fired its whole plan (max_rounds = 1) and the residual one was planned on a scan
    assert len(rec["scan_unseen_fraction"]) == (1 if len(flags) > 1 else 0)
    plain, _, _ = study.run_method("cl-raw", case, models, case.settings, study.StudySettings(**base), seed=3, out_dir=tmp_path / "b")
    assert plain["rounds"] == 1 and not any(p.get("residual") for p in plain["plans"])
    ff, _, _ = study.run_method("ff", case, models, case.settings, st, seed=3, out_dir=tmp_path / "c")
    assert ff["rounds"] == 1 and not any(p.get("residual") for p in ff["plans"])
    for bad in (dict(residual_rounds=-1), dict(residual_overcut_weight=0.0), dict(lookahead=1.5), dict(overcut_weight=float("nan"))):
        with pytest.raises(ValueError, match=next(iter(bad))):
            study.StudySettings(**bad).validate()


@needs_planner
@needs_prediction
def test_first_round_floor_margin_applies_to_every_plan_fired_before_a_rescan(tiny_case, tmp_path):
    """``first_floor_margin_rel``: the closed loop's first plan and the feed-forward plan keep at
    least that relative floor margin (the given ``floor_margin_rel`` when larger), the replans
    ``floor_margin_rel``; on by default (0.2); None turns it off; bad values are named."""
    cases, mfile = tiny_case
    case = study.read_cases(cases)[0]
    models = [DepthModel.load(mfile)]
    base = dict(max_shots=6, shots_per_round=1, max_rounds=3, floor_margin_mm=0.05, floor_margin_rel=0.1, cli_timing=False, scan_lateral_mm=0.04, scan_bscan_mm=0.08)
    assert study.StudySettings().first_floor_margin_rel == 0.2
    st = study.StudySettings(**base, first_floor_margin_rel=0.4)
    rec, _, _ = study.run_method("cl-raw", case, models, case.settings, st, seed=3, out_dir=tmp_path / "a")
    rels = [p["floor_margin_rel"] for p in rec["plans"]]
    assert len(rels) >= 2, rec["plans"]  # a replan happened, so the later rounds are checked too
    assert rels[0] == 0.4 and all(r == 0.1 for r in rels[1:])
    ff, _, _ = study.run_method("ff", case, models, case.settings, st, seed=3, out_dir=tmp_path / "b")
    assert [p["floor_margin_rel"] for p in ff["plans"]] == [0.4]
    # Below the given margin it is the given one; None: floor_margin_rel everywhere.
    for first, want in ((0.05, 0.1), (None, 0.1)):
        st = study.StudySettings(**base, first_floor_margin_rel=first)
        ff, _, _ = study.run_method("ff", case, models, case.settings, st, seed=3, out_dir=tmp_path / f"c{first}")
        assert [p["floor_margin_rel"] for p in ff["plans"]] == [want]
    # With the derived margin: the larger of the two.
    derived = plan_resection_rel(case, models)
    st = study.StudySettings(**{**base, "floor_margin_rel": None}, first_floor_margin_rel=0.0)
    ff, _, _ = study.run_method("ff", case, models, case.settings, st, seed=3, out_dir=tmp_path / "d")
    assert [p["floor_margin_rel"] for p in ff["plans"]] == [derived]
    for bad in (-0.1, float("nan"), True, "0.2", 11.0):
        with pytest.raises(ValueError, match="first_floor_margin_rel"):
            study.StudySettings(first_floor_margin_rel=bad).validate()


def plan_resection_rel(case, models) -> float:
    """The relative floor margin ``plan_resection`` derives for these models."""
    from cavityplan import plan_resection

    return float(plan_resection(case.surface, case.target, models, floor=case.floor, max_shots=1).floor_margin_rel)


def test_study_command_line_options_reach_the_protocol(capsys):
    """``--first-floor-margin-rel``, ``--shots-per-round``, ``--max-rounds`` and
    ``--no-cli-timing`` set those protocol fields and leave the others at their defaults; a
    margin outside [0, 10] or not a number is refused with the option named."""
    ap = study.build_arg_parser()
    st = study.settings_from_args(ap.parse_args(["out", "--first-floor-margin-rel", "0.3", "--shots-per-round", "2", "--max-rounds", "5", "--no-cli-timing"]))
    assert (st.first_floor_margin_rel, st.shots_per_round, st.max_rounds, st.cli_timing) == (0.3, 2, 5, False)
    assert st.floor_margin_rel == study.StudySettings().floor_margin_rel and st.max_shots == study.StudySettings().max_shots
    plain = study.settings_from_args(ap.parse_args(["out"]))
    assert plain == study.StudySettings()
    assert study.settings_from_args(ap.parse_args(["out", "--quick"])) == study.QUICK
    for bad in ("-0.1", "11", "nan", "x"):
        with pytest.raises(SystemExit):
            ap.parse_args(["out", "--first-floor-margin-rel", bad])
        assert "--first-floor-margin-rel" in capsys.readouterr().err


def test_speed_summary_says_whether_the_cli_was_timed():
    """The summary's speed line says "CLI included" only when every case's CLI call was timed
    (``cli_timing=False`` compares the in-process calls alone, and says so)."""
    def run(case, method, t):
        return {"case": case, "method": method, "dice": 0.9, "plan_time_s": [t], "floor_violation_mm3": 0.0}

    runs = [run("a", "ff", 0.2), run("a", "peer-ff", 1.0), run("b", "ff", 0.1), run("b", "peer-ff", 0.8)]
    timed = study._summary({"runs": runs, "cli_times_s": {"a": 0.4, "b": 0.3}})
    (key,) = [k for k in timed if k.startswith("speed")]
    assert "CLI included" in key and timed[key].startswith("2.50")  # a: 1.0 / 0.4
    untimed = study._summary({"runs": runs, "cli_times_s": {}})
    (key,) = [k for k in untimed if k.startswith("speed")]
    assert "CLI included" not in key and "not timed" in key and untimed[key].startswith("5.00")  # a: 1.0 / 0.2


def test_floor_summary_counts_ours_and_the_peer_apart():
    """The zero-violation target is our planner's: the summary counts our runs against it and
    the peer's beside it."""
    def run(method, viol):
        return {"case": "a", "method": method, "dice": 0.9, "plan_time_s": [], "floor_violation_mm3": viol}

    s = study._summary({"runs": [run("ff", 0.0), run("cl", 0.0), run("peer-ff", 1e-4), run("peer-cl", 0.0)]})
    assert s["runs with a floor violation"] == "ours 0 of 2 (met); the peer 1 of 2"
    s = study._summary({"runs": [run("ff", 2e-5), run("cl", 0.0)]})
    assert s["runs with a floor violation"] == "ours 1 of 2 (NOT met)"
