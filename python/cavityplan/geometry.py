"""The one vocabulary of pre-ablation surface models, shared by every stage.

A *pre-surface model* is what the measured surface around a cavity is fitted with, both by
the OCT segmentation (:func:`cavityplan.oct.fit_pre_surface`, in world x, y, z) and by the
tuple building (:func:`cavityplan.dataset.fit_local_surface`, in the local plane's frame):

``"plane"``
    The spec's local plane (section 6).
``"quadric"``
    A quadratic height field ``h = c0 + c1 u + c2 w + c3 u^2 + c4 u w + c5 w^2`` (curved samples).
``"auto"``
    The quadric where the surround is measurably curved (:func:`curvature_is_significant`), else
    the plane.

The older spelling ``"quadratic"`` (the OCT stage's, before one vocabulary) is accepted as
an alias of ``"quadric"`` by :func:`surface_kind`.

The surfaces themselves are the classes here, the same in every stage: :class:`PlaneSurface`
(the simulator's true tilted plane, ``PlaneSurface.through(point, normal)``, and the OCT stage's
fitted plane) and :class:`QuadricSurface` (the OCT stage's fitted quadric). Each gives
``z(x, y)``, ``gradient(x, y)``, ``normal_at(x, y)`` and ``depth_below(points)`` in world mm;
the simulator's curved truth is a sampled :class:`cavityplan.simulate.HeightMapSurface` with
the same ``z`` and ``gradient``.

This module imports nothing from the rest of the package, so every stage can use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CURVATURE_SIGNIFICANCE",
    "PlaneSurface",
    "QuadricSurface",
    "SURFACE_ALIASES",
    "SURFACE_KINDS",
    "curvature_is_significant",
    "surface_kind",
]

#: Pre-surface models, in the order the CLI lists them.
SURFACE_KINDS = ("auto", "plane", "quadric")
#: Accepted older spellings and what they mean.
SURFACE_ALIASES = {"quadratic": "quadric"}

#: ``"auto"`` keeps the quadric when its departure from the best plane over the fitted
#: points (RMS) exceeds this many robust noise sigmas of the quadric's residuals.
CURVATURE_SIGNIFICANCE = 2.0


def surface_kind(value, arg: str = "surface") -> str:
    """The canonical pre-surface model name of ``value`` (``"quadratic"`` -> ``"quadric"``).

    Raises
    ------
    ValueError
        ``value`` is not one of :data:`SURFACE_KINDS` (or an alias); the message names ``arg``.
    """
    kind = SURFACE_ALIASES.get(value, value) if isinstance(value, str) else value
    if kind not in SURFACE_KINDS:
        raise ValueError(f"{arg}: expected 'plane', 'quadric' or 'auto', got {value!r}")
    return kind


def curvature_is_significant(design, h, sigma: float) -> bool:
    """The nested-model test behind ``"auto"``: is the quadric's curvature above the noise?

    On points already restricted to the quadric's inliers, fits the full quadric and the
    plane (its first three columns) by least squares and compares their residual sums of
    squares: the RMS gap between the two surfaces, ``sqrt((RSS_plane - RSS_quadric) / N)``,
    must exceed :data:`CURVATURE_SIGNIFICANCE` times ``sigma`` (the robust noise scale).
    On a plane the gap is noise fitted by three extra terms, ~sigma sqrt(3 / N).

    Parameters
    ----------
    design : ndarray (N, 6)
        Columns ``1, u, w, u^2, u w, w^2`` of the inliers (any in-surface coordinates u, w, mm).
    h : ndarray (N,)
        Heights of the inliers (mm).
    sigma : float
        Robust residual scale (mm).
    """
    a = np.asarray(design, float)
    z = np.asarray(h, float)
    rq = z - a @ np.linalg.lstsq(a, z, rcond=None)[0]
    lin = a[:, :3]
    rp = z - lin @ np.linalg.lstsq(lin, z, rcond=None)[0]
    gap = math.sqrt(max(float(rp @ rp - rq @ rq), 0.0) / z.shape[0])
    return gap > CURVATURE_SIGNIFICANCE * max(float(sigma), 1e-12)


@dataclass(frozen=True)
class PlaneSurface:
    """The plane z = c0 + c1 (x - x0) + c2 (y - y0), world mm, z up.

    Built by a fit (``coef``, the centre ``(x0, y0)``, the robust residual scale ``sigma`` and
    the ``n_inliers`` of the final fit, as :func:`cavityplan.oct.fit_pre_surface` does) or
    through a point with an upward normal (:meth:`through`, the simulator's and the spec's
    ``truth.json`` form). ``point`` is the surface point above ``(x0, y0)``; ``normal`` the
    unit normal with positive z.
    """

    coef: np.ndarray
    x0: float = 0.0
    y0: float = 0.0
    sigma: float = 0.0
    n_inliers: int = 0
    kind: str = "plane"

    #: Coefficients of the height field: 3 for a plane.
    n_coef = 3

    def __post_init__(self):
        c = np.asarray(self.coef, dtype=np.float64)
        if c.shape != (self.n_coef,) or not np.all(np.isfinite(c)):
            raise ValueError(f"{self.kind}: coef must be {self.n_coef} finite numbers, got {self.coef!r}")
        for arg in ("x0", "y0"):
            if not isinstance(getattr(self, arg), (int, float, np.integer, np.floating)):
                raise TypeError(
                    f"{self.kind}: {arg} must be a number, got {getattr(self, arg)!r} (the plane through a point "
                    "with a normal is PlaneSurface.through(point, normal))"
                )
        if not (math.isfinite(self.x0) and math.isfinite(self.y0)):
            raise ValueError(f"{self.kind}: the centre (x0, y0) must be finite, got ({self.x0}, {self.y0})")
        object.__setattr__(self, "coef", c)

    @classmethod
    def through(cls, point, normal) -> PlaneSurface:
        """The plane through ``point`` (3,) with upward ``normal`` (3,; n_z > 0, not near-vertical)."""
        p = np.asarray(point, dtype=np.float64).reshape(3)
        n = np.asarray(normal, dtype=np.float64).reshape(3)
        norm = float(np.linalg.norm(n))
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(n))):
            raise ValueError(f"plane: point and normal must be finite, got {p}, {n}")
        if norm == 0.0 or n[2] / norm < 0.05:
            raise ValueError(f"plane normal: must point up (n_z > 0) and not be near-vertical, got {n}")
        n = n / norm
        return cls(coef=np.array([p[2], -n[0] / n[2], -n[1] / n[2]]), x0=float(p[0]), y0=float(p[1]))

    @property
    def point(self) -> np.ndarray:
        return np.array([self.x0, self.y0, self.coef[0]])

    @property
    def normal(self) -> np.ndarray:
        n = np.array([-self.coef[1], -self.coef[2], 1.0])
        return n / np.linalg.norm(n)

    def z(self, x, y) -> np.ndarray:
        """Height of the surface above (x, y), broadcasting, mm."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return self.coef[0] + self.coef[1] * (x - self.x0) + self.coef[2] * (y - self.y0)

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) at (x, y), broadcast to the shape of x, y."""
        shape = np.broadcast(np.asarray(x), np.asarray(y)).shape
        return np.full(shape, self.coef[1]), np.full(shape, self.coef[2])

    def normal_at(self, x, y) -> np.ndarray:
        """Unit upward normal at (x, y): (..., 3)."""
        shape = np.broadcast(np.asarray(x), np.asarray(y)).shape
        return np.broadcast_to(self.normal, shape + (3,)).copy()

    def depth_below(self, points) -> np.ndarray:
        """Distance of points (N, 3) below the surface along its normal (positive = below), mm."""
        p = np.asarray(points, dtype=np.float64)
        return -(p - self.point) @ self.normal

    def to_dict(self) -> dict:
        """The fit, as a reconstruction records it."""
        return {"kind": self.kind, "coef": self.coef.tolist(), "x0": self.x0, "y0": self.y0, "sigma": self.sigma, "n_inliers": self.n_inliers, "point": self.point.tolist(), "normal": self.normal.tolist()}

    def to_json(self) -> dict:
        """The ``pre_surface`` block of ``truth.json`` (``shared/spec/oct-scan-format.md``)."""
        return {"kind": "plane", "point_mm": [float(v) for v in self.point], "normal": [float(v) for v in self.normal]}


@dataclass(frozen=True)
class QuadricSurface(PlaneSurface):
    """z = c0 + c1 u + c2 v + c3 u^2 + c4 u v + c5 v^2 with u = x - x0, v = y - y0.

    ``point`` and ``normal`` are those at (x0, y0); :meth:`normal_at` gives the local normal.
    """

    kind: str = "quadric"

    n_coef = 6

    def z(self, x, y) -> np.ndarray:
        u = np.asarray(x, dtype=np.float64) - self.x0
        v = np.asarray(y, dtype=np.float64) - self.y0
        c = self.coef
        return c[0] + c[1] * u + c[2] * v + c[3] * u * u + c[4] * u * v + c[5] * v * v

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(x, dtype=np.float64) - self.x0
        v = np.asarray(y, dtype=np.float64) - self.y0
        c = self.coef
        return c[1] + 2 * c[3] * u + c[4] * v, c[2] + c[4] * u + 2 * c[5] * v

    def normal_at(self, x, y) -> np.ndarray:
        gx, gy = self.gradient(x, y)
        n = np.stack(np.broadcast_arrays(-gx, -gy, np.ones_like(gx)), axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def depth_below(self, points) -> np.ndarray:
        """Approximate normal distance below the surface: vertical gap times the local normal's z."""
        p = np.asarray(points, dtype=np.float64)
        gap = self.z(p[:, 0], p[:, 1]) - p[:, 2]
        return gap * self.normal_at(p[:, 0], p[:, 1])[:, 2]

    def to_json(self) -> dict:
        raise TypeError("quadric: the truth.json format has no quadric pre-surface; sample it as a height_map")
