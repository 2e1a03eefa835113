"""The ``cavityplan`` command line."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _demo(args: argparse.Namespace) -> int:
    """Predicts one cavity on a planar patch with a hand-set SLP and prints a summary."""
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
    )
    print_summary(record, args.out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cavityplan", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="predict one cavity with a built-in model")
    d.set_defaults(func=_demo)
    r = sub.add_parser(
        "reproduce",
        help="reproduce the paper's Tables I and II end to end (simulates the default dataset unless --data)",
        description=_reproduce.__doc__,
    )
    r.add_argument("--data", metavar="DATASET", help="dataset folder with dataset.json (default: simulate one into DIR/dataset)")
    r.add_argument("--out", metavar="DIR", default="reproduce", help="output folder (default: ./reproduce); must be new or empty")
    r.add_argument("--quick", action="store_true", help="simulate the small quick dataset (about a minute in all)")
    r.add_argument("--overwrite", action="store_true", help="replace the outputs of a previous reproduce run in DIR")
    r.add_argument("--seed", type=int, default=0, help="seed of the simulation, sampling, fits and planner protocol")
    r.add_argument("--method", default="robust", help="OCT surface detector: robust (default) or argmax (the paper's)")
    r.add_argument("--no-table2", action="store_true", help="skip the planner experiment")
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.set_defaults(func=_reproduce)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileExistsError, FileNotFoundError, TypeError) as exc:
        print(f"cavityplan {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
