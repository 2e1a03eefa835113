"""What the Python layer costs on top of the Rust core, per argument form (one thread, M = 660).

    python benches/bench_boundary.py [--calls 400] [--only plan|fk|volume ...]

* ``plan``: median over calls of (wall time of ``cavityplan.plan(...)`` - the core's own
  ``time_s``), for every argument form. The solve is the same; only the wrapping differs.
* ``predict_cavity`` (FK alone): median time per call and the ratio to the vectorised numpy FK
  (both on one thread), with the fused FK + Jacobian for scale.
* ``volume_metrics`` of two concentric radial fields: wall time through Python against the
  core's own ``time_s`` (reported by the core).
* ``volume_metrics`` of two radial fields with offset centres at tol 1e-1 ... 1e-10: median
  wall time, the core's time, nodes, ns per node, and the actual relative error against a
  high-precision reference (a numpy polar rule about the truth's centre,
  ``tests/reference.py::offset_radial_pair_integrals``), for the default path (the lean polar
  rule) and, interleaved call by call, ``method="polar"`` (the adaptive polar path it replaces).

Every figure is a median over interleaved calls; the machine's load average is printed.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import cavityplan  # noqa: E402
from cavityplan import _core  # noqa: E402

M = 660


def problem():
    """The Table II-like problem: a 660-point patch and the cavity of a known shot."""
    rng = np.random.default_rng(0)
    model = cavityplan.DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    g = np.linspace(-1.5, 1.5, 26)
    xx, yy = np.meshgrid(g, g)
    pre = np.column_stack([xx.ravel(), yy.ravel(), 0.01 * rng.standard_normal(xx.size)])[:M]
    x_true = np.array([0.1, -0.05, 0.0, 0.15, -0.1, -0.98])
    tg = cavityplan.predict_cavity(pre, x_true[:3], x_true[3:], model).points
    x0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
    return model, pre, tg, x0


def plan_forms(model, pre, tg, x0):
    lo, hi = cavityplan.planning.default_bounds(pre)
    eq = (np.array([[0.0, 0.0, -1.0, 0.0, 0.0, 0.0]]), np.array([0.0]))
    ineq = (np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]), np.array([0.5]))  # v_z <= -0.5
    base = (pre, tg, model, x0)
    return {
        "defaults": (base, {}),
        "center_z=0.0": (base, {"center_z": 0.0}),
        'center_z="free"': (base, {"center_z": "free"}),
        "equality": (base, {"equality": eq}),
        "inequalities": (base, {"inequalities": ineq}),
        "center_bounds + direction_bounds": (
            base,
            {"center_bounds": (lo[:3], hi[:3]), "direction_bounds": (lo[3:], hi[3:])},
        ),
        "all constraint forms": (
            base,
            {
                "center_bounds": (lo[:3], hi[:3]),
                "direction_bounds": (lo[3:], hi[3:]),
                "equality": eq,
                "inequalities": ineq,
            },
        ),
        "constraints=, settings= objects": (
            base,
            {
                "constraints": cavityplan.PlanConstraints(
                    center_bounds=(lo[:3], hi[:3]),
                    direction_bounds=(lo[3:], hi[3:]),
                    equality=eq,
                    inequalities=ineq,
                ),
                "settings": cavityplan.PlanSettings(max_iter=500),
            },
        ),
        "settings keywords (tol, max_iter, ...)": (
            base,
            {"tol": 1e-10, "gtol": 1e-10, "max_iter": 500, "coarse": True},
        ),
        'mode="unit"': (base, {"mode": "unit"}),
        "trace=True": (base, {"trace": True}),
        "lists, not arrays": ((pre.tolist(), tg.tolist(), model, x0.tolist()), {}),
    }


def bench_plan(model, pre, tg, x0, calls):
    forms = plan_forms(model, pre, tg, x0)
    over = {k: [] for k in forms}
    solve = {k: [] for k in forms}
    for args, kw in forms.values():
        cavityplan.plan(*args, **kw)
    for _ in range(calls):
        for name, (args, kw) in forms.items():
            t0 = time.perf_counter()
            r = cavityplan.plan(*args, **kw)
            wall = time.perf_counter() - t0
            over[name].append(wall - r.time_s)
            solve[name].append(r.time_s)
    print(f"\nplan, M = {M}: wall - core time_s (median of {calls} interleaved calls)")
    print(f"{'argument form':36s} {'overhead us':>12s} {'core us':>9s}")
    for name in forms:
        o = 1e6 * statistics.median(over[name])
        s = 1e6 * statistics.median(solve[name])
        print(f"{name:36s} {o:12.1f} {s:9.1f}")


def numpy_fk(model, pre, c, v):
    smin, smax = model.s_range
    dmin, dmax = model.d_range
    a = pre - c
    t = (a @ v) / (v @ v)
    e = a - t[:, None] * v
    s = np.sqrt(np.einsum("ij,ij->i", e, e))
    x = (s - smin) * (2.0 / (smax - smin)) - 1.0
    th = np.tanh(np.multiply.outer(x, model.w1) + model.b1)
    d = ((th @ model.w2 + model.b2) + 1.0) * 0.5 * (dmax - dmin) + dmin
    return pre + d[:, None] * v, d, s


def per_call(fns, calls):
    """Median seconds per call of each fn, interleaved in batches of 20."""
    out = [[] for _ in fns]
    for fn in fns:
        fn()
    for _ in range(calls):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            for _ in range(20):
                fn()
            out[i].append((time.perf_counter() - t0) / 20)
    return [statistics.median(t) for t in out]


def bench_fk(model, pre, calls):
    c = np.array([0.1, -0.05, 0.0])
    v = np.array([0.2, -0.1, -0.97])
    qn = numpy_fk(model, pre, c, v)[0]
    qr = cavityplan.predict_cavity(pre, c, v, model).points
    assert np.allclose(qn, qr, rtol=1e-12, atol=1e-14)
    tn, tf, tj, tc = per_call(
        [
            lambda: numpy_fk(model, pre, c, v),
            lambda: cavityplan.predict_cavity(pre, c, v, model, parallel=False),
            lambda: cavityplan.predict_cavity(pre, c, v, model, jacobian=True, parallel=False),
            lambda: _core.forward(pre, c, v, model._net, False),
        ],
        calls,
    )
    print(f"\npredict_cavity, M = {M}, one thread (median of {calls} batches)")
    print(f"  numpy FK                 {1e6 * tn:8.2f} us")
    print(f"  predict_cavity (FK)      {1e6 * tf:8.2f} us   numpy / ours = {tn / tf:5.1f}x")
    print(f"  _core.forward (FK)       {1e6 * tc:8.2f} us   wrapper costs {1e6 * (tf - tc):5.2f} us")
    print(f"  predict_cavity (FK+jac)  {1e6 * tj:8.2f} us")


def radial_pair(model, offset):
    p = cavityplan.RadialDepth(model)
    t = cavityplan.RadialDepth(model, offset=offset, scale=0.8)
    return p, t


def bench_volume(model, calls):
    p, t = radial_pair(model, (0.0, 0.0))
    walls, cores = [], []
    cavityplan.volume_metrics(p, t)
    for _ in range(calls):
        t0 = time.perf_counter()
        m = cavityplan.volume_metrics(p, t)
        walls.append(time.perf_counter() - t0)
        cores.append(getattr(m, "time_s", float("nan")))
    w, c = 1e6 * statistics.median(walls), 1e6 * statistics.median(cores)
    print(f"\nvolume_metrics, concentric radial pair (median of {calls} calls)")
    print(f"  wall {w:7.1f} us   core time_s {c:7.1f} us   overhead {w - c:6.1f} us")

    p, t = radial_pair(model, (0.31, -0.17))
    ref = reference_offset(p, t)
    print("\nvolume_metrics, radial pair with offset centres (0.31, -0.17)")
    print("  (error: max over the five integrals of |ours - reference| / max(V_pred, V_truth); the")
    print("  reference, tests/reference.py at (32, 20, 4), is itself good to ~5e-11 here)")
    print("  (auto: the lean polar rule where it applies; method=\"polar\": the adaptive polar path,")
    print("  main's path before polar4; the two are timed interleaved, call by call)")
    print(
        f"  {'tol':>7s} {'method':>10s} {'wall us':>9s} {'core us':>8s} {'nodes':>8s} {'ns/node':>8s}"
        f" {'lines':>6s} {'max rel err':>12s} {'speed-up':>9s}"
    )
    # tol 1e-1 and 1e-2: the work of the structure alone (the first pass), whatever the accuracy asked.
    for tol in (1e-1, 1e-2, 1e-6, 1e-8, 1e-10):
        n = max(5, calls // 20)
        ts = {"auto": [], "polar": []}
        cs = {"auto": [], "polar": []}
        ms = {}
        for _ in range(n):
            for method in ("auto", "polar"):
                t0 = time.perf_counter()
                ms[method] = cavityplan.volume_metrics(p, t, tol=tol, method=method)
                ts[method].append(time.perf_counter() - t0)
                cs[method].append(getattr(ms[method], "time_s", float("nan")))
        wall = {k: statistics.median(v) for k, v in ts.items()}
        for method in ("auto", "polar"):
            m = ms[method]
            vals = np.array([m.v_pred, m.v_truth, m.v_overlap, m.v_under, m.v_over])
            err = np.max(np.abs(vals - ref)) / max(ref[0], ref[1])
            core = 1e6 * statistics.median(cs[method])
            ratio = f"{wall['polar'] / wall['auto']:8.1f}x" if method == "auto" else ""
            print(
                f"  {tol:7.0e} {m.method:>10s} {1e6 * wall[method]:9.1f} {core:8.1f} {m.nodes:8d}"
                f" {1e3 * core / m.nodes:8.1f} {m.lines:6d} {err:12.2e} {ratio:>9s}"
            )


def reference_offset(p, t):
    """Five integrals by a tensor Gauss-Legendre rule in polar coordinates about the truth's
    centre, with the ROI circle and every crossing radius on each ray split out (numpy; the
    independent reference of the tests, at ~1e-13)."""
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
    try:
        from reference import offset_radial_pair_integrals
    except ImportError:  # an older tree without the reference
        return np.full(5, np.nan)
    return offset_radial_pair_integrals(p, t, 1.0, 32, 20, 4)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=400)
    ap.add_argument(
        "--only", choices=("plan", "fk", "volume"), action="append", help="run only these sections (repeatable)"
    )
    args = ap.parse_args()
    only = set(args.only or ("plan", "fk", "volume"))
    model, pre, tg, x0 = problem()
    print(f"load average {os.getloadavg()[0]:.2f}; numpy {np.__version__}; cavityplan {cavityplan.__version__}")
    if "plan" in only:
        bench_plan(model, pre, tg, x0, args.calls)
    if "fk" in only:
        bench_fk(model, pre, args.calls)
    if "volume" in only:
        bench_volume(model, args.calls)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
