"""Experiments and studies: they reproduce and extend the paper; the library (the stages) never imports them.

Every study runs the same way, ``cavityplan study NAME [options]`` (``cavityplan study`` lists them,
``cavityplan study NAME --help`` gives a study's options); :data:`STUDIES` is the registry, and
:func:`run_study` the call behind the command. ``cavityplan reproduce`` (Tables I and II end to end)
and ``cavityplan resection-study`` stay subcommands of their own.
"""

from __future__ import annotations

import importlib

#: name -> (module under cavityplan.experiments with a ``main(argv) -> int``, one line on what it measures)
STUDIES = {
    "families": ("families", "the pipeline's robustness over phantom physics families (simulate, reconstruct, fit, score)"),
    "oct-real": ("oct_real", "surface detectors vs the real B-scans' delineations ('real') or the simulator's truth ('sim')"),
    "oct-robustness": ("oct_robustness", "surface detectors on seeded perturbations of the real B-scans and synthetic cases"),
    "resection": ("resection", "resection planning: ours feed-forward and closed loop vs the sampling-MPC peer"),
    "slope": ("slope", "the slope-aware depth model: fitted absorption length, sequence dice plain vs slope"),
    "table2": ("table2", "Table II: the single-shot planner on the paper's and stress protocols"),
}


def run_study(name: str, argv: list[str] | None = None) -> int:
    """Runs study ``name`` with its own command-line arguments ``argv``; returns its exit code.

    Raises
    ------
    ValueError
        ``name`` is not one of :data:`STUDIES`.
    """
    if name not in STUDIES:
        raise ValueError(f"study: unknown study {name!r}; the studies are {', '.join(STUDIES)}")
    module = importlib.import_module(f"{__name__}.{STUDIES[name][0]}")
    return int(module.main(list(argv or [])) or 0)
