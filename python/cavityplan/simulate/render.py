"""OCT image formation: B-scans of a (post-ablation) tissue surface.

Each column is an A-scan looking straight down (-z). Its intensity, in linear units
of the noise floor, is

    I(r) = [ S(r) + B(r) ] * R(r) * G  x speckle  +  N x noise

* S: the surface (first air-tissue interface) response, a Gaussian of the axial PSF
  at the surface row r_s, with amplitude A_spec exp(-(tan a / tan a0)^2) + A_diff cos a
  (a = slope of the surface: the specular part falls off steeply once the normal leaves
  the probe's acceptance cone, so steep cavity walls are dim) and widened by the
  lateral PSF times the slope (the wall's height varies across the spot), keeping its
  energy. A pristine surface reflects partly coherently (less speckle); the ablated
  floor is rough (fully developed speckle).
* B: backscatter of the tissue below the surface, B0 exp(-2 mu_t z), z the physical
  depth below the surface: rows below r_s are optical path, z = (r - r_s) dr / n
  (the refractive index compresses only the tissue; the surface and the air-filled
  cavity are seen through air, as the format spec says).
* R: sensitivity roll-off of spectral-domain OCT, exp(-ln 4 (z_opt / z_6dB)^2), z_opt
  the optical distance from the zero delay.
* speckle: |h * w|^2 of complex white noise w blurred by the PSF h (axial and lateral
  FWHM), unit mean; N: the detection noise floor (exponential intensity, white).
* artefacts: occasional saturated columns (a specular flash saturating the line camera,
  a bright vertical streak) and a horizontal reference-reflection line at a fixed row
  in some scans.
Images are log-compressed: value = (10 log10 I - lo) / (hi - lo) x full scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["OctSettings", "render_bscan", "render_stack", "scan_header", "speckle"]


@dataclass(frozen=True)
class OctSettings:
    """OCT system constants (an 840 nm spectral-domain OCT).

    Values: assumptions typical of 840 nm SD-OCT (the paper names a Lumedica system but
    not its specifications): ~6 um axial and ~15 um lateral resolution, ~2 mm imaging
    depth; the levels are typical of SD-OCT B-scans of phantoms (surface ~15-20 dB above
    bulk scatter, bulk ~25-30 dB above the noise floor, 45-55 dB displayed range).
    """

    axial_fwhm_mm: float = 0.006  # in air
    lateral_fwhm_mm: float = 0.015
    rolloff_6db_mm: float = 1.6  # optical depth from the zero delay at which sensitivity is -6 dB
    zero_delay_mm: float = 0.05  # zero delay above row 0
    specular_db: float = 46.0  # flat surface, normal to the probe
    specular_angle_deg: float = 10.0  # a0: acceptance of the specular part
    diffuse_db: float = 35.0  # rough/steep surface, diffuse part
    bulk_db: float = 27.0  # tissue just below the surface
    coherent_fraction_pristine: float = 0.6
    coherent_fraction_ablated: float = 0.15
    display_lo_db: float = -3.0
    display_hi_db: float = 52.0
    gain_rms_db: float = 1.0  # scan-to-scan gain variation
    saturated_column_rate: float = 0.03  # probability that a B-scan has a saturated column group
    saturation_db: float = 48.0
    reference_line_rate: float = 0.5  # probability that a scan shows a reference-reflection line
    reference_line_db: float = 37.0

    def validate(self) -> None:
        for name in ("axial_fwhm_mm", "lateral_fwhm_mm", "rolloff_6db_mm", "specular_angle_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"OctSettings.{name}: must be > 0, got {v}")
        if not self.display_hi_db > self.display_lo_db:
            raise ValueError(f"OctSettings.display_hi_db: must exceed display_lo_db ({self.display_lo_db}), got {self.display_hi_db}")
        for name in ("saturated_column_rate", "reference_line_rate", "coherent_fraction_pristine", "coherent_fraction_ablated"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"OctSettings.{name}: must be in [0, 1], got {v}")


def _gauss_kernel(sigma_px: float) -> np.ndarray:
    r = max(1, int(math.ceil(3.5 * sigma_px)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / max(sigma_px, 1e-6)) ** 2)
    return (k / k.sum()).astype(np.float32)


def speckle(rng: np.random.Generator, shape: tuple[int, int], sigma_rows: float, sigma_cols: float) -> np.ndarray:
    """Fully developed speckle intensity with unit mean, correlated over the PSF.

    |h * w|^2 with w complex white Gaussian noise and h a separable Gaussian PSF of the
    given sigmas (pixels); the intensity is exponentially distributed with mean 1.
    """
    ky = _gauss_kernel(sigma_rows)
    kx = _gauss_kernel(sigma_cols)
    # Complex white Gaussian noise by Box-Muller (twice as fast as standard_normal in float32).
    u = rng.random((2,) + tuple(shape), dtype=np.float32)
    rad = np.sqrt(np.float32(-2.0) * np.log1p(-u[0]))
    th = np.float32(2.0 * math.pi) * u[1]
    a = cv2.sepFilter2D(rad * np.cos(th), -1, kx, ky, borderType=cv2.BORDER_REFLECT)
    b = cv2.sepFilter2D(rad * np.sin(th), -1, kx, ky, borderType=cv2.BORDER_REFLECT)
    norm = 2.0 * float(np.sum(kx.astype(np.float64) ** 2) * np.sum(ky.astype(np.float64) ** 2))
    return (a * a + b * b) * np.float32(1.0 / norm)


def render_bscan(
    rng: np.random.Generator,
    surface_rows: np.ndarray,
    slope: np.ndarray,
    ablated: np.ndarray,
    *,
    rows: int,
    axial_spacing_mm: float,
    lateral_spacing_mm: float,
    refractive_index: float,
    attenuation_per_mm: float,
    oct: OctSettings,
    gain_db: float = 0.0,
    reference_row: float | None = None,
    full_scale: int = 65535,
    saturate: bool = False,
) -> tuple[np.ndarray, list[int]]:
    """One B-scan.

    Parameters
    ----------
    surface_rows : ndarray, shape (cols,)
        Fractional row of the first air-tissue interface of each column.
    slope : ndarray, shape (cols,)
        |grad z| of the surface at each column (tan of the surface tilt).
    ablated : ndarray of bool, shape (cols,)
        Columns whose surface is the ablated (rough) floor.
    reference_row : float or None
        Row of a reference-reflection line, if this scan has one.
    saturate : bool
        Whether this B-scan has a saturated column group.

    Returns
    -------
    image : ndarray of uint16 (or uint8 when full_scale is 255), shape (rows, cols)
    saturated : list of int
        The saturated columns.
    """
    cols = surface_rows.size
    dz = axial_spacing_mm
    r = np.arange(rows, dtype=np.float32)[:, None]
    dr = r - surface_rows.astype(np.float32)[None, :]
    sig_ax = oct.axial_fwhm_mm / 2.3548 / dz  # rows
    sig_lat_mm = oct.lateral_fwhm_mm / 2.3548
    slope = slope.astype(np.float32)
    sig_eff = np.sqrt(sig_ax * sig_ax + (slope * sig_lat_mm / dz) ** 2)
    tan_a0 = math.tan(math.radians(oct.specular_angle_deg))
    cos_a = 1.0 / np.sqrt(1.0 + slope * slope)
    amp = 10 ** (oct.specular_db / 10) * np.exp(-((slope / tan_a0) ** 2)) + 10 ** (oct.diffuse_db / 10) * cos_a
    amp = amp * (sig_ax / sig_eff)
    surf = amp[None, :] * np.exp(-0.5 * (dr / sig_eff[None, :]) ** 2)
    # Bulk: physical depth below the surface (optical rows / n), with the PSF-blurred onset.
    depth_mm = np.maximum(dr, 0.0) * np.float32(dz / refractive_index)
    onset = 0.5 + 0.5 * np.tanh(np.float32(0.85 / max(sig_ax, 0.5)) * dr)
    bulk = np.float32(10 ** (oct.bulk_db / 10)) * np.exp(np.float32(-2.0 * attenuation_per_mm) * depth_mm) * onset
    z_opt = (r * dz + oct.zero_delay_mm) / oct.rolloff_6db_mm
    roll = np.exp(np.float32(-math.log(4.0)) * z_opt * z_opt)
    gain = np.float32(10 ** (gain_db / 10))
    sp = speckle(rng, (rows, cols), sig_ax, oct.lateral_fwhm_mm / 2.3548 / lateral_spacing_mm)
    coh = np.where(ablated, oct.coherent_fraction_ablated, oct.coherent_fraction_pristine).astype(np.float32)[None, :]
    signal = (bulk * sp + surf * (coh + (1.0 - coh) * sp)) * roll * gain
    noise = rng.standard_exponential((rows, cols), dtype=np.float32)
    img = signal + noise
    if reference_row is not None:
        ref = np.float32(10 ** (oct.reference_line_db / 10)) * np.exp(-0.5 * ((r - reference_row) / 0.7) ** 2)
        img += ref * (0.8 + 0.4 * rng.random((1, cols), dtype=np.float32))
    saturated: list[int] = []
    if saturate:
        flat = np.nonzero(slope < 0.05)[0]
        pool = flat if flat.size else np.arange(cols)
        c0 = int(pool[rng.integers(pool.size)])
        width = int(rng.integers(1, 4))
        saturated = [c for c in range(c0, c0 + width) if c < cols]
        streak = np.float32(10 ** (oct.saturation_db / 10)) * (0.7 + 0.6 * rng.random((rows, len(saturated)), dtype=np.float32))
        img[:, saturated] += streak
        rs = np.clip(np.rint(surface_rows[saturated]).astype(int), 0, rows - 1)
        img[rs, saturated] = np.float32(10 ** ((oct.display_hi_db + 10) / 10))
    db = np.float32(10.0) * np.log10(np.maximum(img, np.float32(1e-6)))
    scale = np.float32(full_scale / (oct.display_hi_db - oct.display_lo_db))
    v = (db - np.float32(oct.display_lo_db)) * scale
    np.clip(v, 0, full_scale, out=v)
    dtype = np.uint16 if full_scale > 255 else np.uint8
    return np.rint(v).astype(dtype), saturated


def render_stack(rng: np.random.Generator, seeds: np.random.SeedSequence, surface_rows, slope, ablated, *, rows: int, scan, tissue):
    """The B-scans of one volume, with the artefacts the volume shares.

    Draws now, from ``rng`` and in this order, the volume's gain (``scan.oct.gain_rms_db``),
    whether it has a reference-reflection line and its row, and which B-scans have a saturated
    column group; each B-scan's speckle and noise come from its own child of ``seeds``.

    Parameters
    ----------
    surface_rows, slope, ablated : ndarray, shape (n_bscans, cols)
        Per B-scan, as :func:`render_bscan` takes them.
    rows : int
        Rows of every B-scan.
    scan : ScanSettings or HeightMapScanSettings
        Its ``axial_spacing_mm``, ``lateral_spacing_mm``, ``oct`` (:class:`OctSettings`) and
        ``bit_depth`` (8 or 16).
    tissue : Tissue
        Its ``group_index`` (the refractive index of the image) and ``attenuation_per_mm``.

    Returns
    -------
    reference_row : float or None
        The reference line's row, if the volume has one.
    bscans : callable
        ``bscans()`` yields :func:`render_bscan` of each B-scan in turn (image, saturated
        columns), rendered as it is consumed; every call renders the same images again.
    """
    nb = len(surface_rows)
    oct = scan.oct
    gain_db = float(oct.gain_rms_db * rng.standard_normal())
    reference_row = float(rng.uniform(8, 0.35 * rows)) if rng.random() < oct.reference_line_rate else None
    saturate = rng.random(nb) < oct.saturated_column_rate
    children = seeds.spawn(nb)
    full = 65535 if scan.bit_depth == 16 else 255

    def bscans():
        for j in range(nb):
            yield render_bscan(
                np.random.default_rng(children[j]),
                surface_rows[j],
                slope[j],
                ablated[j],
                rows=rows,
                axial_spacing_mm=scan.axial_spacing_mm,
                lateral_spacing_mm=scan.lateral_spacing_mm,
                refractive_index=tissue.group_index,
                attenuation_per_mm=tissue.attenuation_per_mm,
                oct=oct,
                gain_db=gain_db,
                reference_row=reference_row,
                full_scale=full,
                saturate=bool(saturate[j]),
            )

    return reference_row, bscans


def scan_header(scan, origin_mm, refractive_index: float, images: list[str], **fields) -> dict:
    """The scan.json of a rendered volume (``shared/spec/oct-scan-format.md``): its format,
    ``scan``'s three spacings, ``origin_mm``, the refractive index and the image names, then
    ``fields`` (``laser``, ``labels``) in the order given."""
    return {
        "format": "oct-bscan-stack",
        "version": 1,
        "lateral_spacing_mm": scan.lateral_spacing_mm,
        "axial_spacing_mm": scan.axial_spacing_mm,
        "bscan_spacing_mm": scan.bscan_spacing_mm,
        "origin_mm": list(origin_mm),
        "refractive_index": refractive_index,
        "images": images,
        **fields,
    }
