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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cavityplan", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="predict one cavity with a built-in model")
    d.set_defaults(func=_demo)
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
