"""Subcommands for a lab's own data: ``tuples``, ``fit``, ``predict``, ``plan`` (and ``import-scan``).

The pipeline from reconstructed scans to a planned shot, one file per step (``docs/cli.md`` has a
worked example of each)::

    reconstruct (scan -> reconstruction/)  ->  tuples (reconstructions -> tuples.csv)
    ->  fit (tuples.csv or a dataset -> model.json)  ->  predict (model + surface + shot -> cavity)
    ->  plan (model + surface + target cavity -> shot.json)

Registered by :func:`add_parsers` from :func:`cavityplan.cli.build_parser`. Every output is
checked before any work (never inside an input, never replacing a file without
``--overwrite``); every error names the file or option.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from ._options import COUNT, FINITE_MM, POSITIVE_MM, SEED, number

#: ``format`` of the single-shot configuration JSON that ``plan`` writes and ``predict --shot`` reads.
SHOT_FORMAT = "cavityplan-shot"
#: ``format`` of the predicted-cavity .npz that ``predict`` writes and ``plan --target`` reads.
CAVITY_FORMAT = "cavityplan-predicted-cavity"


def _radius(text: str):
    """--roi-radius: "auto", "none" or a positive number of mm."""
    if text in ("auto", "none"):
        return None if text == "none" else text
    try:
        return POSITIVE_MM(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a radius > 0 mm, 'auto' or 'none', got {text!r}") from None


def _check_output(out: Path, inputs, *, overwrite: bool, suffixes: tuple[str, ...], option: str = "--out") -> Path:
    """The output file's checks, before any work: suffix, not an input (nor inside one), --overwrite."""
    from ._files import check_outputs

    out = Path(out)
    if out.suffix.lower() not in suffixes:
        raise ValueError(f"{option}: {out}: expected a file ending in {' or '.join(suffixes)}")
    for i in inputs:
        if Path(i).exists() and Path(i).resolve() == out.resolve():
            raise ValueError(f"{option}: {out} is the input {i}; write the result elsewhere")
    check_outputs([out], overwrite=overwrite, inputs=[i for i in inputs if Path(i).is_dir()], what=option)
    return out


# ------------------------------------------------------------------ tuples


def _reconstruction_file(path) -> Path:
    """``path`` itself (a ``reconstruction.npz``) or ``path/reconstruction.npz`` (a reconstruct output folder)."""
    p = Path(path)
    f = p / "reconstruction.npz" if p.is_dir() else p
    if not f.is_file():
        raise FileNotFoundError(f"{p}: no reconstruction here (expected a folder written by 'cavityplan reconstruct', or its reconstruction.npz)")
    return f


def _load_reconstruction(path) -> dict:
    """The arrays of a ``reconstruction.npz`` that the tuples need; errors name the file and field."""
    import zipfile

    f = _reconstruction_file(path)
    try:
        with np.load(f, allow_pickle=False) as z:
            missing = [k for k in ("cavity_points", "surround_points", "points") if k not in z.files]
            if missing:
                raise ValueError(f"{f}: not a reconstruction: missing field {missing[0]!r} (have {sorted(z.files)})")
            out = {k: np.asarray(z[k], float) for k in ("cavity_points", "surround_points", "points")}
            out["incident_vector"] = np.asarray(z["incident_vector"], float) if "incident_vector" in z.files else None
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ValueError(f"{f}: not a readable .npz file ({exc})") from None
    for k in ("cavity_points", "surround_points"):
        a = out[k]
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"{f}: field {k!r}: expected (N, 3) points, got shape {a.shape}")
    out["file"] = f
    return out


def _tuples(args: argparse.Namespace) -> int:
    """Reconstructions (or scan datasets) -> (s, d) training tuples CSV (spec section 6)."""
    from .dataset import CavityDataset, process_cavity, process_dataset

    out = _check_output(Path(args.out), args.inputs, overwrite=args.overwrite, suffixes=(".csv",))
    side = _check_output(cavities_file(out), args.inputs, overwrite=args.overwrite, suffixes=(".json",), option="--out (its cavities file)")
    ds = CavityDataset.empty()
    index = args.first_index
    failures = []
    for item in args.inputs:
        p = Path(item)
        if (p / "dataset.json").is_file() or p.name == "dataset.json":
            sub, records = process_dataset(
                p, seed=args.seed, method=args.method, surface=args.surface, roi_radius=args.roi_radius, progress=not args.no_progress
            )  # fmt: skip
            failures += [f"{r.path}: {r.error}" for r in records if r.error]
            try:
                ds.extend(sub)
            except ValueError as exc:
                raise ValueError(f"{p}: {exc} (from an earlier input)") from None
            continue
        rec = _load_reconstruction(p)
        v = np.asarray(args.incident_vector, float) if args.incident_vector is not None else rec["incident_vector"]
        if v is None or not np.all(np.isfinite(v)):
            raise ValueError(f"{rec['file']}: no incident vector (the scan's laser.incident_vector was missing); give --incident-vector VX VY VZ")
        try:
            pc = process_cavity(
                rec["cavity_points"], rec["surround_points"], v, n_samples=args.samples, seed=(args.seed, index),
                surface=args.surface, roi_radius=args.roi_radius,
            )  # fmt: skip
        except ValueError as exc:
            raise ValueError(f"{rec['file']}: {exc}") from None
        ds.add(args.setting, index, pc)
        print(f"{rec['file']}: {args.setting} #{index}: {pc.sample.size} tuples, centre {np.round(pc.center, 4).tolist()} mm, s <= {pc.s.max():.3f} mm, d <= {pc.depth.max():.3f} mm")
        index += 1
    if len(ds) == 0:
        raise ValueError("no tuples: every input failed" + "".join(f"\n  {f}" for f in failures))
    ds.save_csv(out, overwrite=args.overwrite)
    ds.save_cavities(side, overwrite=args.overwrite)
    for f in failures:
        print(f"skipped {f}")
    print(f"wrote {len(ds)} tuples of {len(ds.cavities)} cavities ({', '.join(ds.models)}) to {out} (and {side.name}: each cavity's centre, beam and local plane)")
    return 0


def cavities_file(tuples_csv) -> Path:
    """The per-cavity metadata file beside a tuples CSV: ``tuples.csv`` -> ``tuples.cavities.json``."""
    p = Path(tuples_csv)
    return p.with_name(p.stem + ".cavities.json")


# ------------------------------------------------------------------ fit


def _fit(args: argparse.Namespace) -> int:
    """Tuples CSV (or a scan dataset) -> a fitted depth model JSON (Levenberg-Marquardt, early stopping)."""
    from .dataset import CavityDataset, process_dataset
    from .model import DepthModel

    src = Path(args.data)
    out = _check_output(Path(args.out), [src], overwrite=args.overwrite, suffixes=(".json",))
    if (src / "dataset.json").is_file() or src.name == "dataset.json":
        ds, records = process_dataset(src, seed=args.seed, progress=not args.no_progress)
        for r in records:
            if r.error:
                print(f"skipped {r.path}: {r.error}")
    elif src.is_dir():
        raise FileNotFoundError(f"{src}: a folder without dataset.json; give a tuples CSV (cavityplan tuples) or a dataset folder")
    else:
        ds = CavityDataset.load_csv(src)
        if cavities_file(src).is_file():
            ds.load_cavities(cavities_file(src))
    settings = ds.models
    if not settings:
        raise ValueError(f"{src}: no tuples")
    setting = args.setting
    if setting is None:
        if len(settings) > 1:
            raise ValueError(f"{src}: holds the settings {settings}; choose one with --setting NAME")
        setting = settings[0]
    cavities = args.cavities if args.cavities is not None else ds.indices(setting)
    s, d, idx = ds.select(setting, cavities)
    groups = idx if np.unique(idx).size >= 2 else None
    val = 0.0 if args.no_early_stopping else args.val_fraction
    slope = {}
    if args.slope:
        cos = ds.incidence(setting, idx)
        if cos is None:
            where = f"{cavities_file(src)} (written by 'cavityplan tuples')" if src.suffix.lower() == ".csv" else str(src)
            raise ValueError(f"--slope: the incidence of every cavity is needed; {where} does not give it")
        slope = {"cos_theta": cos}
    model = DepthModel.fit(
        s, d, args.hidden, seed=args.seed, restarts=args.restarts, val_fraction=val, max_fail=args.max_fail, epochs=args.epochs,
        groups=groups, robust=args.robust, **slope,
    )  # fmt: skip
    info = model.fit_info_
    info["data"] = {"source": str(src), "setting": setting, "cavities": [int(i) for i in sorted(set(idx.tolist()))], "tuples": int(s.size)}
    model.save(out, overwrite=args.overwrite)
    r = model(s) - d
    print(
        f"fitted H = {args.hidden} on {s.size} tuples of {setting} (cavities {info['data']['cavities']}): "
        f"RMSE {math.sqrt(float(np.mean(r * r))):.4f} mm, MAE {float(np.mean(np.abs(r))):.4f} mm on them; "
        f"{info['epochs']} epochs ({info['stop_reason']}), best epoch {info['best_epoch']}, restart {info['chosen_restart']} (of 0-{args.restarts - 1}) chosen"
    )
    if args.slope:
        est = info["slope"]
        print(f"slope term: absorption length {est['absorption_length_mm']:.4f} mm (standard error {est.get('se_mm', float('nan')):.4f} mm, {est.get('n_cavities')} cavities)")
    print(f"wrote {out}")
    return 0


# ------------------------------------------------------------------ predict


def _surface_points(path, *, pre_surface: bool) -> tuple[np.ndarray, dict]:
    """Pre-ablation points (M, 3) of a surface file, and what they came from.

    A ``.ply`` point cloud; a height-map ``.npz`` (finite nodes, row-major); a reconstruction
    (folder or ``reconstruction.npz``: its measured height map, or with ``pre_surface`` its fitted
    pre-ablation surface on the same grid).
    """
    from .heightmap import HeightMap

    p = Path(path)
    if p.is_dir():
        p = _reconstruction_file(p)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such surface file")
    if p.suffix.lower() == ".ply":
        if pre_surface:
            raise ValueError(f"--pre-surface: {p} is a point cloud; the fitted pre-surface is in a reconstruction.npz")
        from .oct.cloud import read_ply

        pts = read_ply(p)
        if pts.shape[0] == 0 or not np.all(np.isfinite(pts)):
            raise ValueError(f"{p}: expected finite (N, 3) points, got {pts.shape[0]} (or non-finite) points")
        return pts, {"surface": str(p), "kind": "points"}
    hm = HeightMap.load(p)
    z = hm.z
    kind = "height_map"
    if pre_surface:
        with np.load(p, allow_pickle=False) as f:
            if "pre_surface_coef" not in f.files:
                raise ValueError(f"--pre-surface: {p} holds no fitted pre-surface (field 'pre_surface_coef'); it must be a reconstruction.npz")
            coef = np.asarray(f["pre_surface_coef"], float)
            x0, y0 = (float(v) for v in f["pre_surface_origin"])
        from .oct.cavity import PlaneSurface, QuadricSurface

        cls = PlaneSurface if coef.size == 3 else QuadricSurface
        xx, yy = hm.grid()
        z = cls(coef=coef, x0=x0, y0=y0, sigma=0.0, n_inliers=0).z(xx, yy)
        kind = "fitted_pre_surface"
    xx, yy = hm.grid()
    ok = np.isfinite(z)
    if not ok.any():
        raise ValueError(f"{p}: the height map has no finite node")
    return np.column_stack([xx[ok], yy[ok], z[ok]]), {"surface": str(p), "kind": kind}


def _shot(args) -> tuple[np.ndarray, np.ndarray, dict]:
    """(center, direction) from --shot FILE or --center/--direction."""
    from ._files import read_json

    if args.shot is not None:
        if args.center is not None or args.direction is not None:
            raise ValueError("--shot: give either a shot file or --center and --direction, not both")
        d = read_json(args.shot, what="shot file")
        if not isinstance(d, dict) or d.get("format") != SHOT_FORMAT:
            raise ValueError(f"{args.shot}: field 'format' must be {SHOT_FORMAT!r} (a file written by 'cavityplan plan')")
        vals = []
        for key in ("center_mm", "incident_vector"):
            v = d.get(key)
            if not (isinstance(v, list) and len(v) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)):
                raise ValueError(f"{args.shot}: field {key!r} must be 3 finite numbers, got {json.dumps(v)[:60]}")
            vals.append(np.asarray(v, float))
        return vals[0], vals[1], {"shot": str(args.shot)}
    if args.center is None or args.direction is None:
        raise ValueError("--center and --direction (or --shot FILE): the laser configuration is needed")
    v = np.asarray(args.direction, float)
    if np.linalg.norm(v) < 1e-12:
        raise ValueError(f"--direction: a zero vector ({args.direction})")
    return np.asarray(args.center, float), v, {}


def _predict(args: argparse.Namespace) -> int:
    """Depth model + surface + laser configuration -> the predicted cavity (.npz or .ply)."""
    from .kinematics import predict_cavity
    from .model import DepthModel
    from .oct.cloud import write_ply

    inputs = [args.model, args.surface] + ([args.shot] if args.shot else [])
    out = _check_output(Path(args.out), inputs, overwrite=args.overwrite, suffixes=(".npz", ".ply"))
    model = DepthModel.load(args.model)
    pre, src = _surface_points(args.surface, pre_surface=args.pre_surface)
    center, direction, shot_src = _shot(args)
    cav = predict_cavity(pre, center, direction, model)
    if out.suffix.lower() == ".ply":
        write_ply(out, cav.points, comment="cavityplan predicted cavity (post-ablation surface points), world mm", overwrite=args.overwrite)
    else:
        from ._files import atomic_path

        with atomic_path(out, overwrite=args.overwrite) as tmp:
            np.savez_compressed(
                tmp, format=np.array(CAVITY_FORMAT), pre_points=pre, points=cav.points, depth=cav.depth, s=cav.s,
                center_mm=center, incident_vector=direction, model=np.array(str(args.model)), surface=np.array(src["surface"]),
                surface_kind=np.array(src["kind"]), depth_law=np.array("f(s)"),
            )  # fmt: skip
    l_abs = float(model.params().get("absorption_length_mm", 0.0))
    if l_abs > 0:
        print(
            f"note: {args.model} has a slope term (absorption length {l_abs:.4f} mm); predict and plan use the paper's "
            "f(s) (the single-shot forward kinematics); 'cavityplan predict-plan' applies the slope term on a height map"
        )
    print(
        f"predicted cavity: {pre.shape[0]} points, max depth {float(cav.depth.max()):.4f} mm at s = "
        f"{float(cav.s[int(np.argmax(cav.depth))]):.3f} mm; centre {np.round(center, 4).tolist()} mm, incident vector "
        f"{np.round(direction, 4).tolist()}{' (from ' + shot_src['shot'] + ')' if shot_src else ''}"
    )
    print(f"wrote {out}")
    return 0


# ------------------------------------------------------------------ plan


def _target_points(path, n: int, pre: np.ndarray) -> np.ndarray:
    """Target points q*_k (n, 3), one per surface point, from a predicted-cavity .npz or a .ply."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such target file")
    if p.suffix.lower() == ".ply":
        from .oct.cloud import read_ply

        q = read_ply(p)
    else:
        import zipfile

        try:
            with np.load(p, allow_pickle=False) as f:
                if "points" not in f.files:
                    raise ValueError(f"{p}: not a target cavity: missing field 'points' (have {sorted(f.files)})")
                q = np.asarray(f["points"], float)
                if "pre_points" in f.files:
                    pp = np.asarray(f["pre_points"], float)
                    if pp.shape != pre.shape or not np.allclose(pp, pre, rtol=0, atol=1e-9):
                        raise ValueError(f"{p}: its pre_points are not the points of --surface ({pp.shape} vs {pre.shape}); predict the target on the same surface")
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise ValueError(f"{p}: not a readable .npz file ({exc})") from None
    if q.shape != (n, 3):
        raise ValueError(f"{p}: expected ({n}, 3) target points, one per surface point of --surface (in its order), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{p}: the target points hold non-finite values")
    return q


def _plan(args: argparse.Namespace) -> int:
    """Depth model + surface + target cavity -> the single-shot laser configuration (JSON)."""
    from ._files import atomic_write
    from .model import DepthModel
    from .planning import plan

    inputs = [args.model, args.surface, args.target]
    out = _check_output(Path(args.out), inputs, overwrite=args.overwrite, suffixes=(".json",))
    model = DepthModel.load(args.model)
    pre, src = _surface_points(args.surface, pre_surface=args.pre_surface)
    q = _target_points(args.target, pre.shape[0], pre)
    if args.x0 is not None:
        x0 = np.asarray(args.x0, float)
        start = "--x0"
    else:
        k = int(np.argmax(np.linalg.norm(q - pre, axis=1)))  # deepest target displacement
        x0 = np.concatenate([pre[k], [0.0, 0.0, -1.0]])
        start = f"vertical beam at the deepest target point {np.round(pre[k], 4).tolist()}"
    res = plan(pre, q, model, x0, center_z="free" if args.free_z else None, mode=args.mode, max_iter=args.max_iter, tol=args.tol)
    status = res["status"]
    status_name = status.name.lower() if hasattr(status, "name") else str(status)
    record = {
        "format": SHOT_FORMAT,
        "version": 1,
        "center_mm": [float(v) for v in res.center],
        "incident_vector": [float(v) for v in res.direction],
        "success": bool(res["success"]),
        "status": status_name,
        "message": str(res.get("message", "")),
        "cost_mm2": float(res["cost"]),
        "flat_cost_mm2": float(res["flat_cost"]),
        "iterations": int(res["nit"]),
        "restarts": int(res["restarts"]),
        "model": str(args.model),
        "surface": src["surface"],
        "surface_kind": src["kind"],
        "target": str(args.target),
        "x0": [float(v) for v in x0],
        "start": start,
        "settings": {"mode": args.mode, "max_iter": args.max_iter, "tol": args.tol, "center_z": "free" if args.free_z else "fixed at x0"},
    }
    atomic_write(out, json.dumps(record, indent=2) + "\n", overwrite=args.overwrite)
    rms = math.sqrt(float(res["cost"]) / pre.shape[0])
    print(
        f"{status_name}{'' if res['success'] else ' (NOT converged)'}: centre {np.round(res.center, 4).tolist()} mm, "
        f"incident vector {np.round(res.direction, 4).tolist()}, RMS point error {rms * 1000:.2f} um, {res['nit']} iterations"
    )
    print(f"wrote {out}")
    return 0 if res["success"] else 1


# ------------------------------------------------------------------ import-scan


def _label(text: str) -> tuple[str, object]:
    """--label KEY=VALUE (a number if it reads as one)."""
    k, sep, v = text.partition("=")
    if not sep or not k.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        num = float(v)
        return k.strip(), (int(num) if num.is_integer() and "." not in v and "e" not in v.lower() else num) if math.isfinite(num) else v
    except ValueError:
        return k.strip(), v


def _import_scan(args: argparse.Namespace) -> int:
    """A NumPy volume, a (multi-page) TIFF stack or a vendor file -> a scan folder in the project's format."""
    from .oct.importers import import_volume
    from .oct.io import read_scan

    out = import_volume(
        args.volume_file, args.out, lateral_spacing_mm=args.lateral_spacing_mm, axial_spacing_mm=args.axial_spacing_mm,
        bscan_spacing_mm=args.bscan_spacing_mm, axes=args.axes, flip_rows=args.flip_rows, origin_mm=args.origin_mm,
        refractive_index=args.refractive_index, incident_vector=args.incident_vector, center_mm=args.center_mm,
        labels=dict(args.label or []), stack=args.stack, overwrite=args.overwrite, vendor=args.vendor, volume=args.volume,
        img_shape=args.img_shape,
    )  # fmt: skip
    scan = read_scan(out)  # the check that it reads back
    n, rows, cols = scan.images.shape
    print(f"wrote {out}: {n} B-scans of {rows} x {cols} pixels ({16 if scan.meta.full_scale > 255 else 8} bit), {cols * args.lateral_spacing_mm:.3f} x {n * args.bscan_spacing_mm:.3f} mm")
    return 0


# ------------------------------------------------------------------ parsers


def add_parsers(sub) -> None:
    """Adds ``tuples``, ``fit``, ``predict``, ``plan`` and ``import-scan`` to the CLI's subparsers."""
    t = sub.add_parser(
        "tuples",
        help="reconstructions (or scan datasets) -> (s, d) training tuples CSV",
        description=_tuples.__doc__ + " Each RECON is a folder written by 'cavityplan reconstruct' (or its "
        "reconstruction.npz): one cavity, labelled --setting and numbered from --first-index in the order given. "
        "A folder with dataset.json is reconstructed and processed whole (its own settings and indices).",
    )
    t.add_argument("inputs", nargs="+", metavar="RECON", help="reconstruction folders (or reconstruction.npz), or dataset folders")
    t.add_argument("--out", required=True, help="output tuples CSV (columns model,index,s_mm,d_mm); beside it OUT-stem.cavities.json (each cavity's centre, beam, local plane)")
    t.add_argument("--setting", default="lab", help="laser setting (tissue + energy) of the reconstructions, the CSV's 'model' column (default: lab)")
    t.add_argument("--first-index", type=number(int, min=0, max=10**9, what="an index"), default=1, help="cavity index of the first RECON (default 1)")
    t.add_argument("--incident-vector", type=FINITE_MM, nargs=3, metavar=("VX", "VY", "VZ"), default=None, help="the beam direction (default: each scan's laser.incident_vector)")
    t.add_argument("--surface", choices=["auto", "plane", "quadric"], default="auto", help="local pre-surface model of the depths (default auto: the plane unless measurably curved)")
    t.add_argument("--roi-radius", type=_radius, default=1.0, metavar="MM|auto|none", help="tuples from every point within this distance of the beam axis (default 1 mm); 'auto' follows the crater; 'none' = the segmented cavity only")
    t.add_argument("--samples", type=COUNT, default=660, help="tuples sampled per cavity (default 660, the paper's)")
    t.add_argument("--method", choices=["robust", "argmax"], default="robust", help="surface detector, for dataset folders (default robust)")
    t.add_argument("--seed", type=SEED, default=0, help="sampling seed (default 0)")
    t.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=_tuples)

    f = sub.add_parser(
        "fit",
        help="tuples CSV (or a scan dataset) -> fitted depth model JSON",
        description=_fit.__doc__ + " The network d = f(s) with H tansig hidden units (H = 1 is the paper's SLP); "
        "20 % of the tuples are held out for early stopping unless --no-early-stopping.",
    )
    f.add_argument("data", help="tuples CSV (from 'cavityplan tuples') or a dataset folder with dataset.json")
    f.add_argument("--out", required=True, help="output model JSON")
    f.add_argument("--hidden", type=number(int, min=1, max=64, what="a number of hidden units"), default=1, help="hidden units H (default 1)")
    f.add_argument("--setting", default=None, help="which setting's tuples to fit (needed when the data holds several)")
    f.add_argument("--cavities", type=lambda t: [int(v) for v in t.split(",") if v.strip()], default=None, metavar="I,J,...", help="fit on these cavity indices only (default: all)")
    f.add_argument("--val-fraction", type=number(float, min=0.0, max=0.49, what="a fraction"), default=0.2, help="share held out for early stopping (default 0.2)")
    f.add_argument("--max-fail", type=number(int, min=1, max=10**6, what="a patience"), default=6, help="early stopping: validation failures allowed in a row (default 6)")
    f.add_argument("--epochs", type=number(int, min=1, max=10**6, what="an epoch limit"), default=1000, help="epoch limit (default 1000)")
    f.add_argument("--no-early-stopping", action="store_true", help="train on all tuples to convergence or --epochs")
    f.add_argument("--restarts", type=number(int, min=1, max=1000, what="a number of restarts"), default=5, help="initialisations tried; the best validation error wins (default 5)")
    f.add_argument("--robust", action="store_true", help="trimmed refit against failed reconstructions (not the paper's fit)")
    f.add_argument("--slope", action="store_true", help="also fit the slope term's absorption length from the cavities' incidences (needs 3+ cavities shot at different angles; the tuples' .cavities.json or a dataset)")
    f.add_argument("--seed", type=SEED, default=0, help="seed of the split and the initialisations (default 0)")
    f.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    f.add_argument("--no-progress", action="store_true", help="no progress bar (dataset input)")
    f.set_defaults(func=_fit)

    def _configuration(p):
        p.add_argument("--surface", required=True, help="the pre-ablation surface: height-map .npz, a reconstruction (folder or .npz) or a .ply point cloud")
        p.add_argument("--pre-surface", action="store_true", help="with a reconstruction: use its fitted pre-ablation surface (the tissue before the shot) instead of its measured height map")
        p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")

    pr = sub.add_parser(
        "predict",
        help="depth model + surface + laser configuration -> predicted cavity (.npz or .ply)",
        description=_predict.__doc__ + " The single-shot forward kinematics of the paper: each surface point p_k moves "
        "d(s_k) along the unit beam, s_k its distance to the beam axis. The .npz holds pre_points, points, depth, s, "
        "center_mm and incident_vector ('plan --target' reads it); the .ply the predicted points only.",
    )
    pr.add_argument("model", help="depth model JSON (from 'cavityplan fit')")
    pr.add_argument("--out", required=True, help="output .npz (points, depths, s) or .ply (points)")
    pr.add_argument("--center", type=FINITE_MM, nargs=3, metavar=("X", "Y", "Z"), default=None, help="ablation centre p_c: a point on the beam axis (mm)")
    pr.add_argument("--direction", type=FINITE_MM, nargs=3, metavar=("VX", "VY", "VZ"), default=None, help="incident vector v_c into the tissue (normalised by the model's use: q scales with |v_c|)")
    pr.add_argument("--shot", default=None, help="a shot JSON from 'cavityplan plan' instead of --center/--direction")
    _configuration(pr)
    pr.set_defaults(func=_predict)

    pl = sub.add_parser(
        "plan",
        help="single shot: depth model + surface + target cavity -> laser configuration JSON",
        description=_plan.__doc__ + " The target gives one wanted point q*_k per surface point p_k (a .npz from "
        "'cavityplan predict', or a .ply in the surface's point order); the planner minimises sum |q_k - q*_k|^2. "
        "Exit status 1 (the JSON still written, with success false) when it did not converge.",
    )
    pl.add_argument("model", help="depth model JSON")
    pl.add_argument("--target", required=True, help="target cavity: .npz from 'cavityplan predict' (on the same surface) or .ply")
    pl.add_argument("--out", required=True, help="output shot JSON (center_mm, incident_vector, status)")
    pl.add_argument("--x0", type=FINITE_MM, nargs=6, metavar=("PX", "PY", "PZ", "VX", "VY", "VZ"), default=None, help="start (default: a vertical beam at the deepest target point)")
    pl.add_argument("--free-z", action="store_true", help="leave p_c,z free (default: fixed at the start's, the paper's constraint)")
    pl.add_argument("--mode", choices=["free", "unit"], default="free", help="free: v_c a free 3-vector (the paper); unit: |v_c| = 1")
    pl.add_argument("--max-iter", type=number(int, min=1, max=10**6, what="an iteration limit"), default=100, help="iteration limit of the whole plan, every local run and restart together (default 100)")
    pl.add_argument("--tol", type=number(float, min=0.0, min_open=True, max=1.0, what="a tolerance"), default=1e-10, help="step tolerance (default 1e-10)")
    _configuration(pl)
    pl.set_defaults(func=_plan)

    im = sub.add_parser(
        "import-scan",
        help="NumPy volume / TIFF stack / vendor file (oct-converter) -> a scan folder (the project's format)",
        description=_import_scan.__doc__ + " The spacings are not read from the file: give them. Vendor files "
        "(.fds, .fda, .e2e, .img, .oct, .dcm) need the optional reader: pip install \"cavityplan[vendor]\".",
    )
    im.add_argument("volume_file", metavar="VOLUME", help=".npy, .tif/.tiff (one page per B-scan) or a vendor file")
    im.add_argument("--out", required=True, metavar="SCAN", help="output scan folder (new or empty; --overwrite replaces an earlier import)")
    im.add_argument("--lateral-spacing-mm", type=POSITIVE_MM, required=True, help="x distance between columns (mm)")
    im.add_argument("--axial-spacing-mm", type=POSITIVE_MM, required=True, help="optical path in air between rows (mm)")
    im.add_argument("--bscan-spacing-mm", type=POSITIVE_MM, required=True, help="y distance between B-scans (mm)")
    im.add_argument("--axes", default="bscan,row,col", help="the file's axes in order (default bscan,row,col; e.g. row,col,bscan)")
    im.add_argument("--flip-rows", action="store_true", help="the file's row 0 is the deepest: flip so row 0 is the air side")
    im.add_argument("--origin-mm", type=FINITE_MM, nargs=3, metavar=("X", "Y", "Z"), default=(0.0, 0.0, 0.0), help="world position of row 0, column 0 of the first B-scan (default 0 0 0)")
    im.add_argument("--refractive-index", type=number(float, min=1.0, max=5.0, what="a refractive index"), default=1.0, help="group index of the tissue (default 1)")
    im.add_argument("--incident-vector", type=FINITE_MM, nargs=3, metavar=("VX", "VY", "VZ"), default=None, help="the laser's beam direction, into the tissue (z < 0)")
    im.add_argument("--center-mm", type=FINITE_MM, nargs=3, metavar=("X", "Y", "Z"), default=None, help="the ablation centre, where known")
    im.add_argument("--label", type=_label, action="append", metavar="KEY=VALUE", help="a label of the sample (repeatable), e.g. tissue=agar-1.5%%")
    im.add_argument("--stack", action="store_true", help="write one multi-page volume.tif instead of bscans/*.png")
    im.add_argument("--vendor", choices=["fds", "fda", "e2e", "img", "boct", "poct", "dicom"], default=None, help="read through this oct-converter reader (default: from the extension)")
    im.add_argument("--volume", type=number(int, min=0, max=10**6, what="a volume index"), default=0, help="which volume of a file holding several (default 0)")
    im.add_argument("--img-shape", type=COUNT, nargs=2, metavar=("ROWS", "COLS"), default=None, help="B-scan shape of a raw Zeiss .img")
    im.add_argument("--overwrite", action="store_true", help="replace a scan imported into SCAN before")
    im.set_defaults(func=_import_scan)
