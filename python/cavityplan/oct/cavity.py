"""Cavity segmentation: robust pre-ablation surface fit and the cavity as the region below it.

The pre-ablation surface is fitted to the measured surface *around* the cavity, robustly: an
asymmetric trimmed least-squares fit that starts from the upper half of the points and drops
points that lie well below the current fit (the cavity) or far from it (outliers) until the set
settles. Kinds (the package's one vocabulary, :mod:`cavityplan.geometry`): ``"plane"``
(z = a x + b y + c), ``"quadric"`` (a quadratic height field for curved samples; ``"quadratic"``
is accepted as its older name) or ``"auto"``. The cavity is the connected region deeper than a threshold below the fit (measured
along the surface normal), holes filled; or, as in the paper, a manual ROI (circle or polygon,
world mm).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from ..geometry import PlaneSurface, QuadricSurface, curvature_is_significant, surface_kind

__all__ = ["PlaneSurface", "QuadricSurface", "QuadraticSurface", "fit_pre_surface", "roi_mask", "segment_cavity"]


def _design(kind: str, x: np.ndarray, y: np.ndarray, x0: float, y0: float) -> np.ndarray:
    u, v = x - x0, y - y0
    one = np.ones_like(u)
    if kind == "plane":
        return np.column_stack([one, u, v])
    return np.column_stack([one, u, v, u * u, u * v, v * v])


#: The class's name before the one vocabulary (kept for old imports).
QuadraticSurface = QuadricSurface


def fit_pre_surface(points, kind: str = "plane", *, below_mm: float | None = None, k: float = 3.0, max_iter: int = 30) -> PlaneSurface:
    """Robust fit of the pre-ablation surface to surface points that may include a cavity.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        World points (mm); N >= 3 (plane) or 6 (quadric).
    kind : {"plane", "quadric", "auto"}
        ``"quadratic"`` is accepted for ``"quadric"``.
        ``"auto"``: the quadric fit, kept only if its departure from the least-squares
        plane of its inliers (RMS, sqrt((RSS_plane - RSS_quadric) / N)) exceeds
        :data:`cavityplan.geometry.CURVATURE_SIGNIFICANCE` (2) robust sigmas of its
        residuals; else the plane fit. A strongly curved sample fitted by a plane leaves
        the whole field edge "below" the plane, and the cavity is lost.
    below_mm : float, optional
        Points deeper than this below the current fit are excluded as cavity; default
        ``k`` robust sigmas.
    k : float
        Inlier band in robust sigmas (MAD of the inliers' residuals).
    max_iter : int

    Returns
    -------
    PlaneSurface or QuadricSurface

    Raises
    ------
    ValueError
        Bad shape, non-finite points, too few points or an unknown kind.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points: contains non-finite values")
    kind = surface_kind(kind, "kind")
    if kind == "auto":
        if p.shape[0] >= 6:
            quad = fit_pre_surface(p, "quadric", below_mm=below_mm, k=k, max_iter=max_iter)
            if _curvature_is_significant(p, quad, k):
                return quad
        return fit_pre_surface(p, "plane", below_mm=below_mm, k=k, max_iter=max_iter)
    need = 3 if kind == "plane" else 6
    if p.shape[0] < need:
        raise ValueError(f"points: a {kind} fit needs at least {need} points, got {p.shape[0]}")
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    x0, y0 = float(x.mean()), float(y.mean())
    a = _design(kind, x, y, x0, y0)
    # Start from the upper half (a cavity lies below the surface), then iterate.
    inl = z >= np.median(z)
    if inl.sum() < need:
        inl = np.ones_like(z, dtype=bool)
    coef = np.linalg.lstsq(a[inl], z[inl], rcond=None)[0]
    sigma = 0.0
    for _ in range(max_iter):
        r = z - a @ coef
        ri = r[inl]
        sigma = max(1.4826 * float(np.median(np.abs(ri - np.median(ri)))), 1e-9)
        lo = -(below_mm if below_mm is not None else k * sigma)
        new = (r >= min(lo, -k * sigma)) & (r <= k * sigma)
        if new.sum() < need:
            break
        coef = np.linalg.lstsq(a[new], z[new], rcond=None)[0]
        if np.array_equal(new, inl):
            break
        inl = new
    inl_x, inl_y = x[inl], y[inl]
    # Re-centre on the inliers so that .point is a measured surface point, not the cavity's.
    cx, cy = float(inl_x.mean()), float(inl_y.mean())
    coef = np.linalg.lstsq(_design(kind, inl_x, inl_y, cx, cy), z[inl], rcond=None)[0]
    cls = PlaneSurface if kind == "plane" else QuadricSurface
    return cls(coef=coef, x0=cx, y0=cy, sigma=sigma, n_inliers=int(inl.sum()))


def _curvature_is_significant(p: np.ndarray, quad: QuadricSurface, k: float) -> bool:
    """Nested-model test of ``kind="auto"`` on the quadric's inliers (|residual| <= k sigma)."""
    r = p[:, 2] - quad.z(p[:, 0], p[:, 1])
    inl = np.abs(r) <= k * quad.sigma
    if inl.sum() < 7:
        return False
    return curvature_is_significant(_design("quadric", p[inl, 0], p[inl, 1], quad.x0, quad.y0), p[inl, 2], quad.sigma)


def roi_mask(x, y, roi) -> np.ndarray:
    """Grid cells (n_bscans, cols) inside a manual ROI.

    ``roi`` is ``{"circle": [cx, cy, radius]}`` or ``{"polygon": [[x, y], ...]}`` in world mm
    (or a (cx, cy, r) triple for a circle, or an (M, 2) vertex list for a polygon).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    xx, yy = np.meshgrid(x, y)
    if isinstance(roi, dict):
        if "circle" in roi:
            roi = ("circle", roi["circle"])
        elif "polygon" in roi:
            roi = ("polygon", roi["polygon"])
        else:
            raise ValueError(f"roi: expected a 'circle' or 'polygon' key, got {sorted(roi)}")
    else:
        a = np.asarray(roi, dtype=np.float64)
        roi = ("circle", a) if a.shape == (3,) else ("polygon", a)
    kind, v = roi
    a = np.asarray(v, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError("roi: contains non-finite values")
    if kind == "circle":
        if a.shape != (3,) or a[2] <= 0:
            raise ValueError(f"roi: a circle is (cx, cy, radius > 0) mm, got {a.tolist()}")
        return (xx - a[0]) ** 2 + (yy - a[1]) ** 2 <= a[2] ** 2
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 3:
        raise ValueError(f"roi: a polygon is (M >= 3, 2) vertices in mm, got shape {a.shape}")
    from matplotlib.path import Path as MplPath

    inside = MplPath(a).contains_points(np.column_stack([xx.ravel(), yy.ravel()]), radius=1e-12)
    return inside.reshape(xx.shape)


def segment_cavity(
    x,
    y,
    height_map,
    *,
    kind: str = "plane",
    threshold_mm: float | None = None,
    min_threshold_mm: float = 0.0,
    center_mm=None,
    roi=None,
    guard_cells: int = 2,
) -> tuple[PlaneSurface, np.ndarray, np.ndarray]:
    """Pre-ablation surface and cavity mask from a cleaned height map.

    Parameters
    ----------
    x : (cols,), y : (n_bscans,), height_map : (n_bscans, cols)
        World grid and surface z (mm), NaN where missing.
    kind : {"plane", "quadric", "auto"}
        Pre-surface model (see :func:`fit_pre_surface`); with ``"auto"`` the choice is made
        on the whole field and again on the final surround.
    threshold_mm : float, optional
        Depth below the pre-surface (along its normal) from which a cell is cavity; default
        ``max(6 sigma, min_threshold_mm)`` with sigma the robust residual scale of the fit.
    min_threshold_mm : float
        Floor of the automatic threshold (e.g. two axial pixels, so that a noise-free scan does
        not turn every dimple into cavity).
    center_mm : (2,) or (3,), optional
        Known ablation centre: the cavity is the component containing it (else the largest).
    roi : optional
        A manual ROI (see :func:`roi_mask`) instead of the automatic segmentation.
    guard_cells : int
        The surround used for the final fit excludes the cavity dilated by this many cells.

    Returns
    -------
    pre_surface, cavity_mask (n_bscans, cols) bool, surround_mask (n_bscans, cols) bool
    """
    if threshold_mm is not None and not (isinstance(threshold_mm, (int, float, np.floating, np.integer)) and not isinstance(threshold_mm, bool) and math.isfinite(threshold_mm) and threshold_mm > 0):
        raise ValueError(f"threshold_mm: expected a finite depth > 0 mm (or None for automatic), got {threshold_mm!r}")
    if not (isinstance(min_threshold_mm, (int, float, np.floating, np.integer)) and math.isfinite(min_threshold_mm) and min_threshold_mm >= 0):
        raise ValueError(f"min_threshold_mm: expected a finite depth >= 0 mm, got {min_threshold_mm!r}")
    if isinstance(guard_cells, bool) or not isinstance(guard_cells, (int, np.integer)) or guard_cells < 0:
        raise ValueError(f"guard_cells: expected an integer >= 0, got {guard_cells!r}")
    z = np.asarray(height_map, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if z.shape != (y.size, x.size):
        raise ValueError(f"height_map: expected ({y.size}, {x.size}), got {z.shape}")
    kind = surface_kind(kind, "kind")
    valid = np.isfinite(z)
    xx, yy = np.meshgrid(x, y)
    need = 3 if kind in ("plane", "auto") else 6
    if valid.sum() < need:
        raise ValueError(f"height_map: only {int(valid.sum())} finite cells; cannot fit a {kind} pre-surface")
    if roi is not None:
        inside = roi_mask(x, y, roi)
        cav = inside & valid
        excl = ndimage.binary_dilation(inside, iterations=guard_cells) if guard_cells > 0 and inside.any() else inside
        surround = valid & ~excl
        if surround.sum() < need:
            raise ValueError(f"roi: only {int(surround.sum())} measured cells outside it; cannot fit the pre-surface")
        pts = np.column_stack([xx[surround], yy[surround], z[surround]])
        surf = fit_pre_surface(pts, kind)
        return surf, cav, surround
    pts = np.column_stack([xx[valid], yy[valid], z[valid]])
    surf = fit_pre_surface(pts, kind)
    thr = threshold_mm if threshold_mm is not None else max(6.0 * surf.sigma, min_threshold_mm)
    depth = np.full(z.shape, np.nan)
    depth[valid] = surf.depth_below(pts)
    deep = valid & (depth > thr)
    lab, n = ndimage.label(deep)
    cav = np.zeros_like(deep)
    if n > 0:
        pick = 0
        if center_mm is not None:
            c = np.asarray(center_mm, dtype=np.float64)
            j = int(np.argmin(np.abs(y - c[1])))
            i = int(np.argmin(np.abs(x - c[0])))
            pick = int(lab[j, i])
        if pick == 0:
            sizes = ndimage.sum_labels(deep, lab, index=np.arange(1, n + 1))
            pick = int(np.argmax(sizes)) + 1
        cav = ndimage.binary_fill_holes(lab == pick)
    excl = ndimage.binary_dilation(cav, iterations=guard_cells) if guard_cells > 0 and cav.any() else cav
    surround = valid & ~excl
    if surround.sum() >= need:
        p2 = np.column_stack([xx[surround], yy[surround], z[surround]])
        surf = fit_pre_surface(p2, kind)
    return surf, cav & valid, surround
