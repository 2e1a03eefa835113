"""Robustness study of the surface detectors: seeded, realistic perturbations of the real B-scans.

The 18 real retinal B-scans of ``shared/data/real-oct`` come from one device at one intensity
scale. A detector that is only scored on them can silently depend on their grey levels, their
pixel size or their artefacts. This module perturbs each B-scan the way another device, tissue or
export would (intensity scale and mapping, noise, fall-off, line artefacts, saturation, cropping,
resampling, flipping, empty columns), carries the hand-drawn boundary through every geometric
change, and scores both detectors against it. A few synthetic non-retina cases (a phantom whose
surface echo is its brightest layer, a steeply tilted surface) come from
:func:`cavityplan.simulate.synthetic.synthetic_stack`, scored against their exact truth.

Run ``cavityplan study oct-robustness [--real DIR] [--only NAME ...]`` to print the table of the
OCT robustness study. Was ``cavityplan.oct.robustness`` (a study, not a stage).

Scores are in rows of the *original* image (an error on a 2x vertically resampled image is halved
back), with the real data's delineation convention (robust rows + 0.8 original px); synthetic
cases are scored against the true interface with no offset. Per case: MAE and p95 over the
columns with tissue where the detector gave a row, ``gross`` = share of tissue columns with an
error over 5 px *or no row at all* (so returning NaN is not a way to score well), ``missing`` =
share of tissue columns without a row, and ``false`` = share of the tissue-free columns (a
perturbation that removes tissue) where a row was returned anyway.
"""

from __future__ import annotations

import argparse
import sys
import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..oct.io import read_scan
from ..oct.surface import METHODS, detect_surface
from .oct_real import DELINEATION_OFFSET_PX, find_real_oct, read_boundary

__all__ = ["Perturbed", "PERTURBATIONS", "SYNTHETIC", "synthetic_case", "load_real", "perturb", "score_case", "run_study", "case_seed", "GROSS_PX"]

GROSS_PX = 5.0
# The real B-scans are a log display; ~40 dB over the 8-bit range is typical of OCT exports.
DISPLAY_DB = 40.0


@dataclass
class Perturbed:
    """One perturbed B-scan and its answer key.

    Attributes
    ----------
    image : ndarray, shape (rows, cols)
        The perturbed B-scan, in the dtype a device would deliver (uint8, uint16 or float).
    truth : ndarray, shape (cols,)
        True / delineated boundary row per column of ``image`` (NaN = not delineated).
    no_tissue : ndarray of bool, shape (cols,)
        Columns that hold no tissue after the perturbation (a row there is a false detection).
    row_scale : float
        Perturbed rows per original row (2 for a 2x vertical upsampling): errors are divided by it.
    full_scale : float
        Full-scale value a reader would report (255, 65535, or 1.0 for float data).
    offset_px : float
        Delineation offset in original rows added to the robust method's rows (0.8 for the real
        data's convention, 0 for synthetic truth).
    axial_spacing_mm : float
        Row spacing of ``image`` in mm as its header would give it (0 = unknown); passed to the
        robust detector.
    """

    image: np.ndarray
    truth: np.ndarray
    no_tissue: np.ndarray
    row_scale: float = 1.0
    full_scale: float = 255.0
    offset_px: float = DELINEATION_OFFSET_PX
    axial_spacing_mm: float = 0.0


def load_real(root=None) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """(name, image float32 (rows, cols) in 0..255, boundary (cols,), axial spacing mm) of every real B-scan.

    Raises
    ------
    FileNotFoundError
        If ``root`` (or ``shared/data/real-oct`` when None) has no scans with ``top_boundary.csv``.
    """
    root = Path(root) if root is not None else find_real_oct()
    if root is None or not Path(root).is_dir():
        raise FileNotFoundError(f"real-oct data not found: {root}")
    scans = sorted(p for p in Path(root).iterdir() if (p / "top_boundary.csv").is_file())
    if not scans:
        raise FileNotFoundError(f"{root}: no scans with top_boundary.csv")
    out = []
    for d in scans:
        scan = read_scan(d)
        img = scan.images[0].astype(np.float32)
        b = read_boundary(d / "top_boundary.csv")[: img.shape[1]]
        out.append((d.name, img, b, float(scan.meta.axial_spacing_mm)))
    return out


# --- intensity helpers (the real images are 8-bit log display) -------------------------------


def _to_linear(img: np.ndarray, db: float = DISPLAY_DB) -> np.ndarray:
    """Log display (0..255 over ``db`` dB) -> linear intensity in (0, 1]."""
    return np.power(10.0, (img.astype(np.float64) / 255.0 - 1.0) * db / 10.0)


def _to_display(lin: np.ndarray, db: float = DISPLAY_DB) -> np.ndarray:
    """Linear intensity -> log display 0..255 (clipped), float."""
    return np.clip(255.0 * (1.0 + 10.0 * np.log10(np.maximum(lin, 1e-30)) / db), 0.0, 255.0)


def _u8(a: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(a), 0, 255).astype(np.uint8)


def _keep(img, b, **kw) -> Perturbed:
    return Perturbed(image=img, truth=b, no_tissue=np.zeros(img.shape[1], dtype=bool), **kw)


# --- the perturbations: f(img 0..255 float32, boundary, rng) -> Perturbed -----------------------


def _none(img, b, rng):
    return _keep(_u8(img), b)


def _gain_offset_low(img, b, rng):
    return _keep(_u8(0.35 * img + 60.0), b)  # dim, lifted black level (low-contrast export)


def _gain_high(img, b, rng):
    return _keep(_u8(2.5 * img - 20.0), b)  # hot gain: tissue saturates at 255


def _gamma(g):
    def f(img, b, rng):
        return _keep(_u8(255.0 * (img / 255.0) ** g), b)

    f.__doc__ = f"display gamma {g}"
    return f


def _bit16(img, b, rng):
    # a 16-bit device using its full range, with sub-8-bit detail from a little dither
    a = img * 257.0 + rng.uniform(-128, 128, img.shape)
    return _keep(np.clip(np.rint(a), 0, 65535).astype(np.uint16), b, full_scale=65535.0)


def _bit12(img, b, rng):
    # 12-bit data stored in 16-bit containers (common): only 0..4095 used
    return _keep(np.clip(np.rint(img * 16.0), 0, 4095).astype(np.uint16), b, full_scale=65535.0)


def _float01(img, b, rng):
    return _keep((img / 255.0).astype(np.float32), b, full_scale=1.0)


def _linear(img, b, rng):
    # linear-intensity export (float): 40 dB of dynamic range, tissue is a few % of the peak
    return _keep(_to_linear(img).astype(np.float32), b, full_scale=1.0)


def _linear_u16(img, b, rng):
    return _keep(np.clip(np.rint(_to_linear(img) * 65535.0), 0, 65535).astype(np.uint16), b, full_scale=65535.0)


def _speckle(img, b, rng):
    # fully developed speckle (exponential intensity, 2 looks) multiplied in the linear domain
    lin = _to_linear(img) * rng.gamma(2.0, 0.5, img.shape)
    return _keep(_u8(_to_display(lin)), b)


def _additive(sigma):
    def f(img, b, rng):
        return _keep(_u8(img + rng.normal(0.0, sigma, img.shape)), b)

    return f


def _falloff(img, b, rng):
    # SD-OCT sensitivity roll-off: -15 dB from top to bottom of the image, linear in depth (in dB)
    r = np.arange(img.shape[0], dtype=np.float64)[:, None] / img.shape[0]
    return _keep(_u8(img - 255.0 * 15.0 / DISPLAY_DB * r), b)


def _lines(img, b, rng):
    # fixed-pattern horizontal lines: a DC line near the top, two in the vitreous, one in tissue,
    # 1-2 rows thick, +60..+110 grey levels, with a little column-to-column ripple
    a = img.astype(np.float64).copy()
    r, c = a.shape
    top = int(np.nanmin(b))
    rows = [int(0.03 * r), int(rng.integers(int(0.25 * top), int(0.5 * top))), int(rng.integers(int(0.6 * top), max(int(0.6 * top) + 1, top - 12))), int(np.nanmax(b) + 25)]
    for rr in rows:
        h = int(rng.integers(1, 3))
        a[rr : rr + h] += rng.uniform(60, 110) * (1 + 0.1 * rng.standard_normal(c))
    return _keep(_u8(a), b)


def _specular_band(img, b, rng):
    # saturated specular surface echo: where the surface faces the beam (central third of the
    # columns) the interface echo clips at 255 over 3 rows. An echo is the axial PSF centred on
    # the interface, so is its clipped top: the rows nearest boundary - 1, boundary, boundary + 1.
    a = img.copy()
    r, c = a.shape
    lo, hi = c // 3, 2 * c // 3
    for j in range(lo, hi):
        if np.isfinite(b[j]):
            s = int(np.rint(b[j]))
            a[max(s - 1, 0) : s + 2, j] = 255.0
    return _keep(_u8(a), b)


def _specular_streak(img, b, rng):
    # specular saturation artefact: a few full-height bright vertical streaks (+80..+150)
    a = img.astype(np.float64).copy()
    c = a.shape[1]
    for _ in range(3):
        j = int(rng.integers(20, c - 30))
        w = int(rng.integers(2, 8))
        a[:, j : j + w] += rng.uniform(80, 150)
    return _keep(_u8(a), b)


def _crop_top(img, b, rng):
    # surface near the top edge: crop so that its shallowest point is 4 rows below row 0
    k = max(0, int(np.floor(np.nanmin(b))) - 4)
    return _keep(_u8(img[k:]), b - k)


def _crop_bottom(img, b, rng):
    # a short window: only 30 rows below the deepest boundary point
    k = min(img.shape[0], int(np.ceil(np.nanmax(b))) + 30)
    return _keep(_u8(img[:k]), b)


def _shift_down(img, b, rng):
    # surface deep in the image: 200 rows of air (speckle like the top rows) added on top
    air = img[: max(4, int(np.nanmin(b)) - 20)]
    air = air[air > 0] if np.any(air > 0) else np.array([0.0])
    pad = rng.choice(air, size=(200, img.shape[1]))
    return _keep(_u8(np.vstack([pad, img])), b + 200)


def _resize(img, f, axis):
    """``img`` resampled by the factor ``f`` along ``axis`` (0: rows, 1: columns); area averaging when shrinking."""
    r, c = img.shape
    size = (c, int(round(r * f))) if axis == 0 else (int(round(c * f)), r)
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR)


def _resample_cols(f):
    def g(img, b, rng):
        out = _resize(img, f, axis=1)
        src = (np.arange(out.shape[1]) + 0.5) / f - 0.5  # original column of each new column centre
        ok = np.isfinite(b)
        bt = np.interp(src, np.nonzero(ok)[0], b[ok])
        return _keep(_u8(out), bt)

    return g


def _resample_rows(f):
    def g(img, b, rng):
        return _keep(_u8(_resize(img, f, axis=0)), (b + 0.5) * f - 0.5, row_scale=f)

    return g


def _flip(img, b, rng):
    return _keep(_u8(img[:, ::-1]), b[::-1].copy())


def _no_tissue(img, b, rng):
    # the sample ends: the right 20 % of the columns and a 30-column gap hold only air (vitreous
    # speckle drawn from the rows above the surface), e.g. the edge of a phantom or a hole
    a = img.copy()
    r, c = a.shape
    air = img[: max(4, int(np.nanmin(b)) - 20)]
    air = air[air > 0] if np.any(air > 0) else np.array([0.0])
    empty = np.zeros(c, dtype=bool)
    empty[int(0.8 * c) :] = True
    j = int(rng.integers(int(0.2 * c), int(0.5 * c)))
    empty[j : j + 30] = True
    a[:, empty] = rng.choice(air, size=(r, int(empty.sum())))
    t = b.copy()
    t[empty] = np.nan
    return Perturbed(image=_u8(a), truth=t, no_tissue=empty)


def _shadow(img, b, rng):
    # vessel shadows: in 4 column blocks everything below the surface + 6 rows is dimmed by 15 dB
    a = img.copy()
    r, c = a.shape
    drop = 255.0 * 15.0 / DISPLAY_DB
    for _ in range(4):
        j = int(rng.integers(0, c - 20))
        w = int(rng.integers(8, 20))
        for k in range(j, j + w):
            if np.isfinite(b[k]):
                s = int(b[k]) + 6
                a[s:, k] = np.maximum(a[s:, k] - drop, 0.0)
    return _keep(_u8(a), b)


def _crop_top_touch(img, b, rng):
    # tissue touching the top edge: crop so that the shallowest boundary point is at row 1
    k = max(0, int(np.floor(np.nanmin(b))) - 1)
    return _keep(_u8(img[k:]), b - k)


def _zero_sides(img, b, rng):
    # registration padding at the sides: the first 40 and last 25 columns are exact zeros
    a = img.copy()
    c = a.shape[1]
    empty = np.zeros(c, dtype=bool)
    empty[:40] = True
    empty[c - 25 :] = True
    a[:, empty] = 0.0
    t = b.copy()
    t[empty] = np.nan
    return Perturbed(image=_u8(a), truth=t, no_tissue=empty)


def _zero_bottom(img, b, rng):
    # zero padding at the bottom (a shifted registration): the last 60 rows are exact zeros
    a = img.copy()
    a[-60:] = 0.0
    return _keep(_u8(a), b)


PERTURBATIONS: dict[str, Callable] = {
    "none": _none,
    "gain0.35+offset60": _gain_offset_low,
    "gain2.5 (saturating)": _gain_high,
    "gamma0.5": _gamma(0.5),
    "gamma2": _gamma(2.0),
    "16-bit": _bit16,
    "12-bit in uint16": _bit12,
    "float 0..1": _float01,
    "linear float": _linear,
    "linear uint16": _linear_u16,
    "speckle x gamma(2)": _speckle,
    "additive noise 15": _additive(15.0),
    "additive noise 40": _additive(40.0),
    "fall-off 15 dB": _falloff,
    "horizontal lines": _lines,
    "specular band": _specular_band,
    "specular streaks": _specular_streak,
    "crop top (surface 4 px)": _crop_top,
    "crop top (surface 1 px)": _crop_top_touch,
    "crop bottom (+30 px)": _crop_bottom,
    "zero bottom rows": _zero_bottom,
    "zero side columns": _zero_sides,
    "shift down 200 px": _shift_down,
    "cols x0.5": _resample_cols(0.5),
    "cols x2": _resample_cols(2.0),
    "rows x0.5": _resample_rows(0.5),
    "rows x2": _resample_rows(2.0),
    "flip left-right": _flip,
    "no-tissue columns": _no_tissue,
    "vessel shadows": _shadow,
}


def perturb(name: str, img: np.ndarray, boundary: np.ndarray, seed: int = 0, axial_spacing_mm: float = 0.0) -> Perturbed:
    """Applies perturbation ``name`` (a key of :data:`PERTURBATIONS`) to one real B-scan.

    Parameters
    ----------
    name : str
    img : ndarray, shape (rows, cols)
        8-bit-range B-scan (0..255).
    boundary : ndarray, shape (cols,)
        Delineated boundary row per column.
    seed : int
        Seed of the perturbation's random numbers (deterministic given it).
    axial_spacing_mm : float
        Row spacing of ``img`` in mm (0 = unknown); the result's is this over its ``row_scale``,
        as a header written after the resampling would give it.

    Raises
    ------
    KeyError
        Unknown ``name``.
    """
    if name not in PERTURBATIONS:
        raise KeyError(f"name: unknown perturbation {name!r} (known: {', '.join(PERTURBATIONS)})")
    p = PERTURBATIONS[name](np.asarray(img, dtype=np.float32), np.asarray(boundary, dtype=np.float64), np.random.default_rng(seed))
    return replace(p, axial_spacing_mm=float(axial_spacing_mm) / p.row_scale)


# --- synthetic non-retina cases --------------------------------------------------------------


def synthetic_case(kind: str, seed: int) -> Perturbed:
    """One synthetic non-retina B-scan (``kind`` one of :data:`SYNTHETIC`) with its exact surface.

    Raises
    ------
    KeyError
        Unknown ``kind``.
    """
    from ..simulate.synthetic import synthetic_stack

    if kind == "phantom, surface brightest":
        # agar-like phantom, linear 16-bit intensities: a thin specular surface echo, ~15 dB above
        # the bulk scatter (the simulator's documented SD-OCT levels; the brightest thing in the
        # image) on a dim, fast-attenuating bulk
        d = synthetic_stack(1, 200, 240, seed=seed, surface_row=60, tilt_rows=(20.0, 0.0), tissue_level=2000.0, air_level=100.0, air_noise=40.0, attenuation_rows=25.0, full_scale=65535.0, depth_mm=0.15)
        img = d["images"][0].astype(np.float64)
        s = d["true_rows"][0]
        r = np.arange(img.shape[0])[:, None]
        img += 60000.0 * np.exp(-0.5 * ((r - s[None, :]) / 1.0) ** 2) * np.random.default_rng(seed + 1).rayleigh(0.8, img.shape)
        return Perturbed(np.clip(img, 0, 65535).astype(np.uint16), s, np.zeros(img.shape[1], bool), full_scale=65535.0, offset_px=0.0)
    if kind == "tilted 1.2 px/col":
        d = synthetic_stack(1, 420, 300, seed=seed, surface_row=200, tilt_rows=(360.0, 0.0), depth_mm=0.0)
        return Perturbed(_u8(d["images"][0]), d["true_rows"][0], np.zeros(300, bool), offset_px=0.0)
    if kind == "cavity + bright layer":
        d = synthetic_stack(1, 220, 240, seed=seed, surface_row=50, depth_mm=0.3, bright_layer_row=25.0, center_mm=(1.2, 0.0))
        return Perturbed(_u8(d["images"][0]), d["true_rows"][0], np.zeros(240, bool), offset_px=0.0)
    raise KeyError(f"kind: unknown synthetic case {kind!r}")


SYNTHETIC = ("phantom, surface brightest", "tilted 1.2 px/col", "cavity + bright layer")


# --- scoring ----------------------------------------------------------------------------------


def score_case(cases: list[Perturbed], method: str, **options) -> dict:
    """Pooled errors (original rows) of ``method`` over the perturbed B-scans ``cases``.

    ``options`` go to the robust detector (fields of :class:`~cavityplan.oct.surface.RobustOptions`).

    Returns dict(mae, p95, gross, missing, false, columns); see the module docstring.
    """
    errs, n_tissue, n_missing, n_gross, n_empty, n_false = [], 0, 0, 0, 0, 0
    for p in cases:
        opts = {"axial_spacing_mm": p.axial_spacing_mm, **options} if method == "robust" else {}
        r = detect_surface(p.image, method, full_scale=p.full_scale, **opts)
        off = p.offset_px * p.row_scale if method == "robust" else 0.0
        t = np.isfinite(p.truth) & ~p.no_tissue
        got = t & np.isfinite(r)
        e = np.abs(r[got] + off - p.truth[got]) / p.row_scale
        errs.append(e)
        n_tissue += int(t.sum())
        n_missing += int((t & ~np.isfinite(r)).sum())
        n_gross += int((e > GROSS_PX).sum())
        n_empty += int(p.no_tissue.sum())
        n_false += int((p.no_tissue & np.isfinite(r)).sum())
    e = np.concatenate(errs) if errs else np.zeros(0)
    return {
        "mae": float(e.mean()) if e.size else float("nan"),
        "p95": float(np.percentile(e, 95)) if e.size else float("nan"),
        "gross": (n_gross + n_missing) / max(n_tissue, 1),
        "missing": n_missing / max(n_tissue, 1),
        "false": n_false / n_empty if n_empty else float("nan"),
        "columns": n_tissue,
    }


def case_seed(name: str, index: int, seed: int = 0) -> int:
    """Seed of B-scan ``index`` under perturbation ``name``: stable when cases are added."""
    return seed + 1000 * (zlib.crc32(name.encode()) % 100_000) + index


def run_study(real=None, names=None, methods=METHODS, seed: int = 0, synthetic: bool = True, options: dict | None = None) -> dict:
    """Scores every method on every perturbation (and the synthetic cases): ``{case: {method: score}}``.

    ``real`` is the output of :func:`load_real` (loaded from the default folder when None); B-scan
    i of perturbation ``name`` uses seed :func:`case_seed` (name, i, seed); ``options`` go to the
    robust detector.
    """
    real = load_real() if real is None else real
    sel = None if names is None else set(names)
    out = {}
    for name in PERTURBATIONS:
        if sel is not None and name not in sel:
            continue
        cases = [perturb(name, img, b, case_seed(name, i, seed), dz) for i, (_, img, b, dz) in enumerate(real)]
        out[name] = {m: score_case(cases, m, **(options or {})) for m in methods}
    for k, kind in enumerate(SYNTHETIC if synthetic else ()):
        key = "synthetic: " + kind
        if sel is not None and key not in sel:
            continue
        cases = [synthetic_case(kind, seed + 77 * k + i) for i in range(3)]
        out[key] = {m: score_case(cases, m, **(options or {})) for m in methods}
    return out


def format_table(res: dict) -> str:
    """Markdown table of :func:`run_study`'s result."""
    methods = list(next(iter(res.values())))
    head = "| case | " + " | ".join(f"{m} MAE | {m} p95 | {m} gross" for m in methods) + " | robust missing / false |"
    sep = "|---|" + "---|---|---|" * len(methods) + "---|"
    lines = [head, sep]
    for case, r in res.items():
        cells = []
        for m in methods:
            s = r[m]
            cells.append(f"{s['mae']:.2f} | {s['p95']:.2f} | {100 * s['gross']:.1f} %")
        rb = r.get("robust", r[methods[0]])
        fa = "-" if not np.isfinite(rb["false"]) else f"{100 * rb['false']:.1f} %"
        lines.append(f"| {case} | " + " | ".join(cells) + f" | {100 * rb['missing']:.1f} % / {fa} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from .._options import SEED

    p = argparse.ArgumentParser(prog="cavityplan study oct-robustness", description=__doc__.split("\n\n")[0])
    p.add_argument("--real", default=None, help="real-oct folder (default: shared/data/real-oct)")
    p.add_argument("--only", nargs="*", default=None, help="perturbation names to run (default: all)")
    p.add_argument("--methods", nargs="*", default=list(METHODS))
    p.add_argument("--no-synthetic", action="store_true")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--gamma", default=None, help="robust detector's display gamma: 'auto' or a number (default: its default, 1)")
    a = p.parse_args(argv)
    options = {}
    if a.gamma is not None:
        try:
            options["gamma"] = a.gamma if a.gamma == "auto" else float(a.gamma)
        except ValueError:
            p.error(f"--gamma: expected 'auto' or a number, got {a.gamma!r}")
    try:
        real = load_real(a.real)
    except FileNotFoundError as e:
        print(e, file=sys.stderr)
        return 2
    res = run_study(real, a.only, a.methods, a.seed, synthetic=not a.no_synthetic, options=options)
    print(format_table(res))
    extra = f", robust gamma {options['gamma']}" if options else ""
    print(f"(errors in original rows; robust + {DELINEATION_OFFSET_PX} px on real data; gross = error > {GROSS_PX:g} px or no row; {len(real)} real B-scans, seed {a.seed}{extra})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
