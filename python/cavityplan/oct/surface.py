"""Tissue-surface detection in OCT B-scans: one sub-pixel row per column, NaN where not credible.

Two methods:

``"argmax"``
    The paper's: bilateral filter (sigma_color 300, sigma_space 150), then the brightest pixel of
    each column. In retina the brightest band is the RPE, far below the top boundary.

``"robust"`` (default)
    The first strong air-to-tissue (dark-to-bright) transition, found jointly for all columns by
    dynamic programming on a cost image, as in graph-search OCT layer segmentation (Chiu et al.
    2010): the cost rewards a strong positive axial gradient and penalises candidates that have
    tissue-bright pixels above them (so the path takes the *first* boundary, not the strongest),
    and jumps between neighbouring columns are penalised. Rows are refined to sub-pixel by a
    parabola through the gradient peak; columns whose gradient at the path is not clearly above
    the noise are returned as NaN. Device padding (whole rows of zeros at the top) is filled with
    the air level first so its edge is not taken for tissue. On a stack, a second pass adds a
    pull towards the median of the neighbouring B-scans' surfaces (continuity across B-scans).

Rows follow the image: row 0 is the top (air side); a row value r means the steepest point of the
air-to-tissue step lies at r (pixel centres at integers).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import cv2
import numpy as np

from .. import _core
from .denoise import (
    PAPER_DIAMETER,
    PAPER_SIGMA_COLOR,
    PAPER_SIGMA_SPACE,
    bilateral,
    fill_padding,
    gaussian,
)

__all__ = ["ECHO_SPAN_MM", "GAMMA_RANGE", "LINEAR_CONTRAST", "METHODS", "RobustOptions", "detect_surface", "detect_surfaces", "display_gamma", "log_compress", "speckle_contrast"]

METHODS = ("robust", "argmax")

# Depth the surface-echo search may span below the steepest rise, in mm: the default 4 rows at
# 3.87 um per row (the nominal Spectralis row spacing; the simulator's 3.5 um rows give 4 too).
ECHO_SPAN_MM = 4 * 0.0038716


@dataclass(frozen=True)
class RobustOptions:
    """Settings of the robust detector (pixels unless stated).

    Attributes
    ----------
    sigma_rows, sigma_cols : float
        Gaussian pre-smoothing of the cost image (skipped when the input is already denoised).
    refine_sigma_cols : float
        Lateral sigma of the image whose gradient places the sub-pixel row. Kept small: lateral
        smoothing smears a sloped edge vertically (a 2.5 px/column wall with sigma_cols = 2 loses
        ~1.7 px at p95).
    min_snr : float
        A column's surface is credible when the axial gradient at it exceeds ``min_snr`` times the
        image's robust gradient noise (MAD); otherwise NaN.
    above_weight : float
        Cost added to a candidate row for tissue-bright pixels above it (saturating at
        ``above_pixels`` such pixels); makes the path take the first boundary.
    above_pixels : float
    above_margin : int
        Rows just above a candidate not counted as "above" (the blurred edge itself).
    jump_costs : tuple of (max_jump, cost)
        Piecewise-constant cost of moving by up to ``max_jump`` rows between neighbouring columns
        (the largest ``max_jump`` is a hard limit).
    step_weight, step_window : float, int
        Share of the cost given to the coarse step contrast (mean of ``step_window`` rows below
        minus mean of as many above) instead of the fine gradient; favours boundaries with
        sustained tissue under them over thin faint lines above the tissue.
    prior_weight, prior_rows : float
        Stacks only: second-pass cost for leaving the median of the neighbouring B-scans'
        surfaces, saturating at ``prior_rows`` rows away.
    prior_bscans : int
        Half-width (in B-scans) of that median.
    echo_window, echo_drop : int, float
        Surface echo: if the lightly smoothed intensity peaks within ``echo_window`` rows below
        the steepest rise and then falls by more than ``echo_drop`` of its rise, the column shows
        a thin specular echo, which an OCT images as its axial PSF centred on the interface; the
        surface is then the echo's (sub-pixel) peak. Otherwise (a plain step into bulk tissue)
        it is the steepest rise. In log-scaled images the steepest rise of an echo lies on its
        leading tail, rows above the interface. ``echo_window = 0`` turns this off.
    axial_spacing_mm : float
        Row spacing of the input in mm (0 = unknown). When known, the echo window is capped at
        :data:`ECHO_SPAN_MM` of depth: an echo's axial extent is physical, so on coarse rows
        (a 2x axially downsampled scan) 4 rows would reach the next retinal layer's peak.
    linearize_db : float
        If > 0, the sub-pixel step and the echo test work on intensities linearised from a
        log display spanning this many dB over ``full_scale`` (0 = on the image as it is).
    linear_step_db : float
        If > 0, the sub-pixel row is placed on the steepest rise of intensities linearised from
        a log display of this many dB (``linearize_db``'s transform), while the path, the
        credibility test and the echo test stay on the image as it is. On a sloped wall the
        beam's footprint spreads the edge over depth, and a log display's compression moves its
        steepest rise up the leading tail: simulated single-shot craters read +14 um high at
        slope 0.5-1 and +21 um at 1-2 (the log step), +3 to +5 um and +10 to +12 um at
        35-70 dB (docs/oct.md, "Sloped walls"). 0 (default): the step on the image as it is
        (on real B-scans delineated along the top of the bright band, the option reads deeper
        than the delineation).
    full_scale : float
        Set from :func:`detect_surfaces`' ``full_scale``.
    intensity : {"auto", "log", "linear"}
        Scale of the input: "log" (a log display, as OCT devices export B-scans), "linear"
        (linear intensity or amplitude: log-compressed first, see :func:`log_compress`), or
        "auto": linear when the speckle contrast of the brightest tissue says so (see
        :func:`speckle_contrast`, threshold :data:`LINEAR_CONTRAST`).
    gamma : "auto" or float
        Display gamma of the input (a log display raised to this power on its 0..1 range above
        black): the tissue-bright threshold is Otsu's on the image with it undone, so that a
        gamma does not move the threshold into the vitreous (gamma < 1) or over a dim inner
        retina (gamma > 1). 1 (default) uses the image as it is; "auto" estimates it from the
        speckle (:func:`display_gamma`). Not the default: on the robustness study "auto" fixes
        gamma 0.5 / 2 and fall-off only partly and moves several passing cases (README).
    fixed_pattern : bool
        Suppress fixed-pattern horizontal lines (reference reflections): rows that form a thin
        bright ridge in at least 90 % of the columns are replaced by interpolation from the rows
        beside them before anything else. (A perfectly flat, untilted surface echo would be
        taken for one; its bulk onset still marks the surface.)
    """

    sigma_rows: float = 1.5
    sigma_cols: float = 2.0
    refine_sigma_cols: float = 1.0
    min_snr: float = 4.0
    above_weight: float = 1.0
    above_pixels: float = 8.0
    above_margin: int = 3
    jump_costs: tuple = ((1, 0.01), (3, 0.05), (10, 0.25))
    step_weight: float = 0.5
    step_window: int = 8
    prior_weight: float = 0.3
    prior_rows: float = 10.0
    prior_bscans: int = 2
    echo_window: int = 4
    echo_drop: float = 0.25
    echo_sigma_rows: float = 0.0
    axial_spacing_mm: float = 0.0
    gamma: object = 1.0
    fixed_pattern: bool = True
    linearize_db: float = 0.0
    linear_step_db: float = 0.0
    full_scale: float = 255.0
    intensity: str = "auto"

    def __post_init__(self):
        for f in ("sigma_rows", "sigma_cols", "refine_sigma_cols", "above_pixels", "prior_rows"):
            if not getattr(self, f) > 0:
                raise ValueError(f"{f}: must be > 0, got {getattr(self, f)}")
        for f in ("min_snr", "above_weight", "prior_weight"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"{f}: must be >= 0, got {getattr(self, f)}")
        if not 0 <= self.step_weight <= 1 or self.step_window < 1:
            raise ValueError(f"step_weight, step_window: need 0 <= weight <= 1 and window >= 1, got {self.step_weight}, {self.step_window}")
        if self.echo_window < 0 or not 0 < self.echo_drop < 1:
            raise ValueError(f"echo_window, echo_drop: need window >= 0 and 0 < drop < 1, got {self.echo_window}, {self.echo_drop}")
        if not (np.isfinite(self.axial_spacing_mm) and self.axial_spacing_mm >= 0):
            raise ValueError(f"axial_spacing_mm: must be >= 0 (0 = unknown), got {self.axial_spacing_mm}")
        if not (self.gamma == "auto" or (isinstance(self.gamma, (int, float)) and np.isfinite(self.gamma) and self.gamma > 0)):
            raise ValueError(f"gamma: expected 'auto' or a number > 0, got {self.gamma!r}")
        if self.above_margin < 0 or self.prior_bscans < 0:
            raise ValueError("above_margin, prior_bscans: must be >= 0")
        for f in ("linearize_db", "linear_step_db"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{f}: must be a finite number >= 0 (0 = off), got {v!r}")
        if self.linearize_db > 0 and self.linear_step_db > 0:
            raise ValueError("linearize_db, linear_step_db: set one of them (linearize_db already places the step on linear intensities)")
        if self.intensity not in ("auto", "log", "linear"):
            raise ValueError(f"intensity: expected 'auto', 'log' or 'linear', got {self.intensity!r}")
        jc = tuple((int(j), float(c)) for j, c in self.jump_costs)
        if not jc or any(j < 1 or c < 0 for j, c in jc) or list(j for j, _ in jc) != sorted(j for j, _ in jc):
            raise ValueError(f"jump_costs: expected increasing (max_jump >= 1, cost >= 0) pairs, got {self.jump_costs}")
        object.__setattr__(self, "jump_costs", jc)


def _options(options: dict) -> RobustOptions:
    names = {f.name for f in fields(RobustOptions)}
    bad = sorted(set(options) - names)
    if bad:
        raise TypeError(f"detect_surface: unknown option {bad[0]!r} for method 'robust' (known: {', '.join(sorted(names))})")
    return RobustOptions(**options)


def _as_stack(images, name="images") -> np.ndarray:
    """Validated (n_bscans, rows, cols) C-ordered float32 copy/view of ``images``; errors name ``name``."""
    a = np.asarray(images)
    if a.dtype == object or a.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected real-valued pixels, got dtype {a.dtype}")
    if a.ndim != 3:
        raise ValueError(f"{name}: expected (n_bscans, rows, cols), got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name}: empty, got shape {a.shape}")
    if a.shape[1] < 3:
        raise ValueError(f"{name}: expected at least 3 rows and 1 column per B-scan, got shape {a.shape}")
    # C order whatever the caller's layout (a Fortran-ordered or strided view is valid input);
    # a copy only when needed.
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise ValueError(f"{name}: contains {bad} non-finite (NaN or inf) pixels")
    lo, hi = float(a.min()), float(a.max())
    if hi <= lo:
        raise ValueError(f"{name}: constant (every pixel is {lo:g}): there is no surface to detect")
    return a


# Speckle contrast (local std / local level above the black level) of the brightest tissue. Fully
# developed speckle has contrast 1 in linear intensity and 0.52 in linear amplitude (Goodman); a
# log display turns the multiplicative speckle into an additive ~5.6 dB spread on a level tens of
# dB above the noise floor, i.e. a contrast of a few tenths at most (0.07-0.19 on the 18 real
# B-scans, <= 0.46 with heavy added noise; see the README's robustness table). Above this the
# input is taken for linear. Kept high because log-compressing a display again is far worse
# (real B-scans: 160 px MAE) than missing linear data; linear amplitude (~0.5) needs
# intensity="linear".
LINEAR_CONTRAST = 0.5
# log_compress's floor: 40 dB below the brightest tissue, the displayed range of common OCT viewers.
LOG_FLOOR_DB = 40.0


def speckle_contrast(image) -> float:
    """Median speckle contrast of the brightest 5 % of an image's 5 x 5 neighbourhoods.

    contrast = local std / (local mean - black level), the black level being the 1st percentile
    of the local means (so an offset does not change it, nor does a gain); neighbourhoods touching
    a saturated (maximum-valued) pixel are left out.

    Parameters
    ----------
    image : ndarray, shape (rows, cols)

    Returns
    -------
    float
        About 1 for linear intensity, 0.5 for linear amplitude, well under 0.5 for a log display.
    """
    a = np.asarray(image, dtype=np.float64)
    m = cv2.blur(a, (5, 5), borderType=cv2.BORDER_REFLECT)
    sd = np.sqrt(np.maximum(cv2.blur(a * a, (5, 5), borderType=cv2.BORDER_REFLECT) - m * m, 0.0))
    sat = cv2.blur((a >= a.max()).astype(np.float64), (5, 5), borderType=cv2.BORDER_REFLECT) > 0
    if sat.all():
        return 0.0
    bg = float(np.percentile(m, 1))
    sel = (m >= np.percentile(m[~sat], 95)) & ~sat & (m > bg)
    if not sel.any():
        return 0.0
    return float(np.median(sd[sel] / (m[sel] - bg)))


# Display gamma from speckle. In a log display multiplicative speckle is an additive spread of
# the same size at every level; a display gamma g (v -> v**g on the 0..1 range above black)
# scales it by g v**(g - 1), so the median difference of laterally neighbouring pixels grows with
# the local level m as m**(1 - 1/g). Levels below 30 % of the range (where the detector's own
# noise floor, not speckle, sets the spread) and above 90 % are left out, as are pixels at the
# image's minimum or maximum (clipped: no spread to measure).
GAMMA_RANGE = (1.0 / 3.0, 3.0)
_GAMMA_LEVELS = (0.3, 0.9)
_GAMMA_MIN_PAIRS = 1000


def _speckle_slope(x: np.ndarray) -> float:
    """Slope of log(median |lateral difference|) against log(level above black); NaN if too few pixels."""
    if x.shape[0] < 2 or x.shape[1] < 2:
        return np.nan
    m = cv2.GaussianBlur(x, (0, 0), 3.0, borderType=cv2.BORDER_REFLECT)
    a, b = x[:, 1:], x[:, :-1]
    d = np.abs(a - b)
    mm = 0.5 * (m[:, 1:] + m[:, :-1])
    lo, hi = np.percentile(m, [0.5, 99.5])
    xmin, xmax = x.min(), x.max()
    sel = (mm > lo + _GAMMA_LEVELS[0] * (hi - lo)) & (mm < lo + _GAMMA_LEVELS[1] * (hi - lo))
    sel &= (a > xmin) & (b > xmin) & (a < xmax) & (b < xmax)
    if sel.sum() < _GAMMA_MIN_PAIRS:
        return np.nan
    lm = np.log(mm[sel] - lo)
    ld = d[sel]
    edges = np.quantile(lm, np.linspace(0.0, 1.0, 9))
    idx = np.digitize(lm, edges[1:-1])
    bm = np.array([np.median(lm[idx == k]) for k in range(8) if (idx == k).any()])
    bs = np.array([np.median(ld[idx == k]) for k in range(8) if (idx == k).any()])
    if bm.size < 3 or not (bs > 0).all() or np.ptp(bm) <= 0:
        return np.nan
    return float(np.polyfit(bm, np.log(bs), 1)[0])


def display_gamma(images) -> float:
    """Display gamma of log-display B-scan(s), estimated from how the speckle spread grows with level.

    Parameters
    ----------
    images : ndarray, shape (rows, cols) or (n, rows, cols), or a sequence of 2-D arrays
        Log-display B-scans (lightly smoothed ones give steadier figures; the detector passes its
        cost image).

    Returns
    -------
    float
        The median over the B-scans of 1 / (1 - slope), clipped to :data:`GAMMA_RANGE`; 1.0 when
        no B-scan has enough unclipped mid-level pixels to tell. About 1 for a plain log display
        (0.92-1.87 on the 18 real B-scans as stored, 0.84-2.72 on the detector's smoothed copies),
        about doubled or halved by a gamma of 2 or 0.5.
    """
    imgs = [np.asarray(images, dtype=np.float64)] if np.ndim(images) == 2 else [np.asarray(im, dtype=np.float64) for im in images]
    slopes = np.array([_speckle_slope(im) for im in imgs])
    slopes = slopes[np.isfinite(slopes)]
    if slopes.size == 0:
        return 1.0
    s = float(np.median(slopes))
    lo, hi = GAMMA_RANGE
    return hi if s >= 1.0 - 1.0 / hi else float(np.clip(1.0 / (1.0 - s), lo, hi))


def _bright_threshold(sm: np.ndarray, pad: np.ndarray, gamma: float) -> np.ndarray:
    """Otsu's tissue-bright threshold of each image with the display gamma undone, in image units."""
    if gamma == 1.0:
        return _otsu_batch(sm, pad)
    out = np.empty(sm.shape[0], dtype=np.float32)
    for i in range(sm.shape[0]):
        img = sm[i, pad[i] :]
        if img.size == 0:
            out[i] = np.inf
            continue
        lo, hi = float(img.min()), float(img.max())
        if hi <= lo:
            out[i] = hi
            continue
        u = ((img[::2, ::2] - lo) / (hi - lo)) ** (1.0 / gamma)
        out[i] = lo + (hi - lo) * _otsu(u) ** gamma
    return out


def log_compress(stack: np.ndarray) -> tuple[np.ndarray, float]:
    """Linear intensities -> a log display: 10 log10(max(x - black, 0) + floor), scaled to 0..255.

    ``black`` is the 0.1st percentile of the stack, ``floor`` :data:`LOG_FLOOR_DB` below its 99.9th
    percentile (above black), so noise near black is not blown up.

    Returns
    -------
    display : ndarray, shape (n, rows, cols), float32
    span_db : float
        The dB range that 0..255 spans (to linearise the display again).
    """
    a = np.asarray(stack, dtype=np.float64)
    black = float(np.percentile(a, 0.1))
    top = float(np.percentile(a, 99.9)) - black
    if not top > 0:
        top = float(a.max()) - black
    floor = max(top, 1e-30) * 10.0 ** (-LOG_FLOOR_DB / 10.0)
    db = 10.0 * np.log10(np.maximum(a - black, 0.0) + floor)
    lo, hi = float(db.min()), float(db.max())
    return (255.0 * (db - lo) / max(hi - lo, 1e-12)).astype(np.float32), hi - lo


def _is_linear(stack: np.ndarray) -> bool:
    """Whether a stack looks like linear intensity/amplitude (median contrast of up to 5 B-scans)."""
    idx = np.unique(np.linspace(0, stack.shape[0] - 1, min(stack.shape[0], 5)).astype(int))
    return float(np.median([speckle_contrast(stack[i]) for i in idx])) > LINEAR_CONTRAST


def _jump_table(jump_costs) -> np.ndarray:
    """Tiered (max_jump, cost) pairs as a per-move cost table [0, c(1), ..., c(J)]."""
    jmax = jump_costs[-1][0]
    table = np.zeros(jmax + 1, dtype=np.float32)
    for d in range(1, jmax + 1):
        table[d] = next(c for j, c in jump_costs if d <= j)
    return table


@dataclass
class _Prepared:
    grad: np.ndarray  # (B, R, C) axial gradient of the lightly smoothed image (for refinement)
    base: np.ndarray  # (B, R, C) cost without the B-scan prior
    noise: np.ndarray  # (B,) robust noise of that gradient per image
    fine: np.ndarray  # (B, R, C) the lightly smoothed image itself
    step_grad: np.ndarray | None = None  # (B, R, C) gradient that places the row (linear_step_db)


def _otsu_batch(s: np.ndarray, valid_from: np.ndarray) -> np.ndarray:
    """Otsu's threshold of each image of s (B, R, C), over rows >= valid_from[b] (256 bins)."""
    b = s.shape[0]
    out = np.empty(b, dtype=np.float32)
    for i in range(b):
        out[i] = _otsu(s[i, valid_from[i] :: 2, ::2])  # a subsample is plenty for a histogram
    return out


def _otsu(img: np.ndarray) -> float:
    """Otsu's threshold of the values of img (256 bins over their range; inf when empty)."""
    if img.size == 0:
        return np.inf
    lo, hi = float(img.min()), float(img.max())
    if hi <= lo:
        return hi
    q = ((img - lo) * (255.0 / (hi - lo))).astype(np.int32).ravel()
    hist = np.bincount(q, minlength=256)[:256].astype(np.float64)
    p = hist / hist.sum()
    levels = np.arange(256, dtype=np.float64)
    w0 = np.cumsum(p)
    m0 = np.cumsum(p * levels)
    w1 = 1.0 - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (m0[-1] * w0 - m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    return lo + (int(np.argmax(between)) + 1) * (hi - lo) / 255.0


def _mad_noise(img: np.ndarray) -> np.ndarray:
    """Robust (MAD) noise of each image's axial central-difference gradient, (B,).

    Taken on every 4th row and column (plenty for a median); floored at 1e-3 of the image's
    range so that a noise-free image still has a finite scale.
    """
    b = img.shape[0]
    sub = (0.5 * (img[:, 2::4, ::4] - img[:, :-2:4, ::4])).reshape(b, -1)
    med = np.median(sub, axis=1, keepdims=True)
    mad = np.median(np.abs(sub - med), axis=1) * 1.4826
    flat = img.reshape(b, -1)
    span = flat.max(axis=1) - flat.min(axis=1)
    return np.maximum(np.maximum(mad, 1e-3 * span), 1e-12).astype(np.float64)


def _fixed_pattern_rows(stack: np.ndarray, frac: float = 0.9, gaps=(3, 5, 8)) -> np.ndarray:
    """Rows of fixed-pattern horizontal lines, sorted (empty if none).

    A row is a line candidate when, in at least ``frac`` of the columns of the median B-scan, it
    is brighter by 3 robust noise units than the rows ``g`` above and ``g`` below it, for one of
    the ``gaps`` g (a log display widens a thin reflection). A flat, untilted surface echo passes
    that test too; it is told apart because it always has air above it and tissue below it,
    whereas a line crosses the surface: in at least 10 % of the columns it has tissue-bright
    pixels above or air-dark ones below. Hits are widened by g // 2 rows on both sides.
    """
    b, r, c = stack.shape
    # A sample of B-scans and columns is plenty to find a line that spans all of them.
    sub = stack[np.unique(np.linspace(0, b - 1, min(b, 15)).astype(int))][:, :, :: max(1, c // 128)]
    d = np.abs(np.diff(sub[:, :, ::2], axis=1))
    noise = 1.4826 * float(np.median(d)) / np.sqrt(2) + 1e-6 * float(sub.max() - sub.min() + 1)
    thr = float(np.median(_otsu_batch(sub, np.zeros(sub.shape[0], dtype=np.int64))))
    rows = []
    for gap in gaps:
        if r < 2 * gap + 1:
            continue
        mid = sub[:, gap:-gap]
        above, below = sub[:, : -2 * gap], sub[:, 2 * gap :]
        ridge = (mid > above + 3 * noise) & (mid > below + 3 * noise)
        share = np.median(ridge.mean(axis=2), axis=0)  # per row, median over B-scans
        crosses = np.median(((above > thr) | (below < thr)).mean(axis=2), axis=0)
        hit = np.nonzero((share >= frac) & (crosses >= 0.1))[0] + gap
        w = gap // 2
        for h in hit:
            rows.extend(range(max(0, h - w), min(r, h + w + 1)))
    return np.unique(np.asarray(rows, dtype=np.int64))


def _air_crossing_rows(stack: np.ndarray, bright_frac: float = 0.9, peak_frac: float = 0.75, air_frac: float = 0.9, min_air: float = 0.002, gaps=(3, 5, 8)) -> np.ndarray:
    """Rows of fixed-pattern lines found where they cross air, over the whole stack (sorted).

    A reference reflection lies at the same row in every column of every B-scan, in tissue and
    in air alike. A row is taken for one when, for one of the ``gaps`` g, (a) it is tissue-bright
    (above the stack's Otsu threshold) in at least ``bright_frac`` of all columns of all B-scans,
    (b) it is brighter than the rows g above and g below it (no noise margin, so bulk speckle
    does not hide it) in at least ``peak_frac`` of them, and (c) among the columns where it has
    air-dark pixels both g rows above and g rows below it (3 x 3 box mean under the threshold),
    it is bright in at least ``air_frac``, and such columns make at least ``min_air`` of all
    columns. A retinal layer passes (a) and (c) where the retina is flat but not (b): its row
    drifts across the columns (18 real B-scans: at most 0.44 against >= 0.87 for the
    simulator's lines). A flat tissue surface passes (a) and (b) but not (c): it has air above
    it and tissue below it, so the columns with air on both sides are those where the row lies
    in air and is dark. The test
    catches a line that runs inside tissue except where it crosses a cavity, which the
    ridge test of :func:`_fixed_pattern_rows` misses (bulk speckle hides the ridge there).
    Flagged rows are the line's whole bright band where it crosses air: from each hit, rows are
    added above and below while they still pass (a) and are bright in at least half of the
    columns where the line crosses air, up to ``max(gaps) + 1`` rows (a thicker bright band is
    tissue, e.g. a flat retina, and gets no growth) (a log display spreads a strong line over several rows; replacing only its
    core by interpolation between its still-bright flanks leaves a bright band the detector
    takes for the surface over a crater: held-out case 08-vessel, a closed loop's rescan read
    the surface 0.5 mm high over 89 % of a crater), then widened by one row on each side.
    """
    b, r, c = stack.shape
    sub = stack[np.unique(np.linspace(0, b - 1, min(b, 31)).astype(int))][:, :, :: max(1, c // 256)]
    thr = float(np.median(_otsu_batch(sub, np.zeros(sub.shape[0], dtype=np.int64))))
    box = np.stack([cv2.blur(im, (3, 3), borderType=cv2.BORDER_REPLICATE) for im in sub])
    bright = sub > thr  # (B, R, C)
    dark = box < thr
    hit = np.zeros(r, dtype=bool)
    cand = bright.mean(axis=(0, 2)) >= bright_frac
    max_band = max(gaps) + 1
    for gap in gaps:
        if r < 2 * gap + 1:
            continue
        mid = sub[:, gap:-gap]
        peak = ((mid > sub[:, : -2 * gap]) & (mid > sub[:, 2 * gap :])).mean(axis=(0, 2)) >= peak_frac
        air = dark[:, : -2 * gap] & dark[:, 2 * gap :]  # rows gap .. r - gap - 1
        n_air = air.mean(axis=(0, 2))
        n_both = (air & bright[:, gap:-gap]).mean(axis=(0, 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            share = np.where(n_air > 0, n_both / n_air, 0.0)
        ok = (n_air >= min_air) & (share >= air_frac)
        found = np.nonzero(ok & peak & cand[gap : r - gap])[0] + gap
        hit[found] = True
        for h in found:
            # The whole band: the columns where row h crosses air (air g rows above and below
            # it, the line bright), and every row next to the band still bright in half of them.
            cols = air[:, h - gap] & bright[:, h]
            if not cols.any():
                continue
            band = [h]
            for step in (-1, 1):
                j = h + step
                while 0 <= j < r and cand[j] and bright[:, j][cols].mean() >= 0.5 and len(band) <= max_band:
                    band.append(j)
                    j += step
            if len(band) <= max_band:  # a thin line; a thicker bright band is tissue (a flat retina)
                hit[band] = True
    idx = np.nonzero(hit)[0]
    rows = {j for h in idx for j in range(max(0, h - 1), min(r, h + 2))}
    return np.asarray(sorted(rows), dtype=np.int64)


def _inpaint_rows(img: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Replaces the given rows by linear interpolation (per column) between the nearest kept rows."""
    out = img.copy()
    keep = np.ones(img.shape[0], dtype=bool)
    keep[rows] = False
    kr = np.nonzero(keep)[0]
    if kr.size < 2:
        return out
    for rr in rows:
        lo = kr[kr < rr]
        hi = kr[kr > rr]
        if lo.size and hi.size:
            a, b_ = lo[-1], hi[0]
            t = (rr - a) / (b_ - a)
            out[rr] = (1 - t) * img[a] + t * img[b_]
        else:
            out[rr] = img[lo[-1]] if lo.size else img[hi[0]]
    return out


def _linear(img: np.ndarray, opt: RobustOptions) -> np.ndarray:
    return _linearised(img, opt.linearize_db, opt.full_scale) if opt.linearize_db > 0 else img


def _linearised(img: np.ndarray, db: float, full_scale: float) -> np.ndarray:
    """Intensities of a log display spanning ``db`` dB over ``full_scale`` (1 at full scale)."""
    alpha = db * np.log(10.0) / 10.0
    return np.exp(alpha * (img / np.float32(full_scale) - 1.0)).astype(np.float32)


def _smooth(stack: np.ndarray, opt: RobustOptions, denoised: bool):
    """Padding-filled images smoothed for the cost (sm) and for the sub-pixel step (fine)."""
    b = stack.shape[0]
    sm = np.empty_like(stack)
    fine = np.empty_like(stack)
    pad = np.zeros(b, dtype=np.int64)
    lines = np.union1d(_fixed_pattern_rows(stack), _air_crossing_rows(stack)) if opt.fixed_pattern else np.zeros(0, dtype=np.int64)
    blur = dict(borderType=cv2.BORDER_REPLICATE)
    for i in range(b):
        img = stack[i]
        if not img[0].any():  # only a zero top row can start a padding band
            img, pad[i] = fill_padding(img)
        if lines.size:
            img = _inpaint_rows(img, lines)
        sm[i] = img if denoised else cv2.GaussianBlur(img, (0, 0), sigmaX=opt.sigma_cols, sigmaY=opt.sigma_rows, **blur)
        lin = _linear(img, opt)
        fine[i] = lin if denoised else cv2.GaussianBlur(lin, (0, 0), sigmaX=opt.refine_sigma_cols, sigmaY=opt.sigma_rows, **blur)
    return sm, fine, pad


def _prepare(stack: np.ndarray, opt: RobustOptions, denoised: bool) -> _Prepared:
    sm, fine, pad = _smooth(stack, opt, denoised)
    # (at least one noise unit: min_snr = 0 must not make the normalisers' floor 0)
    floor = (3.0 * max(opt.min_snr, 1.0 / 3.0) * _mad_noise(sm)).astype(np.float32)
    gamma = 1.0 if opt.gamma == "auto" else float(opt.gamma)  # _robust_stack resolves "auto"
    thr = _bright_threshold(sm, pad, gamma) if opt.above_weight > 0 else np.full(sm.shape[0], np.inf, np.float32)
    # The cost image (see cavityplan/src/surface.rs, surface_cost): normalised fine gradient and
    # coarse step contrast, tissue-bright pixels above, padding rows.
    base = _core.surface_cost_stack(
        sm, pad, thr.astype(np.float32), floor, float(opt.step_weight), int(opt.step_window), float(opt.above_weight), float(opt.above_pixels), int(opt.above_margin)
    )
    step_grad = _axial_gradient(_linearised(fine, opt.linear_step_db, opt.full_scale)) if opt.linear_step_db > 0 else None
    return _Prepared(_axial_gradient(fine), base, _mad_noise(fine), fine, step_grad)


def _axial_gradient(img: np.ndarray) -> np.ndarray:
    """Central difference along the rows (axis 1), 0 on the first and last row."""
    g = np.zeros_like(img)
    np.subtract(img[:, 2:], img[:, :-2], out=g[:, 1:-1])
    g *= 0.5
    return g


def _refine(grad: np.ndarray, path: np.ndarray, noise: np.ndarray, min_snr: float, step_grad: np.ndarray | None = None) -> np.ndarray:
    """Snaps each path row to the gradient peak within +-2 rows, then sub-pixel interpolation.

    The gradient of a Gaussian-blurred step is a Gaussian, so a parabola through the logs of the
    three samples around the peak is exact for it (a plain parabola locks towards pixel centres);
    where a sample is not positive the plain parabola is used. With ``step_grad`` the row is
    placed on that gradient's peak instead (where it has a positive one within the window),
    and ``grad`` only decides whether the column is credible.
    """
    out, credible = _place(grad, path)
    credible = credible > min_snr * noise[:, None]
    if step_grad is not None:
        alt, g_alt = _place(step_grad, path)
        out = np.where(g_alt > 0, alt, out)
    return np.where(credible, out, np.nan)


def _place(grad: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel row of the gradient peak within +-2 rows of each path row, and the peak value."""
    b, r, c = grad.shape
    bi = np.arange(b)[:, None]
    ci = np.arange(c)[None, :]
    win = np.arange(-2, 3)
    rows = np.clip(path[:, :, None] + win, 1, r - 2)  # (B, C, 5)
    g = grad[bi[:, :, None], rows, ci[:, :, None]]
    peak = np.take_along_axis(rows, np.argmax(g, axis=2)[:, :, None], axis=2)[:, :, 0]
    peak = np.clip(peak, 1, r - 2)
    g0 = grad[bi, peak, ci]
    gm = grad[bi, peak - 1, ci]
    gp = grad[bi, peak + 1, ci]
    den = gm - 2.0 * g0 + gp
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (gm - gp) / den, 0.0)
        pos = (gm > 0) & (g0 > 0) & (gp > 0)
        lm, l0, lp = (np.log(np.where(pos, v, 1.0)) for v in (gm, g0, gp))
        lden = lm - 2.0 * l0 + lp
        off = np.where(pos & (lden < 0), 0.5 * (lm - lp) / lden, off)
    return peak + np.clip(off, -1.0, 1.0), g0


def _paths(base: np.ndarray, opt: RobustOptions, prior: np.ndarray | None = None) -> np.ndarray:
    table = _jump_table(opt.jump_costs)
    base = np.ascontiguousarray(base, dtype=np.float32)  # the core reads C order
    if prior is None:
        return _core.surface_paths(base, table)
    pr = np.ascontiguousarray(prior, dtype=np.float32)
    return _core.surface_paths(base, table, pr, float(opt.prior_weight), float(opt.prior_rows))


def _robust_stack(stack: np.ndarray, opt: RobustOptions, denoised: bool, progress: bool) -> np.ndarray:
    if opt.intensity == "linear" or (opt.intensity == "auto" and _is_linear(stack)):
        # Everything works on the log display, as for a device's export. (Placing the sub-pixel
        # step on the linear intensities instead, linearize_db=span, was tried: the retina's
        # weak first boundary then fails the noise test in 23 % of the columns.)
        stack, _span_db = log_compress(stack)
        opt = replace(opt, full_scale=255.0)
    if opt.linearize_db > 0 or opt.linear_step_db > 0:
        # Above full scale the linearisation overflows (exp of a large number) and the option
        # would silently fall back to the log step in every column.
        top = float(np.max(stack)) if stack.size else 0.0
        if top > opt.full_scale * (1.0 + 1e-6):
            which = "linearize_db" if opt.linearize_db > 0 else "linear_step_db"
            raise ValueError(
                f"full_scale: the images reach {top:.6g}, above full_scale = {opt.full_scale:.6g}; {which} needs the display's "
                "full scale (for example 65535 for 16-bit images)"
            )
    if opt.gamma == "auto":
        # One gamma per stack (a property of the export), from up to 8 evenly spaced B-scans.
        idx = np.unique(np.linspace(0, stack.shape[0] - 1, min(8, stack.shape[0])).round().astype(np.int64))
        sm, _, pad = _smooth(stack[idx], opt, denoised)
        opt = replace(opt, gamma=display_gamma([sm[k, pad[k] :] for k in range(len(idx))]))
    prep = _prepare_progress(stack, opt, denoised, progress)
    rows = _refine(prep.grad, _paths(prep.base, opt), prep.noise, opt.min_snr, prep.step_grad)
    if stack.shape[0] > 1 and opt.prior_weight > 0 and opt.prior_bscans > 0:
        # Continuity across B-scans: redo the search pulled towards the neighbours' surfaces.
        prior = _neighbour_median(rows, opt.prior_bscans)
        rows = _refine(prep.grad, _paths(prep.base, opt, prior), prep.noise, opt.min_snr, prep.step_grad)
    window = _echo_rows(opt)
    if window > 0:
        if opt.echo_sigma_rows > 0 and not denoised:
            echo_img = np.stack([gaussian(_linear(fill_padding(im)[0], opt), opt.echo_sigma_rows, opt.refine_sigma_cols) for im in stack])
        else:
            echo_img = prep.fine
        rows = _echo_peak(echo_img, rows, window, opt.echo_drop)
    # A column that is constant in the input (registration padding at the sides, a dead
    # A-scan) has no surface, whatever the smoothing spread into it from its neighbours.
    rows[stack.max(axis=1) <= stack.min(axis=1)] = np.nan
    return rows


def _echo_rows(opt: RobustOptions) -> int:
    """Echo window in rows: ``opt.echo_window``, capped at :data:`ECHO_SPAN_MM` when the row spacing is known."""
    if opt.axial_spacing_mm <= 0 or opt.echo_window <= 0:
        return int(opt.echo_window)
    return int(min(opt.echo_window, max(1, round(ECHO_SPAN_MM / opt.axial_spacing_mm))))


def _echo_peak(fine: np.ndarray, edge: np.ndarray, window: int, drop: float) -> np.ndarray:
    """Moves each edge row to the peak of a thin surface echo just below it, where there is one."""
    b, r, c = fine.shape
    ok = np.isfinite(edge)
    e0 = np.where(ok, np.round(edge), 0).astype(np.int64)
    bi = np.arange(b)[:, None, None]
    ci = np.arange(c)[None, :, None]
    offs = np.arange(0, window + 1)
    win = np.clip(e0[:, :, None] + offs, 0, r - 1)  # (B, C, W+1)
    vals = fine[bi, win, ci]
    k = np.argmax(vals, axis=2)
    pk = np.take_along_axis(win, k[:, :, None], axis=2)[:, :, 0]
    ipk = np.take_along_axis(vals, k[:, :, None], axis=2)[:, :, 0]
    bg = fine[bi[:, :, 0], np.clip(e0 - 3, 0, r - 1), ci[:, :, 0]]
    after_rows = np.clip(pk[:, :, None] + np.arange(1, window + 2), 0, r - 1)
    after = fine[bi, after_rows, ci].min(axis=2)
    interior = (k < window) & (pk > 0) & (pk < r - 1)
    echo = ok & interior & (ipk - after > drop * np.maximum(ipk - bg, 1e-12)) & (ipk > bg)
    # A real echo runs along the surface; a speckle grain just under a plain step does not:
    # keep the columns where most of the 9 neighbouring columns see an echo too.
    from scipy.ndimage import uniform_filter1d

    echo &= uniform_filter1d(echo.astype(np.float32), 9, axis=1, mode="nearest") > 0.5
    bi2 = bi[:, :, 0]
    ci2 = ci[:, :, 0]
    pkc = np.clip(pk, 1, r - 2)
    gm, g0, gp = fine[bi2, pkc - 1, ci2], fine[bi2, pkc, ci2], fine[bi2, pkc + 1, ci2]
    den = gm - 2.0 * g0 + gp
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (gm - gp) / den, 0.0)
    peak = pkc + np.clip(off, -0.5, 0.5)
    return np.where(echo, peak, edge)


def _prepare_progress(stack, opt, denoised, progress):
    if not progress or stack.shape[0] < 2:
        return _prepare(stack, opt, denoised)
    from tqdm import tqdm

    parts = []
    step = 8
    with tqdm(total=stack.shape[0], desc="detecting surface", unit="B-scan", leave=False) as bar:
        for i in range(0, stack.shape[0], step):
            parts.append(_prepare(stack[i : i + step], opt, denoised))
            bar.update(min(step, stack.shape[0] - i))
    return _Prepared(
        np.concatenate([p.grad for p in parts]),
        np.concatenate([p.base for p in parts]),
        np.concatenate([p.noise for p in parts]),
        np.concatenate([p.fine for p in parts]),
    )


def _neighbour_median(rows: np.ndarray, half: int) -> np.ndarray:
    """Per column, the nan-median of the surfaces of the B-scans within +-half (excluding itself)."""
    b = rows.shape[0]
    cols = []
    for d in range(-half, half + 1):
        if d == 0:
            continue
        sh = np.full_like(rows, np.nan)
        if d > 0:
            sh[:-d] = rows[d:]
        else:
            sh[-d:] = rows[:d]
        cols.append(sh)
    st = np.stack(cols)
    ok = np.isfinite(st).sum(axis=0) >= min(2, b - 1)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(st, axis=0)
    return np.where(ok, med, np.nan)


def _argmax_options(options: dict) -> None:
    allowed = {"diameter", "sigma_color", "sigma_space"}
    bad = sorted(set(options) - allowed)
    if bad:
        raise TypeError(f"detect_surface: unknown option {bad[0]!r} for method 'argmax' (known: {', '.join(sorted(allowed))})")


def _argmax_stack(stack: np.ndarray, denoised: bool, options: dict, full_scale: float, progress: bool) -> np.ndarray:
    _argmax_options(options)
    d = int(options.get("diameter", PAPER_DIAMETER))
    sc = float(options.get("sigma_color", PAPER_SIGMA_COLOR))
    ss = float(options.get("sigma_space", PAPER_SIGMA_SPACE))
    out = np.empty((stack.shape[0], stack.shape[2]))
    it = range(stack.shape[0])
    if progress and stack.shape[0] > 1:
        from tqdm import tqdm

        it = tqdm(it, desc="detecting surface (argmax)", unit="B-scan", leave=False)
    for i in it:
        f = stack[i] if denoised else bilateral(stack[i], d, sc, ss, full_scale)
        rows = np.argmax(f, axis=0).astype(np.float64)
        flat = f.max(axis=0) <= f.min(axis=0)
        rows[flat] = np.nan  # a constant column has no brightest pixel
        out[i] = rows
    return out


def detect_surfaces(images, method: str = "robust", *, denoised: bool = False, full_scale: float = 255.0, progress: bool = False, **options) -> np.ndarray:
    """Surface rows for every B-scan of a stack (continuity across B-scans for "robust").

    Parameters
    ----------
    images : array_like, shape (n_bscans, rows, cols)
    method : {"robust", "argmax"}
    denoised : bool
        True if the images are already denoised: "argmax" then skips its bilateral filter and
        "robust" its Gaussian.
    full_scale : float
        Full-scale grey value (255 for 8-bit, 65535 for 16-bit); scales the bilateral filter's
        sigma_color for "argmax".
    progress : bool
        tqdm progress bar.
    **options
        "robust": fields of :class:`RobustOptions`; "argmax": diameter, sigma_color, sigma_space.

    Returns
    -------
    ndarray, shape (n_bscans, cols), float64
        Sub-pixel surface row per column (row 0 = top), NaN where no credible surface.

    Raises
    ------
    ValueError
        Bad shape, empty input, non-numeric or non-finite pixels, a constant input (every pixel
        of every B-scan equal: nothing to detect; one constant B-scan of a stack gets NaN rows),
        unknown method or bad option values.
    TypeError
        Unknown option name.
    """
    return _detect(images, "images", method, denoised, full_scale, progress, options)


def _detect(images, name, method, denoised, full_scale, progress, options) -> np.ndarray:
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    opt = replace(_options(options), full_scale=float(full_scale)) if method == "robust" else _argmax_options(options)
    stack = _as_stack(images, name)
    if method == "argmax":
        return _argmax_stack(stack, denoised, options, full_scale, progress)
    return _robust_stack(stack, opt, denoised, progress).astype(np.float64)


def detect_surface(image, method: str = "robust", *, denoised: bool = False, full_scale: float = 255.0, **options) -> np.ndarray:
    """Surface row of each column of one B-scan.

    Parameters
    ----------
    image : array_like, shape (rows, cols)
        One B-scan, raw (not denoised) unless ``denoised=True``: each method applies its own
        denoising ("argmax": the paper's bilateral filter; "robust": a small Gaussian).
    method : {"robust", "argmax"}
    denoised, full_scale, **options
        As :func:`detect_surfaces`.

    Returns
    -------
    ndarray, shape (cols,), float64
        Sub-pixel row (row 0 = top) of the tissue surface in each column, NaN where no credible
        surface was found.

    Raises
    ------
    ValueError, TypeError
        As :func:`detect_surfaces`.
    """
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError(f"image: expected a 2-D B-scan (rows, cols), got shape {a.shape}")
    return _detect(a[None], "image", method, denoised, full_scale, False, options)[0]
