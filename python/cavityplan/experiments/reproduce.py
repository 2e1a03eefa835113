"""``cavityplan reproduce``: the paper's experiments end to end.

1. With no dataset given, simulate the default one (9 phantom-energy models x 6
   cavities; ``--quick``: the simulator's 2-model quick set with small volumes).
2. Reconstruct every scan and build the (s, d) tuples (``tuples.csv``).
3. Fit H = 1, 3, 6 per model on cavities 1, 3, 5 (``models/<model>-H<h>.json``).
4. Table I (``table1.md/csv/json``): regression on cavities 2, 4, 6 and the
   volumetric scores of the H = 1 prediction against the measured cavity (and,
   for simulated scans, against the truth, under a key of their own).
5. Table II (``table2.md/json``): the planner's protocol on every fitted H = 1 model.
6. Figures (``figures/``): regression scatter with the fitted curves per model,
   predicted vs measured cavity per test cavity, planner before/after alignment.

``truth.json`` is read only for the truth-scored columns of Table I.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from .._files import check_not_inside, prepare_output_dir, read_marker, remove_outputs, safe_name

MARKER = "reproduce.json"
_OUTPUTS = ("table1.md", "table1.csv", "table1.json", "table2.md", "table2.json", "tuples.csv", "models", "figures", MARKER)


def _prepare(out: Path, overwrite: bool, keep=None) -> None:
    """Creates ``out`` or clears a previous run's outputs (never ``keep``, the input dataset)."""
    if prepare_output_dir(out, overwrite, replaces="a previous reproduce run"):
        return
    prev = read_marker(out / MARKER)
    if prev is None or prev.get("generator") != "cavityplan reproduce":
        raise FileExistsError(f"{out}: is not empty and holds no {MARKER} of a previous run; refusing to overwrite it even with --overwrite")
    remove_outputs(out, _OUTPUTS)
    sim = out / "dataset"
    inside = keep is not None and (Path(keep).resolve() == sim.resolve() or sim.resolve() in Path(keep).resolve().parents)
    if prev.get("simulated") and sim.is_dir() and not inside:
        shutil.rmtree(sim)


def table2_markdown(rows: list[dict]) -> str:
    lines = [
        "# Table II: simulated planning experiments",
        "",
        "The planner's Table II protocol (225 cases per model, success when |X_opt - X_gt| <= 1e-5) on each",
        "fitted H = 1 model. Paper: 91.11 to 100 % per model, 97.98 % on average (MATLAB fmincon).",
        "",
        "| model | cases | successes | success rate (%) | median solve time (ms) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['model']} | {r['cases']} | {r['successes']} | {100 * r['success_rate']:.2f} | {1000 * r['median_time_s']:.2f} |")
    if rows:
        rate = float(np.mean([r["success_rate"] for r in rows]))
        worst = min(rows, key=lambda r: r["success_rate"])
        lines += ["", f"Mean success rate {100 * rate:.2f} %; worst model {worst['model']} {100 * worst['success_rate']:.2f} %.", ""]
    return "\n".join(lines)


def reproduce(
    out="reproduce",
    data=None,
    *,
    quick: bool = False,
    overwrite: bool = False,
    seed: int = 0,
    method: str = "robust",
    table2: bool = True,
    figures: bool = True,
    progress: bool = True,
    robust_fit: bool = False,
    surface: str = "auto",
    roi_radius: float | str = 1.0,
) -> dict:
    """Runs the whole experiment; see the module docstring for what lands in ``out``.

    Parameters
    ----------
    out : str or Path
        Output folder: new or empty, or a previous run's with ``overwrite``.
    data : str or Path, optional
        A dataset folder (``dataset.json``); default: simulate one into ``out/dataset``.
    quick : bool
        Simulate the quick dataset (ignored with ``data``).
    overwrite : bool
        Replace a previous run's outputs in ``out`` (never anything else).
    seed : int
        Seeds the simulation, the sampling, the fits and the planner protocol.
    method : str
        Surface detector of the reconstruction.
    table2, figures : bool
        Run the planner experiment / draw the figures.
    surface : {"auto", "plane", "quadric"}
        Local pre-surface for the depths of cut: the spec's plane, or a plane plus a
        quadratic height for curved surfaces (the OCT segmentation then also fits a
        quadratic pre-surface); ``"auto"`` (default) takes the quadric only where the
        surround is measurably curved (:func:`cavityplan.dataset.fit_local_surface`), so
        planar phantoms get the spec's plane.
    roi_radius : float or "auto"
        Radius (mm) about the beam axis of the training tuples (default 1 mm, Table I's
        scoring ROI; ``"auto"`` follows the crater: see
        :func:`cavityplan.experiments.table1.process_dataset`).
    robust_fit : bool
        Fit with the trimmed refit (:func:`cavityplan.fitting.fit_depth_model`, ``robust``)
        instead of the paper's plain Levenberg-Marquardt fit.

    Returns
    -------
    dict
        The run record written to ``out/reproduce.json`` (paths, timings, summaries).

    Raises
    ------
    FileExistsError
        ``out`` is not empty and ``overwrite`` is not set (or it does not hold a previous run).
    FileNotFoundError, ValueError
        A missing or malformed dataset.
    """
    from .. import DepthModel  # noqa: F401  (import errors surface before any work)
    from .table1 import process_dataset, table1, write_table1

    if "scipy.linalg" not in sys.modules:
        # scipy's Delaunay computes one tiny LAPACK solve per triangle (the measured depth
        # fields); threaded OpenBLAS makes that ~50x slower on a busy 2-core machine.
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if surface not in ("auto", "plane", "quadric"):
        raise ValueError(f"surface: expected 'auto', 'plane' or 'quadric', got {surface!r}")
    out = Path(out)
    if data is not None and not Path(data).exists():
        raise FileNotFoundError(f"{data}: no such dataset folder")
    if data is not None:
        check_not_inside([out], [data], what="--out")
    _prepare(out, overwrite, keep=data)
    timings: dict = {}
    record: dict = {
        "generator": "cavityplan reproduce",
        "argv": sys.argv,
        "quick": bool(quick),
        "seed": int(seed),
        "method": method,
        "robust_fit": bool(robust_fit),
        "surface": surface,
        "python": platform.python_version(),
    }
    t0 = time.perf_counter()
    if data is None:
        from ..simulate import simulate_dataset

        data = out / "dataset"
        simulate_dataset(data, seed=seed, quick=quick, progress=progress)
        record["simulated"] = True
        timings["simulate_s"] = time.perf_counter() - t0
    else:
        record["simulated"] = False
    record["data"] = str(data)
    # The marker goes down early so that an interrupted run can still be overwritten.
    (out / MARKER).write_text(json.dumps(record, indent=2) + "\n")

    t = time.perf_counter()
    opts = None
    ds, records = process_dataset(data, seed=seed, method=method, surface=surface, roi_radius=roi_radius, progress=progress, reconstruct_options=opts)
    ds.save_csv(out / "tuples.csv")
    timings["reconstruct_and_process_s"] = time.perf_counter() - t

    t = time.perf_counter()
    result, fits = table1(ds, records, seed=seed, progress=progress, robust=robust_fit)
    (out / "models").mkdir()
    for name, by_h in fits.items():
        for h, m in by_h.items():
            m.save(out / "models" / f"{safe_name(name, field='model', source='dataset.json')}-H{h}.json")
    write_table1(result, out)
    timings["table1_s"] = time.perf_counter() - t

    t2_rows: list[dict] = []
    t2_results = {}
    if table2 and fits:
        from tqdm import tqdm

        from .table2 import run_protocol

        t = time.perf_counter()
        for name in tqdm(list(fits), desc="planning (Table II)", unit="model", disable=not progress):
            res = run_protocol(fits[name][1], protocol="paper", seed=seed)
            t2_results[name] = res
            s = res.summary
            t2_rows.append(
                {
                    "model": name,
                    "cases": int(s["cases"]),
                    "successes": int(s["successes"]),
                    "success_rate": float(s["success_rate"]),
                    "median_time_s": float(s["median_time_s"]),
                    "summary": {k: v for k, v in s.items() if isinstance(v, (int, float, str, dict))},
                }
            )
        (out / "table2.json").write_text(
            json.dumps({"protocol": "paper", "seed": seed, "models": t2_rows, "mean_success_rate": float(np.mean([r["success_rate"] for r in t2_rows]))}, indent=2)
            + "\n"
        )
        (out / "table2.md").write_text(table2_markdown(t2_rows))
        timings["table2_s"] = time.perf_counter() - t

    if figures:
        from tqdm import tqdm

        from . import figures as fig

        t = time.perf_counter()
        fdir = out / "figures"
        fdir.mkdir()
        by_key = {(r.model, r.index): r for r in records}
        jobs = [("regression", m) for m in fits] + [
            ("cavity", (m["model"], c)) for m in result["models"] for c in m["test_cavities"]
        ] + [("planner", m) for m in t2_results]  # fmt: skip
        for kind, arg in tqdm(jobs, desc="figures", unit="figure", disable=not progress):
            if kind == "regression":
                fig.regression_figure(ds, arg, fits[arg], fdir / f"regression-{safe_name(arg, field='model')}.png")
            elif kind == "cavity":
                name, c = arg
                fig.cavity_figure(fits[name][1], by_key[(name, c["index"])], c, fdir / f"cavity-{safe_name(name, field='model')}-{c['index']}.png")
            else:
                from .table2 import default_surface

                fig.planner_figure(fits[arg][1], arg, t2_results[arg].records, default_surface(seed), fdir / f"planner-{safe_name(arg, field='model')}.png")
        timings["figures_s"] = time.perf_counter() - t

    timings["total_s"] = time.perf_counter() - t0
    record.update(
        {
            "timings_s": timings,
            "table1_summary": result["summary"],
            "table2_mean_success_rate": float(np.mean([r["success_rate"] for r in t2_rows])) if t2_rows else None,
            "failures": result["failures"],
            "skipped": result["skipped"],
        }
    )
    (out / MARKER).write_text(json.dumps(record, indent=2) + "\n")
    return record


def print_summary(record: dict, out) -> None:
    """A few lines for the terminal: where the tables are and the headline figures."""
    s = record["table1_summary"]
    print(f"reproduce: wrote {out}/table1.md, table1.json, table1.csv, table2.md, models/, figures/")

    def pct(x):
        return "n/a" if x is None else f"{100 * x:.2f} %"

    if s.get("models"):
        print(
            f"  Table I ({s['models']} models): H=1 RMSE {s['rmse_mm_H1']:.4f} mm, MAE {s['mae_mm_H1']:.4f} mm (paper 0.0527 / 0.0408); "
            f"dice vs measured {pct(s.get('dice_mean'))} (paper 91.1 %), Jaccard {pct(s.get('jaccard_mean'))}"
        )
        if "truth_dice_mean" in s:
            print(f"  vs truth: prediction dice {pct(s['truth_dice_mean'])}, reconstruction dice {pct(s.get('measured_vs_truth_dice_mean'))}")
        if s.get("good_reconstruction_cavities"):
            print(
                f"  on the {s['good_reconstruction_cavities']} test cavities reconstructed at >= {100 * s['good_reconstruction_threshold']:.0f} % dice: "
                f"dice vs measured {pct(s['good_reconstruction_dice_mean'])}"
            )
    if record.get("table2_mean_success_rate") is not None:
        print(f"  Table II: mean planning success {pct(record['table2_mean_success_rate'])} (paper 97.98 %)")
    for f in record.get("failures", []):
        print(f"  not scored: {f['model']} #{f['index']}: {f['error']}")
    for sk in record.get("skipped", []):
        print(f"  skipped model {sk['model']}: {sk['reason']}")
    print(f"  total {record['timings_s']['total_s']:.1f} s")
