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

    python benches/bench_resect_cli.py STUDY_DIR [--cases 05-skim 08-vessel] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import os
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
    warm = False
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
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
            t = time.perf_counter()
            r = subprocess.run(cmd, capture_output=True, text=True, env=env)
            t_cli = time.perf_counter() - t
            if r.returncode != 0:
                raise RuntimeError(f"cavityplan resect failed on {case.name}: {r.stderr[-400:]}")
            rows.append((case.name, t_peer, t_ours, t_cli, ours, peer))
            ph = " ".join(f"{k} {v:.3f}" for k, v in ours.phase_s.items())
            print(
                f"{case.name:13s} peer {t_peer:6.3f} s ({len(peer.shots):2d} shots, dice {peer.predicted_metrics.dice:.3f})  "
                f"ours {t_ours:6.3f} s ({len(ours.shots):2d} shots, dice {ours.metrics.dice:.3f}; core {ours.time_s:.3f}: {ph})  "
                f"CLI {t_cli:6.3f} s  peer/ours {t_peer / t_ours:5.2f}  peer/CLI {t_peer / t_cli:5.2f}",
                flush=True,
            )
    print(f"load average after: {os.getloadavg()}")
    if rows:
        print(
            f"smallest peer/ours {min(r[1] / r[2] for r in rows):.2f}, smallest peer/CLI {min(r[1] / r[3] for r in rows):.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
