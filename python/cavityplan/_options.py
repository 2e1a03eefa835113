"""Checked argparse types for the numeric options of every subcommand (``cavityplan.cli.number``).

A module of its own, importing nothing from the package, so that every module that adds a
subcommand's options (the CLI, the studies, the resection commands) can use it without importing
the CLI (which imports them: a cycle).
"""

from __future__ import annotations

import argparse
import math


def number(kind=float, *, min=None, max=None, min_open: bool = False, what: str = "a number"):
    """An argparse ``type=`` for a numeric option: finite, of ``kind`` (float or int), within bounds.

    Every numeric option of every subcommand goes through this (new subcommands too), so
    ``nan``, ``inf``, a negative count or a zero radius is refused by argparse (exit 2, the
    option named) before any work. ``min_open`` makes ``min`` exclusive.
    """

    def parse(text: str):
        try:
            v = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if kind is float and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected a finite {what}, got {text!r}")
        if min is not None and (v <= min if min_open else v < min):
            raise argparse.ArgumentTypeError(
                f"expected {what} {'>' if min_open else '>='} {min}, got {text!r}"
            )
        if max is not None and v > max:
            raise argparse.ArgumentTypeError(f"expected {what} <= {max}, got {text!r}")
        return v

    parse.__name__ = what  # argparse names the type in its messages
    return parse


SEED = number(int, min=0, max=2**63 - 1, what="a seed (integer)")
FINITE_MM = number(float, what="a finite length in mm")
POSITIVE_MM = number(float, min=0.0, min_open=True, what="a length in mm")
COUNT = number(int, min=1, max=4096, what="a count (integer)")
