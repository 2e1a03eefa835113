"""The ``cavityplan`` command line."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from ._options import COUNT, FINITE_MM, POSITIVE_MM, SEED, number  # noqa: F401 (cli.number and friends: every subcommand's numeric options)


def _demo(args: argparse.Namespace) -> int:
    """Predicts one cavity on a planar patch with a hand-set SLP and prints a summary."""
    import numpy as np

    from . import DepthModel, cavity_jacobian, predict_cavity

    model = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    g = np.linspace(-1.5, 1.5, 61)
    xx, yy = np.meshgrid(g, g)
    pre = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    v = np.array([0.0, np.sin(np.radians(20.0)), -np.cos(np.radians(20.0))])
    cav = predict_cavity(pre, [0.0, 0.0, 0.0], v, model)
    jac = cavity_jacobian(pre, [0.0, 0.0, 0.0], v, model)
    print(f"model: {model}")
    print(f"points: {pre.shape[0]}, max depth {cav.depth.max():.4f} mm, jacobian {jac.shape}")
    return 0


def _radius(text: str):
    """--roi-radius: "auto" or a positive number of mm."""
    if text == "auto":
        return text
    try:
        return POSITIVE_MM(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a radius > 0 mm or 'auto', got {text!r}") from None


def _circle(values) -> list[float]:
    cx, cy, r = values
    if not r > 0:
        raise ValueError(f"--roi-circle: the radius R must be > 0 mm, got {r}")
    return [cx, cy, r]


def _polygon(text: str) -> list[list[float]]:
    try:
        verts = [[float(v) for v in pair.split(",")] for pair in text.split(";") if pair.strip()]
    except ValueError:
        raise ValueError(f"--roi-polygon: expected 'x,y;x,y;...' in mm, got {text!r}") from None
    if any(len(v) != 2 for v in verts) or len(verts) < 3:
        raise ValueError(f"--roi-polygon: expected at least 3 'x,y' vertices in mm, got {text!r}")
    if not all(math.isfinite(c) for v in verts for c in v):
        raise ValueError(f"--roi-polygon: vertices must be finite, got {text!r}")
    return verts


def _reproduce(args: argparse.Namespace) -> int:
    """Simulate (unless --data), reconstruct, fit, Table I, Table II, figures."""
    from .experiments.reproduce import print_summary, reproduce

    record = reproduce(
        args.out,
        args.data,
        quick=args.quick,
        overwrite=args.overwrite,
        seed=args.seed,
        method=args.method,
        table2=not args.no_table2,
        progress=not args.no_progress,
        robust_fit=args.robust_fit,
        surface=args.surface,
        roi_radius=args.roi_radius,
    )
    print_summary(record, args.out)
    return 0


def _reconstruct(args: argparse.Namespace) -> int:
    """Reconstructs one OCT scan: surface cloud, height map, cavity mask, preview."""
    import json

    from ._files import check_not_inside
    from .oct import read_scan, reconstruct

    roi = None
    if args.roi_circle is not None and args.roi_polygon is not None:
        raise ValueError("--roi-circle and --roi-polygon: give one ROI, not both")
    if args.roi_circle is not None:
        roi = {"circle": _circle(args.roi_circle)}
    elif args.roi_polygon is not None:
        roi = {"polygon": _polygon(args.roi_polygon)}
    scan_dir = Path(args.scan).parent if Path(args.scan).name == "scan.json" else Path(args.scan)
    check_not_inside([args.output], [scan_dir], what="-o/--output")  # before the (long) read
    scan = read_scan(args.scan, progress=not args.no_progress)
    rec = reconstruct(
        scan,
        args.method,
        pre_surface=args.pre_surface,
        roi=roi,
        threshold_mm=args.threshold_mm,
        progress=not args.no_progress,
    )
    paths = rec.save(args.output, images=scan.images, overwrite=args.overwrite)
    s = rec.summary()
    print(json.dumps({k: s[k] for k in ("scan", "method", "grid", "detected_fraction", "points", "cavity_cells", "cavity_max_depth_mm", "cavity_volume_mm3")}, indent=1))
    for path in paths.values():
        print(f"wrote {path}")
    return 0


def _simulate(args: argparse.Namespace) -> int:
    """Simulates the phantom dataset (or the quick set) and prints a per-model summary."""
    from .simulate import model_summary, simulate_dataset

    models = None
    if args.models:
        models = [m for item in args.models for m in item.split(",") if m]
    out = simulate_dataset(
        args.out,
        seed=args.seed,
        models=models,
        quick=args.quick,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        surface=args.surface,
        workers=args.workers,
        preview=args.preview,
        family=args.family,
    )
    run = simulate_dataset.last_run
    print(f"wrote {run['cavities']} cavities to {out} in {run['seconds']:.1f} s (dataset.json, <model>/cavity-<i>/)")
    for name, e in model_summary(run["results"]).items():
        print(
            f"  {name:14s} depth {min(e['depth_mm']):.3f}-{max(e['depth_mm']):.3f} mm   "
            f"diameter {min(e['diameter_mm']):.2f}-{max(e['diameter_mm']):.2f} mm   "
            f"tilt {min(e['tilt_deg']):.0f}-{max(e['tilt_deg']):.0f} deg"
        )
    if args.preview:
        print(f"previews: {out / 'preview'}")
    return 0


def _resection_study(args: argparse.Namespace) -> int:
    """Ours feed-forward and closed loop vs the sampling-MPC peer over the resection cases."""
    from .experiments.resection import run_from_args

    return run_from_args(args)


def _study(args: argparse.Namespace) -> int:
    """Runs one study by name (``cavityplan study`` lists them)."""
    from .experiments import STUDIES, run_study

    if args.name is None:
        print("studies (cavityplan study NAME [options]; NAME --help for its options):")
        for name, (_, what) in STUDIES.items():
            print(f"  {name:16s} {what}")
        return 0
    return run_study(args.name, args.args)


def _model_override(text: str):
    """--model I=PATH."""
    k, sep, path = text.partition("=")
    if not sep or not k.strip().isdigit() or not path:
        raise argparse.ArgumentTypeError(f"expected I=PATH (a model index of the plan and a model file), got {text!r}")
    return int(k), path


def _predict_plan(args: argparse.Namespace) -> int:
    """The predicted surface after all shots of a plan, on the input surface's grid."""
    from pathlib import Path

    from .plan_prediction import predict_plan

    out = Path(args.out)
    for name, given in (("surface", args.surface), ("plan", args.plan)):
        if Path(given).resolve() == out.resolve():
            raise ValueError(f"--out: {out} is the {name} file; choose another output")
    if out.exists() and not args.overwrite:
        raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")
    pred = predict_plan(args.plan, args.surface, model_dir=args.model_dir, models=dict(args.model or []))
    pred.save(out, overwrite=args.overwrite)
    print(f"predicted surface: {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cavityplan", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="predict one cavity with a built-in model")
    d.set_defaults(func=_demo)
    from .resection import add_resect_parser

    add_resect_parser(sub)  # resect (issue 12)
    rp = sub.add_parser(
        "reproduce",
        help="reproduce the paper's Tables I and II end to end (simulates the default dataset unless --data)",
        description=_reproduce.__doc__,
    )
    rp.add_argument("--data", metavar="DATASET", help="dataset folder with dataset.json (default: simulate one into DIR/dataset)")
    rp.add_argument("--out", metavar="DIR", default="reproduce", help="output folder (default: ./reproduce); must be new or empty")
    rp.add_argument("--quick", action="store_true", help="simulate the small quick dataset (about a minute in all)")
    rp.add_argument("--overwrite", action="store_true", help="replace the outputs of a previous reproduce run in DIR")
    rp.add_argument("--seed", type=SEED, default=0, help="seed of the simulation, sampling, fits and planner protocol")
    rp.add_argument("--method", choices=["robust", "argmax"], default="robust", help="OCT surface detector: robust (default) or argmax (the paper's)")
    rp.add_argument("--surface", choices=["auto", "plane", "quadric"], default="auto", help="local pre-surface for the depths: auto (default: the spec's plane unless the surround is measurably curved), plane, or quadric")
    rp.add_argument("--roi-radius", type=_radius, default=1.0, metavar="MM|auto", help="radius about the beam axis of the training tuples: mm (default 1, Table I's scoring ROI) or auto (follows the crater; better beyond 1 mm)")
    rp.add_argument("--robust-fit", action="store_true", help="trimmed refit against failed reconstructions (not the paper's fit)")
    rp.add_argument("--no-table2", action="store_true", help="skip the planner experiment")
    rp.add_argument("--no-progress", action="store_true", help="no progress bars")
    rp.set_defaults(func=_reproduce)
    r = sub.add_parser("reconstruct", help="OCT scan -> surface point cloud, height map, segmented cavity")
    r.add_argument("scan", help="scan folder (or its scan.json), see shared/spec/oct-scan-format.md")
    r.add_argument("-o", "--output", required=True, help="output folder (created; existing outputs are kept unless --overwrite)")
    r.add_argument("--method", choices=["robust", "argmax"], default="robust", help="surface detector (default robust; argmax = the paper)")
    r.add_argument("--pre-surface", choices=["plane", "quadric", "auto", "quadratic"], default="plane", help="pre-ablation surface model: plane (default), quadric, auto (the quadric where measurably curved); quadratic = quadric (old name)")
    r.add_argument("--roi-circle", type=FINITE_MM, nargs=3, metavar=("CX", "CY", "R"), help="manual cavity ROI: circle in world mm")
    r.add_argument("--roi-polygon", metavar="X,Y;X,Y;...", help="manual cavity ROI: polygon vertices in world mm")
    r.add_argument("--threshold-mm", type=POSITIVE_MM, default=None, help="cavity depth threshold (default automatic)")
    r.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.set_defaults(func=_reconstruct)
    pp = sub.add_parser(
        "predict-plan",
        help="predicted surface after all shots of a resection plan (spec resection.md)",
        description=_predict_plan.__doc__ + " Model files named by the plan are read inside the plan's folder "
        "(or --model-dir); --model I=PATH gives one from anywhere.",
    )
    pp.add_argument("plan", help="plan JSON (format cavityplan-resection-plan)")
    pp.add_argument("--surface", required=True, help="surface height map (.npz, or a reconstruction.npz) the plan starts from")
    pp.add_argument("--out", required=True, help="output height map .npz (on the surface's grid)")
    pp.add_argument("--model-dir", default=None, help="folder for the plan's relative model names (default: the plan's folder)")
    pp.add_argument("--model", type=_model_override, action="append", metavar="I=PATH", help="use this model file for the plan's model I (repeatable)")
    pp.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    pp.set_defaults(func=_predict_plan)
    sm = sub.add_parser(
        "simulate",
        help="simulate the phantom dataset: OCT B-scan stacks of laser cavities with an answer key",
        description="Simulates 3 agarose phantoms x 3 energies x 6 cavities, each imaged as an OCT "
        "B-scan stack with truth.json, in the format of shared/spec/oct-scan-format.md.",
    )
    sm.add_argument("out", help="output folder (new or empty; see --overwrite)")
    sm.add_argument("--seed", type=SEED, default=0, help="random seed (default 0); same seed, same files")
    sm.add_argument("--settings", "--models", dest="models", nargs="+", metavar="SETTING", help="laser settings (tissue + energy), e.g. agar-0.5-low agar-2.5-high (default: all 9); --models is the older name")
    sm.add_argument("--quick", action="store_true", help="small set for tests: 2 models, small volumes")
    sm.add_argument("--surface", choices=["plane", "curved"], default="plane", help="pre-ablation surface (default plane)")
    sm.add_argument("--family", default="default", help="ablation/phantom physics: default, tophat, steady, berm, elliptic, tilted, curved, shallow, deep, tissue, calibration (phantoms tilted 30-60 deg for the depth model's slope term), or a combination such as berm+curved (cavityplan.simulate.families)")
    sm.add_argument("--overwrite", action="store_true", help="replace a dataset previously simulated into OUT")
    sm.add_argument("--preview", action="store_true", help="also write OUT/preview/<model>-bscans.png and -depth.png")
    sm.add_argument("--workers", type=COUNT, default=None, help="processes (default: up to 2)")
    sm.add_argument("--no-progress", action="store_true", help="no progress bar")
    sm.set_defaults(func=_simulate)
    from .resection_cli import add_parsers as _add_resection_parsers

    _add_resection_parsers(sub)  # simulate-resection, fire, score
    from .pipeline_cli import add_parsers as _add_pipeline_parsers

    _add_pipeline_parsers(sub)  # tuples, fit, predict, plan (a lab's own data)
    from .experiments.resection import build_arg_parser as _study_args

    rs = sub.add_parser(
        "resection-study",
        help="resection experiment: our planner feed-forward and closed loop (OCT rescans) vs the sampling-MPC peer",
        description=_resection_study.__doc__,
    )
    _study_args(rs)
    rs.set_defaults(func=_resection_study)
    st = sub.add_parser(
        "study",
        help="run a study by name (cavityplan study lists them: families, oct-real, oct-robustness, resection, slope, table2)",
        description=_study.__doc__ + " Every argument after NAME goes to the study (NAME --help lists them).",
        add_help=True,
    )
    st.add_argument("name", nargs="?", default=None, metavar="NAME", help="the study (omit to list them)")
    st.add_argument("args", nargs=argparse.REMAINDER, help="the study's own options")
    st.set_defaults(func=_study)
    return p


def _resect_parser() -> argparse.ArgumentParser:
    """Only ``resect``'s parser: the planner's CLI call builds no other subcommand (they import
    modules a plan does not need; issue 12 times this call against the peer's plan)."""
    p = argparse.ArgumentParser(prog="cavityplan", description=__doc__)
    from .resection import add_resect_parser

    add_resect_parser(p.add_subparsers(dest="command", required=True))
    return p


#: glibc ``mallopt`` parameters (malloc.h): M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD.
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3


def _keep_freed_memory() -> bool:
    """For ``cavityplan resect`` in its own process: glibc's malloc keeps the memory a plan
    frees for the next allocation instead of giving it back to the kernel and faulting fresh
    zeroed pages in again (the planner allocates and frees a grid-sized buffer per trial
    composition: ~35 000 page faults, ~0.1 s of system time per 6 x 6 mm plan at 0.02 mm,
    benches/bench_resect_cli.py). Allocations up to 32 MB (glibc's largest mmap threshold)
    come from the heap, and the heap is not trimmed below 1 GB: the process ends after one
    plan. Changes no result. False (nothing done) off glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        if not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
            return False  # musl or another libc: its own allocator, left alone
        ok = libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20) == 1
        ok &= libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30) == 1
        ok &= libc.mallopt(_M_TOP_PAD, 64 << 20) == 1
        return bool(ok)
    except (OSError, AttributeError):
        return False


#: The thread-count variables of the BLAS builds numpy ships with (OpenBLAS, MKL, OpenMP).
_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["resect"] and "numpy" not in sys.modules:
        # A plan does no BLAS work: numpy's BLAS need not start a thread per core at its
        # import (about 0.1 s of CPU per call on 2 cores, more with more cores; 0.1-0.5 s of
        # wall time on a loaded machine): one thread for OpenBLAS (the PyPI wheels), MKL and
        # OpenMP builds. A caller who set any of the three chose a thread policy: all three
        # are then left as they are.
        if not any(v in os.environ for v in _BLAS_THREADS):
            for v in _BLAS_THREADS:
                os.environ[v] = "1"
        # Nor does one plan gain from our core's thread pool in a fresh process (its start and
        # the other core's load cost more than the parallel first pass gives on 2 cores:
        # benches/bench_resect_cli.py, docs/resection.md): one thread, as the peer runs. The
        # in-process API keeps the pool; a caller's own RAYON_NUM_THREADS wins.
        os.environ.setdefault("RAYON_NUM_THREADS", "1")
    args = (_resect_parser() if argv[:1] == ["resect"] else build_parser()).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileExistsError, FileNotFoundError, TypeError) as exc:
        print(f"cavityplan {args.command}: error: {exc}", file=sys.stderr)
        return 2


def console_main() -> int:
    """The ``cavityplan`` command (console script and ``python -m cavityplan``): :func:`main`
    in a process of its own. For ``cavityplan resect`` (issue 12 times this call against the
    peer's plan) the process also keeps the memory a plan frees (:func:`_keep_freed_memory`)
    and, after a successful plan, ends with ``os._exit`` once stdout and stderr are flushed:
    the plan file is already written and closed (``atomic_write``: written, closed, renamed),
    so the interpreter's teardown (0.03-0.1 s: module and numpy clean-up) would do nothing
    the caller can see. Any other subcommand, a failure, or an exception exits normally.
    ``main`` itself never does either (tests and callers use it in their own process)."""
    resect = sys.argv[1:2] == ["resect"]
    if resect:
        _keep_freed_memory()
    code = main()
    if resect and code == 0:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except (OSError, ValueError):
            return code  # a closed or broken stream: the normal exit reports it
        if "logging" in sys.modules:
            sys.modules["logging"].shutdown()
        os._exit(0)
    return code


if __name__ == "__main__":
    raise SystemExit(console_main())
