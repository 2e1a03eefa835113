"""The answer key of a simulated scan: ``truth.json`` + ``truth_depth.npy`` (for scoring only).

A reader of scans never needs these files; evaluations use :func:`read_truth` to
score reconstructions (``post_surface_z``) and fitted depth models (``depth_at``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._files import UnsafeNameError, read_json, safe_relpath
from .surfaces import HeightMapSurface, PlaneSurface, bilinear_padded, zero_pad

__all__ = ["Truth", "read_truth"]

TRUTH_FILE = "truth.json"
DEPTH_FILE = "truth_depth.npy"
PRE_SURFACE_FILE = "truth_pre_surface.npy"  # the simulator's name for a height-map pre-surface


@dataclass
class Truth:
    """True laser configuration, pre-ablation surface and depth-of-cut map of one cavity.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Ablation centre p_c on the pre-ablation surface, mm.
    incident_vector : ndarray, shape (3,)
        Unit incident vector v_c (v_z < 0).
    pre_surface : PlaneSurface or HeightMapSurface
        ``.z(x, y)`` gives the pre-ablation height, mm.
    depth_map : ndarray, shape (ny, nx)
        Depth of cut along v_c of the pre-surface point above (x0 + j step, y0 + i step);
        0 outside the cavity, negative on the recast rim (material raised).
        None when truth.json has none (the spec lets a simulator leave it out); then the
        methods that need it raise ValueError.
    x0, y0, step : float
        Grid of ``depth_map``, mm.
    simulation : dict
        The generator's record (model, shot parameters, artefacts); informative only.
    """

    center: np.ndarray
    incident_vector: np.ndarray
    pre_surface: PlaneSurface | HeightMapSurface
    depth_map: np.ndarray | None
    x0: float
    y0: float
    step: float
    simulation: dict = field(default_factory=dict)
    path: Path | None = None

    def _need_depth(self) -> None:
        if self.depth_map is None:
            raise ValueError(f"{self.path}: truth.json has no depth_map (a simulator may leave it out)")

    @property
    def grid_x(self) -> np.ndarray:
        """World x of the depth map's columns, shape (nx,), mm."""
        self._need_depth()
        return self.x0 + self.step * np.arange(self.depth_map.shape[1])

    @property
    def grid_y(self) -> np.ndarray:
        """World y of the depth map's rows, shape (ny,), mm."""
        self._need_depth()
        return self.y0 + self.step * np.arange(self.depth_map.shape[0])

    def depth_at(self, x, y) -> np.ndarray:
        """Depth of cut (mm, along v_c) of the pre-surface point above (x, y); bilinear, 0 off the map."""
        self._need_depth()
        key = (id(self.depth_map), self.depth_map.shape)
        cache = self.__dict__.get("_pad")
        if cache is None or cache[0] != key:
            cache = (key, zero_pad(np.asarray(self.depth_map, dtype=np.float64)))
            self.__dict__["_pad"] = cache
        return bilinear_padded(cache[1], self.x0, self.y0, self.step, self.step, x, y)

    def pre_points(self) -> np.ndarray:
        """Pre-surface points p of the depth-map grid, shape (ny * nx, 3), mm."""
        X, Y = np.meshgrid(self.grid_x, self.grid_y)
        return np.column_stack([X.ravel(), Y.ravel(), self.pre_surface.z(X, Y).ravel()])

    def post_points(self) -> np.ndarray:
        """Post-ablation points q = p + d v_c of the depth-map grid, shape (ny * nx, 3), mm."""
        return self.pre_points() + self.depth_map.reshape(-1, 1) * self.incident_vector

    def post_surface_z(self, x, y, tol: float = 1e-7) -> np.ndarray:
        """Height (mm) of the first tissue surface above world (x, y): what an OCT A-scan sees first.

        The tissue removed is the union of the beam segments p + t v_c, 0 <= t <= d(p).
        Along the column through (x, y) the segment parameter t belongs to the pre-surface
        point p(t) = (x, y) - t v_xy, so the column is in air where d(p(t)) - t > 0. If the
        pre-surface point above (x, y) was cut (d > 0) the surface is the first root t* of
        d(p(t)) = t (found by marching in 8 um steps and bisecting); this is the exact
        inverse of q = p + d v_c and, under an overhanging wall of an oblique cavity, it
        is the lip, not the hidden floor. On the rim (d <= 0) the column is walked down
        from above the highest rim (2 um steps, then bisection) to the first raised
        material (the highest root where a steep berm folds under an oblique beam).

        Parameters
        ----------
        x, y : array_like
            World coordinates, mm; broadcast together.

        Returns
        -------
        ndarray
            z of the surface, shape of the broadcast of x and y.
        """
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        shape = x.shape
        x = x.ravel()
        y = y.ravel()
        v = self.incident_vector
        d0 = self.depth_at(x, y)
        t = np.minimum(d0, 0.0)
        out = d0 <= 0
        rim_h = -float(min(self.depth_map.min(), 0.0))
        if np.any(out) and rim_h > 0:
            # Raised material is the union of the segments p + t v_c, d(p) <= t <= 0. Walking down
            # the column from above the highest rim (t = -rim_h - 1e-3), the first t with
            # g(t) = min(d(p(t)), 0) - t <= 0 is the first tissue met: march in 2 um steps, then
            # bisect. (A fixed-point iteration t = min(d(p(t)), 0) is not a contraction where a
            # steep berm folds over under an oblique beam, and then picked a lower root.)
            xo, yo = x[out], y[out]
            h = 0.002
            t_top = -rim_h - 1e-3
            lo = np.full(xo.size, t_top)
            hi = np.zeros(xo.size)
            open_ = np.ones(xo.size, dtype=bool)
            nk = int(math.ceil(-t_top / h))
            for k in range(1, nk + 1):
                tk = min(t_top + k * h, 0.0)
                idx = np.nonzero(open_)[0]
                if idx.size == 0:
                    break
                g = np.minimum(self.depth_at(xo[idx] - tk * v[0], yo[idx] - tk * v[1]), 0.0) - tk
                done = g <= 0
                hi[idx[done]] = tk
                lo[idx[~done]] = tk
                open_[idx[done]] = False
            for _ in range(int(math.ceil(math.log2(h / tol))) + 1):
                mid = 0.5 * (lo + hi)
                g = np.minimum(self.depth_at(xo - mid * v[0], yo - mid * v[1]), 0.0) - mid
                pos = g > 0
                lo = np.where(pos, mid, lo)
                hi = np.where(pos, hi, mid)
            # A bracket that closed on t = 0 (undisturbed surface) is exactly 0.
            t[out] = np.where((hi == 0.0) & (lo > -2 * tol), 0.0, 0.5 * (lo + hi))
        cut = ~out
        if np.any(cut):
            xc, yc = x[cut], y[cut]
            tmax = float(self.depth_map.max()) + 1e-3
            h = 0.008
            lo = np.zeros(xc.size)
            hi = np.full(xc.size, np.nan)
            open_ = np.ones(xc.size, dtype=bool)
            k = 1
            while np.any(open_) and (k - 1) * h <= tmax:
                tk = min(k * h, tmax)
                idx = np.nonzero(open_)[0]
                g = self.depth_at(xc[idx] - tk * v[0], yc[idx] - tk * v[1]) - tk
                done = g <= 0
                hi[idx[done]] = tk
                lo[idx[~done]] = tk
                open_[idx[done]] = False
                if tk >= tmax:
                    break
                k += 1
            hi = np.where(np.isnan(hi), tmax, hi)
            for _ in range(int(math.ceil(math.log2(h / tol))) + 1):
                mid = 0.5 * (lo + hi)
                g = self.depth_at(xc - mid * v[0], yc - mid * v[1]) - mid
                pos = g > 0
                lo = np.where(pos, mid, lo)
                hi = np.where(pos, hi, mid)
            t[cut] = 0.5 * (lo + hi)
        px = x - t * v[0]
        py = y - t * v[1]
        z = self.pre_surface.z(px, py) + t * v[2]
        return z.reshape(shape)

    def to_json(self) -> dict:
        """The truth.json object (spec fields plus the informative ``simulation`` block)."""
        return {
            "laser": {
                "center_mm": [float(v) for v in self.center],
                "incident_vector": [float(v) for v in self.incident_vector],
            },
            "pre_surface": self.pre_surface.to_json(),
            "depth_map": {"file": DEPTH_FILE, "x0_mm": float(self.x0), "y0_mm": float(self.y0), "step_mm": float(self.step)},
            "simulation": self.simulation,
        }

    def write(self, scan_dir) -> None:
        """Writes truth.json, truth_depth.npy (and the height map of a curved surface) into scan_dir."""
        d = Path(scan_dir)
        np.save(d / DEPTH_FILE, np.ascontiguousarray(self.depth_map, dtype=np.float64))
        if isinstance(self.pre_surface, HeightMapSurface):
            np.save(d / self.pre_surface.file, np.ascontiguousarray(self.pre_surface.heights, dtype=np.float64))
        (d / TRUTH_FILE).write_text(json.dumps(self.to_json(), indent=1) + "\n")


def _err(file, msg):
    return ValueError(f"{file}: {msg}")


def _vec(file, obj, key, n=3) -> np.ndarray:
    v = obj.get(key)
    if not isinstance(v, list) or len(v) != n or not all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in v):
        raise _err(file, f"{key}: expected a list of {n} numbers, got {json.dumps(v)}")
    a = np.asarray(v, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise _err(file, f"{key}: must be finite, got {v}")
    return a


def _num(file, obj, key, positive=False) -> float:
    v = obj.get(key)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise _err(file, f"{key}: expected a finite number, got {json.dumps(v)}")
    if positive and v <= 0:
        raise _err(file, f"{key}: must be > 0, got {v}")
    return float(v)


def _load_npy(file: Path, what: str) -> np.ndarray:
    if not file.is_file():
        raise _err(file, f"file not found (named by {what})")
    try:
        a = np.load(file, allow_pickle=False)
    except Exception as exc:  # numpy raises several types on corrupt files
        raise _err(file, f"cannot read as .npy: {exc}") from None
    if a.ndim != 2 or a.shape[0] < 2 or a.shape[1] < 2:
        raise _err(file, f"expected a 2-D array, got shape {a.shape}")
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise _err(file, "contains non-finite values")
    return a


def read_truth(scan_dir) -> Truth:
    """Reads the answer key of a simulated scan (for scoring only).

    Parameters
    ----------
    scan_dir : str or Path
        A scan folder written by the simulator (or its truth.json).

    Returns
    -------
    Truth

    Raises
    ------
    FileNotFoundError
        If the folder has no truth.json (a real scan has none).
    ValueError
        Naming the file and the field: malformed JSON, missing or mistyped fields,
        a missing or malformed depth map / height map.
    """
    p = Path(scan_dir)
    file = p if p.name == TRUTH_FILE else p / TRUTH_FILE
    if not file.is_file():
        raise FileNotFoundError(f"{file}: no truth.json (only simulated scans have an answer key)")
    obj = read_json(file, what="truth.json")
    if not isinstance(obj, dict):
        raise _err(file, "expected a JSON object")
    laser = obj.get("laser")
    if not isinstance(laser, dict):
        raise _err(file, "laser: required object is missing")
    center = _vec(file, laser, "center_mm")
    v = _vec(file, laser, "incident_vector")
    nv = float(np.linalg.norm(v))
    if abs(nv - 1.0) > 1e-3 or v[2] >= 0:
        raise _err(file, f"laser.incident_vector: must be a unit vector with z < 0, got {v.tolist()}")
    v = v / nv
    ps = obj.get("pre_surface")
    if not isinstance(ps, dict):
        raise _err(file, "pre_surface: required object is missing")
    kind = ps.get("kind")
    if kind == "plane":
        try:
            surf = PlaneSurface.through(_vec(file, ps, "point_mm"), _vec(file, ps, "normal"))
        except ValueError as exc:
            raise _err(file, f"pre_surface: {exc}") from None
    elif kind == "height_map":
        f = ps.get("file")
        if not isinstance(f, str) or not f:
            raise _err(file, "pre_surface.file: expected a file name")
        h = _load_npy(_inside(file, f, "pre_surface.file"), "pre_surface.file")
        grid = ("x0_mm", "y0_mm", "dx_mm", "dy_mm")
        if any(k in ps for k in grid):
            x0, y0 = _num(file, ps, "x0_mm"), _num(file, ps, "y0_mm")
            dx, dy = _num(file, ps, "dx_mm", positive=True), _num(file, ps, "dy_mm", positive=True)
        else:
            # The spec's form: z on the image grid (row j = B-scan j, column c), whose
            # origin and spacings scan.json beside it gives.
            x0, y0, dx, dy = _image_grid(file, h)
        desc = ps.get("description", {})
        surf = HeightMapSurface(h, x0, y0, dx, dy, file=f, description=dict(desc) if isinstance(desc, dict) else {})
    else:
        raise _err(file, f"pre_surface.kind: expected 'plane' or 'height_map', got {json.dumps(kind)}")
    dm = obj.get("depth_map")
    sim = obj.get("simulation", {})
    sim = dict(sim) if isinstance(sim, dict) else {}
    if dm is None:
        # "A simulator that cannot write it leaves it out": the laser and pre-surface still score.
        return Truth(center=center, incident_vector=v, pre_surface=surf, depth_map=None, x0=0.0, y0=0.0, step=1.0, simulation=sim, path=file.parent)
    if not isinstance(dm, dict):
        raise _err(file, f"depth_map: expected an object, got {json.dumps(dm)[:80]}")
    f = dm.get("file")
    if not isinstance(f, str) or not f:
        raise _err(file, "depth_map.file: expected a file name")
    depth = _load_npy(_inside(file, f, "depth_map.file"), "depth_map.file")
    return Truth(
        center=center,
        incident_vector=v,
        pre_surface=surf,
        depth_map=depth,
        x0=_num(file, dm, "x0_mm"),
        y0=_num(file, dm, "y0_mm"),
        step=_num(file, dm, "step_mm", positive=True),
        simulation=sim,
        path=file.parent,
    )


def _inside(file: Path, name: str, field: str) -> Path:
    try:
        return safe_relpath(file.parent, name, field=field, source=file)
    except UnsafeNameError as exc:
        raise _err(file, str(exc).removeprefix(f"{file}: ")) from None


def _image_grid(file: Path, h: np.ndarray) -> tuple[float, float, float, float]:
    """(x0, y0, dx, dy) of the image grid of the scan beside ``file`` (its scan.json)."""
    from ..oct.io import ScanFormatError, _load_json, _parse_meta

    scan_json = file.parent / "scan.json"
    try:
        meta = _parse_meta(scan_json, _load_json(scan_json))
    except ScanFormatError as exc:
        raise _err(file, f"pre_surface: a height map without x0_mm/y0_mm/dx_mm/dy_mm lies on the image grid of scan.json, which cannot be read ({exc})") from None
    raw = _load_json(scan_json)
    n_b = len(raw["images"]) if isinstance(raw.get("images"), list) else None
    if n_b is not None and h.shape[0] != n_b:
        raise _err(file, f"pre_surface.file: a height map on the image grid needs one row per B-scan ({n_b}), got shape {h.shape}")
    o = meta["origin_mm"]
    return float(o[0]), float(o[1]), meta["lateral_spacing_mm"], meta["bscan_spacing_mm"]
