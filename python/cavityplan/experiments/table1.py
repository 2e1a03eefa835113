"""The paper's Table I: regression and volumetric errors of the fitted depth models.

Pipeline per phantom-energy model (``shared/spec/model.md`` sections 6 and 7):

1. Every cavity scan is reconstructed (:func:`cavityplan.oct.reconstruct`) and
   processed into (s, d) tuples (:func:`cavityplan.dataset.process_cavity`: local
   plane, depth of cut, top-15 % laser centre, 660 points sampled).
2. Networks with H = 1, 3, 6 hidden units are fitted on cavities 1, 3, 5
   (Levenberg-Marquardt, 8:2 validation early stopping) and scored on the tuples
   of cavities 2, 4, 6: RMSE and MAE (mm).
3. For each test cavity the fitted H = 1 model predicts the cavity at the
   estimated laser centre with the known incident vector; it is compared with
   the **measured** cavity (the reconstruction's depth of cut, gridded on the
   laser plane) by :func:`cavityplan.volume_metrics` over the 1 mm ROI:
   under-cut, over-cut, dice (the paper's "3D-cavity-IoU") and Jaccard IoU.
4. When the scan folder holds a simulator's ``truth.json``, the same prediction
   is also scored against the **true** depth map on the true laser plane (ROI
   on the true beam axis, so a misplaced centre estimate counts as error), and
   the measured cavity is scored against the truth (the reconstruction's own
   error). Those figures live under the key ``"truth"``; ``truth.json`` is read
   for nothing else.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from ..dataset import CavityDataset, CavityRecord, process_dataset  # noqa: F401 (process_dataset: old import path)
from ..model import DepthModel

TRAIN = (1, 3, 5)
TEST = (2, 4, 6)
HIDDEN = (1, 3, 6)
ROI_RADIUS = 1.0
#: Grid step (mm) of the measured and true depth fields on the laser plane (0.01 changes dice by
#: ~1e-4 and costs 6x the quadrature: grid lines are kinks of the integrands).
FIELD_STEP = 0.02
#: Reconstruction-vs-truth dice above which a test cavity counts as well reconstructed (diagnostic).
GOOD_RECONSTRUCTION = 0.95
#: Relative tolerance of the volume integrals (Table I reports 2 decimals of a percent).
VOLUME_TOL = 1e-6

#: The paper's Table I (means over its nine models) for the README and the tables.
PAPER = {
    "rmse_mm": {1: 0.0527, 3: 0.0513, 6: 0.0510},
    "mae_mm": {1: 0.0408, 3: 0.0393, 6: 0.0389},
    "undercut_pct": {2: 9.10, 4: 9.13, 6: 11.80},
    "overcut_pct": {2: 7.74, 4: 7.68, 6: 6.57},
    "dice_pct": {2: 91.57, 4: 91.51, 6: 90.50},
}


def regression_errors(model: DepthModel, s, d) -> dict:
    """RMSE and MAE (mm) of ``model`` on tuples (s, d)."""
    r = model(s) - np.asarray(d, float)
    return {"rmse_mm": float(np.sqrt(np.mean(r * r))), "mae_mm": float(np.mean(np.abs(r)))}


def training_incidence(ds: CavityDataset, model: str, idx) -> np.ndarray | None:
    """cos theta = -v_c . n of each tuple's cavity (from ``ds.cavities``), or None if unknown
    (:meth:`cavityplan.dataset.CavityDataset.incidence`)."""
    return ds.incidence(model, idx)


def fit_model_set(ds: CavityDataset, model: str, *, hidden=HIDDEN, seed: int = 0, train=TRAIN, test=TEST, restarts: int = 5, robust: bool = False, slope: bool = True):
    """Fits H in ``hidden`` on the training cavities of ``model``; returns (fits, regression rows).

    ``robust`` selects the trimmed refit of :func:`cavityplan.fitting.fit_depth_model` (not the paper's).
    ``slope`` (default): where the dataset knows each cavity's incident vector and local plane,
    the slope term's absorption length is fitted from the training cavities' incidences and
    attached to the flat fit's f (``slope_refit=False``: f, and so Table I, is the paper's fit;
    the estimate and its standard error are in ``fit_info_["slope"]``).

    Raises
    ------
    ValueError
        Missing cavities or fewer than two training cavities (from :meth:`CavityDataset.split`).
    """
    (s, d, idx), (s_te, d_te, _) = ds.split(model, train=train, test=test)
    cos = training_incidence(ds, model, idx) if slope else None
    fits, rows = {}, []
    for h in hidden:
        try:
            m = DepthModel.fit(s, d, h, seed=seed, restarts=restarts, groups=idx, robust=robust, cos_theta=cos, slope_refit=False)
        except ValueError as exc:
            if cos is None or not ("cos_theta" in str(exc) or "groups" in str(exc)):
                raise
            # the slope term cannot be fitted from these cavities (fewer than three, one incidence)
            m = DepthModel.fit(s, d, h, seed=seed, restarts=restarts, groups=idx, robust=robust)
            m.fit_info_["slope"] = {"absorption_length_mm": 0.0, "skipped": str(exc)}
        fits[h] = m
        rows.append({"hidden": int(h), **regression_errors(m, s_te, d_te), "n_train": int(s.size), "n_test": int(s_te.size)})
    return fits, rows


def pool_absorption_lengths(ds: CavityDataset, fits: dict, *, hidden=HIDDEN, train=TRAIN) -> dict:
    """Replaces each model's per-setting absorption length by the estimate pooled over all
    settings of the dataset (:func:`cavityplan.fitting.fit_absorption_lengths_pooled`, per H),
    in place in ``fits``; f is untouched (Table I does not change).

    The per-setting estimate from three training cavities has one degree of freedom; pooled,
    the nine settings' 27 training cavities have 17. Settings whose incidences are unknown (or
    fewer than two cavities) keep their own estimate. Returns ``{"pooled": {h: summary},
    "settings": {name: {h: slope entry}}}`` ({} when fewer than two settings can be pooled).
    """
    from ..fitting import fit_absorption_lengths_pooled

    data = {}
    for name in fits:
        have = set(ds.indices(name)) if name in set(ds.model.tolist()) else set()
        tr = [i for i in train if i in have]
        if len(tr) < 2:
            continue
        s, d, idx = ds.select(name, tr)
        cos = training_incidence(ds, name, idx)
        if cos is not None:
            data[name] = (s, d, idx, cos)
    if len(data) < 2:
        return {}
    out = {"pooled": {}, "settings": {}}
    for h in hidden:
        try:
            est = fit_absorption_lengths_pooled({name: (fits[name][h], *data[name]) for name in data if h in fits[name]})
        except ValueError as exc:
            out["pooled"][str(h)] = {"skipped": str(exc)}
            continue
        out["pooled"][str(h)] = {k: est[k] for k in ("lambda", "lambda_raw", "lambda_se", "dof", "n_cavities", "n_settings")}
        for name, pe in est["settings"].items():
            m = fits[name][h]
            own = (m.fit_info_ or {}).get("slope", {})
            new = m.with_slope_term(absorption_length_mm=pe["absorption_length_mm"])
            info = {
                "absorption_length_mm": pe["absorption_length_mm"],
                "raw_mm": pe["raw_mm"],
                "se_mm": pe["se_mm"],
                "n_cavities": len(pe["cavities"]),
                "method": est["method"],
                "pooled": {**out["pooled"][str(h)], "peak_depth_mm": pe["peak_depth_mm"], "lambda_per_setting": pe["lambda_per_setting"]},
                "per_setting": {k: own.get(k) for k in ("absorption_length_mm", "raw_mm", "se_mm", "n_cavities") if k in own},
            }
            new.fit_info_ = {**(m.fit_info_ or {}), "slope": info}
            fits[name][h] = new
            out["settings"].setdefault(name, {})[h] = {k: info[k] for k in ("absorption_length_mm", "raw_mm", "se_mm", "n_cavities")} | {"method": "pooled", "per_setting_mm": info["per_setting"].get("raw_mm")}
    return out


def _metrics_dict(vm) -> dict:
    return {
        "undercut": vm.undercut,
        "overcut": vm.overcut,
        "dice": vm.dice,
        "jaccard": vm.jaccard,
        "v_pred_mm3": vm.v_pred,
        "v_measured_mm3": vm.v_truth,
        "converged": bool(vm.converged),
    }


def measured_field(post_points, plane_point, plane_normal, center, direction, step: float, half_width: float, depth=None):
    """Gridded measured depth field on the laser plane of (center, direction), as a GridDepth.

    :func:`cavityplan.measured_depth_field` (signed depths of cut, mapped by the laser plane,
    linear on the Delaunay triangulation by :meth:`cavityplan.GridDepth.from_points`, 0 outside
    the convex hull) over the square [-half_width, half_width]^2, nodes on multiples of
    ``step``. ``depth`` (N,), if given, replaces the plane's depths of cut (the quadric local
    surface of a curved pre-surface).
    """
    from .. import GridDepth, laser_plane, measured_depth_field

    extent = (-half_width, half_width, -half_width, half_width)
    if depth is None:
        return measured_depth_field(post_points, plane_point, plane_normal, center, direction, step, extent=extent)
    uw = laser_plane(center, direction).to_plane(post_points)
    return GridDepth.from_points(uw, depth, step, extent=extent)


def _signed_depth(pc, points):
    """Signed depth of cut against the cavity's local surface when it is a quadric, else None (the plane's)."""
    if pc.surface.quadric is None:
        return None
    return pc.surface.ray_parameter(points, pc.direction)


def score_test_cavity(model: DepthModel, rec: CavityRecord, *, roi_radius: float = ROI_RADIUS, step: float = FIELD_STEP, truth: bool = True) -> dict:
    """Volumetric scores of the H = 1 prediction for one test cavity.

    The prediction is ``RadialDepth(model)`` about the estimated laser centre p_c
    (top-15 % rule) with the known incident vector v_c. The measured field grids
    the signed depths of cut of all reconstructed points (against the local plane
    p_N, v_N) on the laser plane of (p_c, v_c). With ``truth`` and a
    ``truth.json`` beside the scan, also scores the prediction and the measured
    field against the true depth map (see the module docstring).
    """
    from .. import RadialDepth, laser_plane, volume_metrics

    pc = rec.processed
    c, v = pc.center, pc.direction
    roi = roi_radius + 3 * step
    plane = laser_plane(c, v)
    pts = rec.points
    near = np.linalg.norm(plane.to_plane(pts), axis=1) <= roi
    measured = measured_field(pts[near], pc.surface.point, pc.surface.normal, c, v, step, roi, depth=_signed_depth(pc, pts[near]))
    pred = RadialDepth(model)
    vm = volume_metrics(pred, measured, roi_radius, tol=VOLUME_TOL)
    out = {
        "index": rec.index,
        "path": str(rec.path),
        "laser_center_mm": [float(x) for x in c],
        "incident_vector": [float(x) for x in v],
        **_metrics_dict(vm),
    }
    if truth and (rec.path / "truth.json").exists():
        scored = _score_against_truth(model, rec, measured_pts=pts, roi_radius=roi_radius, step=step)
        if scored is not None:
            out["truth"] = scored
    return out


def true_depth_field(truth, plane, half_width: float, step: float):
    """The simulator's true depth map as a GridDepth on ``plane`` (the true laser plane).

    Each grid node (u, w) is traced along the beam to the true pre-surface (fixed-point
    iteration on z; the surfaces are gentle, so it contracts fast) and takes the true
    depth of that pre-surface point (bilinear in the depth map). No triangulation.
    """
    from .. import GridDepth

    n = int(math.ceil(half_width / step - 1e-9))
    g = step * np.arange(-n, n + 1)
    U, W = np.meshgrid(g, g)
    o = plane.to_world(np.column_stack([U.ravel(), W.ravel()]))
    v = np.asarray(plane.direction, float)
    t = np.zeros(o.shape[0])
    for _ in range(100):
        p = o + t[:, None] * v
        t_new = (np.asarray(truth.pre_surface.z(p[:, 0], p[:, 1]), float) - o[:, 2]) / v[2]
        done = np.max(np.abs(t_new - t)) < 1e-10
        t = t_new
        if done:
            break
    p = o + t[:, None] * v
    depth = np.asarray(truth.depth_at(p[:, 0], p[:, 1]), float).reshape(U.shape)
    return GridDepth(depth, (g[0], g[0]), step)


def _score_against_truth(model, rec, *, measured_pts, roi_radius, step) -> dict:
    """Prediction and measurement against the simulator's true depth map, on the true laser plane
    (None when truth.json has no depth map)."""
    from .. import RadialDepth, laser_plane, volume_metrics
    from ..simulate import read_truth

    tr = read_truth(rec.path)
    if tr.depth_map is None:
        return None  # another simulator's truth.json without the (optional) depth map
    pc = rec.processed
    tc, tv = np.asarray(tr.center, float), np.asarray(tr.incident_vector, float)
    tv = tv / np.linalg.norm(tv)
    plane = laser_plane(tc, tv)
    roi = roi_radius + 3 * step
    true_field = true_depth_field(tr, plane, roi, step)
    offset = plane.to_plane(pc.center[None, :])[0]
    # The prediction's axis is the estimated one; with v_c known both beams are parallel,
    # so on the true plane the predicted cavity is the radial field about that offset.
    pred = RadialDepth(model, offset)
    vm = volume_metrics(pred, true_field, roi_radius, tol=VOLUME_TOL)
    near_m = np.linalg.norm(plane.to_plane(measured_pts), axis=1) <= roi
    meas = measured_field(measured_pts[near_m], pc.surface.point, pc.surface.normal, tc, tv, step, roi, depth=_signed_depth(pc, measured_pts[near_m]))
    vm_meas = volume_metrics(meas, true_field, roi_radius, tol=VOLUME_TOL)
    return {
        "true_center_mm": tc.tolist(),
        "center_error_mm": float(np.linalg.norm(pc.center - tc)),
        "center_offset_on_plane_mm": float(np.linalg.norm(offset)),
        "prediction": {k: val for k, val in _metrics_dict(vm).items() if k != "v_measured_mm3"} | {"v_true_mm3": vm.v_truth},
        "measured": {"undercut": vm_meas.undercut, "overcut": vm_meas.overcut, "dice": vm_meas.dice, "jaccard": vm_meas.jaccard},
    }


def table1(
    ds: CavityDataset,
    records: list[CavityRecord],
    *,
    seed: int = 0,
    hidden=HIDDEN,
    restarts: int = 5,
    progress: bool = True,
    truth: bool = True,
    robust: bool = False,
):
    """Fits and scores every model of a processed dataset (``robust``: trimmed refit, not the paper's).

    Returns
    -------
    result : dict
        The machine-readable Table I (see :func:`write_table1`): ``{"models": [...], "skipped": [...],
        "failures": [...], "summary": {...}}``.
    fits : dict
        ``fits[model][h]`` the fitted DepthModel.
    """
    from tqdm import tqdm

    by_key = {(r.model, r.index): r for r in records}
    names = []
    for r in records:
        if r.model not in names:
            names.append(r.model)
    failures = [{"model": r.model, "index": r.index, "path": str(r.path), "error": r.error} for r in records if r.error]
    out_models, skipped, fits = [], [], {}
    for name in tqdm(names, desc="fitting and scoring models", unit="model", disable=not progress):
        have = set(ds.indices(name)) if name in set(ds.model.tolist()) else set()
        train = [i for i in TRAIN if i in have]
        test = [i for i in TEST if i in have]
        missing = sorted(set(TRAIN + TEST) - have)
        if len(train) < 2 or not test:
            skipped.append(
                {"model": name, "reason": f"needs at least two training cavities of {list(TRAIN)} and one test cavity of {list(TEST)}; has {sorted(have)}"}
            )
            continue
        f, reg = fit_model_set(ds, name, hidden=hidden, seed=seed, restarts=restarts, train=train, test=test, robust=robust)
        fits[name] = f
        tests = []
        for i in test:
            try:
                tests.append(score_test_cavity(f[1], by_key[(name, i)], truth=truth))
            except ValueError as exc:
                failures.append({"model": name, "index": i, "path": str(by_key[(name, i)].path), "error": f"scoring: {exc}"})
        entry = {
            "model": name,
            "regression": reg,
            "test_cavities": tests,
            "train_indices": train,
            "test_indices": test,
            "fit": {str(h): {k: m.fit_info_[k] for k in ("best_epoch", "epochs", "stop_reason", "chosen_restart")} for h, m in f.items()},
            "slope": {
                str(h): {k: m.fit_info_["slope"].get(k) for k in ("absorption_length_mm", "raw_mm", "se_mm", "n_cavities", "skipped") if k in m.fit_info_["slope"]}
                for h, m in f.items()
                if "slope" in (m.fit_info_ or {})
            },
        }
        if missing:
            entry["missing_cavities"] = missing
        out_models.append(entry)
    pooled = pool_absorption_lengths(ds, fits, hidden=hidden) if fits else {}
    for entry in out_models:
        for h, est in pooled.get("settings", {}).get(entry["model"], {}).items():
            entry["slope"][str(h)] = est
    result = {
        "fit": "robust (trimmed refit, not the paper's)" if robust else "paper (Levenberg-Marquardt on all tuples)",
        "columns": {
            "regression": "RMSE/MAE (mm) of each fitted network on the tuples of test cavities 2, 4, 6",
            "test_cavities": "fitted H = 1 model at the estimated laser centre vs the MEASURED (reconstructed) cavity; ratios are fractions; dice = the paper's 3D-cavity-IoU, jaccard = V_ovl/(V_pred+V_meas-V_ovl)",
            "truth": "only for simulated scans: 'prediction' = the same prediction vs the TRUE depth map on the true laser plane (ROI on the true axis); 'measured' = the reconstruction vs the truth",
        },
        "models": out_models,
        "skipped": skipped,
        "failures": failures,
        "summary": summarise(out_models),
        "paper": {k: {str(i): v for i, v in d.items()} for k, d in PAPER.items()},
    }
    return result, fits


def _mean(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(xs)) if xs else None


def _std(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.std(xs, ddof=1)) if len(xs) > 1 else None


def summarise(models: list[dict]) -> dict:
    """Means (and sample standard deviations) over models of every Table I column."""
    s: dict = {"models": len(models)}
    for h in HIDDEN:
        for key in ("rmse_mm", "mae_mm"):
            vals = [r[key] for m in models for r in m["regression"] if r["hidden"] == h]
            if vals:
                s[f"{key}_H{h}"] = _mean(vals)
                s[f"{key}_H{h}_std"] = _std(vals)
    for key in ("undercut", "overcut", "dice", "jaccard"):
        for i in TEST:
            vals = [t[key] for m in models for t in m["test_cavities"] if t["index"] == i]
            if vals:
                s[f"{key}_idx{i}"] = _mean(vals)
        allv = [t[key] for m in models for t in m["test_cavities"]]
        s[f"{key}_mean"] = _mean(allv)
        s[f"{key}_std"] = _std(allv)
        tv = [t["truth"]["prediction"][key] for m in models for t in m["test_cavities"] if "truth" in t]
        if tv:
            s[f"truth_{key}_mean"] = _mean(tv)
            s[f"truth_{key}_std"] = _std(tv)
        mv = [t["truth"]["measured"][key] for m in models for t in m["test_cavities"] if "truth" in t]
        if mv:
            s[f"measured_vs_truth_{key}_mean"] = _mean(mv)
    # Diagnostic (uses the truth only to pick cavities): dice against the measured cavity over
    # the test cavities whose reconstruction itself scores >= GOOD_RECONSTRUCTION against the truth.
    good = [t["dice"] for m in models for t in m["test_cavities"] if "truth" in t and t["truth"]["measured"]["dice"] >= GOOD_RECONSTRUCTION]
    if any("truth" in t for m in models for t in m["test_cavities"]):
        s["good_reconstruction_threshold"] = GOOD_RECONSTRUCTION
        s["good_reconstruction_cavities"] = len(good)
        s["good_reconstruction_dice_mean"] = _mean(good)
    ce = [t["truth"]["center_error_mm"] for m in models for t in m["test_cavities"] if "truth" in t]
    if ce:
        s["center_error_mm_mean"] = _mean(ce)
        s["center_error_mm_max"] = float(max(ce))
    return s


# ------------------------------------------------------------------ output


def _pct(x):
    return "" if x is None else f"{100 * x:.2f}"


def _mm(x):
    return "" if x is None else f"{x:.4f}"


def write_table1(result: dict, out_dir) -> dict:
    """Writes ``table1.json`` (the contract), ``table1.csv`` (one row per test cavity) and ``table1.md``."""
    out = Path(out_dir)
    paths = {"json": out / "table1.json", "csv": out / "table1.csv", "md": out / "table1.md"}
    paths["json"].write_text(json.dumps(result, indent=2) + "\n")
    cols = [
        "model", "index", "rmse_H1_mm", "mae_H1_mm", "rmse_H3_mm", "mae_H3_mm", "rmse_H6_mm", "mae_H6_mm",
        "undercut", "overcut", "dice", "jaccard", "truth_undercut", "truth_overcut", "truth_dice", "truth_jaccard",
        "center_error_mm", "laser_center_x_mm", "laser_center_y_mm", "laser_center_z_mm",
    ]  # fmt: skip
    with open(paths["csv"], "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for m in result["models"]:
            reg = {r["hidden"]: r for r in m["regression"]}
            for t in m["test_cavities"]:
                tr = t.get("truth", {})
                p = tr.get("prediction", {})
                row = [m["model"], t["index"]]
                for h in HIDDEN:
                    row += [reg[h]["rmse_mm"], reg[h]["mae_mm"]] if h in reg else ["", ""]
                row += [t["undercut"], t["overcut"], t["dice"], t["jaccard"]]
                row += [p.get("undercut", ""), p.get("overcut", ""), p.get("dice", ""), p.get("jaccard", "")]
                row += [tr.get("center_error_mm", "")] + list(t["laser_center_mm"])
                w.writerow(row)
    paths["md"].write_text(table1_markdown(result))
    return paths


def table1_markdown(result: dict) -> str:
    """Table I as Markdown: regression, then volumetric errors vs the measured cavity, then vs the truth."""
    lines = ["# Table I: regression and volumetric errors", ""]
    lines += [
        "Regression: RMSE / MAE (mm) of each network on the tuples of test cavities 2, 4, 6.",
        "Volumetric: fitted H = 1 model at the estimated laser centre vs the **measured** (reconstructed) cavity,",
        "ROI radius 1 mm; under-/over-cut in % of the measured volume; dice = the paper's 3D-cavity-IoU;",
        "Jaccard = the usual IoU.",
        "",
    ]
    head = "| model | H1 RMSE | H1 MAE | H3 RMSE | H3 MAE | H6 RMSE | H6 MAE | under 2/4/6 (%) | over 2/4/6 (%) | dice 2/4/6 (%) | Jaccard 2/4/6 (%) |"
    lines += [head, "|" + "---|" * 11]
    for m in result["models"]:
        reg = {r["hidden"]: r for r in m["regression"]}
        t = {c["index"]: c for c in m["test_cavities"]}

        def trio(key, t=t):
            return " / ".join(_pct(t[i][key]) if i in t else "" for i in TEST)

        cells = [m["model"]]
        for h in HIDDEN:
            cells += [_mm(reg[h]["rmse_mm"]), _mm(reg[h]["mae_mm"])] if h in reg else ["", ""]
        cells += [trio("undercut"), trio("overcut"), trio("dice"), trio("jaccard")]
        lines.append("| " + " | ".join(cells) + " |")
    s = result["summary"]
    if result["models"]:
        cells = ["**mean**"]
        for h in HIDDEN:
            cells += [_mm(s.get(f"rmse_mm_H{h}")), _mm(s.get(f"mae_mm_H{h}"))]
        for key in ("undercut", "overcut", "dice", "jaccard"):
            cells.append(" / ".join(_pct(s.get(f"{key}_idx{i}")) for i in TEST))
        lines.append("| " + " | ".join(cells) + " |")
        p = PAPER
        lines.append(
            "| *paper* | "
            + " | ".join(f"{p['rmse_mm'][h]:.4f} | {p['mae_mm'][h]:.4f}" for h in HIDDEN)
            + " | "
            + " | ".join(" / ".join(f"{p[k][i]:.2f}" for i in TEST) for k in ("undercut_pct", "overcut_pct", "dice_pct"))
            + " | |"
        )
        lines += ["", f"Dice against the measured cavity over all test cavities: {_pct(s.get('dice_mean'))} % "
                  f"(sd {_pct(s.get('dice_std'))}); paper 91.1 +- 3.0 %. Jaccard: {_pct(s.get('jaccard_mean'))} %.", ""]  # fmt: skip
    truth_rows = [m for m in result["models"] if any("truth" in t for t in m["test_cavities"])]
    if truth_rows:
        lines += [
            "## Against the simulator's truth",
            "",
            "The same prediction against the **true** depth map (ROI on the true beam axis, so the centre",
            "estimate's error counts), and the reconstruction itself against the truth.",
            "",
            "| model | centre error 2/4/6 (mm) | pred. under 2/4/6 (%) | pred. over 2/4/6 (%) | pred. dice 2/4/6 (%) | pred. Jaccard 2/4/6 (%) | measured dice 2/4/6 (%) |",
            "|" + "---|" * 7,
        ]
        for m in truth_rows:
            t = {c["index"]: c.get("truth") for c in m["test_cavities"]}

            def tri(f, t=t):
                return " / ".join(f(t[i]) if t.get(i) else "" for i in TEST)

            lines.append(
                "| " + " | ".join([
                    m["model"],
                    tri(lambda x: f"{x['center_error_mm']:.3f}"),
                    tri(lambda x: _pct(x["prediction"]["undercut"])),
                    tri(lambda x: _pct(x["prediction"]["overcut"])),
                    tri(lambda x: _pct(x["prediction"]["dice"])),
                    tri(lambda x: _pct(x["prediction"]["jaccard"])),
                    tri(lambda x: _pct(x["measured"]["dice"])),
                ]) + " |"
            )  # fmt: skip
        lines += ["", f"Mean prediction dice against the truth: {_pct(s.get('truth_dice_mean'))} % "
                  f"(Jaccard {_pct(s.get('truth_jaccard_mean'))} %); reconstruction vs truth dice "
                  f"{_pct(s.get('measured_vs_truth_dice_mean'))} %.", ""]  # fmt: skip
        if s.get("good_reconstruction_cavities"):
            lines += [f"Over the {s['good_reconstruction_cavities']} test cavities whose reconstruction scores >= "
                      f"{100 * GOOD_RECONSTRUCTION:.0f} % dice against the truth, the prediction's dice against the measured "
                      f"cavity averages {_pct(s['good_reconstruction_dice_mean'])} %.", ""]  # fmt: skip
    if result.get("skipped") or result.get("failures"):
        lines += ["## Not scored", ""]
        for f in result.get("failures", []):
            lines.append(f"- cavity {f['model']} #{f['index']}: {f['error']}")
        for sk in result.get("skipped", []):
            lines.append(f"- model {sk['model']}: {sk['reason']}")
        lines.append("")
    return "\n".join(lines)
