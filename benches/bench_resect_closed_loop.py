"""The closed loop's depth correction on held-out resection cases, in the simulator's physics,
with and without a model/physics mismatch.

For choosing the correction's prior strength (``--prior-shots``) on cases other than the study's,
and for showing what the loop recovers when the models are wrong. Every case of the given
``simulate-resection`` sets is run (``cavityplan.experiments.resection.run_method``: fresh
phantom, OCT rescans, the study's protocol) with each method of ``--methods`` (``ff``, ``cl``:
closed loop with the correction, ``cl-raw``: without it, ``peer-cl``/``peer-clc``) under each
``--mismatch``:

* ``none``: the models as fitted (the study's setting);
* ``scale=G``: the planners predict with every model's depth multiplied by G (the simulator
  fires the physics; G < 1: the models say too shallow, so a feed-forward plan overcuts);
* ``gel=F``: the phantom's tissue has its gel factor (ablation enthalpy) multiplied by F (a
  physics the models were not fitted on: a softer or stiffer gel cuts deeper or shallower,
  and wider or narrower).

Prints one row per (mismatch, method, prior) with the mean dice, overcut, undercut, floor
violations and the mean final gains, and the load average.

    cavityplan simulate-resection held1 --seed 1
    python benches/bench_resect_closed_loop.py held1 --models STUDY/models/reproduce/models \\
        --mismatch none --mismatch scale=0.8 --mismatch gel=0.85 --prior-shots 1 --prior-shots 4
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _fields(text: str) -> dict:
    """``name=value,name=value`` -> StudySettings keyword arguments (values as Python literals)."""
    import ast

    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        k, sep, v = part.partition("=")
        if not sep:
            raise SystemExit(f"--set: expected name=value, got {part!r}")
        out[k.strip()] = ast.literal_eval(v.strip())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sets", nargs="+", help="folders written by cavityplan simulate-resection")
    ap.add_argument("--models", required=True, help="folder of <setting>-H1.json model files")
    ap.add_argument("--methods", nargs="+", default=["ff", "cl-raw", "cl"])
    ap.add_argument("--mismatch", action="append", default=None, help="none, scale=G or gel=F (repeatable)")
    ap.add_argument("--prior-shots", action="append", type=float, default=None, help="prior strength(s) of the correction")
    ap.add_argument("--limit", type=int, default=None, help="first N cases of each set")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=None, help="StudySettings fields, name=value[,name=value] (repeatable: one row each)")
    ap.add_argument("--per-case", action="store_true", help="also print each run (case, dice, floor violation, shots, plan time)")
    a = ap.parse_args(argv)
    from cavityplan import DepthModel
    from cavityplan.experiments import resection as study
    from cavityplan.resection import scale_depth_model
    from cavityplan.simulate.physics import TISSUES

    cases = []
    for s in a.sets:
        cs = study.read_cases(s)
        cases += cs[: a.limit] if a.limit else cs
    models_dir = Path(a.models)
    peer = study.load_peer()
    priors = a.prior_shots or [study.StudySettings.gain_prior_shots]
    load0 = os.getloadavg()
    print(f"{len(cases)} cases; load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    print("| mismatch | method | prior shots | mean dice | mean overcut mm^3 | mean undercut mm^3 | floor violations | mean final gain | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for mm in a.mismatch or ["none"]:
            kind, _, val = mm.partition("=")
            for method, prior, extra in [(m, p, e) for e in (a.set or [""]) for m in a.methods for p in (priors if m in study.CORRECTED else [None])]:
                if True:
                    st = study.StudySettings(cli_timing=False, **({} if prior is None else {"gain_prior_shots": prior}), **_fields(extra))
                    rows, gains = [], []
                    t0 = time.perf_counter()
                    for ci, case in enumerate(cases):
                        names = list(case.settings)
                        models = [DepthModel.load(models_dir / f"{n}-H1.json") for n in names]
                        tissue = None
                        if kind == "scale":
                            models = [scale_depth_model(m, float(val)) for m in models]
                        elif kind == "gel":
                            t = TISSUES[case.tissue if case.tissue.endswith("%") else case.tissue + "%"]
                            tissue = dataclasses.replace(t, gel_factor=t.gel_factor * float(val))
                        elif kind != "none":
                            raise SystemExit(f"--mismatch: unknown {mm!r}")
                        cs = a.seed * 10007 + ci
                        rec, _, _ = study.run_method(method, case, models, names, st, seed=cs, out_dir=Path(tmp) / f"{ci}", peer=peer, scan_seed=cs, tissue=tissue)
                        rows.append(rec)
                        if a.per_case:
                            print(f"    {case.name} ({mm} {extra}, {method}, seed {cs}): dice {rec['dice']:.4f}, overcut {rec['overcut_mm3']:.4f}, undercut {rec['undercut_mm3']:.4f}, floor violation {rec['floor_violation_mm3']:.2e} mm^3 (max {rec['max_violation_depth_mm']:.4f} mm), {rec['shots']} shots, plan {rec['plan_time_total_s']:.3f} s (first call {(rec['plan_time_s'] or [0])[0]:.3f} s)", flush=True)
                        if rec["depth_corrections"]:
                            gains += rec["depth_corrections"][-1]["gains"]
                    dt = time.perf_counter() - t0
                    def mean(k, rows=rows):
                        return float(np.mean([r[k] for r in rows]))

                    nv = sum(r["floor_violation_mm3"] > 0 for r in rows)
                    g = f"{np.mean(gains):.3f}" if gains else ""
                    print(f"| {mm} {extra} | {method} | {'' if prior is None else f'{prior:g}'} | {mean('dice'):.4f} | {mean('overcut_mm3'):.4f} | {mean('undercut_mm3'):.4f} | {nv} / {len(rows)} | {g} | {dt:.0f} |", flush=True)
    l1 = os.getloadavg()
    print(f"load average after {l1[0]:.2f} {l1[1]:.2f} {l1[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
