"""Training tuples (s, d) from measured cavities (spec section 6).

For one reconstructed cavity with a known unit incident vector v_c:

1. **Local surface** around the cavity from the surface points outside the
   cavity ROI: a robust plane (centre p_N = mean of the inliers, unit normal v_N
   pointing up, out of the tissue) by iteratively trimmed least squares
   (points more than 3 robust standard deviations off the plane are dropped,
   up to 10 rounds). With ``surface="quadric"`` a quadratic height field over
   that plane is fitted as well (for curved pre-surfaces).
2. **Depth of cut** of each cavity point p_k: the length of the beam segment
   from p_k back (along -v_c) to the local surface. For the plane this is the
   spec's ``d_k = | [(-v_N).(p_k - p_N) / ((-v_N).(-v_c))] (-v_c) |``; for the
   quadric the ray-surface intersection is a quadratic equation in the length
   and its root nearest to the point is used. As in the spec the absolute value
   is taken for the cavity points (so noise points slightly above the surface get
   a small positive depth); the surrounding points of step 4 keep their sign.
3. **Laser centre** by the top-15 % rule: the cavity points are projected along
   v_c onto the laser incident plane (the plane through p_N perpendicular to
   v_c; any plane perpendicular to v_c gives the same result); the mean m of the
   projections of the ``ceil(0.15 K)`` points with the largest depths lies on
   the beam axis. The returned **p_c is the point where that axis meets the
   local pre-surface** (plane or quadric), i.e. ``m + t v_c`` with t chosen so
   the point lies on the surface. s_k = |P(p_k - p_c)| does not depend on where
   along the axis p_c sits; lifting it to the surface makes p_c a valid
   ablation centre for the planner and for :func:`cavityplan.predict_cavity`.
4. Optionally (``roi_radius``) the tuples are drawn from every reconstructed point
   within that distance of the beam axis (cavity and undisturbed surroundings;
   ``"auto"``: a multiple of the measured crater radius, see :func:`process_cavity`),
   so that the fitted network learns d ~ 0 at the edge of the volumetric ROI; their
   depths are signed (a raised rim is negative, as in the measured field).
5. **s per point** from the core forward kinematics
   (:func:`cavityplan.predict_cavity` returns s for any model), and **660
   points** sampled uniformly at random without replacement (seeded per cavity).

A :class:`CavityDataset` collects the tuples of many cavities (model name and
cavity index kept) and round-trips through CSV.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._files import atomic_path
from ._validate import as_float_array
from .geometry import CURVATURE_SIGNIFICANCE, curvature_is_significant, surface_kind  # noqa: F401 (CURVATURE_SIGNIFICANCE: old import path)
from .kinematics import predict_cavity
from .model import DepthModel

#: Points per cavity in the paper's datasets.
SAMPLES_PER_CAVITY = 660
#: Share of the deepest points whose mean projection gives the laser centre.
TOP_FRACTION = 0.15

# A model is needed to call the core FK for s; its depth output is ignored.
_AXIS_MODEL = DepthModel([0.0], [0.0], [0.0], 0.0, [0.0, 1.0], [0.0, 1.0])


# ------------------------------------------------------------------ local surface


@dataclass(frozen=True)
class LocalSurface:
    """Local pre-ablation surface around a cavity.

    Attributes
    ----------
    point : ndarray (3,)
        p_N, the centre of the inlier surface points (mm).
    normal : ndarray (3,)
        v_N, unit normal, z component >= 0 (out of the tissue).
    quadric : ndarray (6,) or None
        Height above the plane h(u, w) = c0 + c1 u + c2 w + c3 u^2 + c4 u w + c5 w^2
        in the plane's frame (u, w, normal) about ``point``; None for a plane.
    axes : ndarray (2, 3)
        Unit in-plane axes u and w.
    n_inliers : int
        Surface points kept by the robust fit.
    rms : float
        RMS residual of the inliers (mm).
    """

    point: np.ndarray
    normal: np.ndarray
    axes: np.ndarray
    quadric: np.ndarray | None = None
    n_inliers: int = 0
    rms: float = 0.0

    def ray_parameter(self, points, direction) -> np.ndarray:
        """Signed t with ``points - t * direction`` on the surface, shape (K,).

        Positive for points below the surface (the beam must travel back up).
        For the quadric the root of smallest |t| is used; where the ray misses
        the quadric (no real root) the plane's t is used.
        """
        p = np.asarray(points, float) - self.point
        v = np.asarray(direction, float)
        n = self.normal
        pn, vn = p @ n, v @ n
        t_plane = pn / vn
        if self.quadric is None:
            return t_plane
        u, w = self.axes
        pu, pw, vu, vw = p @ u, p @ w, v @ u, v @ w
        c0, c1, c2, c3, c4, c5 = self.quadric
        # g(t) = (pn - t vn) - h(pu - t vu, pw - t vw) = A t^2 + B t + C
        a = -(c3 * vu * vu + c4 * vu * vw + c5 * vw * vw)
        b = -vn + c1 * vu + c2 * vw + 2 * c3 * pu * vu + c4 * (pu * vw + pw * vu) + 2 * c5 * pw * vw
        c = pn - (c0 + c1 * pu + c2 * pw + c3 * pu * pu + c4 * pu * pw + c5 * pw * pw)
        # Roots of A t^2 + B t + C in the cancellation-free form; with A = 0 only r2 is finite.
        disc = b * b - 4 * a * c
        ok = disc >= 0
        qq = -0.5 * (b + np.copysign(np.sqrt(np.where(ok, disc, 0.0)), b))
        with np.errstate(divide="ignore", invalid="ignore"):
            r1 = np.where(a != 0, qq / a, np.inf)
            r2 = np.where(qq != 0, c / qq, np.inf)
        t = np.where(np.abs(r1) < np.abs(r2), r1, r2)
        return np.where(ok & np.isfinite(t), t, t_plane)

    def lift(self, point, direction) -> np.ndarray:
        """The point where the line ``point + t direction`` meets the surface, shape (3,)."""
        p = np.asarray(point, float)[None, :]
        t = self.ray_parameter(p, direction)[0]
        return p[0] - t * np.asarray(direction, float)


def _plane_frame(normal):
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = helper - (helper @ normal) * normal
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    return np.stack([u, w])


def fit_local_surface(surround_points, *, surface: str = "plane", k: float = 3.0, rounds: int = 10) -> LocalSurface:
    """Robust local surface (plane or plane + quadric height) from points around a cavity.

    Parameters
    ----------
    surround_points : array_like, shape (M, 3)
        Pre-surface points outside the cavity ROI (mm).
    surface : {"plane", "quadric", "auto"}
        ``"auto"`` fits the quadric and keeps it only where the surface is measurably
        curved: the RMS gap between the quadric and the least-squares plane of the
        quadric's inliers, sqrt((RSS_plane - RSS_quadric) / N), must exceed
        ``CURVATURE_SIGNIFICANCE`` (2) robust sigmas of the quadric's residuals. On a
        plane the gap is noise fitted by 3 extra terms, ~sigma sqrt(3 / N) (N in the
        thousands), so the spec's plane is returned; a curved phantom whose sag over
        the surround exceeds twice the surface noise gets the quadric.
    k : float
        Points further than k robust sigmas (1.4826 MAD) from the fit are dropped.
    rounds : int
        Maximum trimming rounds.

    Raises
    ------
    ValueError
        Bad shape or non-finite points, an unknown ``surface``, fewer than 3
        points (6 for a quadric), or (nearly) collinear points.
    """
    pts = as_float_array("surround_points", surround_points, ndim=2, shape=(None, 3))
    surface = surface_kind(surface, "surface")
    if surface == "auto":
        if pts.shape[0] < 6:
            return fit_local_surface(pts, surface="plane", k=k, rounds=rounds)
        quad = fit_local_surface(pts, surface="quadric", k=k, rounds=rounds)
        return quad if quadric_is_significant(pts, quad, k=k) else fit_local_surface(pts, surface="plane", k=k, rounds=rounds)
    need = 3 if surface == "plane" else 6
    if pts.shape[0] < need:
        raise ValueError(f"surround_points: need at least {need} points for a {surface} fit, got {pts.shape[0]}")
    mask = np.ones(pts.shape[0], bool)
    for _ in range(rounds):
        centre = pts[mask].mean(axis=0)
        _, sv, vt = np.linalg.svd(pts[mask] - centre, full_matrices=False)
        if sv[1] <= 1e-9 * max(sv[0], 1e-300):
            raise ValueError("surround_points: points are (nearly) collinear; no local plane")
        normal = vt[2] if vt[2][2] >= 0 else -vt[2]
        axes = _plane_frame(normal)
        coef = None
        rel = pts - centre
        if surface == "quadric":
            u, w = rel[mask] @ axes[0], rel[mask] @ axes[1]
            design = np.column_stack([np.ones_like(u), u, w, u * u, u * w, w * w])
            coef, *_ = np.linalg.lstsq(design, rel[mask] @ normal, rcond=None)
            ua, wa = rel @ axes[0], rel @ axes[1]
            resid = rel @ normal - np.column_stack([np.ones_like(ua), ua, wa, ua * ua, ua * wa, wa * wa]) @ coef
        else:
            resid = rel @ normal
        r_in = resid[mask]
        sigma = 1.4826 * np.median(np.abs(r_in - np.median(r_in)))
        new = np.abs(resid - np.median(r_in)) <= max(k * sigma, 1e-12)
        if new.sum() < need or np.array_equal(new, mask):
            break
        mask = new
    rms = float(np.sqrt(np.mean(resid[mask] ** 2)))
    return LocalSurface(point=centre, normal=normal, axes=axes, quadric=coef, n_inliers=int(mask.sum()), rms=rms)


def quadric_is_significant(points, quad: LocalSurface, *, k: float = 3.0) -> bool:
    """Whether a fitted quadric's curvature is measurable above the noise (``surface="auto"``).

    On the quadric's inliers (|residual| <= k robust sigmas) compares the quadric's residual
    sum of squares with that of the least-squares plane of the same points (nested models:
    the difference is the squared gap between the two surfaces); see :func:`fit_local_surface`.
    """
    rel = np.asarray(points, float) - quad.point
    u, w, h = rel @ quad.axes[0], rel @ quad.axes[1], rel @ quad.normal
    one = np.ones_like(u)
    full = np.column_stack([one, u, w, u * u, u * w, w * w])
    r = h - full @ quad.quadric
    med = float(np.median(r))
    sigma = 1.4826 * float(np.median(np.abs(r - med)))
    inl = np.abs(r - med) <= max(k * sigma, 1e-12)
    if inl.sum() < 7:
        return False
    return curvature_is_significant(full[inl], h[inl], sigma)


# ------------------------------------------------------------------ formulas


def _unit(name, v):
    v = as_float_array(name, v, ndim=1, shape=(3,))
    nv = np.linalg.norm(v)
    if nv < 1e-12:
        raise ValueError(f"{name}: (near-)zero vector")
    return v / nv


def top_fraction_center(points, depths, direction, plane_point, *, fraction: float = TOP_FRACTION) -> np.ndarray:
    """Mean of the projections of the ``ceil(fraction K)`` deepest points, shape (3,).

    The projection is along ``direction`` onto the plane through ``plane_point``
    perpendicular to it (the laser incident plane). Ties in depth are broken by
    point order (stable sort).

    Raises
    ------
    ValueError
        Mismatched lengths, no points, or ``fraction`` outside (0, 1].
    """
    p = as_float_array("points", points, ndim=2, shape=(None, 3))
    dep = as_float_array("depths", depths, ndim=1, shape=(p.shape[0],))
    v = _unit("direction", direction)
    o = as_float_array("plane_point", plane_point, ndim=1, shape=(3,))
    if p.shape[0] == 0:
        raise ValueError("points: empty cavity ROI (0 points)")
    if not (0.0 < fraction <= 1.0):
        raise ValueError(f"fraction: expected a value in (0, 1], got {fraction!r}")
    n_top = max(1, math.ceil(fraction * p.shape[0] - 1e-9))
    top = np.argsort(-dep, kind="stable")[:n_top]
    proj = p[top] - ((p[top] - o) @ v)[:, None] * v[None, :]
    return proj.mean(axis=0)


# ------------------------------------------------------------------ tuple radius

#: Fallback and floor of the automatic tuple radius (mm): the paper's volumetric ROI.
ROI_RADIUS_FLOOR = 1.0
#: Automatic tuple radius = this multiple of the measured crater radius.
ROI_RADIUS_FACTOR = 1.5
#: Radial bin width (mm) of the depth profile that locates the crater's end.
_PROFILE_BIN = 0.05
#: Fewest points a profile bin needs to count.
_PROFILE_MIN_POINTS = 5


def field_radius(s, points, center, direction, *, sectors: int = 64) -> float:
    """Radius (mm) of the largest disk about the beam axis that the scan covers.

    The points are split into ``sectors`` angular sectors about the axis (on the laser
    plane); the scanned field reaches ``max s`` in each, which for a convex field is at
    most ``1 / cos(pi / sectors)`` beyond the field's edge across the sector; the covered
    disk is the smallest reach times ``cos(pi / sectors)`` (0 if a sector is empty).
    """
    v = np.asarray(direction, float)
    u, w = _plane_frame(v)
    q = np.asarray(points, float) - np.asarray(center, float)
    ang = np.arctan2(q @ w, q @ u)
    k = np.minimum(((ang + np.pi) / (2 * np.pi) * sectors).astype(int), sectors - 1)
    reach = np.zeros(sectors)
    np.maximum.at(reach, k, np.asarray(s, float))
    return float(reach.min() * math.cos(math.pi / sectors))


def crater_radius(s, depth, noise: float) -> float | None:
    """Distance (mm) from the beam axis where the crater's radial depth profile falls into the noise.

    The signed depths of all points are binned in s (0.05 mm bins, >= 5 points each);
    the crater ends at the outer edge of the last bin, going out from the axis, whose
    median depth is above ``max(3 noise, 0.02 d_max)`` before the first bin that is not
    (bins too sparse to count are skipped). None when the profile cannot say: no point,
    no bin above the threshold, or no bin below it inside the points' reach.
    """
    s = np.asarray(s, float)
    d = np.asarray(depth, float)
    if s.size == 0:
        return None
    nb = int(math.ceil(s.max() / _PROFILE_BIN)) + 1
    k = np.minimum((s / _PROFILE_BIN).astype(int), nb - 1)
    order = np.argsort(k, kind="stable")
    ks, ds = k[order], d[order]
    edges = np.searchsorted(ks, np.arange(nb + 1))
    med = np.full(nb, np.nan)
    for b in range(nb):
        if edges[b + 1] - edges[b] >= _PROFILE_MIN_POINTS:
            med[b] = np.median(ds[edges[b] : edges[b + 1]])
    good = np.isfinite(med)
    if not good.any():
        return None
    thr = max(3.0 * noise, 0.02 * float(np.nanmax(med)))
    above = good & (med > thr)
    if not above.any():
        return None
    first = int(np.argmax(above))
    below = np.flatnonzero(good & ~above & (np.arange(nb) > first))
    if below.size == 0:
        return None
    last_above = np.flatnonzero(above[: below[0]])[-1]
    return float((last_above + 1) * _PROFILE_BIN)


# ------------------------------------------------------------------ one cavity


@dataclass(frozen=True)
class ProcessedCavity:
    """Section-6 processing of one cavity (all lengths mm).

    Attributes
    ----------
    surface : LocalSurface
        p_N (``surface.point``), v_N (``surface.normal``).
    direction : ndarray (3,)
        Unit incident vector v_c.
    center : ndarray (3,)
        Estimated laser centre p_c on the local pre-surface (see the module docstring).
    points : ndarray (K, 3)
        The points the tuples are drawn from: the cavity points, or with
        ``roi_radius`` every point within that distance of the beam axis.
    depth, s : ndarray (K,)
        Depth of cut and distance to the beam axis of each of those points.
    sample : ndarray (n,)
        Indices of the sampled points (sorted).
    """

    surface: LocalSurface
    direction: np.ndarray
    center: np.ndarray
    points: np.ndarray
    depth: np.ndarray
    s: np.ndarray
    sample: np.ndarray
    #: The tuple radius used (mm; None without ``roi_radius``): ``"auto"`` resolved.
    roi_radius: float | None = None

    @property
    def s_sample(self) -> np.ndarray:
        return self.s[self.sample]

    @property
    def d_sample(self) -> np.ndarray:
        return self.depth[self.sample]


def process_cavity(
    cavity_points,
    surround_points,
    incident_vector,
    *,
    n_samples: int = SAMPLES_PER_CAVITY,
    seed=0,
    surface: str = "plane",
    top_fraction: float = TOP_FRACTION,
    center=None,
    roi_radius: float | str | None = None,
    signed: bool = True,
) -> ProcessedCavity:
    """Runs spec section 6 on one cavity.

    Parameters
    ----------
    cavity_points : array_like (K, 3)
        Reconstructed points inside the cavity ROI (mm).
    surround_points : array_like (M, 3)
        Pre-surface points outside the ROI, for the local surface.
    incident_vector : array_like (3,)
        Beam direction v_c into the tissue (normalised here).
    n_samples : int
        Points sampled uniformly at random without replacement (660 in the paper).
    seed : int or sequence of int
        Seeds the sampling (pass e.g. ``(seed, cavity_index)`` for per-cavity streams).
    surface : {"plane", "quadric", "auto"}
        Local surface model for the depths (plane = the spec; ``"auto"``: the quadric
        only where the surround is measurably curved, see :func:`fit_local_surface`).
    top_fraction : float
        Share of the deepest points that locate the laser centre.
    center : array_like (3,), optional
        A known laser centre; skips the top-15 % estimate (it is still lifted to the surface).
    roi_radius : float or "auto", optional
        When given, the tuples come from every point (cavity and surroundings) within
        this distance (mm) of the beam axis through the estimated centre, not from the
        segmented cavity alone: the network then also sees the undisturbed surface
        (d ~ 0) at the edge of the volumetric ROI instead of extrapolating there. The
        centre is still estimated from the cavity points only.

        ``"auto"``: ``max(1 mm, min(1.5 r_c, r_field))``, where r_c is the measured crater
        radius (:func:`crater_radius`: where the radial median depth profile of all points
        falls to 3 x the local surface's RMS residual, or 2 % of the deepest bin) and
        r_field the largest disk about the axis the scan covers (:func:`field_radius`);
        1 mm when r_c cannot be measured. Why: a fixed 1 mm truncates craters wider
        than 2 mm (the ``deep`` family reaches 2.5 mm), so the fit never sees where
        they end and extrapolates the tail; the tuples must reach past the crater's
        edge into undisturbed surface. The factor 1.5 leaves a band of d ~ 0 half a
        crater radius wide beyond the measured edge, which is also where a smooth
        tail sinks below the noise (the measured r_c underestimates the true end).
        The 1 mm floor keeps the paper's volumetric ROI (Table I scores inside it),
        so cavities no wider than ~1.3 mm get exactly the fixed-1 mm tuples; the
        field cap keeps the disk inside the scan (beyond it points are missing in
        some directions, which would bias the sample towards one side).
    signed : bool
        With ``roi_radius``: keep the sign of the depth of cut of the surrounding points
        (negative on a raised recast rim or berm, as in the measured field that Table I
        scores against, where :func:`cavityplan.volume_metrics` counts it as 0). The spec's
        ``|.|`` (``signed=False``) mirrors a rim below the surface and teaches the network
        a cut that is not there (measured on the ``berm`` family: +0.02-0.03 mm at
        s = 0.6-1 mm, 20-27 % over-cut). Cavity points lie below the surface, so for them
        both are the same; without ``roi_radius`` the spec's ``|.|`` is used.

    Raises
    ------
    ValueError
        An empty cavity ROI, fewer cavity points (with ``roi_radius``: points within
        it) than ``n_samples``, bad
        shapes or non-finite values, a beam pointing out of the tissue or
        parallel to the local surface.
    """
    pts = as_float_array("cavity_points", cavity_points, ndim=2, shape=(None, 3))
    if pts.shape[0] == 0:
        raise ValueError("cavity_points: empty cavity ROI (0 points)")
    if not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples: expected an integer >= 1, got {n_samples!r}")
    if roi_radius is None and pts.shape[0] < n_samples:
        raise ValueError(f"cavity_points: too few points to sample {n_samples}: got {pts.shape[0]}")
    v = _unit("incident_vector", incident_vector)
    surf = fit_local_surface(surround_points, surface=surface)
    vn = v @ surf.normal
    if vn > -1e-6:
        raise ValueError(
            f"incident_vector: must point into the tissue (against the surface normal {surf.normal.round(4).tolist()}), "
            f"got {v.round(4).tolist()}"
        )
    t = surf.ray_parameter(pts, v)
    depth = np.abs(t)
    if center is None:
        m = top_fraction_center(pts, depth, v, surf.point, fraction=top_fraction)
    else:
        m = as_float_array("center", center, ndim=1, shape=(3,))
    p_c = surf.lift(m, v)
    s = predict_cavity(pts, p_c, v, _AXIS_MODEL).s
    if roi_radius is not None:
        sur = as_float_array("surround_points", surround_points, ndim=2, shape=(None, 3))
        s_sur = predict_cavity(sur, p_c, v, _AXIS_MODEL).s
        if isinstance(roi_radius, str):
            if roi_radius != "auto":
                raise ValueError(f"roi_radius: expected a value > 0 mm or 'auto', got {roi_radius!r}")
            roi_radius = auto_roi_radius(pts, sur, s, s_sur, surf, p_c, v)
        elif not (isinstance(roi_radius, (int, float, np.integer, np.floating)) and np.isfinite(roi_radius) and roi_radius > 0):
            raise ValueError(f"roi_radius: expected a value > 0 mm or 'auto', got {roi_radius!r}")
        roi_radius = float(roi_radius)
        keep_c, keep_s = s <= roi_radius, s_sur <= roi_radius
        pts = np.concatenate([pts[keep_c], sur[keep_s]])
        s = np.concatenate([s[keep_c], s_sur[keep_s]])
        t_roi = surf.ray_parameter(pts, v)
        depth = t_roi if signed else np.abs(t_roi)
        if pts.shape[0] < n_samples:
            raise ValueError(f"roi_radius: only {pts.shape[0]} points within {roi_radius} mm of the beam axis; need {n_samples}")
    rng = np.random.default_rng(seed)
    sample = np.sort(rng.choice(pts.shape[0], size=n_samples, replace=False))
    return ProcessedCavity(surface=surf, direction=v, center=p_c, points=pts, depth=depth, s=s, sample=sample, roi_radius=roi_radius)


def auto_roi_radius(cavity_points, surround_points, s_cavity, s_surround, surface: LocalSurface, center, direction) -> float:
    """The ``roi_radius="auto"`` rule of :func:`process_cavity` (mm; see there for why).

    ``max(ROI_RADIUS_FLOOR, min(ROI_RADIUS_FACTOR * r_c, r_field))`` with r_c from
    :func:`crater_radius` on the signed depths of all points (noise: the local surface's
    RMS residual) and r_field from :func:`field_radius`; ``ROI_RADIUS_FLOOR`` (1 mm)
    when r_c cannot be measured.
    """
    pts = np.concatenate([cavity_points, surround_points])
    s = np.concatenate([s_cavity, s_surround])
    r_c = crater_radius(s, surface.ray_parameter(pts, direction), surface.rms)
    if r_c is None:
        return ROI_RADIUS_FLOOR
    r_field = field_radius(s, pts, center, direction)
    return float(max(ROI_RADIUS_FLOOR, min(ROI_RADIUS_FACTOR * r_c, r_field)))


# ------------------------------------------------------------------ dataset of tuples


@dataclass
class CavityDataset:
    """(s, d) tuples of many cavities, one row per tuple.

    Attributes
    ----------
    model : ndarray of str (N,)
        Phantom-energy model of the row's cavity.
    index : ndarray of int (N,)
        Cavity index within its model (1..6 in the paper).
    s, d : ndarray (N,)
        Distance to the laser centre and depth of cut (mm).
    cavities : dict
        Optional per-cavity metadata keyed by ``(model, index)``
        (centre, incident vector, local plane); not saved in the CSV.
    """

    model: np.ndarray
    index: np.ndarray
    s: np.ndarray
    d: np.ndarray
    cavities: dict = field(default_factory=dict)

    COLUMNS = ("model", "index", "s_mm", "d_mm")

    def __post_init__(self):
        self.model = np.asarray(self.model, dtype=str)
        self.index = np.asarray(self.index, dtype=int)
        self.s = as_float_array("s", self.s, ndim=1)
        self.d = as_float_array("d", self.d, ndim=1)
        n = self.s.shape[0]
        for name in ("model", "index", "d"):
            a = getattr(self, name)
            if a.shape != (n,):
                raise ValueError(f"{name}: expected ({n},) to match s, got {a.shape}")

    def __len__(self) -> int:
        return int(self.s.shape[0])

    @classmethod
    def empty(cls) -> CavityDataset:
        return cls(np.array([], str), np.array([], int), np.array([]), np.array([]))

    def add(self, model: str, index: int, processed: ProcessedCavity) -> None:
        """Appends the sampled tuples of one processed cavity."""
        if (model, int(index)) in self.cavities:
            raise ValueError(f"cavity {model!r} #{index}: already in the dataset")
        n = processed.sample.size
        self.model = np.concatenate([self.model, np.full(n, model)])
        self.index = np.concatenate([self.index, np.full(n, int(index))])
        self.s = np.concatenate([self.s, processed.s_sample])
        self.d = np.concatenate([self.d, processed.d_sample])
        self.cavities[(model, int(index))] = {
            "center_mm": processed.center.tolist(),
            "incident_vector": processed.direction.tolist(),
            "plane_point_mm": processed.surface.point.tolist(),
            "plane_normal": processed.surface.normal.tolist(),
        }

    @property
    def setting(self) -> np.ndarray:
        """The laser setting of each tuple: the ``model`` column (the CSV's spec'd name)."""
        return self.model

    @property
    def settings(self) -> list[str]:
        """Laser settings in order of first appearance (the same as :attr:`models`)."""
        return self.models

    @property
    def models(self) -> list[str]:
        """Setting names (the ``model`` column) in order of first appearance."""
        _, first = np.unique(self.model, return_index=True)
        return [str(self.model[i]) for i in sorted(first)]

    def indices(self, model: str) -> list[int]:
        return sorted({int(i) for i in self.index[self.model == model]})

    def select(self, model: str, indices) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, d, index) of the tuples of ``model`` whose cavity index is in ``indices``.

        Raises
        ------
        ValueError
            ``model`` is unknown or any requested cavity is missing.
        """
        if model not in set(self.model.tolist()):
            raise ValueError(f"model: {model!r} not in the dataset (has {self.models})")
        have = self.indices(model)
        missing = sorted(set(int(i) for i in indices) - set(have))
        if missing:
            raise ValueError(f"model {model!r}: missing cavities {missing} (has {have})")
        m = (self.model == model) & np.isin(self.index, list(indices))
        return self.s[m], self.d[m], self.index[m]

    def split(self, model: str, train=(1, 3, 5), test=(2, 4, 6)):
        """The paper's split: ``((s, d, index) train, (s, d, index) test)``.

        Raises
        ------
        ValueError
            Fewer than two training cavities requested, overlapping sets, or missing cavities.
        """
        train, test = tuple(int(i) for i in train), tuple(int(i) for i in test)
        if len(set(train)) < 2:
            raise ValueError(f"train: a model needs at least two training cavities, got {list(train)}")
        if set(train) & set(test):
            raise ValueError(f"train/test: cavities {sorted(set(train) & set(test))} are in both")
        return self.select(model, train), self.select(model, test)

    def save_csv(self, path, *, overwrite: bool = False) -> Path:
        """Writes ``model,index,s_mm,d_mm`` rows (floats round-trip exactly).

        Raises ``FileExistsError`` if ``path`` exists and ``overwrite`` is False.
        """
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path}: exists; pass overwrite=True to replace it")
        with atomic_path(path, overwrite=overwrite) as tmp, open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(self.COLUMNS)
            for row in zip(self.model, self.index, self.s, self.d):
                w.writerow([row[0], int(row[1]), repr(float(row[2])), repr(float(row[3]))])
        return path

    @classmethod
    def load_csv(cls, path) -> CavityDataset:
        """Reads a file written by :meth:`save_csv`; errors name the file, line and field."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such dataset file")
        model, index, s, d = [], [], [], []
        with open(path, newline="") as fh:
            r = csv.reader(fh)
            header = next(r, None)
            if header is None or tuple(header) != cls.COLUMNS:
                raise ValueError(f"{path}: header must be {','.join(cls.COLUMNS)}, got {header}")
            for line, row in enumerate(r, start=2):
                if len(row) != 4:
                    raise ValueError(f"{path}:{line}: expected 4 fields, got {len(row)}")
                try:
                    model.append(row[0])
                    index.append(int(row[1]))
                    s.append(float(row[2]))
                    d.append(float(row[3]))
                except ValueError as exc:
                    raise ValueError(f"{path}:{line}: {exc}") from None
                if not (math.isfinite(s[-1]) and math.isfinite(d[-1])):
                    raise ValueError(f"{path}:{line}: non-finite s_mm or d_mm")
        return cls(np.array(model, str), np.array(index, int), np.array(s, float), np.array(d, float))

    def extend(self, other: CavityDataset) -> None:
        """Appends the tuples and cavity metadata of ``other``.

        Raises
        ------
        ValueError
            A cavity of ``other`` is already in this dataset.
        """
        both = sorted(set(self.cavities) & set(other.cavities))
        if both:
            raise ValueError(f"cavity {both[0][0]!r} #{both[0][1]}: already in the dataset")
        self.model = np.concatenate([self.model, other.model])
        self.index = np.concatenate([self.index, other.index])
        self.s = np.concatenate([self.s, other.s])
        self.d = np.concatenate([self.d, other.d])
        self.cavities.update(other.cavities)

    def incidence(self, setting: str, idx) -> np.ndarray | None:
        """cos theta = -v_c . v_N of each tuple's cavity (``idx``: the tuples' cavity indices), or None
        when any of those cavities lacks its incident vector or local plane normal in :attr:`cavities`."""
        idx = np.asarray(idx)
        out = np.empty(idx.shape[0])
        for i in np.unique(idx):
            meta = self.cavities.get((setting, int(i)))
            if not meta or "plane_normal" not in meta or "incident_vector" not in meta:
                return None
            v = np.asarray(meta["incident_vector"], float)
            n = np.asarray(meta["plane_normal"], float)
            out[idx == i] = -float(v @ n) / (np.linalg.norm(v) * np.linalg.norm(n))
        return out

    #: ``format`` of the per-cavity metadata file beside a tuples CSV (:meth:`save_cavities`).
    CAVITIES_FORMAT = "cavityplan-tuple-cavities"

    def save_cavities(self, path, *, overwrite: bool = False) -> Path:
        """Writes :attr:`cavities` (estimated centre, incident vector, local plane of each cavity) as JSON.

        The CSV holds the tuples only; this file keeps what the slope term's fit needs (each
        cavity's incidence). Raises ``FileExistsError`` if ``path`` exists and not ``overwrite``.
        """
        import json

        from ._files import atomic_write

        rows = [{"setting": k[0], "index": int(k[1]), **v} for k, v in self.cavities.items()]
        return atomic_write(Path(path), json.dumps({"format": self.CAVITIES_FORMAT, "version": 1, "cavities": rows}, indent=1) + "\n", overwrite=overwrite)

    def load_cavities(self, path) -> None:
        """Reads a file written by :meth:`save_cavities` into :attr:`cavities`; errors name the file and field."""
        from ._files import read_json

        d = read_json(path, what="tuple-cavities file")
        if not isinstance(d, dict) or d.get("format") != self.CAVITIES_FORMAT:
            raise ValueError(f"{path}: field 'format' must be {self.CAVITIES_FORMAT!r}")
        rows = d.get("cavities")
        if not isinstance(rows, list):
            raise ValueError(f"{path}: field 'cavities' must be a list")
        for i, r in enumerate(rows):
            if not isinstance(r, dict) or not isinstance(r.get("setting"), str) or isinstance(r.get("index"), bool) or not isinstance(r.get("index"), int):
                raise ValueError(f"{path}: cavities[{i}]: needs 'setting' (a string) and 'index' (an integer)")
            meta = {}
            for key in ("center_mm", "incident_vector", "plane_point_mm", "plane_normal"):
                v = r.get(key)
                if v is None:
                    continue
                if not (isinstance(v, list) and len(v) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)):
                    raise ValueError(f"{path}: cavities[{i}].{key}: expected 3 finite numbers")
                meta[key] = [float(c) for c in v]
            self.cavities[(r["setting"], r["index"])] = meta


# ------------------------------------------------------------------ a whole dataset


@dataclass
class CavityRecord:
    """One cavity of a dataset after reconstruction and section-6 processing (or the error that stopped it).

    ``setting`` is the cavity's laser setting (the phantom-energy group, the ``model`` key of
    ``dataset.json``); ``record.model`` still reads it (old name).
    """

    setting: str
    index: int
    path: Path
    incident_vector: np.ndarray | None = None
    processed: ProcessedCavity | None = None
    #: All reconstructed surface points (cavity and surroundings), for the measured field.
    points: np.ndarray | None = None
    error: str | None = None
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def model(self) -> str:
        """The setting's name (the field's old name)."""
        return self.setting


def process_dataset(
    data,
    *,
    seed: int = 0,
    method: str = "robust",
    surface: str = "auto",
    roi_radius: float | str | None = 1.0,
    progress: bool = True,
    reconstruct_options=None,
    on_reconstruction=None,
) -> tuple[CavityDataset, list[CavityRecord]]:
    """Reconstructs and processes every cavity of a dataset (a ``dataset.json`` folder) into tuples.

    The "scans -> tuples" stage for a whole dataset: each cavity's scan is reconstructed
    (:func:`cavityplan.oct.reconstruct`) and processed (:func:`process_cavity`) with the
    incident vector its ``scan.json`` records. A cavity that cannot be reconstructed or
    processed is kept as a record with ``error`` set (and no tuples); callers decide whether
    that is fatal.

    Parameters
    ----------
    data : str or Path
        Dataset folder (or its ``dataset.json``).
    seed : int
        Sampling seed; cavity (setting m, index i) samples with the stream (seed, m's position, i).
    method : str
        Surface detector passed to :func:`cavityplan.oct.reconstruct`.
    surface : {"auto", "plane", "quadric"}
        Pre-surface model (:mod:`cavityplan.geometry`) of the depths and, unless
        ``reconstruct_options`` names one, of the OCT segmentation. ``"auto"`` (default) is the
        spec's plane except where the surround is measurably curved.
    roi_radius : float, "auto" or None
        Tuples from every point within this distance (mm) of the beam axis. Default 1 mm,
        the radius of the volumetric ROI that Table I scores (spec section 7): wider tuples
        make an H = 1 fit bend to the crater's tail and cost 0.4-0.8 dice points inside it.
        ``"auto"``: 1.5 x the measured crater radius, at least 1 mm, at most the scanned
        field (:func:`process_cavity`): 2-5x closer to the truth over the
        whole crater, for predictions beyond 1 mm. None = the segmented cavity points only.
    progress : bool
        A tqdm bar over the cavities.
    reconstruct_options : dict, optional
        Further keyword arguments of :func:`cavityplan.oct.reconstruct`.
    on_reconstruction : callable, optional
        Called as ``on_reconstruction(record, reconstruction, scan)`` after each successful
        reconstruction (before the processing), e.g. to keep more of it in ``record.extra``.

    Returns
    -------
    dataset : CavityDataset
        The sampled tuples of every processed cavity.
    records : list of CavityRecord
        One per cavity of the manifest, in its order.

    Raises
    ------
    FileNotFoundError, ValueError
        The dataset manifest is missing or malformed (from :func:`cavityplan.oct.read_dataset`),
        or a bad ``surface``.
    """
    import time

    from tqdm import tqdm

    from .oct import read_dataset, read_scan, reconstruct

    surface = surface_kind(surface, "surface")
    opts = dict(reconstruct_options or {})
    opts.setdefault("pre_surface", surface)
    manifest = read_dataset(data)
    settings = list(dict.fromkeys(c.model for c in manifest.cavities))
    ds = CavityDataset.empty()
    records = []
    for c in tqdm(manifest.cavities, desc="reconstructing cavities", unit="cavity", disable=not progress):
        t0 = time.perf_counter()
        rec = CavityRecord(setting=c.model, index=int(c.index), path=Path(c.path))
        try:
            scan = read_scan(c.path)
            v = scan.meta.incident_vector
            if v is None:
                raise ValueError(f"{c.path}/scan.json: laser.incident_vector is missing; the fit needs the known beam direction")
            rec.incident_vector = np.asarray(v, float)
            r = reconstruct(scan, method, **opts)
            rec.points = r.points
            rec.extra["reconstruction"] = {k: v for k, v in r.summary().items() if k in ("cavity_cells", "cavity_max_depth_mm", "detected_fraction")}
            if on_reconstruction is not None:
                on_reconstruction(rec, r, scan)
            rec.processed = process_cavity(
                r.cavity_points, r.surround_points, rec.incident_vector, seed=(seed, settings.index(c.model), int(c.index)),
                surface=surface,
                roi_radius=roi_radius,
            )  # fmt: skip
            ds.add(c.model, int(c.index), rec.processed)
        except (ValueError, FileNotFoundError, OSError) as exc:
            rec.error = f"{type(exc).__name__}: {exc}"
        rec.seconds = time.perf_counter() - t0
        records.append(rec)
    return ds, records
