"""Scoring the surface detectors: real B-scans against hand delineations, simulated scans against truth.

Run ``cavityplan study oct-real real [DIR]`` or ``cavityplan study oct-real sim [OUT]`` to print the
tables of the OCT reconstruction page (``docs/``). Was ``cavityplan.oct.evaluate`` (a study, not a stage).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from ..oct.io import read_scan
from ..oct.surface import METHODS, detect_surface

__all__ = ["DELINEATION_OFFSET_PX", "find_real_oct", "read_boundary", "score_real", "score_simulated"]

# The real data's README: the delineation lies about 0.8 px below the steepest dark-to-bright step
# (median over all 100 source B-scans). Our detector returns the steepest step, so scores compare
# row + 0.8 with the delineation; the raw score is reported beside it.
DELINEATION_OFFSET_PX = 0.8


def find_real_oct(start: Path | None = None) -> Path | None:
    """``shared/data/real-oct`` beside the repository (or one of its parents), or None."""
    here = Path(start) if start is not None else Path(__file__).resolve()
    for p in [here, *here.parents]:
        cand = p / "shared" / "data" / "real-oct"
        if (cand / "manifest.csv").is_file():
            return cand
    return None


def read_boundary(path: Path) -> np.ndarray:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = np.array([int(r["column"]) for r in rows])
    vals = np.array([float(r["row"]) for r in rows])
    out = np.full(cols.max() + 1, np.nan)
    out[cols] = vals
    return out


def score_real(root, methods=METHODS, offset_px: float = DELINEATION_OFFSET_PX) -> dict:
    """MAE (px) of each method against the delineated top boundary of every real B-scan.

    Returns ``{method: {"per_image": {scan: mae}, "pooled_mae", "pooled_mae_raw", "mean_of_images",
    "within_2px", "missing", "columns"}}``; pooled over all scored columns. Missing (NaN) columns
    are not scored and are counted in ``missing``. ``offset_px`` is added to the robust method's
    rows (the steepest step) before comparing; argmax's brightest row is compared as it is.
    """
    root = Path(root)
    scans = sorted(p for p in root.iterdir() if (p / "top_boundary.csv").is_file())
    if not scans:
        raise ValueError(f"{root}: no scans with top_boundary.csv")
    out = {}
    for m in methods:
        errs, raw, per, missing, total = [], [], {}, 0, 0
        for d in scans:
            img = read_scan(d).images[0]
            b = read_boundary(d / "top_boundary.csv")[: img.shape[1]]
            r = detect_surface(img, m)
            off = offset_px if m == "robust" else 0.0
            ok = np.isfinite(r) & np.isfinite(b)
            e = np.abs(r[ok] + off - b[ok])
            errs.append(e)
            raw.append(np.abs(r[ok] - b[ok]))
            per[d.name] = float(e.mean())
            missing += int((~np.isfinite(r) & np.isfinite(b)).sum())
            total += int(np.isfinite(b).sum())
        e = np.concatenate(errs)
        out[m] = {
            "per_image": per,
            "pooled_mae": float(e.mean()),
            "pooled_mae_raw": float(np.concatenate(raw).mean()),
            "mean_of_images": float(np.mean(list(per.values()))),
            "within_2px": float((e <= 2).mean()),
            "missing": missing / total,
            "columns": total,
        }
    return out


def score_simulated(out_dir, quick: bool = True, methods=METHODS, models=None) -> dict:
    """Surface height error (um) vs the simulator's true post-ablation surface, per model and method.

    Uses ``cavityplan.simulate.simulate_dataset(out_dir, quick=quick)`` and
    ``cavityplan.simulate.read_truth(scan).post_surface_z(x, y)``. Errors are taken on the
    reconstructed height map (after outlier removal and smoothing) wherever both are finite.
    Returns ``{model: {method: {"median_um", "p95_um", "coverage", "gentle_median_um",
    "gentle_p95_um", "gentle_share"}}}``; "gentle" = cells where the true surface slopes less than
    20 degrees (the steep cavity walls are the rest).
    """
    from .. import simulate
    from ..oct.io import read_dataset
    from ..oct.pipeline import reconstruct

    out_dir = Path(out_dir)
    if not (out_dir / "dataset.json").exists():
        simulate.simulate_dataset(out_dir, quick=quick, models=models, progress=False)
    ds = read_dataset(out_dir)
    res: dict = {}
    for model in ds.models:
        for m in methods:
            errs, cov, flat = [], [], []
            for cav in ds.by_model(model):
                scan = read_scan(cav.path)
                rec = reconstruct(scan, m)
                truth = simulate.read_truth(cav.path)
                xx, yy = np.meshgrid(rec.x, rec.y)
                zt = np.asarray(truth.post_surface_z(xx, yy), dtype=np.float64)
                ok = np.isfinite(rec.height_map) & np.isfinite(zt)
                err = np.abs(rec.height_map - zt) * 1000.0
                errs.append(err[ok])
                cov.append(ok.mean())
                gy, gx = np.gradient(np.where(np.isfinite(zt), zt, 0.0), rec.y, rec.x)
                gentle = ok & (np.degrees(np.arctan(np.hypot(gx, gy))) < 20.0)
                flat.append(err[gentle])
            e = np.concatenate(errs)
            f = np.concatenate(flat)
            res.setdefault(model, {})[m] = {
                "median_um": float(np.median(e)),
                "p95_um": float(np.percentile(e, 95)),
                "coverage": float(np.mean(cov)),
                "gentle_median_um": float(np.median(f)) if f.size else float("nan"),
                "gentle_p95_um": float(np.percentile(f, 95)) if f.size else float("nan"),
                "gentle_share": f.size / max(e.size, 1),
            }
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="cavityplan study oct-real", description=__doc__)
    sub = p.add_subparsers(dest="what", required=True)
    r = sub.add_parser("real", help="MAE vs the delineations of shared/data/real-oct")
    r.add_argument("root", nargs="?", default=None)
    s = sub.add_parser("sim", help="height error vs simulator truth (needs cavityplan.simulate)")
    s.add_argument("out", help="dataset folder (simulated into if it has no dataset.json)")
    s.add_argument("--full", action="store_true", help="full-size simulation instead of quick")
    a = p.parse_args(argv)
    if a.what == "real":
        root = Path(a.root) if a.root else find_real_oct()
        if root is None:
            print("real-oct data not found (expected <repo>/../shared/data/real-oct)", file=sys.stderr)
            return 2
        res = score_real(root)
        names = list(res[METHODS[0]]["per_image"])
        print(f"{'scan':<22}" + "".join(f"{m + ' MAE px':>16}" for m in res))
        for n in names:
            print(f"{n:<22}" + "".join(f"{res[m]['per_image'][n]:>16.2f}" for m in res))
        for key, label in (("pooled_mae", "pooled MAE"), ("mean_of_images", "mean of images"), ("pooled_mae_raw", "pooled MAE, no offset"), ("within_2px", "within 2 px"), ("missing", "missing columns")):
            print(f"{label:<22}" + "".join(f"{res[m][key]:>16.3f}" for m in res))
        print(f"(robust rows + {DELINEATION_OFFSET_PX} px, the delineation convention; {res[METHODS[0]]['columns']} columns)")
        return 0
    res = score_simulated(a.out, quick=not a.full)
    print(f"{'model':<16}" + "".join(f"{m + ' med um':>16}{m + ' p95 um':>16}" for m in METHODS))
    for model, r_ in res.items():
        print(f"{model:<16}" + "".join(f"{r_[m]['median_um']:>16.2f}{r_[m]['p95_um']:>16.2f}" for m in METHODS))
    print("slopes under 20 deg only:")
    for model, r_ in res.items():
        print(f"{model:<16}" + "".join(f"{r_[m]['gentle_median_um']:>16.2f}{r_[m]['gentle_p95_um']:>16.2f}" for m in METHODS) + f"   ({100 * r_[METHODS[0]]['gentle_share']:.0f} % of cells)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
