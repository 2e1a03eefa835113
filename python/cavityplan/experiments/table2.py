"""The paper's Table II planning experiment (spec section 5), a stress protocol and a noise report.

Protocols, per depth model (225 cases each, seeded):

- ground truth: centre p_gt = (0, 0, 0) on the surface; 25 orientations
  v_gt = R(theta_x, theta_y) v_0, theta_x, theta_y in {-30, -15, 0, 15, 30} degrees,
  v_0 = (0, 0, -1), R(a, b) = R_x(a) R_y(b);
- target: q*_k = FK(X_gt; p_k);
- 9 starts per ground truth: centre p_gt + (sigma_x, sigma_y, 0), orientation
  R(theta_x + dx, theta_y + dy) v_0 with
  ``"paper"``: sigma ~ U[-0.5, 0.5] mm, dx, dy in {-15, 0, 15} degrees;
  ``"stress"``: sigma ~ U[-1, 1] mm, dx, dy in {-30, 0, 30} degrees;
- success when |X_opt - X_gt|_2 <= 1e-5 (judged against the truth, not the solver's flag).

The surface: M = 660 points drawn uniformly (seeded) on the planar disk of radius 1.5 mm at
z = 0 (:func:`default_surface`). Constraints: the planner's defaults (p_c,z fixed at the start's
z = 0, p_c,x,y in [-2, 2] mm, v_c in [-1, 1]^3).

Until fitted models exist, :func:`reference_models` gives nine depth models of clearly
different shapes (H = 1, 3, 6; narrow / wide, shallow / deep, V-shaped, flat-bottomed,
two-stage). Run ``python -m cavityplan.experiments.table2`` to print the tables.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import numpy as np

from ..kinematics import predict_cavity
from ..model import DepthModel
from ..planning import plan_many

__all__ = [
    "PROTOCOLS",
    "Table2Result",
    "cases",
    "default_surface",
    "noise_report",
    "reference_models",
    "rotation",
    "run_protocol",
]

SUCCESS_TOL = 1e-5
GT_ANGLES = (-30.0, -15.0, 0.0, 15.0, 30.0)
PROTOCOLS = {
    "paper": {"offsets": (-15.0, 0.0, 15.0), "sigma": 0.5},
    "stress": {"offsets": (-30.0, 0.0, 30.0), "sigma": 1.0},
}
#: Points of the simulated surface and radius (mm) of the disk they are drawn from.
M_POINTS = 660
SURFACE_RADIUS = 1.5


def rotation(theta_x_deg: float, theta_y_deg: float) -> np.ndarray:
    """R = R_x(theta_x) R_y(theta_y) (3, 3); angles in degrees."""
    a, b = np.radians(theta_x_deg), np.radians(theta_y_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    return rx @ ry


def default_surface(seed: int = 0, m: int = M_POINTS, radius: float = SURFACE_RADIUS) -> np.ndarray:
    """(m, 3) points uniform on the planar disk of ``radius`` (mm) at z = 0, seeded."""
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(0.0, 1.0, m))
    a = rng.uniform(0.0, 2 * np.pi, m)
    return np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros(m)])


def _crater_model(units, d_max):
    """A depth network whose profile falls from d_max at s = 0 to 0 at s -> inf.

    Each unit (s_half, k, beta) contributes a tanh step of half-depth radius s_half (mm),
    steepness k (1/mm) and relative weight beta. The input transform spans s in
    [0, 3 max(s_half)].
    """
    s_max = 3.0 * max(u[0] for u in units)
    w1 = np.array([k * s_max / 2 for _, k, _ in units])
    b1 = np.array([k * (s_max / 2 - sh) for sh, k, _ in units])
    beta = np.array([b for _, _, b in units], dtype=float)
    t0 = np.tanh(b1 - w1)  # tanh at s = 0 (x = -1)
    alpha = 2 * beta / np.sum(beta * (1 - t0))
    w2 = -alpha
    b2 = -1.0 + alpha.sum()
    return DepthModel(w1, b1, w2, b2, [0.0, s_max], [0.0, d_max])


def reference_models() -> dict[str, DepthModel]:
    """Nine documented depth models of clearly different shapes (until fitted models exist).

    ===================  ==  ==========================================  =========
    name                 H   profile (half-depth radius, steepness)      depth
    ===================  ==  ==========================================  =========
    slp_narrow_shallow   1   0.30 mm, 12/mm                              0.15 mm
    slp_medium_deep      1   0.50 mm, 8/mm                               0.60 mm
    slp_wide_deep        1   0.90 mm, 5/mm                               0.80 mm
    mlp3_narrow_deep     3   0.20 / 0.35 / 0.50 mm, steep core           0.90 mm
    mlp3_wide_shallow    3   0.60 / 0.90 / 1.10 mm, gentle               0.20 mm
    mlp3_flat_bottom     3   0.40-0.55 mm, very steep walls              0.40 mm
    mlp6_v_shape         6   0.10 ... 0.60 mm evenly, 15/mm (cone)       0.50 mm
    mlp6_two_stage       6   deep core 0.15-0.25 mm, shelf 0.7-0.9 mm    0.70 mm
    mlp6_wide_gaussian   6   0.20 ... 1.20 mm, 4-6/mm (bell)             0.35 mm
    ===================  ==  ==========================================  =========
    """
    return {
        "slp_narrow_shallow": _crater_model([(0.30, 12.0, 1.0)], 0.15),
        "slp_medium_deep": _crater_model([(0.50, 8.0, 1.0)], 0.60),
        "slp_wide_deep": _crater_model([(0.90, 5.0, 1.0)], 0.80),
        "mlp3_narrow_deep": _crater_model([(0.20, 20.0, 1.0), (0.35, 10.0, 0.5), (0.50, 8.0, 0.2)], 0.90),
        "mlp3_wide_shallow": _crater_model([(0.60, 6.0, 1.0), (0.90, 5.0, 0.5), (1.10, 8.0, 0.3)], 0.20),
        "mlp3_flat_bottom": _crater_model([(0.50, 25.0, 1.0), (0.55, 15.0, 0.5), (0.40, 30.0, 0.3)], 0.40),
        "mlp6_v_shape": _crater_model([(0.1 * i, 15.0, 1.0) for i in range(1, 7)], 0.50),
        "mlp6_two_stage": _crater_model(
            [(0.15, 30.0, 1.0), (0.20, 25.0, 0.8), (0.25, 20.0, 0.6), (0.70, 10.0, 0.5), (0.80, 10.0, 0.4), (0.90, 10.0, 0.3)],
            0.70,
        ),
        "mlp6_wide_gaussian": _crater_model([(0.2 * i, 4.0 + 0.4 * i, 1.0) for i in range(1, 7)], 0.35),
    }


def cases(protocol: str = "paper", seed: int = 0):
    """The 225 (ground truth, start) pairs of a protocol.

    Returns
    -------
    x_gt : ndarray (225, 6)
    x0 : ndarray (225, 6)
    meta : list of dict
        Per case: ``theta_gt`` (deg, 2), ``offset`` (deg, 2), ``sigma`` (mm, 2), ``gt_index``.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {sorted(PROTOCOLS)}, got {protocol!r}")
    spec = PROTOCOLS[protocol]
    rng = np.random.default_rng(seed)
    v0 = np.array([0.0, 0.0, -1.0])
    x_gt, x0, meta = [], [], []
    gi = 0
    for tx in GT_ANGLES:
        for ty in GT_ANGLES:
            vg = rotation(tx, ty) @ v0
            for dx in spec["offsets"]:
                for dy in spec["offsets"]:
                    sig = rng.uniform(-spec["sigma"], spec["sigma"], 2)
                    vi = rotation(tx + dx, ty + dy) @ v0
                    x_gt.append(np.concatenate([[0.0, 0.0, 0.0], vg]))
                    x0.append(np.concatenate([[sig[0], sig[1], 0.0], vi]))
                    meta.append({"theta_gt": (tx, ty), "offset": (dx, dy), "sigma": tuple(sig), "gt_index": gi})
            gi += 1
    return np.array(x_gt), np.array(x0), meta


@dataclass
class Table2Result:
    """Per-case records and a summary of one protocol on one model."""

    protocol: str
    mode: str
    records: list = field(repr=False)
    summary: dict = field(default_factory=dict)


def _targets(pre, x_gt, model):
    uniq, inv = np.unique(x_gt, axis=0, return_inverse=True)
    tg = np.stack([predict_cavity(pre, x[:3], x[3:], model).points for x in uniq])
    return tg[np.asarray(inv).ravel()]


def _summarise(records, wall):
    err = np.array([r["error"] for r in records])
    t = np.array([r["time_s"] for r in records])
    ok = np.array([r["success"] for r in records])
    flag = np.array([r["solver_success"] for r in records])
    statuses: dict[str, int] = {}
    for r in records:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {
        "cases": len(records),
        "successes": int(ok.sum()),
        "success_rate": float(ok.mean()) if len(records) else float("nan"),
        "median_time_s": float(np.median(t)),
        "mean_time_s": float(np.mean(t)),
        "max_time_s": float(np.max(t)),
        "batch_wall_s": float(wall),
        "solves_per_s": float(len(records) / wall) if wall > 0 else float("nan"),
        "median_error": float(np.median(err)),
        "max_error": float(np.max(err)),
        "median_nit": float(np.median([r["nit"] for r in records])),
        "median_nfev": float(np.median([r["nfev"] for r in records])),
        "restarted": int(sum(r["restarts"] > 0 for r in records)),
        "cases_with_qp": int(sum(r["qp_solves"] > 0 for r in records)),
        "false_success": int(np.sum(flag & ~ok)),
        "max_constraint_violation": float(max(r["constraint_violation"] for r in records)),
        "statuses": statuses,
    }


def run_protocol(model, protocol: str = "paper", seed: int = 0, pre_points=None, mode: str = "free", **plan_kwargs) -> Table2Result:
    """Runs the 225 cases of ``protocol`` on ``model`` (batched, all cores).

    Parameters
    ----------
    model : DepthModel
    protocol : {"paper", "stress"}
    seed : int
        Seeds the start offsets sigma (and the default surface).
    pre_points : array_like (M, 3), optional
        Surface; default :func:`default_surface` (660 points on a disk of radius 1.5 mm).
    mode : {"free", "unit"}
    **plan_kwargs
        Passed to :func:`cavityplan.plan_many` (tol, max_iter, recover, ...).

    Returns
    -------
    Table2Result
        ``records``: per case ``x_gt``, ``x0``, ``x``, ``error`` = |x - x_gt|, ``success``
        (error <= 1e-5), ``solver_success`` (the planner's flag), ``status``, ``nit``,
        ``nfev``, ``cost``, ``restarts``, ``time_s``, ``constraint_violation`` and the case
        metadata. ``summary``: cases, successes, success_rate, median/mean/max time per
        solve, batch wall time and solves per second, errors, iteration counts, statuses,
        ``false_success`` (flag set but error > 1e-5).
    """
    pre = default_surface(seed) if pre_points is None else np.asarray(pre_points, dtype=np.float64)
    x_gt, x0, meta = cases(protocol, seed)
    tg = _targets(pre, x_gt, model)
    t0 = time.perf_counter()
    res = plan_many(pre, tg, model, x0, mode=mode, **plan_kwargs)
    wall = time.perf_counter() - t0
    records = []
    for i, r in enumerate(res):
        err = float(np.linalg.norm(r.x - x_gt[i])) if np.all(np.isfinite(r.x)) else float("inf")
        records.append(
            {
                **meta[i],
                "x_gt": x_gt[i],
                "x0": x0[i],
                "x": r.x,
                "error": err,
                "success": err <= SUCCESS_TOL,
                "solver_success": bool(r.success),
                "status": str(r.status),  # the PlanStatus name ("converged"), as before
                "nit": int(r.nit),
                "nfev": float(r.nfev),
                "cost": float(r.cost),
                "restarts": int(r.restarts),
                "qp_solves": int(r.qp_solves),
                "time_s": float(r.time_s),
                "constraint_violation": float(r.constraint_violation),
            }
        )
    return Table2Result(protocol=protocol, mode=mode, records=records, summary=_summarise(records, wall))


def noise_report(model, levels=(0.0, 0.002, 0.005, 0.01, 0.02), seed: int = 0, n_gt: int = 5, pre_points=None) -> list[dict]:
    """Noisy targets (no exact solution): residual and distance to X_gt per noise level.

    For ``n_gt`` ground truths (diagonal of the Table II grid) and the paper's nine start
    offsets, Gaussian noise of standard deviation ``level`` (mm, per coordinate) is added to
    the targets; two extra starts lie outside the bounds (centre 3 mm off, |v| = 1.4) and are
    projected first. Returns one dict per level: ``level``, ``cases``, ``converged``,
    ``median_rms_residual`` (mm, sqrt(F / M)), ``median_error`` and ``max_error``
    (|X - X_gt|), ``median_time_s``.
    """
    rng = np.random.default_rng(seed)
    pre = default_surface(seed) if pre_points is None else np.asarray(pre_points, dtype=np.float64)
    m = pre.shape[0]
    v0 = np.array([0.0, 0.0, -1.0])
    gts, starts = [], []
    for i in range(n_gt):
        th = GT_ANGLES[i % len(GT_ANGLES)]
        vg = rotation(th, -th) @ v0
        for dx in (-15.0, 0.0, 15.0):
            for dy in (-15.0, 0.0, 15.0):
                s = rng.uniform(-0.5, 0.5, 2)
                gts.append(np.concatenate([[0, 0, 0], vg]))
                starts.append(np.concatenate([[s[0], s[1], 0.0], rotation(th + dx, -th + dy) @ v0]))
        for off in ((3.0, 0.0), (0.0, -3.0)):  # outside the +-2 mm box, |v| = 1.4 > 1
            gts.append(np.concatenate([[0, 0, 0], vg]))
            starts.append(np.concatenate([[off[0], off[1], 0.0], 1.4 * (rotation(th + 10, -th) @ v0)]))
    gts, starts = np.array(gts), np.array(starts)
    clean = _targets(pre, gts, model)
    out = []
    for lv in levels:
        noisy = clean + rng.normal(0.0, lv, clean.shape) if lv > 0 else clean
        res = plan_many(pre, noisy, model, starts)
        err = np.array([np.linalg.norm(r.x - g) for r, g in zip(res, gts)])
        rms = np.array([np.sqrt(r.cost / m) for r in res])
        out.append(
            {
                "level": float(lv),
                "cases": len(res),
                "converged": int(sum(r.success for r in res)),
                "median_rms_residual": float(np.median(rms)),
                "median_error": float(np.median(err)),
                "max_error": float(np.max(err)),
                "median_time_s": float(np.median([r.time_s for r in res])),
                "max_violation": float(max(r.constraint_violation for r in res)),
            }
        )
    return out


def main(argv=None) -> int:
    from .._options import SEED

    ap = argparse.ArgumentParser(prog="cavityplan study table2", description=__doc__.split("\n")[0])
    ap.add_argument("--protocol", choices=["paper", "stress", "both"], default="both")
    ap.add_argument("--mode", choices=["free", "unit", "both"], default="both")
    ap.add_argument("--seed", type=SEED, default=0)
    ap.add_argument("--noise", action="store_true", help="also print the noisy-target report")
    args = ap.parse_args(argv)
    protocols = ["paper", "stress"] if args.protocol == "both" else [args.protocol]
    modes = ["free", "unit"] if args.mode == "both" else [args.mode]
    models = reference_models()
    for mode in modes:
        for prot in protocols:
            print(f"\n## protocol={prot} mode={mode} seed={args.seed} (225 cases per model, M = {M_POINTS})")
            print(f"{'model':<20} {'success':>9} {'median ms':>10} {'max ms':>8} {'solves/s':>9} {'med nit':>8} {'restart':>8} {'false+':>6} {'max err':>9}")
            rates = []
            for name, mdl in models.items():
                s = run_protocol(mdl, prot, seed=args.seed, mode=mode).summary
                rates.append(s["success_rate"])
                print(
                    f"{name:<20} {100 * s['success_rate']:8.2f}% {1e3 * s['median_time_s']:10.3f} {1e3 * s['max_time_s']:8.2f} "
                    f"{s['solves_per_s']:9.0f} {s['median_nit']:8.1f} {s['restarted']:8d} {s['false_success']:6d} {s['max_error']:9.2e}"
                )
            print(f"{'mean':<20} {100 * np.mean(rates):8.2f}%")
    if args.noise:
        for name in ("slp_medium_deep", "mlp3_narrow_deep"):
            print(f"\n## noisy targets, model {name} (sigma per coordinate, mm)")
            print(f"{'sigma':>7} {'cases':>6} {'converged':>9} {'rms resid':>10} {'median |X-Xgt|':>15} {'max |X-Xgt|':>12}")
            for r in noise_report(models[name], seed=args.seed):
                print(
                    f"{r['level']:7.3f} {r['cases']:6d} {r['converged']:9d} {r['median_rms_residual']:10.2e} "
                    f"{r['median_error']:15.2e} {r['max_error']:12.2e}"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
