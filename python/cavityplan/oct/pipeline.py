"""The reconstruction pipeline: scan -> surface rows -> height map -> point cloud -> segmented cavity."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._files import atomic_path, atomic_write, check_outputs
from .cavity import PlaneSurface, segment_cavity
from .cloud import clean_height_map, grid_points, write_ply
from .io import Scan, ScanMeta, read_scan
from .surface import METHODS, detect_surfaces

__all__ = ["Reconstruction", "reconstruct"]

_OUTPUTS = ("surface.ply", "cavity.ply", "reconstruction.npz", "preview.png", "summary.json")


@dataclass
class Reconstruction:
    """A reconstructed scan (world mm, z up; see ``shared/spec/oct-scan-format.md``).

    Attributes
    ----------
    rows : ndarray (n_bscans, cols)
        Detected sub-pixel surface rows, NaN where not credible (before cleaning).
    x : ndarray (cols,), y : ndarray (n_bscans,)
        World grid.
    height_map : ndarray (n_bscans, cols)
        Surface z after outlier removal, smoothing and small-hole filling; NaN where missing.
    outliers : ndarray of bool (n_bscans, cols)
        Cells dropped as outliers.
    points : ndarray (N, 3)
        The surface point cloud (finite cells of ``height_map``).
    pre_surface : PlaneSurface or QuadricSurface
        Robust fit around the cavity: ``.z(x, y)``, ``.point``, ``.normal`` (upward).
    cavity_mask : ndarray of bool (n_bscans, cols)
    cavity_points : ndarray (K, 3)
        Surface points inside the cavity (the post-ablation floor).
    surround_points : ndarray (M, 3)
        Points outside the (slightly dilated) cavity, to which the pre-surface was fitted.
    incident_vector, center_mm : ndarray (3,) or None
        From the scan's metadata.
    """

    rows: np.ndarray
    x: np.ndarray
    y: np.ndarray
    height_map: np.ndarray
    outliers: np.ndarray
    points: np.ndarray
    pre_surface: PlaneSurface
    cavity_mask: np.ndarray
    cavity_points: np.ndarray
    surround_points: np.ndarray
    method: str
    meta: ScanMeta
    scan_path: Path | None = None
    timings: dict = field(default_factory=dict)
    _preview_image: np.ndarray | None = None

    @property
    def incident_vector(self):
        return self.meta.incident_vector

    @property
    def center_mm(self):
        return self.meta.center_mm

    @property
    def depth_map(self) -> np.ndarray:
        """Depth below the pre-surface along its normal (n_bscans, cols), mm; NaN where missing."""
        xx, yy = np.meshgrid(self.x, self.y)
        ok = np.isfinite(self.height_map)
        d = np.full(self.height_map.shape, np.nan)
        d[ok] = self.pre_surface.depth_below(np.column_stack([xx[ok], yy[ok], self.height_map[ok]]))
        return d

    def summary(self) -> dict:
        d = self.depth_map
        cav = self.cavity_mask
        cell = abs(float(np.diff(self.x[:2])[0]) if self.x.size > 1 else 0.0) * abs(float(np.diff(self.y[:2])[0]) if self.y.size > 1 else 0.0)
        return {
            "scan": str(self.scan_path) if self.scan_path else None,
            "method": self.method,
            "grid": list(self.height_map.shape),
            "detected_fraction": float(np.isfinite(self.rows).mean()),
            "outlier_fraction": float(self.outliers.mean()),
            "points": int(self.points.shape[0]),
            "cavity_cells": int(cav.sum()),
            "cavity_area_mm2": float(cav.sum() * cell),
            "cavity_max_depth_mm": float(np.nanmax(d[cav])) if cav.any() else 0.0,
            "cavity_volume_mm3": float(np.nansum(np.clip(d[cav], 0, None)) * cell) if cav.any() else 0.0,
            "pre_surface": self.pre_surface.to_dict(),
            "incident_vector": None if self.incident_vector is None else self.incident_vector.tolist(),
            "timings_s": self.timings,
        }

    def save(self, out_dir, *, images: np.ndarray | None = None, overwrite: bool = False) -> dict:
        """Writes surface.ply, cavity.ply, reconstruction.npz, summary.json and preview.png.

        Parameters
        ----------
        out_dir : str or Path
            Created if missing.
        images : ndarray (n_bscans, rows, cols), optional
            The B-scans, for the preview's overlay (default: the scan's, if it can be read).
        overwrite : bool
            Replace existing outputs; otherwise an existing output raises FileExistsError.

        Returns
        -------
        dict of output name -> Path

        Raises
        ------
        FileExistsError
            An output exists (without ``overwrite``) or exists as a folder: checked for all
            five before the first is written.
        ValueError
            ``out_dir`` is (or lies inside) the scan folder that was reconstructed.
        """
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise FileExistsError(f"{out}: exists and is not a folder")
        paths = {n: out / n for n in _OUTPUTS}
        # Every output checked (exists / not a file / inside the scan read) before the first is written.
        check_outputs(paths.values(), overwrite=overwrite, inputs=[self.scan_path] if self.scan_path is not None else [])
        out.mkdir(parents=True, exist_ok=True)
        write_ply(paths["surface.ply"], self.points, overwrite=overwrite)
        write_ply(paths["cavity.ply"], self.cavity_points, comment="cavityplan OCT cavity floor, world mm", overwrite=overwrite)
        with atomic_path(paths["reconstruction.npz"], overwrite=overwrite) as tmp:
            self._save_npz(tmp)
        atomic_write(paths["summary.json"], json.dumps(self.summary(), indent=2) + "\n", overwrite=overwrite)
        if images is None and self.scan_path is not None:
            try:
                images = read_scan(self.scan_path).images
            except (ValueError, OSError):
                images = None
        with atomic_path(paths["preview.png"], overwrite=overwrite) as tmp:
            _preview(self, images, tmp)
        return paths

    def _save_npz(self, path) -> None:
        ps = self.pre_surface
        np.savez_compressed(
            path,
            x=self.x,
            y=self.y,
            rows=self.rows,
            height_map=self.height_map,
            outliers=self.outliers,
            cavity_mask=self.cavity_mask,
            depth_map=self.depth_map,
            points=self.points,
            cavity_points=self.cavity_points,
            surround_points=self.surround_points,
            pre_surface_kind=np.array(ps.kind),
            pre_surface_coef=ps.coef,
            pre_surface_origin=np.array([ps.x0, ps.y0]),
            pre_surface_point=ps.point,
            pre_surface_normal=ps.normal,
            incident_vector=np.full(3, np.nan) if self.incident_vector is None else self.incident_vector,
        )


def _preview(rec: Reconstruction, images, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    cav = rec.cavity_mask
    j = int(np.argmax(cav.sum(axis=1))) if cav.any() else rec.height_map.shape[0] // 2
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    if images is not None:
        img = images[j]
        ax[0].imshow(img, cmap="gray", aspect="auto", interpolation="nearest")
        cols = np.arange(img.shape[1])
        ax[0].plot(cols, rec.rows[j], "r-", lw=0.8, label=f"detected surface ({rec.method})")
        ax[0].plot(cols[cav[j]], rec.rows[j][cav[j]], "c.", ms=1.5, label="cavity")
        m = rec.meta
        pre_rows = (m.origin_mm[2] - rec.pre_surface.z(rec.x, rec.y[j])) / m.axial_spacing_mm
        ax[0].plot(cols, pre_rows, "y--", lw=0.8, label="pre-surface fit")
        ax[0].set_ylim(img.shape[0] - 0.5, -0.5)
        ax[0].legend(loc="lower right", fontsize=7)
        ax[0].set_xlabel("column")
        ax[0].set_ylabel("row")
    else:
        ax[0].plot(rec.x, rec.height_map[j], "r-")
        ax[0].set_xlabel("x (mm)")
        ax[0].set_ylabel("z (mm)")
    ax[0].set_title(f"B-scan {j}")
    ext = [rec.x[0], rec.x[-1], rec.y[-1], rec.y[0]] if rec.x.size > 1 and rec.y.size > 1 else None
    im = ax[1].imshow(rec.height_map, cmap="viridis", aspect="equal" if ext else "auto", extent=ext, interpolation="nearest")
    fig.colorbar(im, ax=ax[1], label="z (mm)")
    if cav.any() and cav.shape[0] > 1 and cav.shape[1] > 1:
        ax[1].contour(rec.x, rec.y, cav.astype(float), levels=[0.5], colors="r", linewidths=1.0)
    ax[1].set_xlabel("x (mm)")
    ax[1].set_ylabel("y (mm)")
    ax[1].set_title("height map, cavity outlined")
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: Spacings and world coordinates (mm) the reconstruction computes in float64: the
#: format allows any positive spacing and any origin, but squares and products of
#: coordinates (plane fits, smoothing kernels) overflow or lose every digit far beyond these.
WORLD_RANGE_MM = (1e-9, 1e9)


def _check_world_range(scan: Scan) -> None:
    """Raises ValueError naming scan.json and the field when the scan's world grid is outside
    :data:`WORLD_RANGE_MM` (spec-valid but not computable), before any work."""
    m = scan.meta
    lo, hi = WORLD_RANGE_MM
    src = f"{scan.path / 'scan.json'}" if scan.path is not None else "scan"
    nb, rows, cols = scan.images.shape
    for name in ("lateral_spacing_mm", "axial_spacing_mm", "bscan_spacing_mm"):
        v = getattr(m, name)
        if not lo <= v <= hi:
            raise ValueError(f"{src}: {name}: {v:g} mm is valid in the format but outside what the reconstruction computes ({lo:g} to {hi:g} mm)")
    ends = [
        ("origin_mm[0]", m.origin_mm[0], m.lateral_spacing_mm * (cols - 1)),
        ("origin_mm[1]", m.origin_mm[1], m.bscan_spacing_mm * (nb - 1)),
        ("origin_mm[2]", m.origin_mm[2], -m.axial_spacing_mm * (rows - 1)),
    ]
    for name, o, span in ends:
        if not (abs(o) <= hi and abs(o + span) <= hi):
            raise ValueError(f"{src}: {name}: the grid from {o:g} over {span:g} mm leaves the range the reconstruction computes (|x| <= {hi:g} mm)")


def reconstruct(
    scan_or_path,
    method: str = "robust",
    *,
    pre_surface: str = "plane",
    roi=None,
    threshold_mm: float | None = None,
    smooth_mm: float | None = None,
    outlier_k: float = 5.0,
    progress: bool = False,
    detect_options: dict | None = None,
) -> Reconstruction:
    """Reconstructs the surface and segments the cavity of one scan.

    Parameters
    ----------
    scan_or_path : Scan or str or Path
        A scan from :func:`read_scan`, or its folder.
    method : {"robust", "argmax"}
        Surface detector (see :func:`detect_surface`).
    pre_surface : {"plane", "quadric", "auto"}
        Model of the pre-ablation surface (:mod:`cavityplan.geometry`; ``"quadratic"`` is
        accepted for ``"quadric"``; ``"auto"``: the quadric only where the
        surface is measurably curved, see :func:`cavityplan.oct.fit_pre_surface`).
    roi : dict or sequence, optional
        Manual cavity ROI in world mm (``{"circle": [cx, cy, r]}`` or ``{"polygon": [[x, y], ...]}``);
        default: automatic segmentation.
    threshold_mm : float, optional
        Cavity depth threshold (default: 6 robust sigmas of the fit, at least 2 axial pixels).
    smooth_mm : float, optional
        Height-map smoothing/interpolation sigma in mm (default: one lateral pixel; 0 = none).
    outlier_k : float
        Outlier threshold in robust sigmas of the residual to the 3x3 local median (floor: 8 axial
        pixels, so only real detection failures go, not a steep cavity wall).
    progress : bool
        tqdm progress bars while reading and detecting.
    detect_options : dict, optional
        Passed to the surface detector.

    Returns
    -------
    Reconstruction

    Raises
    ------
    ScanFormatError
        For a malformed scan.
    ValueError
        Bad settings, too little surface found to fit a pre-surface, or spacings / an
        origin outside :data:`WORLD_RANGE_MM` (named with the scan.json field).
    """
    t0 = time.perf_counter()
    scan = scan_or_path if isinstance(scan_or_path, Scan) else read_scan(scan_or_path, progress=progress)
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    m = scan.meta
    _check_world_range(scan)
    t1 = time.perf_counter()
    try:
        rows = detect_surfaces(scan.images, method, full_scale=m.full_scale, progress=progress, **(detect_options or {}))
    except ValueError as e:
        if scan.path is not None and str(e).startswith("images:"):  # bad pixels: name the scan
            raise ValueError(f"{scan.path}: {e}") from e
        raise
    t2 = time.perf_counter()
    x, y = scan.x(), scan.y()
    z = scan.surface_z(rows)  # seen through air: the refractive index never applies here
    smooth = m.lateral_spacing_mm if smooth_mm is None else float(smooth_mm)
    if not smooth >= 0:
        raise ValueError(f"smooth_mm: must be >= 0, got {smooth_mm}")
    # In pixels; a smoothing wider than the grid is capped at its size (the kernel would not fit).
    sig = (min(smooth / m.bscan_spacing_mm, float(max(z.shape))), min(smooth / m.lateral_spacing_mm, float(max(z.shape))))
    hm, outliers = clean_height_map(z, outlier_k=outlier_k, outlier_min=8.0 * m.axial_spacing_mm, smooth_sigma=sig)
    if np.isfinite(hm).sum() < 3:
        src = scan.path if scan.path else "scan"
        raise ValueError(f"{src}: only {int(np.isfinite(hm).sum())} surface cells found; cannot reconstruct")
    t3 = time.perf_counter()
    surf, cav, surround = segment_cavity(
        x, y, hm, kind=pre_surface, threshold_mm=threshold_mm, min_threshold_mm=2.0 * m.axial_spacing_mm, center_mm=m.center_mm, roi=roi
    )
    xx, yy = np.meshgrid(x, y)
    t4 = time.perf_counter()
    return Reconstruction(
        rows=rows,
        x=x,
        y=y,
        height_map=hm,
        outliers=outliers,
        points=grid_points(x, y, hm),
        pre_surface=surf,
        cavity_mask=cav,
        cavity_points=np.column_stack([xx[cav], yy[cav], hm[cav]]),
        surround_points=np.column_stack([xx[surround], yy[surround], hm[surround]]),
        method=method,
        meta=m,
        scan_path=scan.path,
        timings={"read": t1 - t0, "detect": t2 - t1, "cloud": t3 - t2, "segment": t4 - t3, "total": t4 - t0},
    )
