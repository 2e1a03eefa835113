"""Speed of our resection planner against the sampling-MPC peer on the study's cases, CLI included.

For every case of a resection-study folder (the cases ``simulate-resection`` wrote and the models
``reproduce`` fitted, e.g. ``OUT`` of ``cavityplan resection-study OUT``), in one run:

* the peer's plan call in process (``cavityplan.experiments.peer_mpc.plan_peer``, its study
  settings: N = 24, H = 3, the same shot limit and floor margin);
* our ``plan_resection`` call in process (with the core's own time and its phases);
* our ``cavityplan resect`` CLI call in a fresh process (Python start, import, loading the
  files, planning, writing the plan), wall time, with Python's bytecode cache on as in an
  installed package (``cavityplan.experiments.resection.cli_env``: ``PYTHONDONTWRITEBYTECODE``
  dropped; one untimed call first writes the cache);

and prints the ratios peer / ours and peer / ours-CLI with the load average before and after.
``cavityplan resect`` runs our core on one thread (it sets ``RAYON_NUM_THREADS=1`` unless the
caller set it; the peer is single-threaded too); the CLI call is also timed with our core's
thread pool on every core (``RAYON_NUM_THREADS`` = the core count; column ``CLIn``). With
``--repeat N`` the whole sequence runs N times, interleaved (case by case, round after round),
and a summary gives each case's spread (min, median, max) of peer / CLI and peer / CLIn over
the rounds.

    python benches/bench_resect_cli.py STUDY_DIR [--cases 05-skim 08-vessel] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", help="resection-study folder (cases/, models/reproduce/models/)")
    ap.add_argument("--cases", nargs="*", default=None, help="case folder names (default all)")
    ap.add_argument("--max-shots", type=int, default=60)
    ap.add_argument("--floor-margin", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=1, help="rounds over the cases, interleaved (default 1)")
    a = ap.parse_args(argv)
    import cavityplan
    from cavityplan.experiments.peer_mpc import PeerSettings, plan_peer
    from cavityplan.experiments.resection import cli_env
    from cavityplan.heightmap import HeightMap

    study = Path(a.study)
    mdir = study / "models" / "reproduce" / "models"
    cases = sorted(p for p in (study / "cases").iterdir() if (p / "case.json").exists())
    if a.cases:
        cases = [c for c in cases if c.name in a.cases]
    print(f"load average before: {os.getloadavg()}, cores {os.cpu_count()}")
    rows = []
    env = cli_env()
    env.pop("RAYON_NUM_THREADS", None)  # the command's own default (one thread)
    env_n = {**env, "RAYON_NUM_THREADS": str(os.cpu_count() or 1)}
    warm = False
    with tempfile.TemporaryDirectory() as tmp:
        for rnd, case in ((r, c) for r in range(max(1, a.repeat)) for c in cases):
            cj = json.loads((case / "case.json").read_text(encoding="utf-8"))
            files = [mdir / f"{s}-H1.json" for s in cj["settings"]]
            models = [cavityplan.DepthModel.load(f) for f in files]
            surf, tgt = HeightMap.load(case / "surface.npz"), HeightMap.load(case / "target.npz")
            fl = HeightMap.load(case / "floor.npz") if (case / "floor.npz").exists() else None
            ps = PeerSettings(max_shots=a.max_shots, floor_margin_mm=a.floor_margin)
            t = time.perf_counter()
            peer = plan_peer(surf, tgt, models, floor=fl, settings=ps, seed=a.seed)
            t_peer = time.perf_counter() - t
            t = time.perf_counter()
            ours = cavityplan.plan_resection(
                surf, tgt, files, floor=fl, max_shots=a.max_shots, floor_margin_mm=a.floor_margin
            )
            t_ours = time.perf_counter() - t
            cmd = [
                sys.executable,
                "-m",
                "cavityplan",
                "resect",
                "--surface",
                str(case / "surface.npz"),
                "--target",
                str(case / "target.npz"),
            ]
            for f in files:
                cmd += ["--model", str(f)]
            if fl is not None:
                cmd += ["--floor", str(case / "floor.npz")]
            cmd += [
                "--max-shots",
                str(a.max_shots),
                "--floor-margin",
                str(a.floor_margin),
                "--out",
                str(Path(tmp) / "plan.json"),
                "--overwrite",
            ]
            if not warm:
                subprocess.run(cmd, capture_output=True, text=True, env=env)
                warm = True
            t_cli = {}
            for name, e in (("CLI", env), ("CLIn", env_n)):
                t = time.perf_counter()
                r = subprocess.run(cmd, capture_output=True, text=True, env=e)
                t_cli[name] = time.perf_counter() - t
                if r.returncode != 0:
                    raise RuntimeError(f"cavityplan resect failed on {case.name}: {r.stderr[-400:]}")
            rows.append((case.name, t_peer, t_ours, t_cli["CLI"], t_cli["CLIn"]))
            ph = " ".join(f"{k} {v:.3f}" for k, v in ours.phase_s.items())
            print(
                f"[{rnd + 1}] {case.name:13s} peer {t_peer:6.3f} s ({len(peer.shots):2d} shots, dice {peer.predicted_metrics.dice:.3f})  "
                f"ours {t_ours:6.3f} s ({len(ours.shots):2d} shots, dice {ours.metrics.dice:.3f}; core {ours.time_s:.3f}: {ph})  "
                f"CLI {t_cli['CLI']:6.3f} s  CLIn {t_cli['CLIn']:6.3f} s  peer/ours {t_peer / t_ours:5.2f}  "
                f"peer/CLI {t_peer / t_cli['CLI']:5.2f}  peer/CLIn {t_peer / t_cli['CLIn']:5.2f}  load {os.getloadavg()[0]:.1f}",
                flush=True,
            )
    print(f"load average after: {os.getloadavg()}")
    if rows:
        print(
            f"smallest peer/ours {min(r[1] / r[2] for r in rows):.2f}, smallest peer/CLI {min(r[1] / r[3] for r in rows):.2f}, "
            f"smallest peer/CLIn {min(r[1] / r[4] for r in rows):.2f}"
        )
    if a.repeat > 1:
        print("per case over the rounds, min / median / max: CLI s, peer/CLI, CLIn s, peer/CLIn")
        for c in cases:
            mine = [r for r in rows if r[0] == c.name]
            cols = [[r[3] for r in mine], [r[1] / r[3] for r in mine], [r[4] for r in mine], [r[1] / r[4] for r in mine]]
            print(f"  {c.name:13s} " + "   ".join(" / ".join(f"{f(v):.2f}" for f in (min, statistics.median, max)) for v in cols))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
