"""Table I machinery on analytic cavities (no OCT, no simulator): fits, scores, files, bad input."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from cavityplan import DepthModel, predict_cavity
from cavityplan.dataset import CavityDataset, process_cavity
from cavityplan.experiments.table1 import (
    CavityRecord,
    regression_errors,
    score_test_cavity,
    table1,
    table1_markdown,
    write_table1,
)

TRUE = {
    "narrow": DepthModel([3.0], [1.0], [-1.0], 0.0, [0.0, 1.0], [0.0, 0.5]),
    "wide": DepthModel([2.5], [-0.5], [-1.0], 0.0, [0.0, 1.0], [0.0, 0.3]),
}


def _beam(theta_deg, phi_deg):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), -np.cos(t)])


def _cavity(model, index, step=0.04, half=1.8):
    """Pre-surface: a slightly tilted plane; the 'measurement' is the exact FK of ``model``."""
    rng = np.random.default_rng(index)
    n = int(round(half / step))
    g = step * np.arange(-n, n + 1)
    xx, yy = np.meshgrid(g, g)
    z = 0.02 * xx.ravel() - 0.01 * yy.ravel()
    pre = np.column_stack([xx.ravel(), yy.ravel(), z])
    v = _beam(5.0 * index, 60.0 * index)
    cxy = rng.uniform(-0.1, 0.1, 2)
    pc = np.array([cxy[0], cxy[1], 0.02 * cxy[0] - 0.01 * cxy[1]])
    cav = predict_cavity(pre, pc, v, model)
    inside = cav.s < 0.95
    return cav.points, inside, v, pc


def _records(names=("narrow", "wide"), indices=range(1, 7)):
    ds = CavityDataset.empty()
    records = []
    for name in names:
        for i in indices:
            pts, inside, v, pc = _cavity(TRUE[name], i)
            proc = process_cavity(pts[inside], pts[~inside], v, seed=(0, i), roi_radius=1.0)
            ds.add(name, i, proc)
            records.append(CavityRecord(setting=name, index=i, path=Path(f"/nonexistent/{name}/cavity-{i}"), incident_vector=v, processed=proc, points=pts))
    return ds, records


@pytest.fixture(scope="module")
def result():
    ds, records = _records()
    res, fits = table1(ds, records, hidden=(1, 3), restarts=2, progress=False, truth=False)
    return ds, records, res, fits


def test_table1_on_analytic_cavities_recovers_the_models(result):
    ds, records, res, fits = result
    assert [m["model"] for m in res["models"]] == ["narrow", "wide"]
    assert res["failures"] == [] and res["skipped"] == []
    for m in res["models"]:
        reg = {r["hidden"]: r for r in m["regression"]}
        # Exact cavities: what is left is the centre estimate's error (a fraction of the 0.04 mm grid).
        assert reg[1]["rmse_mm"] < 0.01 and reg[1]["mae_mm"] <= reg[1]["rmse_mm"]
        assert reg[1]["n_train"] == 1980 and reg[1]["n_test"] == 1980
        assert [t["index"] for t in m["test_cavities"]] == [2, 4, 6]
        for t in m["test_cavities"]:
            assert t["dice"] > 0.97 and t["jaccard"] > 0.94
            assert t["jaccard"] <= t["dice"]
            assert t["undercut"] < 0.05 and t["overcut"] < 0.05
            # The dice/Jaccard identity J = D / (2 - D) holds for these volume definitions.
            assert t["jaccard"] == pytest.approx(t["dice"] / (2 - t["dice"]), rel=1e-9)
            assert "truth" not in t
        grid = np.linspace(0.0, 0.9, 50)
        np.testing.assert_allclose(fits[m["model"]][1](grid), TRUE[m["model"]](grid), atol=0.02)
    s = res["summary"]
    assert s["models"] == 2 and s["dice_mean"] > 0.97
    assert s["rmse_mm_H1"] == pytest.approx(np.mean([m["regression"][0]["rmse_mm"] for m in res["models"]]))


def test_a_wrong_model_scores_badly(result):
    # The metric is not a rubber stamp: predicting 'narrow' cavities with the 'wide' model fails.
    ds, records, res, fits = result
    rec = [r for r in records if r.model == "narrow" and r.index == 2][0]
    bad = score_test_cavity(fits["wide"][1], rec, truth=False)
    good = score_test_cavity(fits["narrow"][1], rec, truth=False)
    assert bad["dice"] < 0.85 < good["dice"]


def test_table1_files_follow_the_json_contract(result, tmp_path):
    ds, records, res, fits = result
    paths = write_table1(res, tmp_path)
    doc = json.loads(paths["json"].read_text())
    m = doc["models"][0]
    assert set(m) >= {"model", "regression", "test_cavities"}
    assert set(m["regression"][0]) >= {"hidden", "rmse_mm", "mae_mm"}
    t = m["test_cavities"][0]
    assert set(t) >= {"index", "path", "laser_center_mm", "incident_vector", "undercut", "overcut", "dice", "jaccard"}
    assert len(t["laser_center_mm"]) == 3 and len(t["incident_vector"]) == 3
    rows = list(csv.DictReader(paths["csv"].open()))
    assert len(rows) == 6 and rows[0]["model"] == "narrow" and float(rows[0]["dice"]) == pytest.approx(t["dice"])
    md = paths["md"].read_text()
    assert "| narrow |" in md and "| *paper* |" in md and "Against the simulator's truth" not in md


def test_missing_cavities_are_reported_not_guessed():
    ds, records = _records(names=("narrow",), indices=(1, 2, 4, 5, 6))
    ds2, records2 = _records(names=("wide",), indices=(1, 2, 4, 6))
    ds.model = np.concatenate([ds.model, ds2.model])
    ds.index = np.concatenate([ds.index, ds2.index])
    ds.s = np.concatenate([ds.s, ds2.s])
    ds.d = np.concatenate([ds.d, ds2.d])
    records += records2
    records.append(CavityRecord(setting="wide", index=3, path=Path("/x/wide/cavity-3"), error="ValueError: cavity_points: empty cavity ROI (0 points)"))
    res, _ = table1(ds, records, hidden=(1,), restarts=1, progress=False, truth=False)
    narrow = res["models"][0]
    assert narrow["model"] == "narrow" and narrow["train_indices"] == [1, 5] and narrow["missing_cavities"] == [3]
    assert [s["model"] for s in res["skipped"]] == ["wide"]
    assert "needs at least two training cavities" in res["skipped"][0]["reason"]
    assert res["failures"][0]["error"].startswith("ValueError: cavity_points: empty cavity ROI")
    md = table1_markdown(res)
    assert "model wide: needs at least two training cavities" in md and "cavity wide #3" in md


def test_regression_errors_closed_form():
    m = DepthModel([1.0], [0.0], [0.0], 0.0, [0.0, 1.0], [0.0, 1.0])  # f = 0.5 everywhere
    e = regression_errors(m, [0.1, 0.2, 0.3, 0.4], [0.5, 0.7, 0.3, 0.5])
    assert e["rmse_mm"] == pytest.approx(np.sqrt(0.08 / 4)) and e["mae_mm"] == pytest.approx(0.1)


def test_figures_render(result, tmp_path):
    from cavityplan.experiments import figures

    ds, records, res, fits = result
    p1 = figures.regression_figure(ds, "narrow", fits["narrow"], tmp_path / "reg.png")
    rec = [r for r in records if r.model == "narrow" and r.index == 2][0]
    p2 = figures.cavity_figure(fits["narrow"][1], rec, res["models"][0]["test_cavities"][0], tmp_path / "cav.png")
    pre = np.column_stack([np.linspace(-1.5, 1.5, 200), np.zeros(200), np.zeros(200)])
    v = [0.0, 0.0, -1.0]
    recs = [
        {"x_gt": [0, 0, 0, *v], "x0": [0.3, 0.1, 0, 0.2, 0, -0.98], "x": [0, 0, 0, *v], "theta_gt": (0, 0), "offset": (15, 0), "success": True, "error": 1e-9},
        {"x_gt": [0, 0, 0, *v], "x0": [0.1, 0.1, 0, 0, 0, -1], "x": [0.01, 0, 0, *v], "theta_gt": (0, 0), "offset": (0, 0), "success": False, "error": 1e-2},
    ]
    p3 = figures.planner_figure(fits["narrow"][1], "narrow", recs, pre, tmp_path / "plan.png")
    for p in (p1, p2, p3):
        assert p.exists() and p.stat().st_size > 10_000


def test_a_curved_pre_surface_is_scored_with_the_quadric():
    # A dome: the measured depths must come from the same local surface as the tuples.
    model = TRUE["narrow"]
    n = 45
    g = 0.04 * np.arange(-n, n + 1)
    xx, yy = np.meshgrid(g, g)
    pre = np.column_stack([xx.ravel(), yy.ravel(), -0.06 * (xx.ravel() ** 2 + yy.ravel() ** 2)])
    v = _beam(0.0, 0.0)
    cav = predict_cavity(pre, [0, 0, 0], v, model)
    inside, ring = cav.s < 0.95, np.hypot(pre[:, 0], pre[:, 1]) > 1.2
    scores = {}
    for surface in ("plane", "quadric"):
        proc = process_cavity(cav.points[inside], pre[ring], v, surface=surface, roi_radius=1.0)
        rec = CavityRecord(setting="dome", index=2, path=Path("/x"), incident_vector=v, processed=proc, points=cav.points)
        scores[surface] = score_test_cavity(model, rec, truth=False)["dice"]
    assert scores["quadric"] > 0.99 > scores["plane"] + 0.02
