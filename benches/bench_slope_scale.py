"""Cost of the slope averaging (``normal_scale_mm``, issue 15) in a composed prediction and in the
resection planner (whose Jacobians carry tangents through the averaged normal).

Same models with ``normal_scale_mm`` = 0 (node-scale normals) and = sigma, timed in one run:

1. ``predict_shots`` of 20 vertical shots in a 0.8 mm disc on a flat 4.4 mm field (0.02 mm grid):
   values only; best of 5 calls each; ns per node and shot;
2. ``plan_resection`` of a 2 x 1.6 mm pocket 0.25 mm deep (walls 0.8 mm/mm) on a 4 x 4 mm field
   (0.02 mm) with two crater models carrying a slope term (l = 0.12 mm); one call each: shots,
   status, predicted dice, wall time.

Prints the ratios and the load average.

    python benches/bench_slope_scale.py [--sigma 0.15]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cavityplan import DepthModel, HeightMap, plan_resection, predict_shots
from cavityplan.experiments.provenance import markdown_stamp, provenance


def crater_model(depth: float, width: float, ell: float, sigma: float) -> DepthModel:
    w1, b1 = 6.0, 2.0
    t0 = np.tanh(b1 - w1)
    alpha = 2.0 / (1.0 - t0)
    return DepthModel([w1], [b1], [-alpha], alpha - 1.0, [0.0, width], [0.0, depth], absorption_length_mm=ell, normal_scale_mm=sigma)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sigma", type=float, default=0.15, help="normal_scale_mm of the averaged runs (mm)")
    a = ap.parse_args(argv)
    prov = provenance()
    # 1. predict_shots
    g = np.arange(-2.2, 2.2 + 1e-9, 0.02)
    pre = HeightMap(g, g, np.zeros((g.size, g.size)))
    rng = np.random.default_rng(0)
    r, t = 0.4 * np.sqrt(rng.uniform(0, 1, 20)), rng.uniform(0, 2 * np.pi, 20)
    shots = [([x, y, 0.0], [0.0, 0.0, -1.0], 0) for x, y in zip(r * np.cos(t), r * np.sin(t))]
    times = {}
    for sigma in (0.0, a.sigma):
        m = crater_model(0.3, 0.9, 0.2, sigma)
        best = np.inf
        for _ in range(5):
            t0 = time.perf_counter()
            predict_shots(pre, shots, [m])
            best = min(best, time.perf_counter() - t0)
        times[sigma] = best
        print(f"predict_shots, 20 shots, normal_scale {sigma:.2f} mm: {best * 1e3:8.2f} ms ({best / (pre.z.size * 20) * 1e9:.1f} ns per node and shot)")
    print(f"  ratio averaged / node-scale: {times[a.sigma] / times[0.0]:.2f}")
    # 2. plan_resection
    x = np.arange(200) * 0.02 - 2.0
    X, Y = np.meshgrid(x, x)
    surface = HeightMap(x, x, np.zeros_like(X), source="plane")
    target = surface.with_z(-np.clip(np.minimum(1.0 - np.abs(X), 0.8 - np.abs(Y)) * 0.8, 0.0, 0.25))
    ptimes = {}
    for sigma in (0.0, a.sigma):
        models = [crater_model(0.15, 0.9, 0.12, sigma), crater_model(0.08, 0.6, 0.12, sigma)]
        t0 = time.perf_counter()
        p = plan_resection(surface, target, models, floor_margin_mm=0.02, max_shots=40)
        ptimes[sigma] = time.perf_counter() - t0
        print(f"plan_resection, normal_scale {sigma:.2f} mm: {len(p.shots):3d} shots  {p.status:12s} predicted dice {p.metrics.dice:.4f}  {ptimes[sigma]:7.2f} s (nit {p.nit}, predictions {p.nfev})")
    print(f"  ratio averaged / node-scale: {ptimes[a.sigma] / ptimes[0.0]:.2f}")
    print(markdown_stamp(prov, load_after=provenance()["load_average"]).strip())


if __name__ == "__main__":
    main()
