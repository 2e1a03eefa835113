"""Predicted quality and planner effort of ``plan_resection`` settings on held-out resection cases.

For choosing a planner default on cases other than the study's: every case folder of the given
``simulate-resection`` sets is planned (in prediction, the models of a resection-study folder,
60 shots, floor margin 0.05 mm) once per setting given with ``--setting`` (``name=value`` keyword
arguments of ``plan_resection``, comma-separated; an empty string is the defaults); per setting it
prints the mean and smallest predicted dice, the largest floor violation, the Gauss-Newton
iterations and compositions in all, and the core's time with the load average.

    cavityplan simulate-resection held1 --seed 1; cavityplan simulate-resection held2 --seed 2
    python benches/bench_resect_heldout.py held1 held2 --models STUDY/models/reproduce/models \\
        --setting "ftol=1e-4" --setting "ftol=3e-4" --setting "ftol=1e-3"
"""

from __future__ import annotations

import argparse
import ast
import json
import os
from pathlib import Path

import numpy as np


def _kwargs(text: str) -> dict:
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        k, sep, v = part.partition("=")
        if not sep:
            raise SystemExit(f"--setting: expected name=value, got {part!r}")
        out[k.strip()] = ast.literal_eval(v.strip())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sets", nargs="+", help="folders written by cavityplan simulate-resection")
    ap.add_argument("--models", required=True, help="folder of <setting>-H1.json model files")
    ap.add_argument(
        "--setting",
        action="append",
        default=None,
        help="plan_resection keywords, e.g. ftol=1e-3 (repeatable)",
    )
    ap.add_argument("--max-shots", type=int, default=60)
    ap.add_argument("--floor-margin", type=float, default=0.05)
    a = ap.parse_args(argv)
    import cavityplan

    cases = [c for s in a.sets for c in sorted(Path(s).iterdir()) if (c / "case.json").exists()]
    print(f"{len(cases)} cases; load average {os.getloadavg()}, cores {os.cpu_count()}")
    for text in a.setting or [""]:
        kw = _kwargs(text)
        rows = []
        for case in cases:
            cj = json.loads((case / "case.json").read_text(encoding="utf-8"))
            models = [str(Path(a.models) / f"{s}-H1.json") for s in cj["settings"]]
            fl = case / "floor.npz"
            p = cavityplan.plan_resection(
                str(case / "surface.npz"),
                str(case / "target.npz"),
                models,
                floor=str(fl) if fl.exists() else None,
                max_shots=a.max_shots,
                floor_margin_mm=a.floor_margin,
                **kw,
            )
            rows.append(
                (p.metrics.dice, p.metrics.floor_violation_mm3 or 0.0, p.nit, p.nfev, p.time_s)
            )
        r = np.array(rows)
        print(
            f"{text or 'defaults':24s} mean dice {r[:, 0].mean():.4f}  min dice {r[:, 0].min():.4f}  "
            f"max floor violation {r[:, 1].max():.2e} mm^3  Gauss-Newton iterations {r[:, 2].sum():.0f}  "
            f"compositions {r[:, 3].sum():.0f}  core time {r[:, 4].sum():.2f} s  (load {os.getloadavg()[0]:.1f})",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
