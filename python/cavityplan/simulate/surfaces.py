"""Pre-ablation tissue surfaces: a tilted plane (the paper's case) and curved height maps.

Both expose ``z(x, y)`` (height in mm, z up) and ``gradient(x, y)`` (dz/dx, dz/dy),
vectorised over any broadcastable ``x``, ``y``, and ``to_json()`` giving the
``pre_surface`` block of ``truth.json`` (``shared/spec/oct-scan-format.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..geometry import PlaneSurface

__all__ = ["HeightMapSurface", "PlaneSurface", "bilinear", "bilinear_padded", "curved_surface", "tilted_plane", "zero_pad"]


@dataclass(frozen=True)
class HeightMapSurface:
    """Heights ``z[i, j]`` (mm) at world (x0 + j dx, y0 + i dy), bilinear in between.

    Outside the grid the height is that of the nearest edge point (clamped).
    """

    heights: np.ndarray
    x0: float
    y0: float
    dx: float
    dy: float
    file: str = "truth_pre_surface.npy"
    description: dict = field(default_factory=dict)
    kind: str = field(default="height_map", init=False)

    def __post_init__(self):
        h = np.asarray(self.heights, dtype=np.float64)
        if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
            raise ValueError(f"height map: expected a (ny, nx) array with ny, nx >= 2, got shape {h.shape}")
        if not np.all(np.isfinite(h)):
            raise ValueError("height map: contains non-finite heights")
        for name in ("dx", "dy"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"height map {name}: must be > 0, got {v}")
        object.__setattr__(self, "heights", h)

    def z(self, x, y) -> np.ndarray:
        """Height above (x, y), mm, bilinear (clamped at the edges); broadcasts."""
        return bilinear(self.heights, self.x0, self.y0, self.dx, self.dy, x, y, outside="clamp")

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) by central differences of the bilinear height (step dx/2, dy/2)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        hx, hy = 0.5 * self.dx, 0.5 * self.dy
        gx = (self.z(x + hx, y) - self.z(x - hx, y)) / (2 * hx)
        gy = (self.z(x, y + hy) - self.z(x, y - hy)) / (2 * hy)
        return gx, gy

    def to_json(self) -> dict:
        return {
            "kind": "height_map",
            "file": self.file,
            "x0_mm": float(self.x0),
            "y0_mm": float(self.y0),
            "dx_mm": float(self.dx),
            "dy_mm": float(self.dy),
            "description": dict(self.description),
        }


def bilinear(grid: np.ndarray, x0: float, y0: float, dx: float, dy: float, x, y, outside: str = "zero") -> np.ndarray:
    """Bilinear interpolation of ``grid[i, j]`` sampled at (x0 + j dx, y0 + i dy).

    Parameters
    ----------
    outside : {"zero", "clamp"}
        Value beyond the grid: 0 (a depth map is 0 outside the cavity), or the
        nearest edge value.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    ny, nx = grid.shape
    fj = (x - x0) / dx
    fi = (y - y0) / dy
    if outside == "clamp":
        fj = np.clip(fj, 0.0, nx - 1.0)
        fi = np.clip(fi, 0.0, ny - 1.0)
        j0 = np.minimum(np.floor(fj).astype(np.int64), nx - 2)
        i0 = np.minimum(np.floor(fi).astype(np.int64), ny - 2)
        tj = fj - j0
        ti = fi - i0
        g00 = grid[i0, j0]
        g01 = grid[i0, j0 + 1]
        g10 = grid[i0 + 1, j0]
        g11 = grid[i0 + 1, j0 + 1]
        return (g00 * (1 - tj) + g01 * tj) * (1 - ti) + (g10 * (1 - tj) + g11 * tj) * ti
    if outside != "zero":
        raise ValueError(f"outside: expected 'zero' or 'clamp', got {outside!r}")
    return bilinear_padded(zero_pad(grid), x0, y0, dx, dy, x, y)


def zero_pad(grid: np.ndarray) -> np.ndarray:
    """``grid`` with a ring of zeros, for :func:`bilinear_padded`."""
    ny, nx = grid.shape
    pad = np.zeros((ny + 2, nx + 2), dtype=np.float64)
    pad[1:-1, 1:-1] = grid
    return pad


def bilinear_padded(pad: np.ndarray, x0: float, y0: float, dx: float, dy: float, x, y) -> np.ndarray:
    """Bilinear interpolation, 0 beyond the grid, of a grid already padded by :func:`zero_pad`.

    Every cell touching the grid interpolates towards 0, so a depth map fades to 0 over
    one step beyond its edge.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    ny, nx = pad.shape[0] - 2, pad.shape[1] - 2
    fj = (x - x0) / dx + 1.0
    fi = (y - y0) / dy + 1.0
    inside = (fj >= 0) & (fj <= nx + 1) & (fi >= 0) & (fi <= ny + 1)
    fj = np.clip(fj, 0.0, nx + 1.0)
    fi = np.clip(fi, 0.0, ny + 1.0)
    j0 = np.minimum(np.floor(fj).astype(np.int64), nx)
    i0 = np.minimum(np.floor(fi).astype(np.int64), ny)
    tj = fj - j0
    ti = fi - i0
    v = (pad[i0, j0] * (1 - tj) + pad[i0, j0 + 1] * tj) * (1 - ti) + (pad[i0 + 1, j0] * (1 - tj) + pad[i0 + 1, j0 + 1] * tj) * ti
    return np.where(inside, v, 0.0)


def tilted_plane(rng: np.random.Generator, max_tilt_deg: float = 2.5, z0: float = 0.0, min_tilt_deg: float = 0.3, azimuth: float | None = None) -> PlaneSurface:
    """A plane through (0, 0, z0) tilted by ``min_tilt_deg``..``max_tilt_deg`` in a random direction.

    Cast agarose settles level to within a degree or two; the phantom holder on the
    stage adds a small tilt (the paper estimates a local normal per cavity).
    ``azimuth`` (rad) fixes the tilt direction instead of drawing it.
    """
    tilt = math.radians(rng.uniform(min_tilt_deg, max_tilt_deg))
    az = rng.uniform(0.0, 2 * math.pi) if azimuth is None else float(azimuth)
    n = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
    return PlaneSurface.through(np.array([0.0, 0.0, z0]), n)


CURVED_KINDS = ("dome", "bowl", "cylinder", "wave")


def curved_surface(rng: np.random.Generator, xs: np.ndarray, ys: np.ndarray, kind: str | None = None, radii: dict | None = None) -> HeightMapSurface:
    """A smooth curved surface (the paper's future work) sampled on the scan's image grid.

    ``kind`` (random when None): ``dome`` (sphere, R 10-20 mm, convex), ``bowl``
    (sphere, R 12-25 mm, concave), ``cylinder`` (R 8-16 mm, random axis), ``wave``
    (sinusoid, amplitude 20-50 um, wavelength 2.5-4 mm); apex / axis within 0.6 mm of
    the origin; each plus a tilt of up to 2 degrees. z = 0 at the origin (where the
    cavity is aimed). Relief over a 3.2 mm field stays under ~0.3 mm (the OCT window).
    ``radii`` ({"dome": (lo, hi), "bowl": ..., "cylinder": ...}, mm) replaces those radius
    ranges and draws the kind among its keys only (strongly curved families).
    """
    if radii is not None:
        kinds = tuple(k for k in CURVED_KINDS if k in radii)
        if not kinds or set(radii) - set(kinds):
            raise ValueError(f"radii: expected keys among dome/bowl/cylinder, got {sorted(radii)}")
        if kind is None:
            kind = kinds[int(rng.integers(len(kinds)))]
    if kind is None:
        kind = CURVED_KINDS[int(rng.integers(len(CURVED_KINDS)))]
    if kind not in CURVED_KINDS:
        raise ValueError(f"surface kind: expected one of {CURVED_KINDS}, got {kind!r}")
    X, Y = np.meshgrid(xs, ys)
    ax, ay = rng.uniform(-0.6, 0.6, 2)
    desc: dict = {"shape": kind}
    if kind in ("dome", "bowl"):
        lo, hi = (radii or {}).get(kind, (10.0, 20.0) if kind == "dome" else (12.0, 25.0))
        R = rng.uniform(lo, hi)
        sign = 1.0 if kind == "dome" else -1.0
        r2 = (X - ax) ** 2 + (Y - ay) ** 2
        Z = sign * (np.sqrt(R * R - r2) - R)
        Z -= sign * (math.sqrt(R * R - ax * ax - ay * ay) - R)
        desc.update(radius_mm=float(R), apex_mm=[float(ax), float(ay)])
    elif kind == "cylinder":
        lo, hi = (radii or {}).get(kind, (8.0, 16.0))
        R = rng.uniform(lo, hi)
        phi = rng.uniform(0.0, math.pi)
        u = -(X - ax) * math.sin(phi) + (Y - ay) * math.cos(phi)
        u0 = -(0 - ax) * math.sin(phi) + (0 - ay) * math.cos(phi)
        Z = np.sqrt(R * R - u * u) - math.sqrt(R * R - u0 * u0)
        desc.update(radius_mm=float(R), axis_deg=float(math.degrees(phi)), axis_point_mm=[float(ax), float(ay)])
    else:
        A = rng.uniform(0.02, 0.05)
        lam = rng.uniform(2.5, 4.0)
        phi = rng.uniform(0.0, math.pi)
        ph0 = rng.uniform(0.0, 2 * math.pi)
        u = X * math.cos(phi) + Y * math.sin(phi)
        Z = A * (np.sin(2 * math.pi * u / lam + ph0) - math.sin(ph0))
        desc.update(amplitude_mm=float(A), wavelength_mm=float(lam), direction_deg=float(math.degrees(phi)))
    tilt = math.radians(rng.uniform(0.0, 2.0))
    az = rng.uniform(0.0, 2 * math.pi)
    Z = Z + math.tan(tilt) * (X * math.cos(az) + Y * math.sin(az))
    desc.update(tilt_deg=float(math.degrees(tilt)), tilt_azimuth_deg=float(math.degrees(az)))
    dx = float(xs[1] - xs[0])
    dy = float(ys[1] - ys[0])
    return HeightMapSurface(Z, float(xs[0]), float(ys[0]), dx, dy, description=desc)
