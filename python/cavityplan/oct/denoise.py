"""B-scan denoising with OpenCV (the paper's bilateral filter, and a Gaussian for the robust detector)."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["bilateral", "gaussian", "fill_padding", "padding_rows"]

# The paper: cv2.bilateralFilter with sigma_color 300 and sigma_space 150 (on 8-bit images).
# The neighbourhood diameter is not given; 9 px (OpenCV's documented example) keeps it fast.
PAPER_DIAMETER = 9
PAPER_SIGMA_COLOR = 300.0
PAPER_SIGMA_SPACE = 150.0


def _as_image(image, name: str = "image") -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D B-scan (rows, cols), got shape {a.shape}")
    if a.shape[0] < 2 or a.shape[1] < 1:
        raise ValueError(f"{name}: expected at least 2 rows and 1 column, got shape {a.shape}")
    a = a.astype(np.float32, copy=False)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite pixels")
    return a


def bilateral(
    image,
    diameter: int = PAPER_DIAMETER,
    sigma_color: float = PAPER_SIGMA_COLOR,
    sigma_space: float = PAPER_SIGMA_SPACE,
    full_scale: float = 255.0,
) -> np.ndarray:
    """The paper's denoising: ``cv2.bilateralFilter`` on one B-scan.

    Parameters
    ----------
    image : array_like, shape (rows, cols)
        Raw intensities.
    diameter : int
        Pixel neighbourhood diameter (``d`` of OpenCV; <= 0 lets OpenCV derive it from sigma_space,
        which for 150 is a 450-px window and very slow).
    sigma_color : float
        Range sigma in 8-bit grey levels; scaled by ``full_scale / 255`` so that a 16-bit image is
        filtered like its 8-bit version.
    sigma_space : float
        Spatial sigma in pixels.
    full_scale : float
        The image's full-scale value (255 for 8-bit, 65535 for 16-bit data).

    Returns
    -------
    ndarray, shape (rows, cols), float32

    Raises
    ------
    ValueError
        On a non-2-D image, non-finite pixels or non-positive sigmas.
    """
    a = _as_image(image)
    if not (sigma_color > 0 and sigma_space > 0 and full_scale > 0):
        raise ValueError(f"sigma_color, sigma_space, full_scale: must be > 0, got {sigma_color}, {sigma_space}, {full_scale}")
    if full_scale == 255.0 and a.min() >= 0 and a.max() <= 255 and np.array_equal(a, np.rint(a)):
        # 8-bit data: filter it as 8-bit, exactly the paper's OpenCV call (OpenCV's 8-bit and
        # float kernels differ slightly).
        out = cv2.bilateralFilter(a.astype(np.uint8), int(diameter), float(sigma_color), float(sigma_space))
        return out.astype(np.float32)
    return cv2.bilateralFilter(np.ascontiguousarray(a), int(diameter), float(sigma_color) * full_scale / 255.0, float(sigma_space))


def gaussian(image, sigma_rows: float = 1.5, sigma_cols: float = 2.0) -> np.ndarray:
    """Anisotropic Gaussian smoothing (``cv2.GaussianBlur``), sigmas in pixels; (rows, cols) float32."""
    a = _as_image(image)
    if not (sigma_rows > 0 and sigma_cols > 0):
        raise ValueError(f"sigma_rows, sigma_cols: must be > 0, got {sigma_rows}, {sigma_cols}")
    return cv2.GaussianBlur(np.ascontiguousarray(a), (0, 0), sigmaX=float(sigma_cols), sigmaY=float(sigma_rows), borderType=cv2.BORDER_REPLICATE)


def padding_rows(image) -> int:
    """Number of leading rows that are exactly zero across the whole B-scan (device padding).

    Registration padding of OCT devices is whole rows of zeros at the top; the step from that
    band to the air/vitreous speckle is not a tissue boundary.
    """
    a = np.asarray(image)
    return int(np.cumprod(np.all(a == 0, axis=1)).sum())


def fill_padding(image, depth: int = 8) -> tuple[np.ndarray, int]:
    """Replaces the top zero band by the air level just below it, so it leaves no false edge.

    The fill value is the median of the ``depth`` rows below the band, pooled over all columns
    (so a band that runs straight onto tissue in one column does not erase that column's edge).

    Returns
    -------
    filled : ndarray, shape (rows, cols), float32
    n_rows : int
        The number of padding rows.
    """
    a = _as_image(image)
    k = padding_rows(a)
    if k == 0 or k >= a.shape[0]:
        return a, k
    a = a.copy()
    a[:k] = np.median(a[k : min(a.shape[0], k + depth)])
    return a, k
