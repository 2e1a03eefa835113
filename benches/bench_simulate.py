"""Times the simulator: the quick set and the full 54-cavity dataset (2 worker processes).

Run:  python benches/bench_simulate.py [--skip-full] [--workers N] [--keep DIR] [--truth-fit]

Prints wall time, per-cavity time, pixels per second, the bytes written and the CPU
seconds used (the machine is shared, so wall time depends on the load; CPU / workers
is what the run takes on free cores), plus the
per-model depth / diameter ranges of the run. The issue's targets: the quick set in a
few seconds, the full set in under 2 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from cavityplan.simulate import QUICK_SETTINGS, ScanSettings, model_summary, simulate_dataset


def _bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def run(label: str, out: Path, quick: bool, workers: int) -> None:
    def cpu() -> float:
        me = resource.getrusage(resource.RUSAGE_SELF)
        ch = resource.getrusage(resource.RUSAGE_CHILDREN)
        return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime

    c0 = cpu()
    t0 = time.perf_counter()
    simulate_dataset(out, quick=quick, progress=False, workers=workers)
    wall = time.perf_counter() - t0
    cpu_s = cpu() - c0
    run_ = simulate_dataset.last_run
    n = run_["cavities"]
    s = QUICK_SETTINGS if quick else ScanSettings()
    px = n * s.n_bscans * s.rows * s.cols
    per = [r["seconds"] for r in run_["results"].values()]
    print(
        f"{label}: {n} cavities, {s.n_bscans} B-scans of {s.rows}x{s.cols} each, workers={workers}: "
        f"wall {wall:.2f} s, {wall / n:.3f} s/cavity wall, {sum(per) / n:.3f} s/cavity in a worker, "
        f"{px / wall / 1e6:.1f} Mpx/s, {_bytes(out) / 1e6:.0f} MB written; CPU {cpu_s:.1f} s "
        f"({cpu_s / n:.2f} s/cavity; wall on {workers} free cores would be ~{cpu_s / workers:.1f} s)"
    )
    for name, e in model_summary(run_["results"]).items():
        print(
            f"    {name:14s} depth {min(e['depth_mm']):.3f}-{max(e['depth_mm']):.3f} mm  "
            f"diameter {min(e['diameter_mm']):.2f}-{max(e['diameter_mm']):.2f} mm  "
            f"tilt {min(e['tilt_deg']):.1f}-{max(e['tilt_deg']):.1f} deg"
        )


def truth_fit() -> None:
    """SLP (H = 1) fitted to the true (s, d) of cavities 1, 3, 5, tested on 2, 4, 6, per model.

    Uses the answer key (true centre, true depth of cut; s within the 2 mm ROI), no OCT: the
    error floor of the paper's depth model on this data (it is not a tansig family).
    """
    from dataclasses import replace

    import numpy as np

    from cavityplan.fitting import fit_depth_model
    from cavityplan.simulate import MODELS, simulate_cavity

    s = replace(ScanSettings(), bscan_spacing_mm=0.4)  # the depth map does not depend on it
    rng = np.random.default_rng(0)
    rmses = []
    for name in MODELS:
        train_s, train_d, test = [], [], []
        for i in range(1, 7):
            t = simulate_cavity(name, i, settings=s).truth
            w = t.pre_points() - t.center
            v = t.incident_vector
            sd = np.linalg.norm(w - np.outer(w @ v, v), axis=1)
            d = t.depth_map.ravel()
            keep = sd < 1.0
            sd, d = sd[keep], d[keep]
            if i % 2:
                k = rng.choice(sd.size, 660, replace=False)
                train_s.append(sd[k])
                train_d.append(d[k])
            else:
                test.append((sd, d))
        m = fit_depth_model(np.concatenate(train_s), np.concatenate(train_d), 1, seed=0)
        err = np.concatenate([m(a) - b for a, b in test])
        rmses.append(float(np.sqrt(np.mean(err**2))))
        print(f"    {name:14s} truth-only SLP test RMSE {rmses[-1] * 1000:.1f} um, MAE {np.mean(np.abs(err)) * 1000:.1f} um")
    print(f"truth-only SLP test RMSE, mean over models: {np.mean(rmses) * 1000:.1f} um")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--skip-full", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", type=Path, default=None, help="write the full set here (kept) instead of a temp folder")
    ap.add_argument("--truth-fit", action="store_true", help="only print the truth-only SLP fit error per model")
    args = ap.parse_args()
    if args.truth_fit:
        truth_fit()
        return
    print(f"cores available: {len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()}, "
          f"load average: {' '.join(f'{v:.1f}' for v in os.getloadavg())}")
    tmp = Path(tempfile.mkdtemp(prefix="bench_simulate_"))
    try:
        run("quick set", tmp / "quick", True, args.workers)
        if not args.skip_full:
            out = args.keep if args.keep is not None else tmp / "full"
            run("full set ", out, False, args.workers)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
