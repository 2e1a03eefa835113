"""Volumetric cavity metrics on the laser incident plane (spec section 7).

A predicted and a measured cavity are compared as depth-of-cut fields D(u, w) (mm) on
the laser incident plane, over a disk ROI of radius ``roi_radius`` (1.0 mm in the paper)
centred on the beam axis, (u, w) = (0, 0)::

    V_pred = int D_pred+          V_truth = int D_truth+          V_overlap = int min(D_pred+, D_truth+)
    undercut = int (D_truth+ - D_pred+)+ / V_truth
    overcut  = int (D_pred+ - D_truth+)+ / V_truth
    dice     = 2 V_overlap / (V_pred + V_truth)           (the paper's "3D-cavity-IoU")
    jaccard  = V_overlap / (V_pred + V_truth - V_overlap)  (the usual IoU)

where ``x+ = max(x, 0)``. **Negative depths are clamped to 0 in both fields**: a point
above the pre-ablation plane (a recast rim, scan noise, or a network extrapolating below
0) removes no material, so it counts as depth 0 for the predicted and the measured cavity
alike. The fields themselves keep their signed values (see :meth:`GridDepth.__call__`).

Fields are evaluated and integrated in the Rust core with the GIL released: adaptive
Gauss-Kronrod quadrature that splits each line at the kinks of the integrands (where a
field crosses 0 or the two fields cross), exact in structure for two radial fields
centred on the beam axis (1-D in r) and iterated over the disk otherwise.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, fields

import numpy as np

from . import _core
from ._validate import as_float_array
from .model import DepthModel

__all__ = [
    "DEFAULT_GRID_TOL",
    "DEFAULT_TOL",
    "GridDepth",
    "LaserPlane",
    "RadialDepth",
    "VolumeMetrics",
    "depth_of_cut",
    "laser_plane",
    "measured_depth_field",
    "volume_metrics",
]

#: Default relative tolerance of :func:`volume_metrics` (relative to max(V_pred, V_truth))
#: for radial fields: cheap there (about 100 nodes on the beam axis).
DEFAULT_TOL = 1e-10
#: Default when a field is a grid: its own interpolation error (O(step^2)) is far larger,
#: and a measured grid's noise around 0 outside the cavity makes a maze of kinks to
#: resolve (0.02 mm noisy grid vs a network: 1.7 M nodes at 1e-6 with an actual error of
#: 1.2e-8, 14 M nodes at 1e-8).
DEFAULT_GRID_TOL = 1e-6


class LaserPlane:
    """The laser incident plane through the ablation centre p_c, normal to the beam v_c.

    Basis: ``u`` and ``w`` are the world x and y axes carried by the smallest rotation
    that takes (0, 0, -1) to the unit beam direction v, so that (u, w, -v) is a
    right-handed orthonormal frame (``u x w = -v``, the normal pointing back to the
    laser) and a vertical beam (0, 0, -1) gives (u, w) = (x, y). The basis varies
    smoothly with v except at v = (0, 0, +1) (a beam pointing out of the tissue), where
    u = x and w = -y.

    Plane coordinates of a world point p are ``(u . (p - p_c), w . (p - p_c))``, the
    orthogonal projection along the beam: the beam axis through p_c, and so the laser
    origin p_o = p_c - L v_c, maps to (0, 0), the centre of the metrics' ROI disk. The
    plane coordinates of a point are unchanged by moving it along the beam.

    Attributes
    ----------
    center : ndarray (3,)
        p_c (mm).
    direction : ndarray (3,)
        Unit beam direction v_c / |v_c|.
    u, w : ndarray (3,)
        Unit basis vectors of the plane.
    """

    def __init__(self, center, direction):
        c = as_float_array("center", center, ndim=1, shape=(3,))
        v = as_float_array("direction", direction, ndim=1, shape=(3,))
        self._plane = _core.LaserPlane(c, v)
        self.center = self._plane.center
        self.direction = self._plane.direction
        self.u = self._plane.u
        self.w = self._plane.w
        for a in (self.center, self.direction, self.u, self.w):
            a.flags.writeable = False

    def to_plane(self, points) -> np.ndarray:
        """Plane coordinates (N, 2) of world points (N, 3), mm.

        Raises ``ValueError`` on a wrong shape or non-finite values.
        """
        p = as_float_array("points", points, ndim=2, shape=(None, 3))
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        return self._plane.to_plane(p)

    def to_world(self, uw, along: float = 0.0) -> np.ndarray:
        """World points (N, 3) = p_c + a u + b w + along v of plane coordinates uw (N, 2), mm."""
        q = as_float_array("uw", uw, ndim=2, shape=(None, 2))
        along = float(as_float_array("along", along, ndim=0))
        return self._plane.to_world(q, along)

    def __repr__(self) -> str:
        return f"LaserPlane(center={self.center.tolist()}, direction={self.direction.tolist()})"


def laser_plane(center, direction) -> LaserPlane:
    """The laser incident plane of configuration (p_c = ``center``, v_c = ``direction``); see :class:`LaserPlane`.

    Raises ``ValueError`` on wrong shapes, NaN/inf or a (near-)zero direction.
    """
    return LaserPlane(center, direction)


def _offset(offset) -> np.ndarray:
    return as_float_array("offset", offset, ndim=1, shape=(2,))


class _Field:
    _field: _core.DepthField

    def __call__(self, uw) -> np.ndarray:
        """Signed (unclamped) depth D at plane points uw (N, 2) -> (N,), mm."""
        q = as_float_array("uw", uw, ndim=2, shape=(None, 2))
        return self._field.evaluate(q)


class RadialDepth(_Field):
    """Radial depth field D(u, w) = scale * f(|(u, w) - offset|) of a depth model f.

    Parameters
    ----------
    model : DepthModel
        The depth model (a predicted cavity); evaluated by the core network.
    offset : array_like (2,)
        Centre of the cavity on the laser plane (mm); (0, 0) is the beam axis.
    scale : float
        Non-negative factor on the depth (1 by default).

    Raises
    ------
    TypeError
        ``model`` is not a DepthModel.
    ValueError
        Bad ``offset`` or ``scale``.

    See also :meth:`cone` and :meth:`paraboloid` for closed-form profiles.
    """

    def __init__(self, model, offset=(0.0, 0.0), *, scale: float = 1.0):
        if not isinstance(model, DepthModel):
            raise TypeError(f"model: expected a cavityplan.DepthModel, got {type(model).__name__}")
        self.model = model
        self.offset = _offset(offset)
        self.scale = float(scale)
        self.profile = "model"
        self._field = _core.DepthField.radial_net(model._net, self.offset, self.scale)

    @classmethod
    def _closed(cls, kind, depth, radius, offset, scale):
        self = cls.__new__(cls)
        self.model = None
        self.offset = _offset(offset)
        self.scale = float(scale)
        self.profile = kind
        make = _core.DepthField.cone if kind == "cone" else _core.DepthField.paraboloid
        self._field = make(float(depth), float(radius), self.offset, self.scale)
        self.depth, self.radius = float(depth), float(radius)
        return self

    @classmethod
    def cone(cls, depth: float, radius: float, offset=(0.0, 0.0), *, scale: float = 1.0) -> RadialDepth:
        """Cone D = scale * depth * (1 - r / radius) for r < radius, 0 beyond (mm).

        Raises ``ValueError`` when depth < 0, radius <= 0 or a value is not finite.
        """
        return cls._closed("cone", depth, radius, offset, scale)

    @classmethod
    def paraboloid(cls, depth: float, radius: float, offset=(0.0, 0.0), *, scale: float = 1.0) -> RadialDepth:
        """Paraboloid D = scale * depth * (1 - (r / radius)^2) for r < radius, 0 beyond (mm)."""
        return cls._closed("paraboloid", depth, radius, offset, scale)

    def __repr__(self) -> str:
        return f"RadialDepth(profile={self.profile!r}, offset={self.offset.tolist()}, scale={self.scale})"


class GridDepth(_Field):
    """Gridded depth field: bilinear interpolation of a regular grid, 0 outside it.

    ``values[i, j]`` is the depth (mm) at (u, w) = (origin[0] + j * step, origin[1] + i * step):
    rows run along w, columns along u.

    Parameters
    ----------
    values : array_like (rows, cols)
        Signed depths of cut (mm), rows >= 2 and cols >= 2, all finite.
    origin : array_like (2,)
        (u, w) of ``values[0, 0]`` (mm).
    step : float
        Grid spacing (mm), > 0.

    Raises
    ------
    ValueError
        Fewer than 2 x 2 nodes, NaN/inf in ``values``, bad ``origin`` or ``step``.
    """

    def __init__(self, values, origin, step: float):
        v = as_float_array("values", values)  # names the argument for strings / objects too
        if v.ndim != 2:
            raise ValueError(f"values: expected a 2-D (rows, cols) array, got shape {v.shape}")
        if v.shape[0] < 2 or v.shape[1] < 2:
            raise ValueError(f"values: grid needs at least 2 x 2 nodes for bilinear interpolation, got {v.shape}")
        o = as_float_array("origin", origin, ndim=1, shape=(2,))
        step = float(as_float_array("step", step, ndim=0))
        if step <= 0:
            raise ValueError(f"step: must be > 0 mm, got {step}")
        self._field = _core.DepthField.grid(np.ascontiguousarray(v), o, step)
        self.values, self.origin, self.step = v, o, step
        for a in (self.values, self.origin):
            a.flags.writeable = False

    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape

    @property
    def u(self) -> np.ndarray:
        """u coordinate of each column (cols,), mm."""
        return self.origin[0] + self.step * np.arange(self.values.shape[1])

    @property
    def w(self) -> np.ndarray:
        """w coordinate of each row (rows,), mm."""
        return self.origin[1] + self.step * np.arange(self.values.shape[0])

    @classmethod
    def from_points(cls, uw, depth, step: float = 0.01, *, extent=None, fill: float = 0.0) -> GridDepth:
        """Grids scattered depths: piecewise-linear interpolation on the Delaunay triangulation.

        Method: the Delaunay triangulation of the points (``scipy.spatial.Delaunay``, qhull)
        and, at each grid node, the linear (barycentric) interpolation of the triangle that
        contains it, or ``fill`` (0) outside the points' convex hull. This is what
        ``scipy.interpolate.griddata(..., method="linear", fill_value=fill)`` computes; the
        core does it by scanning each triangle's bounding box, which is far faster than
        locating every node. Grid nodes sit on multiples of ``step`` (so two grids of the
        same step share their lines) and cover ``extent`` (by default the points' bounding
        box, widened to the enclosing multiples of ``step``).

        Parameters
        ----------
        uw : array_like (N, 2)
            Plane coordinates of the points (mm), N >= 3 not all collinear.
        depth : array_like (N,)
            Depth of cut of each point (mm, signed).
        step : float
            Grid spacing (mm).
        extent : (u_min, u_max, w_min, w_max), optional
            Region to grid (mm).
        fill : float
            Value outside the convex hull.

        Raises
        ------
        ValueError
            Mismatched shapes, NaN/inf, fewer than 3 points, degenerate (collinear) points,
            bad ``step`` or ``extent``.
        """
        from scipy.spatial import Delaunay, QhullError

        q = as_float_array("uw", uw, ndim=2, shape=(None, 2))
        d = as_float_array("depth", depth, ndim=1)
        if d.shape[0] != q.shape[0]:
            raise ValueError(f"depth: expected ({q.shape[0]},) to match uw ({q.shape[0]}, 2), got {d.shape}")
        if q.shape[0] < 3:
            raise ValueError(f"uw: need at least 3 points to triangulate, got {q.shape[0]}")
        step = float(as_float_array("step", step, ndim=0))
        if step <= 0:
            raise ValueError(f"step: must be > 0 mm, got {step}")
        fill = float(as_float_array("fill", fill, ndim=0))
        if extent is None:
            lo = q.min(axis=0)
            hi = q.max(axis=0)
        else:
            e = as_float_array("extent", extent, ndim=1, shape=(4,))
            if not (e[1] > e[0] and e[3] > e[2]):
                raise ValueError(f"extent: expected (u_min, u_max, w_min, w_max) with max > min, got {e.tolist()}")
            lo, hi = np.array([e[0], e[2]]), np.array([e[1], e[3]])
        with np.errstate(over="ignore", invalid="ignore"):
            k0 = np.floor(lo / step - 1e-9)
            k1 = np.ceil(hi / step + 1e-9)
            nf = k1 - k0 + 1.0  # in float first: a tiny step makes it inf (or NaN), not a 2 x 2 grid
            ok = bool(np.all(np.isfinite(nf)) and nf[0] * nf[1] <= 50_000_000)
        if not ok:
            raise ValueError(
                f"step: {step:g} mm over the extent u {lo[0]:g}..{hi[0]:g}, w {lo[1]:g}..{hi[1]:g} mm needs "
                f"{nf[0]:.3g} x {nf[1]:.3g} nodes (limit 5e7 in all); use a larger step"
            )
        n = np.maximum(nf.astype(np.int64), 2)
        origin = k0 * step
        try:
            tri = Delaunay(q)
        except QhullError as exc:
            raise ValueError(f"uw: points cannot be triangulated (collinear or duplicate?): {exc}") from None
        simplices = np.ascontiguousarray(tri.simplices, dtype=np.int64)
        vals = _core.rasterize(q, d, simplices, origin, step, int(n[1]), int(n[0]), fill)
        return cls(vals, origin, step)

    def __repr__(self) -> str:
        return f"GridDepth(shape={self.shape}, origin={self.origin.tolist()}, step={self.step})"


def depth_of_cut(post_points, plane_point, plane_normal, direction) -> np.ndarray:
    """Signed depth of cut of measured points (spec section 6, step 2), (N,) mm.

    ``d_k = v_N . (p_k - p_N) / (v_N . v)`` with v the unit beam direction: the signed
    length of the beam segment from p_k back to the pre-ablation plane (p_N, v_N).
    Positive below the plane (into the tissue), negative above it; for points below the
    plane it equals the spec's ``|[(-v_N).(p_k - p_N) / ((-v_N).(-v_c))] (-v_c)|`` with a
    unit v_c. Independent of the sign and length of v_N and of the length of v_c.

    Raises ``ValueError`` on bad shapes, NaN/inf, zero vectors, or a beam parallel to
    the plane (|cos| < 1e-6).
    """
    p = as_float_array("post_points", post_points, ndim=2, shape=(None, 3))
    if p.shape[0] == 0:
        raise ValueError("post_points: expected (N, 3) with N >= 1, got (0, 3)")
    pn = as_float_array("plane_point", plane_point, ndim=1, shape=(3,))
    nn = as_float_array("plane_normal", plane_normal, ndim=1, shape=(3,))
    v = as_float_array("direction", direction, ndim=1, shape=(3,))
    return _core.depth_of_cut(p, pn, nn, v)


def measured_depth_field(post_points, plane_point, plane_normal, center, direction, step: float = 0.01, **kw) -> GridDepth:
    """Gridded depth field of a measured cavity on the laser plane of (``center``, ``direction``).

    Computes the signed depth of cut of every post-ablation point (:func:`depth_of_cut`,
    against the pre-ablation plane through ``plane_point`` with normal ``plane_normal``),
    maps the points to the laser plane (:meth:`LaserPlane.to_plane`) and grids them
    (:meth:`GridDepth.from_points`, linear on the Delaunay triangulation, 0 outside the
    points' convex hull). Points above the plane keep their negative depth in the grid;
    :func:`volume_metrics` counts negative depths as 0.

    Parameters
    ----------
    post_points : array_like (N, 3)
        Measured post-ablation surface points (mm), cavity and surroundings.
    plane_point, plane_normal : array_like (3,)
        Local pre-ablation surface plane p_N, v_N.
    center, direction : array_like (3,)
        Laser configuration p_c, v_c defining the laser plane (the ROI is centred on its axis).
    step : float
        Grid spacing (mm).
    **kw
        Passed to :meth:`GridDepth.from_points` (``extent``, ``fill``).
    """
    d = depth_of_cut(post_points, plane_point, plane_normal, direction)
    uw = laser_plane(center, direction).to_plane(post_points)
    return GridDepth.from_points(uw, d, step, **kw)


@dataclass(frozen=True)
class VolumeMetrics:
    """Result of :func:`volume_metrics`: volumes in mm^3, ratios as fractions (not %)."""

    #: int D_pred+ over the ROI.
    v_pred: float
    #: int D_truth+ over the ROI.
    v_truth: float
    #: int min(D_pred+, D_truth+).
    v_overlap: float
    #: int (D_truth+ - D_pred+)+ (material that should have been removed and was not).
    v_under: float
    #: int (D_pred+ - D_truth+)+.
    v_over: float
    #: v_under / v_truth.
    undercut: float
    #: v_over / v_truth.
    overcut: float
    #: 2 v_overlap / (v_pred + v_truth): the paper's "3D-cavity-IoU" (a Dice coefficient).
    dice: float
    #: v_overlap / (v_pred + v_truth - v_overlap): the Jaccard IoU.
    jaccard: float
    roi_radius: float
    #: Summed quadrature error estimate, max over the five integrals (mm^3).
    error_estimate: float
    #: Points at which both fields were evaluated.
    nodes: int
    #: Accepted pieces of the (outer) 1-D integral.
    pieces: int
    #: Inner line integrals (0 for the radial method).
    lines: int
    tol: float
    #: Whether the error estimate met ``tol * max(v_pred, v_truth)``.
    converged: bool
    #: "radial" (1-D in r, both fields radial about the beam axis), "lean_polar" or "polar"
    #: (two radial fields, one centred inside the ROI: angle about that centre, then along
    #: each ray; the lean rule where both profiles are non-increasing where positive, see
    #: docs/volume-metrics.md) or "cartesian" (2-D).
    method: str
    #: Wall time of the core's computation (s), GIL released.
    time_s: float = float("nan")

    @property
    def rel_error(self) -> float:
        """error_estimate / max(v_pred, v_truth)."""
        return self.error_estimate / max(self.v_pred, self.v_truth)

    def to_dict(self) -> dict:
        return asdict(self)


#: The field names of VolumeMetrics, which the core's result dict holds exactly (tested).
METRIC_FIELDS = tuple(f.name for f in fields(VolumeMetrics))


def _metrics(d: dict) -> VolumeMetrics:
    """The core's dict as a VolumeMetrics without the frozen dataclass's ``__init__`` (one
    ``object.__setattr__`` per field, ~3 us of a ~15 us call): the dict becomes the instance's
    ``__dict__``. ``tests/volume/test_volume.py`` checks that its keys are exactly the fields."""
    m = object.__new__(VolumeMetrics)
    object.__setattr__(m, "__dict__", d)
    return m


def _real(arg: str, v) -> float:
    if type(v) is float:
        return v
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{arg}: expected a number, got {v!r}") from None


def _as_field(arg: str, f):
    if isinstance(f, DepthModel):
        f = RadialDepth(f)
    if not isinstance(f, _Field):
        raise TypeError(f"{arg}: expected a RadialDepth, GridDepth or DepthModel, got {type(f).__name__}")
    return f._field


def volume_metrics(
    pred,
    truth,
    roi_radius: float = 1.0,
    *,
    tol: float | None = None,
    max_nodes: int = 20_000_000,
    method: str = "auto",
) -> VolumeMetrics:
    """Volumetric metrics of a predicted against a measured cavity over the ROI disk.

    Parameters
    ----------
    pred, truth : RadialDepth, GridDepth or DepthModel
        Depth fields on the same laser plane (a DepthModel means ``RadialDepth(model)``).
        Negative depths count as 0 in both.
    roi_radius : float
        Radius of the ROI disk centred on the beam axis (mm), > 0.
    tol : float, optional
        Requested error of every integral relative to max(V_pred, V_truth), in [1e-14, 0.1].
        Default :data:`DEFAULT_TOL` (1e-10), or :data:`DEFAULT_GRID_TOL` (1e-6) when a
        field is a :class:`GridDepth`.
    max_nodes : int
        Work limit (field-pair evaluations), a hard one: ``nodes <= max_nodes`` always. Hitting
        it while refining returns ``converged=False`` and warns; hitting it before one pass
        over the ROI (every piece between kinks, grid lines and rims integrated once) raises.
    method : {"auto", "cartesian", "polar"}
        ``"auto"``: radial for two fields centred on the beam axis; for two radial fields one
        of whose centres is inside the ROI the lean polar rule (``"lean_polar"``) where it
        applies, else the adaptive polar one; cartesian otherwise. ``"cartesian"`` forces the
        2-D Cartesian path and ``"polar"`` the adaptive polar one where it applies (to compare
        the methods).

    Returns
    -------
    VolumeMetrics

    Raises
    ------
    ValueError
        ``roi_radius`` <= 0 or not finite, bad ``tol``/``max_nodes``, ``max_nodes`` too small for
        one pass, a field that evaluates to NaN (naming ``pred`` or ``truth``), or a ``truth`` with
        no positive depth inside the ROI (V_truth = 0).
    TypeError
        A field of the wrong type.
    """
    p = _as_field("pred", pred)
    t = _as_field("truth", truth)
    if tol is None:
        tol = DEFAULT_GRID_TOL if "grid" in (p.kind, t.kind) else DEFAULT_TOL
    roi_radius = _real("roi_radius", roi_radius)
    if not math.isfinite(roi_radius) or roi_radius <= 0:
        raise ValueError(f"roi_radius: must be > 0 mm, got {roi_radius}")
    tol = _real("tol", tol)
    if isinstance(max_nodes, bool) or not isinstance(max_nodes, (int, np.integer)) or not 1000 <= max_nodes <= 2**63 - 1:
        raise ValueError(f"max_nodes: must be an integer in [1000, 2**63 - 1], got {max_nodes!r}")
    m = _metrics(_core.volume_metrics(p, t, roi_radius, tol, int(max_nodes), method))
    if not m.converged:
        warnings.warn(
            f"volume_metrics: tolerance {tol:g} not met within {max_nodes} nodes "
            f"(error estimate {m.error_estimate:.3g} mm^3, relative {m.rel_error:.3g})",
            RuntimeWarning,
            stacklevel=2,
        )
    return m
