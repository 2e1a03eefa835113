"""Times cavityplan.volume_metrics against plain scipy/numpy peers in one process.

    python benches/volume_peer.py

Cases: (1) two H = 1 networks on the beam axis: ours (default tol 1e-10) against
scipy.integrate.quad over r with the crossing radii given as breakpoints (found by sampling
and brentq, not timed); (2) an H = 3 network shifted by (0.1, -0.05) mm against an H = 1
network: ours (tol 1e-6) against a numpy midpoint rule on n x n rows/chords of the disk.
Prints the time per call, the ratio and each side's error against ours at tol 1e-12.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import quad
from scipy.optimize import brentq

import cavityplan as cp


def _model(w1, b1, w2, b2):
    return cp.DepthModel(w1, b1, w2, b2, [0.0, 1.5], [0.0, 0.8])


def _timeit(fn, min_time=1.0):
    n, t = 0, 0.0
    start = time.perf_counter()
    while t < min_time:
        fn()
        n += 1
        t = time.perf_counter() - start
    return t / n


def _quad_peer(fp, ft, kinks):
    def integ(h):
        return 2 * np.pi * quad(lambda r: h(r) * r, 0, 1, points=kinks or None, epsabs=1e-14, epsrel=1e-12, limit=200)[0]

    a = lambda r: max(fp(r), 0.0)  # noqa: E731
    b = lambda r: max(ft(r), 0.0)  # noqa: E731
    return np.array([integ(a), integ(b), integ(lambda r: min(a(r), b(r)))])


def _brute(fp, ft, n):
    phi = -np.pi / 2 + (np.arange(n) + 0.5) * np.pi / n
    xi = -1 + (np.arange(n) + 0.5) * 2 / n
    w = np.sin(phi)[:, None]
    c = np.cos(phi)[:, None]
    u = c * xi[None, :]
    a = np.maximum(fp(u, w), 0)
    b = np.maximum(ft(u, w), 0)
    wt = c * c * (2 / n) * (np.pi / n)
    return np.array([(a * wt).sum(), (b * wt).sum(), (np.minimum(a, b) * wt).sum()])


def main():
    mp = _model([-2.5], [0.3], [1.1], 0.05)
    mt = _model([-2.0], [0.1], [1.0], 0.0)
    # 1. on the beam axis
    fp = lambda r: float(mp(np.array([r]))[0])  # noqa: E731
    ft = lambda r: float(mt(np.array([r]))[0]) * 1.1  # noqa: E731
    rs = np.linspace(0, 1, 2001)
    kinks = []
    for g in (fp, ft, lambda r: fp(r) - ft(r)):
        v = np.array([g(r) for r in rs])
        for i in np.nonzero(np.sign(v[:-1]) * np.sign(v[1:]) < 0)[0]:
            kinks.append(brentq(g, rs[i], rs[i + 1], xtol=1e-15))
    pred, truth = cp.RadialDepth(mp), cp.RadialDepth(mt, scale=1.1)
    ref = cp.volume_metrics(pred, truth, tol=1e-13)
    ref3 = np.array([ref.v_pred, ref.v_truth, ref.v_overlap])
    ours = cp.volume_metrics(pred, truth)
    t_ours = _timeit(lambda: cp.volume_metrics(pred, truth))
    peer = _quad_peer(fp, ft, kinks)
    t_peer = _timeit(lambda: _quad_peer(fp, ft, kinks))
    e_ours = np.max(np.abs([ours.v_pred, ours.v_truth, ours.v_overlap] - ref3)) / ref3.max()
    e_peer = np.max(np.abs(peer - ref3)) / ref3.max()
    print(f"radial, beam axis: ours {t_ours * 1e6:9.1f} us ({ours.nodes} nodes, rel err {e_ours:.1e}) | "
          f"scipy quad {t_peer * 1e6:9.1f} us (rel err {e_peer:.1e}) | ratio {t_peer / t_ours:.1f}x")
    # 2. offset, 2-D
    mp3 = cp.DepthModel([-2.5, 1.3, 0.7], [0.3, -0.4, 0.1], [1.1, -0.3, 0.2], 0.05, [0.0, 1.5], [0.0, 0.8])
    off = (0.1, -0.05)
    pred, truth = cp.RadialDepth(mp3, off, scale=1.1), cp.RadialDepth(mp)
    ref = cp.volume_metrics(pred, truth, tol=1e-12)
    ref3 = np.array([ref.v_pred, ref.v_truth, ref.v_overlap])
    ours = cp.volume_metrics(pred, truth, tol=1e-6)
    t_ours = _timeit(lambda: cp.volume_metrics(pred, truth, tol=1e-6))
    e_ours = np.max(np.abs([ours.v_pred, ours.v_truth, ours.v_overlap] - ref3)) / ref3.max()
    fp2 = lambda u, w: 1.1 * mp3(np.hypot(u - off[0], w - off[1]))  # noqa: E731
    ft2 = lambda u, w: mp(np.hypot(u, w))  # noqa: E731
    for n in (300, 1000):
        peer = _brute(fp2, ft2, n)
        t_peer = _timeit(lambda n=n: _brute(fp2, ft2, n), min_time=0.5)
        e_peer = np.max(np.abs(peer - ref3)) / ref3.max()
        print(f"offset, 2-D:       ours {t_ours * 1e6:9.1f} us ({ours.nodes} nodes, rel err {e_ours:.1e}) | "
              f"numpy midpoint n={n} {t_peer * 1e6:9.1f} us (rel err {e_peer:.1e}) | ratio {t_peer / t_ours:.1f}x")


if __name__ == "__main__":
    main()
