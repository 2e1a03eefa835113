"""Resection cases: seeded problems in the format of ``shared/spec/resection.md``.

One folder per case holds ``surface.npz`` (the tissue surface now), ``target.npz``
(the wanted final surface), optionally ``floor.npz`` (the no-go floor, NaN where
there is none), ``case.json`` (tissue, available laser settings, description and
shape parameters) and ``figure.png`` (surface, target depth, floor). Targets are
analytic pockets (signed-distance shapes with smooth walls of a drawn wall angle),
not made by any depth model; their depths and widths need several overlapping
simulator shots (a single shot cuts ~0.4-0.9 mm deep and 1.3-2.0 mm wide).

Kinds (one case each per set): ``pocket`` (flat-floored rounded rectangle),
``bowl`` (paraboloid), ``trench`` (narrow capsule), ``l-shape`` (two rectangles),
``skim`` (wide and shallow), ``well`` (deep and narrow), ``protected`` (a pocket
with a protected zone beside it: a floor just under the surface there) and
``vessel`` (a pocket over part of a vessel: the vessel's top is a floor that binds
inside the target).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import cv2
import numpy as np

from .._files import atomic_write, check_outputs, replace_previous_run
from ..heightmap import HeightMap
from .dataset import MODELS
from .multishot import _check_seed
from .physics import TISSUES

__all__ = ["CASE_KINDS", "resection_case", "simulate_resection"]

CASE_FORMAT = "cavityplan-resection-case"
SET_FORMAT = "cavityplan-resection-cases"
GENERATOR = "cavityplan.simulate.resection_cases"
CASE_KINDS = ("pocket", "bowl", "trench", "l-shape", "skim", "well", "protected", "vessel")
#: Default field: 6 x 6 mm at 0.02 mm (301 x 301 nodes); quick: 4 x 4 mm at 0.04 mm.
FIELD_MM, STEP_MM = 6.0, 0.02
QUICK_FIELD_MM, QUICK_STEP_MM = 4.0, 0.04


def _rot(x, y, phi):
    c, s = math.cos(phi), math.sin(phi)
    return c * x + s * y, -s * x + c * y


def _sd_rect(X, Y, cx, cy, a, b, phi, rc):
    """Signed distance (mm, negative inside) to a rounded rectangle of half sizes a, b."""
    u, v = _rot(X - cx, Y - cy, phi)
    qx = np.abs(u) - (a - rc)
    qy = np.abs(v) - (b - rc)
    out = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return out + np.minimum(np.maximum(qx, qy), 0.0) - rc


def _sd_capsule(X, Y, x0, y0, x1, y1, r):
    dx, dy = x1 - x0, y1 - y0
    t = np.clip(((X - x0) * dx + (Y - y0) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return np.hypot(X - x0 - t * dx, Y - y0 - t * dy) - r


#: Rounding of the pockets' edges (Gaussian sigma, mm): no knife edges a laser could not cut.
EDGE_ROUNDING_MM = 0.1


def _walled(sd, depth, wall_deg, step):
    """Depth profile of a flat-floored pocket: walls of slope wall_deg from the outline inwards, edges rounded."""
    w = depth / math.tan(math.radians(wall_deg))
    D = (depth * np.clip(-sd / w, 0.0, 1.0)).astype(np.float32)
    D = cv2.GaussianBlur(D, (0, 0), sigmaX=EDGE_ROUNDING_MM / step, sigmaY=EDGE_ROUNDING_MM / step, borderType=cv2.BORDER_REPLICATE)
    return np.maximum(D.astype(np.float64), 0.0)


def _pre_surface(rng, X, Y) -> tuple[np.ndarray, dict]:
    """A gently tilted plane, sometimes gently curved (dome/bowl R 15-40 mm or a low wave)."""
    tilt = math.radians(rng.uniform(0.0, 3.0))
    az = rng.uniform(0.0, 2 * math.pi)
    Z = math.tan(tilt) * (X * math.cos(az) + Y * math.sin(az))
    desc = {"tilt_deg": round(math.degrees(tilt), 4), "tilt_azimuth_deg": round(math.degrees(az), 4)}
    kind = ("plane", "dome", "bowl", "wave")[int(rng.integers(4))]
    if kind in ("dome", "bowl"):
        R = rng.uniform(15.0, 40.0)
        sign = 1.0 if kind == "dome" else -1.0
        ax, ay = rng.uniform(-1.0, 1.0, 2)
        Z = Z + sign * (np.sqrt(R * R - (X - ax) ** 2 - (Y - ay) ** 2) - R)
        desc.update(radius_mm=round(R, 4), apex_mm=[round(float(ax), 4), round(float(ay), 4)])
    elif kind == "wave":
        A, lam, phi = rng.uniform(0.01, 0.03), rng.uniform(4.0, 8.0), rng.uniform(0, math.pi)
        Z = Z + A * np.sin(2 * math.pi * (X * math.cos(phi) + Y * math.sin(phi)) / lam)
        desc.update(amplitude_mm=round(A, 4), wavelength_mm=round(lam, 4), direction_deg=round(math.degrees(phi), 4))
    Z = Z - float(Z[Z.shape[0] // 2, Z.shape[1] // 2])
    desc["kind"] = kind
    return Z, desc


def _shape(kind: str, rng, X, Y, field: float, step: float) -> tuple[np.ndarray, np.ndarray | None, dict, str]:
    """(depth D >= 0 to remove, floor depth below the surface or None (NaN: no floor), params, description)."""
    k = field / FIELD_MM  # lateral sizes scale with the field (quick sets)
    c = rng.uniform(-0.3, 0.3, 2) * k
    phi = rng.uniform(0.0, math.pi)
    floor = None
    if kind == "pocket":
        a, b = rng.uniform(1.4, 1.9) * k, rng.uniform(1.2, 1.6) * k
        depth, wall = rng.uniform(0.8, 1.4), rng.uniform(40.0, 60.0)
        rc = rng.uniform(0.2, 0.5) * k
        D = _walled(_sd_rect(X, Y, c[0], c[1], a, b, phi, rc), depth, wall, step)
        p = {"center_mm": c, "half_sizes_mm": [a, b], "rotation_deg": math.degrees(phi), "corner_radius_mm": rc, "depth_mm": depth, "wall_deg": wall}
        text = f"flat-floored pocket {2 * a:.1f} x {2 * b:.1f} mm, {depth:.2f} mm deep, walls up to {wall:.0f} deg"
    elif kind == "bowl":
        R, depth = rng.uniform(1.4, 2.0) * k, rng.uniform(0.8, 1.3)
        r2 = ((X - c[0]) ** 2 + (Y - c[1]) ** 2) / (R * R)
        D = depth * np.maximum(1.0 - r2, 0.0)
        p = {"center_mm": c, "radius_mm": R, "depth_mm": depth}
        text = f"paraboloid bowl of radius {R:.2f} mm, {depth:.2f} mm deep"
    elif kind == "trench":
        L, r = rng.uniform(3.0, 3.8) * k, rng.uniform(0.7, 0.9)
        depth, wall = rng.uniform(0.4, 0.7), rng.uniform(35.0, 50.0)
        dx, dy = 0.5 * L * math.cos(phi), 0.5 * L * math.sin(phi)
        D = _walled(_sd_capsule(X, Y, c[0] - dx, c[1] - dy, c[0] + dx, c[1] + dy, r), depth, wall, step)
        p = {"center_mm": c, "length_mm": L, "half_width_mm": r, "direction_deg": math.degrees(phi), "depth_mm": depth, "wall_deg": wall}
        text = f"narrow trench {L:.1f} mm long, {2 * r:.1f} mm wide at the top, {depth:.2f} mm deep"
    elif kind == "l-shape":
        a1, b1 = rng.uniform(1.4, 1.8) * k, rng.uniform(0.75, 0.95) * k
        depth, wall = rng.uniform(0.6, 0.9), rng.uniform(40.0, 55.0)
        # The second arm: along the local y of the first, from its end.
        u0, v0 = -a1 + b1, b1 + a1 * 0.5
        ox, oy = c[0] + u0 * math.cos(phi) - v0 * math.sin(phi), c[1] + u0 * math.sin(phi) + v0 * math.cos(phi)
        a2 = 0.5 * a1 + b1
        sd = np.minimum(_sd_rect(X, Y, c[0], c[1], a1, b1, phi, 0.2 * k), _sd_rect(X, Y, ox, oy, b1, a2, phi, 0.2 * k))
        D = _walled(sd, depth, wall, step)
        p = {"center_mm": c, "arm1_half_sizes_mm": [a1, b1], "arm2_center_mm": [ox, oy], "arm2_half_sizes_mm": [b1, a2], "rotation_deg": math.degrees(phi), "depth_mm": depth, "wall_deg": wall}
        text = f"L-shaped pocket, arms {2 * a1:.1f} and {2 * a2:.1f} mm long, {2 * b1:.1f} mm wide, {depth:.2f} mm deep"
    elif kind == "skim":
        a, b = rng.uniform(1.8, 2.3) * k, rng.uniform(1.5, 2.0) * k
        depth, wall = rng.uniform(0.3, 0.45), rng.uniform(20.0, 35.0)
        D = _walled(_sd_rect(X, Y, c[0], c[1], a, b, phi, 0.6 * k), depth, wall, step)
        p = {"center_mm": c, "half_sizes_mm": [a, b], "rotation_deg": math.degrees(phi), "depth_mm": depth, "wall_deg": wall}
        text = f"wide shallow skim {2 * a:.1f} x {2 * b:.1f} mm, {depth:.2f} mm deep"
    elif kind == "well":
        R, depth = rng.uniform(0.9, 1.2), rng.uniform(1.5, 2.1)
        r2 = ((X - c[0]) ** 2 + (Y - c[1]) ** 2) / (R * R)
        D = depth * np.maximum(1.0 - r2, 0.0) ** 1.5
        p = {"center_mm": c, "radius_mm": R, "depth_mm": depth, "profile": "depth (1 - r^2/R^2)^1.5"}
        text = f"deep narrow well of radius {R:.2f} mm, {depth:.2f} mm deep"
    elif kind == "protected":
        a, b = rng.uniform(1.1, 1.4) * k, rng.uniform(1.0, 1.3) * k
        depth, wall = rng.uniform(0.7, 1.1), rng.uniform(40.0, 55.0)
        cc = c - np.array([0.9, 0.0]) * k
        D = _walled(_sd_rect(X, Y, cc[0], cc[1], a, b, 0.0, 0.3 * k), depth, wall, step)
        gap, rz = rng.uniform(0.4, 0.7), rng.uniform(0.5, 0.7) * k
        zc = np.array([cc[0] + a + gap + rz, cc[1]])
        inside = (X - zc[0]) ** 2 + (Y - zc[1]) ** 2 <= rz * rz
        margin = 0.02
        floor = np.where(inside, margin, np.nan)
        p = {"center_mm": cc, "half_sizes_mm": [a, b], "depth_mm": depth, "wall_deg": wall, "zone_center_mm": zc, "zone_radius_mm": rz, "zone_gap_mm": gap, "zone_floor_below_surface_mm": margin}
        text = f"pocket {2 * a:.1f} x {2 * b:.1f} mm, {depth:.2f} mm deep, with a protected disc of radius {rz:.2f} mm {gap:.2f} mm beside it (floor {1000 * margin:.0f} um under the surface)"
    elif kind == "vessel":
        a, b = rng.uniform(1.4, 1.8) * k, rng.uniform(1.2, 1.5) * k
        depth, wall = rng.uniform(1.0, 1.3), rng.uniform(40.0, 55.0)
        D = _walled(_sd_rect(X, Y, c[0], c[1], a, b, phi, 0.3 * k), depth, wall, step)
        rv = rng.uniform(0.25, 0.4)
        off = rng.uniform(0.2, 0.45) * b  # the vessel runs under part of the pocket, along its local x
        u, v = _rot(X - c[0], Y - c[1], phi)
        dist = np.abs(v - off)
        # Its top lies above the deepest target over it: the floor binds there.
        top = rng.uniform(0.55, 0.8) * float(D[dist < rv].max())
        floor = np.where(dist < rv, top + rv - np.sqrt(np.maximum(rv * rv - dist * dist, 0.0)), np.nan)
        p = {"center_mm": c, "half_sizes_mm": [a, b], "rotation_deg": math.degrees(phi), "depth_mm": depth, "wall_deg": wall, "vessel_radius_mm": rv, "vessel_top_below_surface_mm": top, "vessel_offset_mm": off}
        text = f"pocket {2 * a:.1f} x {2 * b:.1f} mm, {depth:.2f} mm deep, over a vessel of radius {rv:.2f} mm whose top lies {top:.2f} mm under the surface (the floor binds)"
    else:
        raise ValueError(f"kind: expected one of {', '.join(CASE_KINDS)}, got {kind!r}")
    return D, floor, _jsonable(p), text


def _jsonable(p: dict) -> dict:
    out = {}
    for key, v in p.items():
        if isinstance(v, (np.ndarray, list, tuple)):
            out[key] = [round(float(e), 6) for e in np.ravel(v)]
        elif isinstance(v, (float, np.floating)):
            out[key] = round(float(v), 6)
        else:
            out[key] = v
    return out


def resection_case(kind: str, *, seed: int, quick: bool = False, index: int = 0) -> dict:
    """One case (no files): ``{"surface", "target", "floor" (HeightMap or None), "case" (case.json)}``.

    Raises
    ------
    ValueError
        Unknown kind, negative seed.
    """
    seed = _check_seed(seed)
    if kind not in CASE_KINDS:
        raise ValueError(f"kind: expected one of {', '.join(CASE_KINDS)}, got {kind!r}")
    field, step = (QUICK_FIELD_MM, QUICK_STEP_MM) if quick else (FIELD_MM, STEP_MM)
    n = int(round(field / step)) + 1
    g = -0.5 * field + step * np.arange(n)
    X, Y = np.meshgrid(g, g)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11, CASE_KINDS.index(kind), index]))
    tissue = list(TISSUES.values())[int(rng.integers(len(TISSUES)))]
    Z, pre_desc = _pre_surface(rng, X, Y)
    D, floor_depth, params, text = _shape(kind, rng, X, Y, field, step)
    surface = HeightMap(g, g, Z, source="surface")
    target = HeightMap(g, g, Z - D, source="target")
    floor = None if floor_depth is None else HeightMap(g, g, Z - floor_depth, source="floor")
    settings = [name for name, m in MODELS.items() if m.tissue.name == tissue.name]
    A = step * step
    info = {
        "format": CASE_FORMAT,
        "version": 1,
        "kind": kind,
        "description": text,
        "tissue": tissue.name,
        "settings": settings,
        "files": {"surface": "surface.npz", "target": "target.npz", **({"floor": "floor.npz"} if floor is not None else {})},
        "grid": {"field_mm": field, "step_mm": step, "nodes": [n, n]},
        "pre_surface": pre_desc,
        "shape": params,
        "target_mm3": round(float(D.sum() * A), 6),
        "max_target_depth_mm": round(float(D.max()), 6),
        "generator": {"name": GENERATOR, "seed": seed, "quick": bool(quick), "index": index},
    }
    if floor is not None:
        fl = floor.z
        info["floor_nodes"] = int(np.isfinite(fl).sum())
        info["target_below_floor_mm3"] = round(float(np.nansum(np.maximum(fl - target.z, 0.0)) * A), 6)
    return {"surface": surface, "target": target, "floor": floor, "case": info}


def _panel(values: np.ndarray, title: str, unit: str, cmap: int, size: int = 300, shade=None) -> np.ndarray:
    """One colour-mapped panel (y up) with a title and a colour bar labelled with its range;
    NaN light grey, or darker grey where ``shade`` (the target's footprint)."""
    ok = np.isfinite(values)
    lo, hi = (float(values[ok].min()), float(values[ok].max())) if ok.any() else (0.0, 1.0)
    if hi - lo > 1e-9 * max(1.0, abs(hi)):
        u8 = np.where(ok, np.clip((values - lo) / (hi - lo) * 255.0, 0, 255), 0).astype(np.uint8)
    else:  # constant (to rounding): one colour
        u8 = np.full(values.shape, 128, np.uint8)
    img = cv2.applyColorMap(u8, cmap)
    img[~ok] = (235, 235, 235)
    if shade is not None:
        img[~ok & shade] = (190, 190, 190)
    img = cv2.resize(img[::-1], (size, size), interpolation=cv2.INTER_NEAREST)
    bar = cv2.applyColorMap(np.linspace(255, 0, size).astype(np.uint8)[:, None].repeat(14, axis=1), cmap)
    canvas = np.full((size + 60, size + 110, 3), 255, np.uint8)
    canvas[40 : 40 + size, 5 : 5 + size] = img
    canvas[40 : 40 + size, size + 15 : size + 29] = bar
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(canvas, title, (5, 26), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    if ok.any():
        cv2.putText(canvas, f"{hi:.3g}", (size + 33, 50), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, f"{lo:.3g}", (size + 33, 38 + size), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, unit, (size + 33, 45 + size // 2), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    else:
        cv2.putText(canvas, "none", (size // 2 - 20, 40 + size // 2), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def _figure(path: Path, case: dict) -> None:
    """surface z (um), target depth z - z* (mm) and the floor's depth below the surface (mm), side by side."""
    s, t, f = case["surface"], case["target"], case["floor"]
    panels = [
        _panel(s.z * 1000.0, "surface z", "um", cv2.COLORMAP_VIRIDIS),
        _panel(np.maximum(s.z - t.z, 0.0), "target depth z - z*", "mm", cv2.COLORMAP_MAGMA),
        _panel(
            s.z - f.z if f is not None else np.full(s.z.shape, np.nan),
            "floor depth below z (grey: target)",
            "mm",
            cv2.COLORMAP_CIVIDIS,
            shade=(s.z - t.z) > 1e-3,
        ),
    ]
    fig = np.concatenate(panels, axis=1)
    x0, x1, y0, y1 = s.extent
    info = case["case"]
    text = f"{info['kind']} ({info['tissue']}): {info['description']}"
    cut = text.rfind(" ", 0, 130) if len(text) > 130 else len(text)
    lines = [text[:cut], text[cut:].strip(), f"x {x0:g}..{x1:g} mm (right), y {y0:g}..{y1:g} mm (up), step {s.dx:g} mm"]
    lines = [ln for ln in lines if ln]
    head = np.full((8 + 20 * len(lines), fig.shape[1], 3), 255, np.uint8)
    for k, ln in enumerate(lines):
        grey = (80, 80, 80) if k == len(lines) - 1 else (0, 0, 0)
        cv2.putText(head, ln, (5, 18 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, grey, 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), np.concatenate([head, fig], axis=0)):
        raise OSError(f"{path}: could not write")


def _prepare(out: Path, overwrite: bool) -> None:
    # A manifest from before generator.files: the generator's own names in each case folder.
    def legacy(obj):
        return [f"{c.get('path')}/{f}" for c in obj.get("cases", []) if isinstance(c, dict) for f in CASE_FILES]

    replace_previous_run(out, overwrite, manifest="cases.json", fmt=SET_FORMAT, generator=GENERATOR, replaces="a set of cases", legacy=legacy)


#: The files :func:`simulate_resection` writes into a case folder (floor.npz where the kind has one).
CASE_FILES = ("surface.npz", "target.npz", "floor.npz", "case.json", "figure.png")


def simulate_resection(out, *, seed: int = 0, quick: bool = False, overwrite: bool = False, kinds=None, progress: bool = True) -> Path:
    """Writes a set of resection cases, one folder per kind, and ``cases.json``.

    Parameters
    ----------
    out : str or Path
        New or empty folder (or a previous set with ``overwrite``).
    seed : int
        Non-negative; same seed, same files.
    quick : bool
        4 x 4 mm fields at 0.04 mm (lateral sizes scaled by 2/3) instead of 6 x 6 mm at 0.02 mm.
    kinds : sequence of str, optional
        Subset of :data:`CASE_KINDS` (default all, in that order).

    Returns
    -------
    Path
        ``out``: ``cases.json`` and ``NN-<kind>/{surface,target[,floor]}.npz, case.json, figure.png``.

    Raises
    ------
    ValueError
        Unknown kinds, a negative seed.
    FileExistsError
        ``out`` not empty (and not a previous set to overwrite).
    """
    seed = _check_seed(seed)
    if kinds is None:
        kinds = list(CASE_KINDS)
    else:
        kinds = [kinds] if isinstance(kinds, str) else list(kinds)
        bad = [k for k in kinds if k not in CASE_KINDS]
        if bad or not kinds:
            raise ValueError(f"kinds: expected some of {', '.join(CASE_KINDS)}, got {kinds!r}")
    out = Path(out)
    _prepare(out, overwrite)
    from tqdm import tqdm

    t0 = time.perf_counter()
    entries = []
    for i, kind in enumerate(tqdm(kinds, desc="writing resection cases", unit="case", disable=not progress)):
        case = resection_case(kind, seed=seed, quick=quick, index=i)
        name = f"{i + 1:02d}-{kind}"
        d = out / name
        check_outputs([d / f for f in CASE_FILES], overwrite=False)
        d.mkdir(exist_ok=True)
        case["surface"].save(d / "surface.npz")
        case["target"].save(d / "target.npz")
        if case["floor"] is not None:
            case["floor"].save(d / "floor.npz")
        (d / "case.json").write_text(json.dumps(case["case"], indent=1) + "\n")
        _figure(d / "figure.png", case)
        entries.append({"path": name, "kind": kind, "tissue": case["case"]["tissue"], "target_mm3": case["case"]["target_mm3"], "floor": case["floor"] is not None})
    written = [f"{e['path']}/{f}" for e in entries for f in CASE_FILES if f != "floor.npz" or e["floor"]]
    gen = {"name": GENERATOR, "seed": seed, "quick": bool(quick), "files": written + ["cases.json"]}  # what --overwrite may remove
    manifest = {"format": SET_FORMAT, "version": 1, "cases": entries, "generator": gen}
    atomic_write(out / "cases.json", json.dumps(manifest, indent=1) + "\n")
    simulate_resection.last_run = {"seconds": time.perf_counter() - t0, "cases": len(entries)}
    return out


simulate_resection.last_run = None
