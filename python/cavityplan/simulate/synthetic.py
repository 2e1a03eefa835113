"""Small synthetic B-scan stacks with a known surface, for tests and benchmarks (not a simulator).

A tilted plane with a Gaussian-profile cavity, seen through air; tissue below the surface is an
exponentially attenuating speckle field (multiplicative Rayleigh noise), air is dim additive
noise. The true surface row of every column is returned with the images.
"""

from __future__ import annotations

import numpy as np


def synthetic_stack(
    n_bscans: int = 24,
    rows: int = 160,
    cols: int = 120,
    *,
    seed: int = 0,
    lateral_mm: float = 0.01,
    axial_mm: float = 0.005,
    bscan_mm: float = 0.04,
    surface_row: float = 50.0,
    tilt_rows: tuple[float, float] = (8.0, -4.0),
    depth_mm: float = 0.2,
    radius_mm: float = 0.25,
    center_mm: tuple[float, float] | None = None,
    tissue_level: float = 150.0,
    air_level: float = 12.0,
    air_noise: float = 6.0,
    attenuation_rows: float = 80.0,
    bright_layer_row: float | None = None,
    full_scale: float = 255.0,
) -> dict:
    """Returns dict(images (n, rows, cols) float32, true_rows (n, cols), meta kwargs for write_scan).

    ``tilt_rows`` is the surface's rise in rows across all columns and all B-scans.
    ``bright_layer_row`` adds a band brighter than the surface this many rows below it (like the
    RPE in retina), which defeats the brightest-pixel detector.
    """
    rng = np.random.default_rng(seed)
    x = np.arange(cols) * lateral_mm
    y = np.arange(n_bscans) * bscan_mm
    cx, cy = center_mm if center_mm is not None else (x[-1] / 2, y[-1] / 2)
    xx, yy = np.meshgrid(x, y)
    plane = surface_row + tilt_rows[0] * (xx / max(x[-1], 1e-9) - 0.5) + tilt_rows[1] * (yy / max(y[-1], 1e-9) - 0.5)
    cav = depth_mm * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * (radius_mm / 2) ** 2)) / axial_mm
    true_rows = plane + cav  # deeper = larger row
    r = np.arange(rows, dtype=np.float64)[None, :, None]
    s = true_rows[:, None, :]
    # sub-pixel partial volume at the interface
    frac = np.clip(r - s + 0.5, 0.0, 1.0)
    inside = np.maximum(r - s, 0.0)
    tissue = tissue_level * np.exp(-inside / attenuation_rows)
    if bright_layer_row is not None:
        tissue = tissue + 1.6 * tissue_level * np.exp(-0.5 * ((r - s - bright_layer_row) / 3.0) ** 2)
    speckle = rng.rayleigh(1.0 / np.sqrt(np.pi / 2), size=(n_bscans, rows, cols))
    img = air_level + rng.normal(0.0, air_noise, size=(n_bscans, rows, cols)) + frac * tissue * speckle
    img = np.clip(img, 0, full_scale).astype(np.float32)
    origin_z = 1.0
    meta = dict(lateral_spacing_mm=lateral_mm, axial_spacing_mm=axial_mm, bscan_spacing_mm=bscan_mm, origin_mm=(0.0, 0.0, origin_z))
    return {"images": img, "true_rows": true_rows, "meta": meta, "center_mm": (cx, cy), "true_z": origin_z - true_rows * axial_mm}
