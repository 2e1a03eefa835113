"""Volumetric resection: the surface a sequence of laser shots leaves (composed prediction).

Each shot k (beam axis through ``center_mm`` along the unit ``incident_vector`` v, fired with
depth model m) moves every node p of the surface left by shots 1..k-1 that it reaches to
p + d v, with d = ``DepthModel.depth_on_surface(s, cos theta)``: s the distance of p from the
beam axis, theta the angle between the beam and the upward normal of that surface at p. A
model reaches the nodes with s below its reach radius (:func:`reach_radius`). The composition
runs in the Rust core (``cavityplan._core.predict_shots``); see ``docs/resection-planner.md``.
"""

from __future__ import annotations

import numpy as np

from . import _core
from .heightmap import HeightMap, load_height_map

__all__ = ["normalize_shots", "plan_resection", "predict_shots", "reach_radius", "ResectionPlan"]


def _net(model, k: int):
    net = getattr(model, "_net", None)
    if not isinstance(net, _core.DepthNet):
        raise TypeError(f"models[{k}]: expected a DepthModel, got {type(model).__name__}")
    return net


def reach_radius(model) -> float:
    """Reach radius R (mm) of a depth model: the smallest s >= 0 at which its depth on a flat
    surface falls to max(1e-4 mm, 1e-3 f(0)); beyond R a shot leaves the surface alone (0 when
    the model cuts nothing at its centre)."""
    return float(_core.reach_radius(_net(model, 0)))


def normalize_shots(shots, n_models: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Shots as (centers (N, 3), incident vectors (N, 3), model indices).

    ``shots`` is a list of ``(center_mm, incident_vector, model_index)``, of dicts with those
    keys (the plan file's ``shots``), or a plan dict with a ``shots`` list.

    Raises
    ------
    ValueError, TypeError
        Naming ``shots[k]`` and the field (wrong length, non-finite, bad model index).
    """
    if isinstance(shots, dict):
        if "shots" not in shots:
            raise ValueError("shots: a plan dict needs a 'shots' list")
        shots = shots["shots"]
    try:
        shots = list(shots)
    except TypeError:
        raise TypeError(f"shots: expected a list of shots or a plan dict, got {type(shots).__name__}") from None
    cs, vs, ms = [], [], []
    for k, s in enumerate(shots):
        if isinstance(s, dict):
            try:
                c, v, m = s["center_mm"], s["incident_vector"], s["model"]
            except KeyError as exc:
                raise ValueError(f"shots[{k}]: missing field {exc.args[0]!r}") from None
        else:
            try:
                c, v, m = s
            except (TypeError, ValueError):
                raise ValueError(f"shots[{k}]: expected (center_mm, incident_vector, model_index)") from None
        c = np.asarray(c, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"shots[{k}].center_mm: expected 3 finite numbers, got {c.tolist()}")
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"shots[{k}].incident_vector: expected 3 finite numbers, got {v.tolist()}")
        nv = float(np.linalg.norm(v))
        if nv == 0:
            raise ValueError(f"shots[{k}].incident_vector: zero-length vector")
        v = v / nv
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 0 <= int(m) < n_models:
            raise ValueError(f"shots[{k}].model: expected an index in 0..{n_models - 1}, got {m!r}")
        cs.append(c)
        vs.append(v)
        ms.append(int(m))
    n = len(cs)
    return np.array(cs, dtype=np.float64).reshape(n, 3), np.array(vs, dtype=np.float64).reshape(n, 3), ms


def _surface_arrays(surface: HeightMap) -> tuple[tuple[float, float, float, float], np.ndarray]:
    return (float(surface.x[0]), float(surface.y[0]), surface.dx, surface.dy), np.ascontiguousarray(surface.z, dtype=np.float64)


def predict_shots(surface, shots, models) -> HeightMap:
    """The predicted surface after ``shots`` (in firing order), on the grid of ``surface``.

    Parameters
    ----------
    surface : HeightMap, .npz path or (x, y, z) tuple
        The surface before the first shot (mm; NaN nodes are unknown and never moved).
    shots : list or plan dict
        ``(center_mm, incident_vector, model_index)`` triples (or the plan file's shot dicts):
        a point on the beam axis (mm; the plan's point where the axis meets the surface), the
        incident vector (pointing into the tissue, v_z < 0; normalised here) and the index into
        ``models``.
    models : list of DepthModel
        The depth models (laser settings) the shots use.

    Returns
    -------
    HeightMap
        The final surface on the input grid. Vertical beams keep each node on its column; after
        tilted beams the map is the upper envelope of the moved surface (NaN where no part of it
        lies above a node, e.g. where the edge of the surface moved inwards).

    Raises
    ------
    ValueError, TypeError
        No model, a model that is not a DepthModel, a bad shot (naming ``shots[k]`` and the
        field), a surface with no known node.
    """
    surface = load_height_map(surface, "surface")
    models = list(models) if models is not None else []
    if not models:
        raise ValueError("models: needs at least one DepthModel")
    nets = [_net(m, k) for k, m in enumerate(models)]
    c, v, m = normalize_shots(shots, len(nets))
    grid, z = _surface_arrays(surface)
    out, _, _ = _core.predict_shots(grid, z, c, v, m, nets)
    return surface.with_z(out, source=f"prediction on {surface.source}")


# -- the resection planner ---------------------------------------------------------------------

PLAN_FORMAT = "cavityplan-resection-plan"
PLAN_VERSION = 1
#: Margin used when a floor is given, no margin is set and no model file carries a measured
#: error (mm): the paper's regression RMSE for H = 1 (spec model.md section 8).
FALLBACK_MARGIN_MM = 0.05
#: The derived margin is this many times the largest validation RMSE of the models.
MARGIN_RMSE_FACTOR = 2.0
#: Relative floor margin used when no model file carries a measured error: the margin at a floor
#: node grows by this fraction of the depth the plan cuts there (docs/resection-planner.md).
FLOOR_MARGIN_REL = 0.1


def relative_rmse(model) -> float | None:
    """The model's measured error relative to its depth: :func:`measured_rmse` over the flat
    depth at the beam axis f(0) (None without a measured error or with f(0) <= 0)."""
    r = measured_rmse(model)
    if r is None:
        return None
    d0 = float(np.ravel(model.depth_on_surface(np.array([0.0]), np.array([1.0])))[0])
    return r / d0 if np.isfinite(d0) and d0 > 0 else None


def effective_floor(surface_z, floor_z, margin_mm: float, margin_rel: float):
    """The lowest height a plan may take each node to: ``floor + margin_mm + margin_rel x r``
    with ``r`` the depth cut at the node, solved for the final height.

    A node at height z cut by r ends at z - r; keeping z - (1 + rel) r >= floor + margin (the
    cut may be ``margin_rel`` deeper than predicted and still leave ``margin_mm``) is
    r <= (z - floor - margin) / (1 + rel), so the bound is the constant
    ``z - (z - floor - margin) / (1 + rel)`` per node (``floor + margin`` where that is at or
    above z, or z is unknown). NaN where there is no floor.
    """
    z = np.asarray(surface_z, dtype=np.float64)
    f = np.asarray(floor_z, dtype=np.float64)
    base = f + float(margin_mm)
    room = z - base
    with np.errstate(invalid="ignore"):
        grow = np.isfinite(room) & (room > 0)
    out = base.copy()
    out[grow] = z[grow] - room[grow] / (1.0 + float(margin_rel))
    return out


def dilate_floor(bound_z, dx: float, dy: float, radius_mm: float):
    """The largest of ``bound_z`` within ``radius_mm`` of each node (a grey dilation by a disk;
    NaN, no floor, counts as -inf): the lateral part of the floor margin.

    A crater that comes out up to ``radius_mm`` wider than predicted puts its wall that much
    further out, so the surface a plan predicts at a node ends, in the worst case, at a
    neighbour's node within that distance. Keeping the prediction at every node above the
    bounds of all its neighbours within ``radius_mm`` covers it (exactly for a wall moved
    sideways by at most the radius). Where the floor is flat and wide this changes nothing; at
    the floor's lateral edges (a vessel's side) the no-go region grows by the radius, and under
    a sloped floor the bound rises by slope x radius.
    """
    b = np.asarray(bound_z, dtype=np.float64)
    r = float(radius_mm)
    if not (np.isfinite(r) and r >= 0):
        raise ValueError(f"radius_mm: must be finite and >= 0, got {radius_mm!r}")
    if r == 0 or b.size == 0:
        return b.copy()
    ki, kj = int(np.floor(r / dy + 1e-9)), int(np.floor(r / dx + 1e-9))
    known = np.isfinite(b)
    if not known.any():
        return b.copy()
    # Only the floor's bounding box grown by the radius can change (a vessel under part of a
    # field: a few ms instead of ~14 for a 301 x 301 map at radius 5 nodes).
    rows, cols = np.flatnonzero(known.any(axis=1)), np.flatnonzero(known.any(axis=0))
    i0, i1 = max(rows[0] - ki, 0), min(rows[-1] + ki + 1, b.shape[0])
    j0, j1 = max(cols[0] - kj, 0), min(cols[-1] + kj + 1, b.shape[1])
    full = np.full(b.shape, np.nan)
    full[i0:i1, j0:j1] = _dilate_box(np.where(known, b, -np.inf)[i0:i1, j0:j1], ki, kj, dx, dy, r)
    return full


def _dilate_box(src, ki: int, kj: int, dx: float, dy: float, r: float):
    out = src.copy()
    ny, nx = src.shape
    for di in range(-ki, ki + 1):
        for dj in range(-kj, kj + 1):
            if (di == 0 and dj == 0) or (di * dy) ** 2 + (dj * dx) ** 2 > r * r * (1 + 1e-12):
                continue
            # out[i, j] = max(out[i, j], src[i + di, j + dj]) where the neighbour exists
            o = out[max(0, -di) : ny - max(0, di), max(0, -dj) : nx - max(0, dj)]
            np.maximum(o, src[max(0, di) : ny - max(0, -di), max(0, dj) : nx - max(0, -dj)], out=o)
    out[np.isneginf(out)] = np.nan
    return out


def lateral_margin(models, rel: float) -> float:
    """The lateral part of the floor margin (mm): ``rel`` x the largest reach radius of the
    models (:func:`reach_radius`): a crater up to ``rel`` wider than predicted, as the relative
    part allows it to be ``rel`` deeper."""
    radii = [reach_radius(m) for m in models]
    return float(rel) * max(radii) if radii else 0.0


def _setting_name(path) -> str:
    """Interface 2: ``models/<setting>-H<h>.json`` -> ``<setting>``."""
    import re
    from pathlib import Path

    stem = Path(path).stem
    return re.sub(r"-H\d+$", "", stem)


def _load_models(models) -> tuple[list, list[dict]]:
    from pathlib import Path

    from .model import DepthModel

    if models is None or isinstance(models, (str, bytes)) or not hasattr(models, "__iter__"):
        models = [models] if models is not None else []
    models = list(models)
    if not models:
        raise ValueError("models: needs at least one depth model (a DepthModel or a model .json file)")
    out, entries = [], []
    for k, m in enumerate(models):
        if isinstance(m, (str, Path)):
            p = Path(m)
            out.append(DepthModel.load(p))
            entries.append({"name": _setting_name(p), "file": str(m)})
        elif isinstance(m, DepthModel):
            out.append(m)
            entries.append({"name": f"model-{k}", "file": None})
        else:
            raise TypeError(f"models[{k}]: expected a DepthModel or a path to a model .json file, got {type(m).__name__}")
    return out, entries


def derived_floor_margin_rel(models) -> tuple[float, str]:
    """The relative floor margin :func:`plan_resection` uses when none is given, for these models
    (DepthModel objects or model file paths), and the sentence the plan reports about it."""
    dms = _load_models(models)[0]
    return _margin_from_models(dms, relative_rmse, FLOOR_MARGIN_REL, "relative to their depth at the axis ({:.4f})")


def _margin_from_models(models, measure, fallback: float, what: str) -> tuple[float, str]:
    """MARGIN_RMSE_FACTOR x the largest of ``measure(model)`` over the models that carry it, or
    ``fallback``; with the sentence the plan reports (``what`` formats the largest value)."""
    vals = [r for r in (measure(m) for m in models) if r is not None]
    if not vals:
        return fallback, "fallback: no model file carries a measured error"
    return MARGIN_RMSE_FACTOR * max(vals), f"{MARGIN_RMSE_FACTOR:g} x the largest validation RMSE of the models {what.format(max(vals))}"


def measured_rmse(model) -> float | None:
    """The model's measured error (mm): sqrt of the best validation MSE its fit recorded
    (``fit_info['val_mse_mm2']``, written by ``fit_depth_model`` / ``reproduce``), or None."""
    info = getattr(model, "fit_info_", None) or {}
    val = info.get("val_mse_mm2")
    try:
        v = np.asarray(val, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return None
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    return float(np.sqrt(v.min()))


class ResectionPlan:
    """The outcome of :func:`plan_resection`.

    Attributes
    ----------
    shots : list of dict
        In firing order: ``center_mm`` (where the beam axis meets the predicted surface at the
        moment of the shot, mm), ``incident_vector`` (unit, into the tissue), ``model`` (index
        into ``models``).
    models : list of dict
        ``{"name", "file"}`` of each depth model (the laser setting's name: the file stem less
        ``-H<h>``; ``file`` as given, None for an in-memory model).
    predicted : HeightMap
        The predicted final surface on the surface grid (``predict_shots`` of the shots).
    metrics : ResectionMetrics
        ``resection_metrics(surface, predicted, target, floor)``: the spec's figures in prediction.
    status, success, message
        How the run ended (``converged``, ``nothing_to_remove``: success; ``max_shots``,
        ``max_iterations``: a limit stopped it).
    floor_margin_mm, floor_margin_rel, floor_margin_lateral_mm, margin_source
        The safety margin kept above the floor (fixed part, mm; relative part, a fraction of
        the depth cut at a floor node; lateral part, mm: the bound of every node within it
        holds at a node) and where it came from.
    unreachable_mm3
        Target volume below the floor plus margin, left uncut.
    nit, nfev, insertions, removals, reseats, lookaheads, qp_solves, cost, cost_empty, time_s
        Counts (``lookaheads``: look-ahead insertions kept), the surrogate cost (mm^3) at the plan and for the empty plan, wall time (s).
    phase_s : dict
        Seconds of the core's phases: ``insertion`` (scoring candidates), ``compose``
        (composed predictions), ``evaluate`` (cost and constraints), ``normal_equations``,
        ``qp`` (the step problems).
    """

    def __init__(self, **kw):
        self.__dict__.update(kw)

    def to_dict(self) -> dict:
        """The spec's plan JSON (plus a ``planner`` block that readers may ignore)."""
        return {
            "format": PLAN_FORMAT,
            "version": PLAN_VERSION,
            "models": self.models,
            "shots": self.shots,
            "predicted": self.metrics.to_dict(),
            "planner": {
                "status": self.status,
                "success": self.success,
                "message": self.message,
                "floor_margin_mm": self.floor_margin_mm,
                "floor_margin_rel": self.floor_margin_rel,
                "floor_margin_lateral_mm": self.floor_margin_lateral_mm,
                "margin_source": self.margin_source,
                "unreachable_mm3": self.unreachable_mm3,
                "max_tilt_deg": self.max_tilt_deg,
                "nit": self.nit,
                "nfev": self.nfev,
                "insertions": self.insertions,
                "removals": self.removals,
                "reseats": self.reseats,
                "lookaheads": self.lookaheads,
                "qp_solves": self.qp_solves,
                "cost_mm3": self.cost,
                "cost_empty_mm3": self.cost_empty,
                "time_s": self.time_s,
                "phase_s": self.phase_s,
            },
        }

    def save(self, path, *, overwrite: bool = False):
        """Writes the plan JSON; ``FileExistsError`` if ``path`` exists and not ``overwrite``."""
        import json

        from ._files import atomic_write

        return atomic_write(path, json.dumps(self.to_dict(), indent=1), overwrite=overwrite)

    def __repr__(self) -> str:
        m = self.metrics
        return f"ResectionPlan({len(self.shots)} shots, status={self.status!r}, predicted dice {m.dice:.4f})"


def plan_resection(
    surface,
    target,
    models,
    *,
    floor=None,
    max_shots: int = 60,
    max_tilt_deg: float = 0.0,
    floor_margin_mm: float | None = None,
    floor_margin_rel: float | None = None,
    floor_margin_lateral_mm: float | None = None,
    overcut_weight: float = 1.0,
    delta_mm: float = 0.005,
    min_gain_mm3: float | None = None,
    max_iter: int = 400,
    refine_iter: int = 3,
    reseat_passes: int = 0,
    ftol: float | None = None,
    lookahead: int = 0,
) -> ResectionPlan:
    """Plans the shots that carve ``target`` out of ``surface`` without crossing ``floor``.

    The planner (Rust core, ``docs/resection-planner.md``) minimises a smooth surrogate of
    undercut + ``overcut_weight`` x overcut over all shots jointly (greedy insertion trying every
    model, projected Gauss-Newton with the floor as linear inequalities, removal and re-seating
    of shots that do not pay); every returned plan keeps the predicted surface at or above
    ``floor + margin + floor_margin_rel x (the depth cut at the node)`` (nodes already below
    it are not lowered).

    Parameters
    ----------
    surface, target, floor : HeightMap, .npz path or (x, y, z) tuple
        The measured surface, the wanted final surface and the optional no-go floor (mm).
        ``target`` and ``floor`` are sampled on the surface grid (absent outside their extent).
    models : list of DepthModel or model .json paths
        The laser settings; shot ``model`` indices follow this order.
    max_shots : int
        Most shots in the plan (a limit: status ``max_shots`` when it stopped the run).
    max_tilt_deg : float
        Largest beam tilt from the vertical (degrees, 0..60; 0 = vertical shots).
    floor_margin_mm : float, optional
        Safety margin above the floor (mm). Default: ``MARGIN_RMSE_FACTOR`` x the largest
        measured validation RMSE of the models (:func:`measured_rmse`), else
        ``FALLBACK_MARGIN_MM``; reported on the result.
    floor_margin_rel : float, optional
        Relative part of the margin (0..10): at a floor node the plan keeps
        ``floor_margin_mm + floor_margin_rel x`` the depth it cuts there, so a cut up to that
        fraction deeper than predicted still keeps ``floor_margin_mm``
        (:func:`effective_floor`); 0: the fixed margin alone. Default: ``MARGIN_RMSE_FACTOR``
        x the largest measured error of the models relative to their depth at the axis
        (:func:`relative_rmse`), else ``FLOOR_MARGIN_REL``; reported on the result.
    floor_margin_lateral_mm : float, optional
        Lateral part of the margin (mm, >= 0): the bound at a node is the highest bound within
        this distance (:func:`dilate_floor`), so a crater whose wall comes out that much further
        sideways than predicted still keeps the margin. Default: ``floor_margin_rel`` x the
        largest reach radius of the models (:func:`lateral_margin`); 0: off. Reported on the
        result.
    overcut_weight, delta_mm, min_gain_mm3, max_iter, refine_iter, reseat_passes
        Cost weight of overcut, pseudo-Huber scale (mm), the smallest cost decrease for which a
        shot pays (mm^3; default 1e-3 of the empty plan's cost), the Gauss-Newton iteration
        limit, iterations per insertion, re-seating passes.
    lookahead : int
        When no insertion pays on its own, the best candidate of each of the ``lookahead``
        best models is inserted anyway and the plan refined jointly; one that then pays is kept
        and the insertion resumes (0: off).
    ftol : float, optional
        Convergence of a joint refinement: an accepted step lowering the cost by less than this
        fraction of it (default: the core's, ``docs/resection-planner.md``).

    Returns
    -------
    ResectionPlan

    Raises
    ------
    ValueError, TypeError, FileNotFoundError
        No model, a file that is not a depth model, a surface without known nodes, a target (or
        floor) with no known value on the surface grid (a NaN or non-overlapping map), bad
        settings (naming the argument).
    """
    from .heightmap import resection_metrics

    surface = load_height_map(surface, "surface")
    target_hm = load_height_map(target, "target")
    floor_hm = load_height_map(floor, "floor") if floor is not None else None
    dms, entries = _load_models(models)
    nets = [_net(m, k) for k, m in enumerate(dms)]
    if not np.any(np.isfinite(surface.z)):
        raise ValueError(f"surface: {surface.source} has no known height (all NaN)")
    t = target_hm.resample(surface)
    if not np.any(np.isfinite(t.z) & np.isfinite(surface.z)):
        raise ValueError(f"target: {target_hm.source} has no known value on the surface grid of {surface.source} (all NaN, or no overlap)")
    fz = None
    if floor_hm is not None:
        f = floor_hm.resample(surface)
        if not np.any(np.isfinite(f.z)):
            raise ValueError(f"floor: {floor_hm.source} has no known value on the surface grid of {surface.source} (all NaN, or no overlap)")
        fz = np.ascontiguousarray(f.z, dtype=np.float64)
    if floor_margin_mm is None:
        margin, source = _margin_from_models(dms, measured_rmse, FALLBACK_MARGIN_MM, "({:.4f} mm)")
    else:
        margin = float(floor_margin_mm)
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"floor_margin_mm: must be finite and >= 0, got {floor_margin_mm!r}")
        source = "set by the caller"
    if floor_margin_rel is None:
        rel, rel_source = derived_floor_margin_rel(dms)
    else:
        rel = floor_margin_rel
        if isinstance(rel, bool) or not isinstance(rel, (int, float, np.integer, np.floating)) or not (np.isfinite(rel) and 0 <= rel <= 10):
            raise ValueError(f"floor_margin_rel: must be a number in [0, 10], got {floor_margin_rel!r}")
        rel_source = "set by the caller"
    rel = float(rel)
    source += f"; plus {rel:.4g} x the depth cut at each floor node ({rel_source})"
    if floor_margin_lateral_mm is None:
        lateral = lateral_margin(dms, rel)
        lat_source = f"{rel:.4g} x the largest reach radius of the models"
    else:
        lateral = floor_margin_lateral_mm
        if isinstance(lateral, bool) or not isinstance(lateral, (int, float, np.integer, np.floating)) or not (np.isfinite(lateral) and lateral >= 0):
            raise ValueError(f"floor_margin_lateral_mm: must be a finite number >= 0, got {floor_margin_lateral_mm!r}")
        lateral = float(lateral)
        lat_source = "set by the caller"
    if lateral > 0:
        source += f"; within {lateral:.4f} mm sideways ({lat_source})"
    core_margin = margin
    if fz is not None and (rel > 0 or lateral > 0):
        # the per-node bound folds every part of the margin into the floor the core sees
        fz = effective_floor(surface.z, fz, margin, rel)
        if lateral > 0:
            fz = dilate_floor(fz, abs(float(surface.x[1] - surface.x[0])), abs(float(surface.y[1] - surface.y[0])), lateral)
        fz = np.ascontiguousarray(fz)
        core_margin = 0.0
    for name, v in (("max_shots", max_shots), ("max_iter", max_iter), ("refine_iter", refine_iter), ("reseat_passes", reseat_passes), ("lookahead", lookahead)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name}: expected an integer >= 0, got {v!r}")
    grid, z = _surface_arrays(surface)
    r = _core.plan_resection(
        grid,
        z,
        np.ascontiguousarray(t.z, dtype=np.float64),
        fz,
        nets,
        max_shots=int(max_shots),
        max_tilt_deg=float(max_tilt_deg),
        floor_margin=core_margin,
        overcut_weight=float(overcut_weight),
        delta=float(delta_mm),
        min_gain=None if min_gain_mm3 is None else float(min_gain_mm3),
        max_iter=int(max_iter),
        refine_iter=int(refine_iter),
        reseat_passes=int(reseat_passes),
        ftol=None if ftol is None else float(ftol),
        lookahead=int(lookahead),
    )
    shots = [
        {"center_mm": [float(v) for v in c], "incident_vector": [float(v) for v in d], "model": int(m)}
        for c, d, m in zip(r["centers"], r["directions"], r["models"])
    ]
    predicted = surface.with_z(r["predicted"], source=f"plan prediction on {surface.source}")
    metrics = resection_metrics(surface, predicted, target_hm, floor_hm)
    return ResectionPlan(
        shots=shots,
        models=entries,
        predicted=predicted,
        metrics=metrics,
        status=r["status"],
        success=bool(r["success"]),
        message=r["message"],
        floor_margin_mm=margin,
        floor_margin_rel=rel,
        floor_margin_lateral_mm=lateral,
        margin_source=source,
        unreachable_mm3=float(r["unreachable_mm3"]),
        max_tilt_deg=float(max_tilt_deg),
        nit=r["nit"],
        nfev=r["nfev"],
        insertions=r["insertions"],
        removals=r["removals"],
        reseats=r["reseats"],
        lookaheads=r["lookaheads"],
        qp_solves=r["qp_solves"],
        cost=r["cost"],
        cost_empty=r["cost_empty"],
        time_s=r["time_s"],
        phase_s={k: float(v) for k, v in r["phase_s"].items()},
    )


def load_surface(value, *, progress: bool = False) -> HeightMap:
    """A surface from a height-map ``.npz``, a ``reconstruction.npz`` or an OCT scan folder
    (reconstructed first with the default robust detector)."""
    from pathlib import Path

    p = Path(value)
    if p.is_dir() or p.name == "scan.json":
        from .oct import read_scan, reconstruct

        rec = reconstruct(read_scan(p, progress=progress), progress=progress)
        return HeightMap(rec.x, rec.y, rec.height_map, source=f"reconstruction of {p}")
    return HeightMap.load(p)


def resect_main(args) -> int:
    """``cavityplan resect``: plan, save the plan JSON, print the plan and its predicted figures."""
    import json
    from pathlib import Path

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise FileExistsError(f"--out: {out} exists; pass --overwrite to replace it")
    ins = [Path(args.surface), Path(args.target)] + [Path(m) for m in args.model] + ([Path(args.floor)] if args.floor else [])
    for p in ins:
        if p.exists() and out.resolve() == p.resolve():
            raise ValueError(f"--out: {out} is one of the inputs")
    surface = load_surface(args.surface, progress=not args.no_progress)
    plan = plan_resection(
        surface,
        args.target,
        args.model,
        floor=args.floor,
        max_shots=args.max_shots,
        max_tilt_deg=args.max_tilt_deg,
        floor_margin_mm=args.floor_margin,
        floor_margin_rel=args.floor_margin_rel,
        floor_margin_lateral_mm=args.floor_margin_lateral,
        lookahead=args.lookahead,
        reseat_passes=args.reseat_passes,
    )
    plan.save(out, overwrite=args.overwrite)
    print(f"plan: {len(plan.shots)} shot(s), status {plan.status} ({plan.message})")
    for k, s in enumerate(plan.shots):
        c, v = s["center_mm"], s["incident_vector"]
        print(f"  {k:3d}  model {s['model']} ({plan.models[s['model']]['name']})  center ({c[0]:+.4f}, {c[1]:+.4f}, {c[2]:+.4f}) mm  v ({v[0]:+.4f}, {v[1]:+.4f}, {v[2]:+.4f})")
    print(f"floor margin {plan.floor_margin_mm:.4f} mm + {plan.floor_margin_rel:.4g} x the cut, within {plan.floor_margin_lateral_mm:.4f} mm sideways ({plan.margin_source}); unreachable {plan.unreachable_mm3:.4f} mm^3; plan time {plan.time_s:.3f} s")
    print("predicted: " + json.dumps(plan.metrics.to_dict()))
    print(f"wrote {out}")
    return 0


def add_resect_parser(sub) -> None:
    """Registers ``cavityplan resect`` on the CLI's subparsers."""
    from ._options import number

    r = sub.add_parser(
        "resect",
        help="plan a volumetric resection: shots that carve a target surface, never below a floor",
        description="Plans the shots (positions, tilts, laser settings) that carve --target out of --surface without taking the predicted surface below --floor plus a safety margin; writes the plan JSON of shared/spec/resection.md.",
    )
    r.add_argument("--surface", required=True, metavar="S", help="surface: height-map .npz, reconstruction.npz or an OCT scan folder (reconstructed first)")
    r.add_argument("--target", required=True, metavar="T", help="target (wanted final surface) height-map .npz")
    r.add_argument("--model", required=True, action="append", metavar="M.json", help="depth-model file (repeat for several laser settings; shot 'model' indices follow this order)")
    r.add_argument("--floor", metavar="F", help="no-go floor height-map .npz")
    r.add_argument("--max-shots", type=number(int, min=0, max=100000, what="a shot count (integer)"), default=60, metavar="N", help="most shots in the plan (default 60)")
    r.add_argument("--max-tilt-deg", type=number(float, min=0.0, max=60.0, what="a tilt in degrees"), default=0.0, metavar="A", help="largest beam tilt from the vertical, degrees (default 0: vertical)")
    r.add_argument("--floor-margin", type=number(float, min=0.0, what="a margin in mm"), default=None, metavar="MM", help="safety margin above the floor, mm (default: 2 x the models' validation RMSE, else 0.05)")
    r.add_argument("--floor-margin-rel", type=number(float, min=0.0, max=10.0, what="a fraction of the cut"), default=None, metavar="REL", help=f"relative margin: at a floor node also keep this fraction of the depth cut there (default: 2 x the models' validation RMSE relative to their depth at the axis, else {FLOOR_MARGIN_REL:g}; 0: the fixed margin only; 0.2 for a plan fired whole without a rescan, or on a tissue the models were not fitted on: docs/resection-planner.md)")
    r.add_argument("--floor-margin-lateral", type=number(float, min=0.0, max=10.0, what="a distance in mm"), default=None, metavar="MM", help="lateral margin: the floor bound of every node within MM holds at a node (a crater wall that far further out than predicted keeps the margin; default: the relative margin x the largest reach radius of the models; 0: off)")
    r.add_argument("--lookahead", type=number(int, min=0, max=100, what="a count of look-ahead shots (integer)"), default=0, metavar="N", help="when no shot pays on the current surface, try the N best insertions with a refinement around them (default 0; with --reseat-passes 1 the held-out mean dice rose 0.006 at 3-8x the plan time: docs/resection.md)")
    r.add_argument("--reseat-passes", type=number(int, min=0, max=100, what="a pass count (integer)"), default=0, metavar="N", help="passes that move each shot to the best insertion point of the plan without it, kept where the cost falls (default 0)")
    r.add_argument("--out", required=True, metavar="PLAN.json", help="plan file to write")
    r.add_argument("--overwrite", action="store_true", help="replace an existing plan file")
    r.add_argument("--no-progress", action="store_true", help="no progress bars (reconstruction of a scan folder)")
    r.set_defaults(func=resect_main)


# -- closed-loop depth correction ----------------------------------------------------------------

#: Prior strength of :func:`estimate_depth_gains`: the uncalibrated model counts as this many
#: observed shots of its setting (docs/resection-planner.md says how it was chosen).
GAIN_PRIOR_SHOTS = 4.0
#: Range a depth gain is clipped to.
GAIN_BOUNDS = (0.5, 2.0)


def scale_depth_model(model, gain: float):
    """The depth model with every depth multiplied by ``gain`` (> 0): f(s) and the slope term,
    so ``depth_on_surface`` of the copy is ``gain`` times the original's (the output range
    ``d_range`` and the absorption length scale; the reach radius does not change).

    Raises ``TypeError`` for a non-model and ``ValueError`` for a gain that is not a finite
    number > 0."""
    from .model import DepthModel

    if not isinstance(model, DepthModel):
        raise TypeError(f"model: expected a DepthModel, got {type(model).__name__}")
    g = float(gain) if isinstance(gain, (int, float, np.integer, np.floating)) and not isinstance(gain, bool) else float("nan")
    if not (np.isfinite(g) and g > 0):
        raise ValueError(f"gain: expected a finite number > 0, got {gain!r}")
    m = DepthModel(
        model.w1, model.b1, model.w2, model.b2, model.s_range, g * np.asarray(model.d_range),
        absorption_length_mm=g * model.absorption_length_mm, normal_scale_mm=model.normal_scale_mm,
    )
    m.fit_info_ = dict(model.fit_info_) if model.fit_info_ is not None else None
    return m


class DepthCorrection:
    """Outcome of :func:`estimate_depth_gains`.

    Attributes
    ----------
    gains : ndarray (M,)
        Shrunk depth gain of each model (1 where the model was not observed).
    raw_gains : ndarray (M,)
        The same without the prior (NaN where not observed), for reporting.
    shots : ndarray (M,) of int
        Shots of each model in the observations.
    offsets_mm : ndarray (R,)
        Height offset of each round's observation (a scan bias; nuisance).
    rms_before_mm, rms_after_mm : float
        RMS of observed - predicted over the observed nodes with gains 1 and with ``gains``.
    """

    def __init__(self, **kw):
        self.__dict__.update(kw)

    def models(self, models) -> list:
        """The models scaled by their gains."""
        return [scale_depth_model(m, float(g)) for m, g in zip(models, self.gains)]

    def to_dict(self) -> dict:
        return {
            "gains": [round(float(g), 5) for g in self.gains],
            "raw_gains": [None if not np.isfinite(g) else round(float(g), 5) for g in self.raw_gains],
            "shots": [int(n) for n in self.shots],
            "offsets_mm": [round(float(c), 6) for c in self.offsets_mm],
            "rms_before_mm": round(float(self.rms_before_mm), 6),
            "rms_after_mm": round(float(self.rms_after_mm), 6),
        }

    def __repr__(self) -> str:
        return f"DepthCorrection(gains={np.round(self.gains, 4).tolist()}, shots={self.shots.tolist()})"


# Gate of a rescan (gate_rescan): a node is refused where the scan says less was removed than
# the smallest depth gain the correction allows (GAIN_BOUNDS[0]) times the predicted removal,
# less SCAN_TOL_MM (about the reconstruction's 99th-percentile error on crater walls, 0.09 mm on
# the held-out vessel case's good scans), or where it says the surface rose by more than that.
SCAN_TOL_MM = 0.1


def _same_grid_maps(ref_name: str, ref: HeightMap, **maps) -> None:
    for name, m in maps.items():
        if not ref.same_grid(m):
            raise ValueError(f"{name}: expected the grid of {ref_name} ({ref.shape[0]} x {ref.shape[1]} nodes), got {m.shape[0]} x {m.shape[1]} (resample it first)")


def gate_rescan(seen, before, predicted, *, low_gain: float | None = None, tol_mm: float = SCAN_TOL_MM):
    """A rescan with the nodes no plausible cut explains set to NaN, and how many they are.

    For a closed loop that replans from OCT rescans: ``before`` is the surface the shots were
    fired on (as the loop knew it), ``predicted`` the models' prediction of the shots on it
    (:func:`predict_shots`), ``seen`` the rescan, all on one grid. Ablation only removes
    material, and a shot removes at least ``low_gain`` (default: the depth correction's lower
    gain bound, ``GAIN_BOUNDS[0]`` = 0.5) times what its model predicts, so a node that reads the
    surface higher than ``before - low_gain * (before - predicted) + tol_mm`` is a reconstruction
    error (e.g. a reference-reflection line across a crater taken for the surface: on held-out
    case 08-vessel, ``simulate-resection --seed 1``, 0.7 mm of predicted removal read as none
    over the vessel, and a loop without the gate cut 0.60 mm into it). Fill refused nodes like
    unseen ones and keep them out of :func:`estimate_depth_gains`. Readings deeper than
    predicted are kept: they are what a closed loop is for, and they can only make a planner
    leave more over a floor.

    Returns
    -------
    (HeightMap, int)
        The gated rescan and the number of refused nodes.
    """
    seen = load_height_map(seen, "seen")
    before = load_height_map(before, "before")
    predicted = load_height_map(predicted, "predicted")
    _same_grid_maps("before", before, seen=seen, predicted=predicted)
    lo = GAIN_BOUNDS[0] if low_gain is None else low_gain
    for name, v in (("low_gain", lo), ("tol_mm", tol_mm)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
            raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
    b = before.z
    p = np.where(np.isfinite(predicted.z), predicted.z, b)
    removal = np.maximum(b - p, 0.0)
    z = seen.z
    with np.errstate(invalid="ignore"):
        bad = np.isfinite(z) & np.isfinite(b) & (z > b - float(lo) * removal + float(tol_mm))
    n = int(np.count_nonzero(bad))
    if not n:
        return seen, 0
    return seen.with_z(np.where(bad, np.nan, z)), n


def floor_safe_surface(measured, expected, floor):
    """Over the floor's nodes the lower of ``measured`` and ``expected``; elsewhere ``measured``.

    For a closed loop: ``measured`` is the rescan (gated, :func:`gate_rescan`, and filled),
    ``expected`` the previous surface advanced by the prediction of the shots fired since. The
    planner keeps floor + margin below the surface it is given, so a surface read too high over a
    floor makes it cut into the floor; the lower of the two can only make it believe less is left
    there (where the models cut too shallow the rescan is the lower and is used). Off the floor
    the rescan is used as it is. ``floor`` None (or all NaN) returns ``measured``.
    """
    measured = load_height_map(measured, "measured")
    if floor is None:
        return measured
    expected = load_height_map(expected, "expected")
    floor = load_height_map(floor, "floor")
    _same_grid_maps("measured", measured, expected=expected, floor=floor)
    f = np.isfinite(floor.z)
    if not f.any():
        return measured
    z = measured.z.copy()
    e = expected.z
    use = f & np.isfinite(e) & np.isfinite(z)
    z[use] = np.minimum(z[use], e[use])
    return measured.with_z(z)


def estimate_depth_gains(rounds, models, *, prior_shots: float = GAIN_PRIOR_SHOTS, bounds=GAIN_BOUNDS, iterations: int = 3, fd_step: float = 0.02) -> DepthCorrection:
    """Estimates a depth gain per model from what fired shots actually removed.

    Each round is ``(before, after, shots)``: the surface the shots were fired on (as the
    planner saw it), the surface measured after them (NaN where the scan saw nothing) and the
    shots (``(center_mm, incident_vector, model_index)`` or the plan file's dicts). The
    observed surface is modelled as ``predict_shots(before, shots, [gain_m x model_m]) + c_r``
    (a height offset per round absorbs a scan bias); the gains minimise the squared residual
    over the observed nodes (area-weighted, Huber-weighted at 3 robust sigmas of the residual
    where the shots reach, so a few lost scan nodes on a steep wall do not steer it) plus the
    prior ``lambda_m (g_m - 1)^2`` that shrinks toward the uncalibrated model: ``lambda_m`` is
    ``prior_shots`` times the information (sum of squared sensitivities) of one observed shot
    of model m, so with n shots of a setting its gain moves about n / (n + prior_shots) of the
    way from 1 to the data's value. Gauss-Newton with forward differences in the gains (the
    composition is linear in them for vertical shots without a slope term), clipped to
    ``bounds``.

    Raises
    ------
    ValueError, TypeError
        No model, a bad shot, a bad setting (naming the argument).
    """
    models = list(models) if models is not None else []
    if not models:
        raise ValueError("models: needs at least one DepthModel")
    for k, m in enumerate(models):
        _net(m, k)
    if isinstance(prior_shots, bool) or not isinstance(prior_shots, (int, float)) or not (np.isfinite(prior_shots) and prior_shots >= 0):
        raise ValueError(f"prior_shots: expected a finite number >= 0, got {prior_shots!r}")
    lo, hi = (float(b) for b in bounds)
    if not (0 < lo <= 1 <= hi and np.isfinite(hi)):
        raise ValueError(f"bounds: expected (lo, hi) with 0 < lo <= 1 <= hi, got {bounds!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations: expected an integer >= 1, got {iterations!r}")
    M = len(models)
    obs = []
    nshots = np.zeros(M, dtype=int)
    for r, item in enumerate(rounds):
        try:
            before, after, shots = item
        except (TypeError, ValueError):
            raise ValueError(f"rounds[{r}]: expected (before, after, shots)") from None
        before = load_height_map(before, f"rounds[{r}].before")
        after = load_height_map(after, f"rounds[{r}].after").resample(before)
        c, v, mi = normalize_shots(shots, M)
        if not mi:
            continue
        for m in mi:
            nshots[m] += 1
        mask = np.isfinite(after.z) & np.isfinite(before.z)
        obs.append((before, after.z, (c, v, mi), mask))
    R = len(obs)
    present = [m for m in range(M) if nshots[m] > 0]
    g = np.ones(M)
    raw = np.full(M, np.nan)
    offs = np.zeros(R)
    if not present or R == 0:
        return DepthCorrection(gains=g, raw_gains=raw, shots=nshots, offsets_mm=offs, rms_before_mm=0.0, rms_after_mm=0.0)

    def predict(k, gains):
        before, _, (c, v, mi), _ = obs[k]
        sc = [scale_depth_model(models[m], gains[m]) if m in mi else models[m] for m in range(M)]
        grid, z = _surface_arrays(before)
        out, _, _ = _core.predict_shots(grid, z, c, v, mi, [s._net for s in sc])
        return out

    def residuals(gains, offsets):
        res = []
        for k, (_b, az, _, mask) in enumerate(obs):
            p = predict(k, gains)
            ok = mask & np.isfinite(p)
            res.append((np.where(ok, az - p - offsets[k], 0.0), ok, p))
        return res

    cell = [o[0].dx * o[0].dy for o in obs]
    rms0 = None
    lam = np.zeros(M)
    for it in range(iterations + 1):
        res = residuals(g, offs)
        sq = sum(float(np.sum(r[0] ** 2)) * cell[k] for k, r in enumerate(res))
        area = sum(float(np.count_nonzero(r[1])) * cell[k] for k, r in enumerate(res))
        rms = float(np.sqrt(sq / area)) if area > 0 else 0.0
        if rms0 is None:
            rms0 = rms
        if it == iterations:
            break
        n = M + R
        A = np.zeros((n, n))
        b = np.zeros(n)
        sens = []
        for k, (_b, _az, (_c, _v, mi), _m) in enumerate(obs):
            rk, ok, p = res[k]
            J = np.zeros((n,) + rk.shape)
            for m in set(mi):
                gp = g.copy()
                gp[m] += fd_step
                pm = predict(k, gp)
                J[m] = np.where(ok & np.isfinite(pm), (pm - p) / fd_step, 0.0)
            J[M + k] = ok.astype(float)
            touched = np.any(J[:M] != 0, axis=0)
            w = ok.astype(float)
            if np.count_nonzero(touched) > 10:
                med = np.median(rk[touched])
                sig = 1.4826 * np.median(np.abs(rk[touched] - med))
                if sig > 0:
                    a = np.abs(rk) / (3.0 * sig)
                    w = np.where(a > 1, 1.0 / np.maximum(a, 1e-300), 1.0) * w
            Jf = J.reshape(n, -1)
            wf = (w * cell[k]).ravel()
            A += (Jf * wf) @ Jf.T
            b += (Jf * wf) @ rk.ravel()
            sens.append(Jf[:M] ** 2 @ wf)
        if it == 0:
            info = np.sum(sens, axis=0)  # information of all observed shots at g = 1
            lam = np.where(nshots > 0, prior_shots * info / np.maximum(nshots, 1), 0.0)
            # the data's own value, for reporting: one unregularised step from 1
            try:
                d0 = np.linalg.lstsq(A + np.diag(np.where(nshots > 0, 0.0, 1.0).tolist() + [0.0] * R), b, rcond=None)[0]
                raw = np.where(nshots > 0, 1.0 + d0[:M], np.nan)
            except np.linalg.LinAlgError:
                pass
        P = A.copy()
        P[:M, :M] += np.diag(lam + np.where(nshots > 0, 0.0, 1.0))
        rhs = b.copy()
        rhs[:M] -= lam * (g - 1.0)
        try:
            step = np.linalg.solve(P, rhs)
        except np.linalg.LinAlgError:
            step = np.linalg.lstsq(P, rhs, rcond=None)[0]
        g = np.clip(g + np.where(nshots > 0, step[:M], 0.0), lo, hi)
        offs = offs + step[M:]
    return DepthCorrection(gains=g, raw_gains=np.clip(raw, lo, hi), shots=nshots, offsets_mm=offs, rms_before_mm=rms0, rms_after_mm=rms)
