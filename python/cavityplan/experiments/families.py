"""The pipeline under other phantom physics: one Table-I run per simulator family.

For each family of :data:`cavityplan.simulate.families.FAMILIES` (flat-top beam,
steady-state law, berm, elliptical spot, strongly tilted / curved surfaces, shallow,
deep, another tissue) a small seeded dataset is simulated (default: the quick set,
2 models x 6 cavities), run through the whole pipeline (reconstruction, section-6
tuples, fits, Table I) and scored against the answer key at every stage:

* ``roi_iou``: the segmented cavity mask against the truly ablated cells of the scan
  grid (pre-surface minus post-surface > 2 axial pixels), Jaccard;
* ``normal_err_deg`` / ``plane_offset_mm``: the local surface (p_N, v_N or quadric)
  against the true pre-surface: angle of the normals at the true centre, and the gap
  between the two surfaces along the beam axis through the true centre;
* ``center_err_mm``: the top-15 % centre's distance from the true beam axis;
* ``rmse_mm``: H = 1 test RMSE on the test cavities' tuples (as Table I);
  ``rmse_truth_mm``: the same model against the true (s, d) of the test cavities
  (s from the true centre, d the true depth map, within the 1 mm ROI);
* ``dice`` (vs the measured cavity), ``dice_truth`` (the prediction vs the true depth
  map, ROI on the true axis), ``recon_dice`` (the reconstruction vs the truth);
* ``failures``: cavities not reconstructed/processed/scored, and models skipped.

``python -m cavityplan.experiments.families`` prints the per-family table (README
section "Other phantom physics").
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["cavity_diagnostics", "family_markdown", "run_family", "run_families", "true_crater_extent"]


def _angle_deg(a, b) -> float:
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def _true_normal(truth, x, y) -> np.ndarray:
    gx, gy = truth.pre_surface.gradient(np.asarray(x, float), np.asarray(y, float))
    n = np.array([-float(gx), -float(gy), 1.0])
    return n / np.linalg.norm(n)


def cavity_diagnostics(rec, truth) -> dict:
    """Stage-by-stage errors of one processed cavity against its answer key (see the module docstring).

    Parameters
    ----------
    rec : cavityplan.experiments.table1.CavityRecord
        A processed record (``rec.processed`` set); with ``rec.extra["cavity_mask"]`` =
        (mask, x, y, axial spacing) of the reconstruction the ROI is scored too.
    truth : cavityplan.simulate.Truth

    Returns
    -------
    dict
        ``center_err_mm``, ``normal_err_deg``, ``plane_offset_mm``, ``roi_iou`` and ``extra``.
    """
    pc = rec.processed
    v = pc.direction
    tc = np.asarray(truth.center, float)
    w = pc.center - tc
    center_err = float(np.linalg.norm(w - (w @ v) * v))
    ns = pc.surface.normal
    if pc.surface.quadric is not None:
        # Local normal of the quadric at the true centre (numerically, through lift()).
        h = 0.02
        u, ww = pc.surface.axes
        p0 = pc.surface.lift(tc, v)
        pu = pc.surface.lift(tc + h * u, v)
        pw = pc.surface.lift(tc + h * ww, v)
        ns = np.cross(pu - p0, pw - p0)
        ns = ns if ns[2] > 0 else -ns
    normal_err = _angle_deg(ns, _true_normal(truth, tc[0], tc[1]))
    # Gap between the fitted and the true surface along the beam through the true centre.
    plane_offset = float(pc.surface.ray_parameter(tc[None, :], v)[0])
    out = {"center_err_mm": center_err, "normal_err_deg": normal_err, "plane_offset_mm": plane_offset}
    mask = rec.extra.get("cavity_mask")
    out["roi_iou"] = None
    if mask is not None:
        cav, x, y, axial = mask
        X, Y = np.meshgrid(x, y)
        true_mask = truth.pre_surface.z(X, Y) - truth.post_surface_z(X, Y) > 2 * axial
        union = np.count_nonzero(cav | true_mask)
        out["roi_iou"] = np.count_nonzero(cav & true_mask) / union if union else 1.0
    return out


def _true_tuples(truth, roi_radius: float):
    """True (s, d) of the depth-map grid points within ``roi_radius`` of the true axis."""
    p = truth.pre_points()
    v = np.asarray(truth.incident_vector, float)
    w = p - np.asarray(truth.center, float)
    s = np.linalg.norm(w - np.outer(w @ v, v), axis=1)
    d = truth.depth_map.ravel()
    keep = s <= roi_radius
    return s[keep], d[keep]


def true_crater_extent(truth, fraction: float = 0.02) -> float:
    """Largest distance (mm) from the true beam axis of a depth-map node cut deeper than ``fraction`` of the maximum depth."""
    p = truth.pre_points()
    v = np.asarray(truth.incident_vector, float)
    v = v / np.linalg.norm(v)
    w = p - np.asarray(truth.center, float)
    s = np.linalg.norm(w - np.outer(w @ v, v), axis=1)
    d = truth.depth_map.ravel()
    cut = d > fraction * d.max()
    return float(s[cut].max()) if cut.any() else 0.0


def run_family(
    family: str,
    workdir,
    *,
    models=None,
    seed: int = 0,
    quick: bool = True,
    surface: str = "auto",
    restarts: int = 3,
    keep: bool = False,
    roi_radius="auto",
) -> dict:
    """Simulates one family's dataset and runs and scores the whole pipeline on it.

    Parameters
    ----------
    family : str
        A name of :data:`cavityplan.simulate.families.FAMILIES`.
    workdir : str or Path
        Where the dataset is simulated (``workdir/<family>``; replaced if a previous
        simulated dataset is there).
    models : sequence of str, optional
        Phantom-energy models (default: the quick set's two).
    seed : int
    quick : bool
        Small volumes (the simulator's quick settings, widened as the family needs).
    surface : {"auto", "plane", "quadric"}
        Local surface of the section-6 processing and of the OCT segmentation, as
        ``cavityplan reproduce --surface`` (default ``"auto"``, the pipeline's default).
    restarts : int
        Seeded restarts of the H = 1 fit.
    keep : bool
        Keep the simulated dataset (else it is deleted after scoring).
    roi_radius : float or "auto"
        Tuple radius of the section-6 processing (mm; default ``"auto"``, the pipeline's
        default: see :func:`cavityplan.dataset.process_cavity`).

    Returns
    -------
    dict
        ``family``, ``summary`` (the table's figures), ``cavities`` (per-cavity diagnostics),
        ``table1`` (the Table-I result) and ``seconds``.
    """
    import shutil

    from ..dataset import process_dataset
    from ..simulate import QUICK_MODELS, read_truth, simulate_dataset
    from ..simulate.families import get_family
    from .table1 import ROI_RADIUS, table1

    fam = get_family(family)
    t0 = time.perf_counter()
    data = Path(workdir) / fam.name
    names = list(models) if models is not None else list(QUICK_MODELS)
    simulate_dataset(data, seed=seed, models=names, quick=quick, family=fam.name, overwrite=True, progress=False)

    def keep_mask(rec, r, scan):
        rec.extra["cavity_mask"] = (r.cavity_mask, r.x, r.y, scan.meta.axial_spacing_mm)

    ds, records = process_dataset(
        data, seed=seed, method="robust", surface=surface, roi_radius=roi_radius, progress=False, on_reconstruction=keep_mask
    )
    result, fits = table1(ds, records, seed=seed, hidden=(1,), restarts=restarts, progress=False, truth=True)
    cav_rows = []
    for rec in records:
        row = {"model": rec.model, "index": rec.index, "error": rec.error}
        if rec.processed is not None:
            tr = read_truth(rec.path)
            row.update(cavity_diagnostics(rec, tr))
            row["max_depth_mm"] = float(tr.simulation.get("summary", {}).get("max_depth_mm", float("nan")))
            if rec.model in fits and rec.index in (2, 4, 6):
                s_t, d_t = _true_tuples(tr, ROI_RADIUS)
                r_ = fits[rec.model][1](s_t) - d_t
                row["rmse_truth_mm"] = float(np.sqrt(np.mean(r_ * r_)))
                # The same over the whole true crater (and as far again beyond its 2 % edge, into d ~ 0).
                s_w, d_w = _true_tuples(tr, 1.5 * true_crater_extent(tr))
                r_ = fits[rec.model][1](s_w) - d_w
                row["rmse_truth_wide_mm"] = float(np.sqrt(np.mean(r_ * r_)))
            row["roi_radius_mm"] = rec.processed.roi_radius
            row["true_extent_mm"] = true_crater_extent(tr)
        cav_rows.append(row)
    tests = [t for m in result["models"] for t in m["test_cavities"]]
    ok = [r for r in cav_rows if r.get("error") is None]

    def mean(key, rows=ok):
        vals = [r[key] for r in rows if r.get(key) is not None and math.isfinite(r[key])]
        return float(np.mean(vals)) if vals else None

    def worst(key, rows=ok, fn=max, absolute=False):
        vals = [abs(r[key]) if absolute else r[key] for r in rows if r.get(key) is not None and math.isfinite(r[key])]
        return float(fn(vals)) if vals else None

    reg = [r["rmse_mm"] for m in result["models"] for r in m["regression"] if r["hidden"] == 1]
    summary = {
        "cavities": len(records),
        "failures": len(result["failures"]),
        "skipped_models": len(result["skipped"]),
        "max_depth_mm": [worst("max_depth_mm", fn=min), worst("max_depth_mm")],
        "roi_iou_mean": mean("roi_iou"),
        "roi_iou_min": worst("roi_iou", fn=min),
        "center_err_mm_mean": mean("center_err_mm"),
        "center_err_mm_max": worst("center_err_mm"),
        "normal_err_deg_mean": mean("normal_err_deg"),
        "normal_err_deg_max": worst("normal_err_deg"),
        "plane_offset_mm_mean_abs": float(np.mean([abs(r["plane_offset_mm"]) for r in ok])) if ok else None,
        "plane_offset_mm_max_abs": worst("plane_offset_mm", absolute=True),
        "rmse_mm": float(np.mean(reg)) if reg else None,
        "rmse_truth_mm": mean("rmse_truth_mm"),
        "rmse_truth_wide_mm": mean("rmse_truth_wide_mm"),
        "roi_radius_mm": [worst("roi_radius_mm", fn=min), worst("roi_radius_mm")],
        "true_extent_mm": [worst("true_extent_mm", fn=min), worst("true_extent_mm")],
        "dice": float(np.mean([t["dice"] for t in tests])) if tests else None,
        "dice_min": float(min(t["dice"] for t in tests)) if tests else None,
        "dice_truth": float(np.mean([t["truth"]["prediction"]["dice"] for t in tests if "truth" in t])) if tests else None,
        "dice_truth_min": float(min(t["truth"]["prediction"]["dice"] for t in tests if "truth" in t)) if tests else None,
        "recon_dice": float(np.mean([t["truth"]["measured"]["dice"] for t in tests if "truth" in t])) if tests else None,
        "test_cavities_scored": len(tests),
    }
    if not keep:
        shutil.rmtree(data, ignore_errors=True)
    for r in records:
        r.extra.pop("cavity_mask", None)
    return {
        "family": fam.name,
        "why": fam.why,
        "surface": surface,
        "seed": seed,
        "models": names,
        "summary": summary,
        "cavities": cav_rows,
        "failures": result["failures"],
        "skipped": result["skipped"],
        "table1": result,
        "seconds": time.perf_counter() - t0,
    }


def run_families(families=None, workdir=None, **kwargs) -> list[dict]:
    """:func:`run_family` for each family (default: all), in a temporary folder unless ``workdir``."""
    from ..simulate.families import FAMILIES

    # "calibration" is a lab protocol (steep tilts for the slope term), not another physics
    names = [n for n in FAMILIES if n != "calibration"] if families is None else list(families)
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="cavityplan-families-") as tmp:
            return [run_family(f, tmp, **kwargs) for f in names]
    return [run_family(f, workdir, **kwargs) for f in names]


def _f(x, fmt):
    return "-" if x is None else format(x, fmt)


def _rng(pair):
    lo, hi = pair
    return "-" if lo is None else f"{lo:.2f}-{hi:.2f}"


def family_markdown(runs: list[dict]) -> str:
    """The per-family table (Markdown): stage errors against the truth and Table-I figures."""
    lines = [
        "| family | depth (mm) | fail | ROI IoU mean / min | centre err mean / max (mm) | normal err mean / max (deg) "
        "| plane gap mean / max (mm) | H1 RMSE (mm) | RMSE vs truth (mm) | dice vs measured mean / min (%) "
        "| dice vs truth mean / min (%) | recon dice vs truth (%) | tuple radius (mm) | true extent (mm) "
        "| RMSE vs truth, whole crater (mm) |",
        "|" + "---|" * 15,
    ]
    for r in runs:
        s = r["summary"]
        pct = lambda x: "-" if x is None else f"{100 * x:.1f}"  # noqa: E731
        dep = s["max_depth_mm"]
        lines.append(
            "| " + " | ".join([
                r["family"] + ("" if r["surface"] == "auto" else f" ({r['surface']})"),
                "-" if dep[0] is None else f"{dep[0]:.2f}-{dep[1]:.2f}",
                f"{s['failures']}/{s['cavities']}" + (f" +{s['skipped_models']} models" if s["skipped_models"] else ""),
                f"{pct(s['roi_iou_mean'])} / {pct(s['roi_iou_min'])}",
                f"{_f(s['center_err_mm_mean'], '.3f')} / {_f(s['center_err_mm_max'], '.3f')}",
                f"{_f(s['normal_err_deg_mean'], '.3f')} / {_f(s['normal_err_deg_max'], '.3f')}",
                f"{_f(s['plane_offset_mm_mean_abs'], '.3f')} / {_f(s['plane_offset_mm_max_abs'], '.3f')}",
                _f(s["rmse_mm"], ".3f"),
                _f(s["rmse_truth_mm"], ".3f"),
                f"{pct(s['dice'])} / {pct(s['dice_min'])}",
                f"{pct(s['dice_truth'])} / {pct(s['dice_truth_min'])}",
                pct(s["recon_dice"]),
                _rng(s["roi_radius_mm"]),
                _rng(s["true_extent_mm"]),
                _f(s["rmse_truth_wide_mm"], ".3f"),
            ]) + " |"
        )  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from .._options import SEED
    from ..simulate.families import FAMILIES

    p = argparse.ArgumentParser(prog="cavityplan study families", description=__doc__.split("\n\n")[0])
    p.add_argument("--families", nargs="+", default=None, help=f"families (default all: {' '.join(FAMILIES)})")
    p.add_argument("--models", nargs="+", default=None, help="phantom-energy models (default: the quick set's two)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--full", action="store_true", help="full-resolution scans instead of the quick set's small volumes")
    p.add_argument("--surface", choices=["auto", "plane", "quadric"], default="auto", help="local surface of the processing (default auto, as reproduce)")
    p.add_argument("--roi-radius", default="auto", help="tuple radius: 'auto' (default) or a value in mm")
    p.add_argument("--json", metavar="FILE", help="also write every figure to FILE (not overwritten)")
    p.add_argument("--workdir", metavar="DIR", help="simulate into DIR (kept) instead of a temporary folder")
    a = p.parse_args(argv)
    if a.json and Path(a.json).exists():
        print(f"{a.json}: exists; not overwriting", file=sys.stderr)
        return 2
    try:
        roi = a.roi_radius if a.roi_radius == "auto" else float(a.roi_radius)
    except ValueError:
        p.error(f"--roi-radius: expected 'auto' or a value in mm, got {a.roi_radius!r}")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    runs = []
    names = a.families or list(FAMILIES)
    for f in names:
        kw = dict(models=a.models, seed=a.seed, quick=not a.full, surface=a.surface, roi_radius=roi)
        if a.workdir:
            r = run_family(f, a.workdir, keep=True, **kw)
        else:
            with tempfile.TemporaryDirectory(prefix="cavityplan-families-") as tmp:
                r = run_family(f, tmp, **kw)
        runs.append(r)
        print(f"{f}: {r['seconds']:.1f} s" + "".join(f"\n  failure {x['model']} #{x['index']}: {x['error']}" for x in r["failures"]), file=sys.stderr)
    print(family_markdown(runs))
    if a.json:
        slim = [{k: v for k, v in r.items() if k != "table1"} for r in runs]
        Path(a.json).write_text(json.dumps(slim, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
