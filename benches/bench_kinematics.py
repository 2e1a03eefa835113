"""Rust core vs vectorised numpy: forward kinematics + Jacobian, ns per point and ratio.

Run: python benches/bench_kinematics.py [--quick]

numpy is pinned to one thread (its elementwise kernels are single-threaded
anyway); the Rust core runs once single-threaded (parallel=False) and once on
all cores (parallel=True). The three take turns in each round; each time is the median
over rounds and each ratio the median of the per-round ratios.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import itertools  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import cavityplan  # noqa: E402


def numpy_fk_jac(model: cavityplan.DepthModel, pre, c, v):
    """Vectorised numpy FK + Jacobian of spec sections 1-3 (the peer)."""
    smin, smax = model.s_range
    dmin, dmax = model.d_range
    vv = v @ v
    a = pre - c
    t = (a @ v) / vv
    e = a - t[:, None] * v
    s = np.sqrt(np.einsum("ij,ij->i", e, e))
    x = (s - smin) * (2.0 / (smax - smin)) - 1.0
    th = np.tanh(np.multiply.outer(x, model.w1) + model.b1)
    d = ((th @ model.w2 + model.b2) + 1.0) * 0.5 * (dmax - dmin) + dmin
    fp = ((1.0 - th * th) @ (model.w2 * model.w1)) * (dmax - dmin) / (smax - smin)
    q = pre + d[:, None] * v
    with np.errstate(invalid="ignore", divide="ignore"):
        eh = np.where(s[:, None] > 1e-12, e / s[:, None], 0.0)
    g = np.concatenate([-fp[:, None] * eh, -(fp * t)[:, None] * eh], axis=1)
    jac = v[None, :, None] * g[:, None, :]
    jac[:, [0, 1, 2], [3, 4, 5]] += d[:, None]
    return q, d, s, jac


def rust_fk_jac(model, pre, c, v, parallel):
    cav = cavityplan.predict_cavity(pre, c, v, model, jacobian=True, parallel=parallel)
    return cav.points, cav.depth, cav.s, cav.jacobian


def interleaved(fns, m):
    """Median seconds per call of each fn and median per-round ratio fns[0] / fns[i].

    The contenders take turns within each round (each a batch of calls lasting ~2 ms) in an
    order that changes from round to round, so a change in machine load, and the state of
    cache and heap one leaves to the next, hit all of them alike.
    """
    batch = []
    for fn in fns:
        fn()
        t0 = time.perf_counter()
        fn()
        batch.append(max(1, int(2e-3 / max(time.perf_counter() - t0, 1e-7))))
    rounds = max(5, min(60, int(3e7 / (m * batch[0]))))
    per_call = [[] for _ in fns]
    # Every order in turn: whoever follows numpy meets a cold cache and a heap glibc has
    # just trimmed (page faults), so each contender takes that place equally often.
    orders = list(itertools.permutations(range(len(fns))))
    rounds = len(orders) * max(1, round(rounds / len(orders)))
    for r in range(rounds):
        for i in orders[r % len(orders)]:
            fn = fns[i]
            t0 = time.perf_counter()
            for _ in range(batch[i]):
                fn()
            per_call[i].append((time.perf_counter() - t0) / batch[i])
    t = np.array(per_call)
    return np.median(t, axis=1), np.median(t[0] / t, axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    args = ap.parse_args()
    sizes = [660, 10_000] if args.quick else [660, 10_000, 100_000, 1_000_000]
    rng = np.random.default_rng(0)
    model = cavityplan.DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    c = np.array([0.1, -0.05, 0.0])
    v = np.array([0.2, -0.1, -0.97])
    print(f"cores: {os.cpu_count()}  numpy {np.__version__}")
    print(f"{'M':>9} {'numpy ns/pt':>12} {'rust-1 ns/pt':>13} {'rust-all ns/pt':>15} {'ratio 1-thread':>15} {'ratio all':>10}")
    for m in sizes:
        pre = rng.uniform(-1.5, 1.5, (m, 3))
        pre[:, 2] = 0.01 * rng.standard_normal(m)
        qn, dn, sn, jn = numpy_fk_jac(model, pre, c, v)
        qr, dr, sr, jr = rust_fk_jac(model, pre, c, v, False)
        assert np.allclose(jn, jr, rtol=1e-10, atol=1e-12) and np.allclose(qn, qr, rtol=1e-12)
        (tn, t1, ta), (_, r1, ra) = interleaved(
            [
                lambda pre=pre: numpy_fk_jac(model, pre, c, v),
                lambda pre=pre: rust_fk_jac(model, pre, c, v, False),
                lambda pre=pre: rust_fk_jac(model, pre, c, v, True),
            ],
            m,
        )
        print(f"{m:>9} {tn / m * 1e9:>12.1f} {t1 / m * 1e9:>13.1f} {ta / m * 1e9:>15.1f} {r1:>15.1f} {ra:>10.1f}")


if __name__ == "__main__":
    main()
