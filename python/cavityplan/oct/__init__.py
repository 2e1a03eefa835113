"""OCT reconstruction: B-scan stack -> surface point cloud -> segmented cavity.

Stage 1 of the pipeline (paper section "Cavity reconstruction from OCT B-scan").

* ``io``: reader/validator/writer of the on-disk format (``shared/spec/oct-scan-format.md``).
* ``denoise``: the paper's bilateral filter, Gaussian smoothing, device-padding handling.
* ``surface``: per-column surface detection, ``"argmax"`` (the paper) and ``"robust"``.
* ``cloud``: height map cleaning (outliers, smoothing, hole filling), point cloud, PLY.
* ``cavity``: robust pre-ablation surface fit and cavity segmentation (automatic or ROI).
* ``pipeline``: :func:`reconstruct` and :class:`Reconstruction` (``.save`` writes PLY/NPZ/PNG).
"""

from .cavity import (
    PlaneSurface,
    QuadraticSurface,
    QuadricSurface,
    fit_pre_surface,
    roi_mask,
    segment_cavity,
)
from .cloud import clean_height_map, grid_points, read_ply, write_ply
from .denoise import bilateral, fill_padding, gaussian, padding_rows
from .io import (
    Cavity,
    Dataset,
    Scan,
    ScanFormatError,
    ScanMeta,
    read_dataset,
    read_scan,
    validate_scan,
    write_scan,
)
from .pipeline import Reconstruction, reconstruct
from .surface import METHODS, RobustOptions, detect_surface, detect_surfaces, display_gamma

__all__ = [
    "METHODS",
    "Cavity",
    "Dataset",
    "PlaneSurface",
    "QuadraticSurface",
    "QuadricSurface",
    "Reconstruction",
    "RobustOptions",
    "Scan",
    "ScanFormatError",
    "ScanMeta",
    "bilateral",
    "clean_height_map",
    "detect_surface",
    "detect_surfaces",
    "display_gamma",
    "fill_padding",
    "fit_pre_surface",
    "gaussian",
    "grid_points",
    "padding_rows",
    "read_dataset",
    "read_ply",
    "read_scan",
    "reconstruct",
    "roi_mask",
    "segment_cavity",
    "validate_scan",
    "write_ply",
    "write_scan",
]
