"""The planner against off-the-shelf solvers on the Table II and stress protocols (M = 660).

Run: python benches/peer_planner.py [--models NAME ...] [--protocols paper stress] [--quick]

One process, numpy pinned to one thread (environment variables set before numpy is
imported). The same 225 cases per protocol and model are solved by

- ``cavityplan.plan`` (one call per case, one thread; the wall time of the Python call),
- scipy ``least_squares(method="lm")`` (MINPACK) with the analytic Jacobian, on the five free
  coordinates (p_c,z fixed; LM takes no bounds),
- scipy ``minimize(method="SLSQP")`` with the analytic gradient, the paper's bounds and the
  equality on p_c,z,
- IPOPT through casadi (symbolic FK of the same model, exact Jacobian) with a Gauss-Newton
  Hessian of the Lagrangian, 2 J^T J, supplied as ``hess_lag``; the same bounds and p_c,z fixed.

Success is judged by |X - X_gt| <= 1e-5, never by the solver's own flag; ``false+`` counts
cases a solver flagged as successful that are not. Times are medians per solve; ratios are
peer median / planner median. ``--order blocked`` (default) runs each solver over a
model's cases in a row; ``--order interleaved`` solves case by case with all four in turn.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
from bench_boundary import numpy_fk  # noqa: E402  (same folder: run as a script)
from bench_kinematics import numpy_fk_jac  # noqa: E402
from scipy.optimize import least_squares, minimize  # noqa: E402

import cavityplan  # noqa: E402
from cavityplan.experiments import table2 as t2  # noqa: E402
from cavityplan.planning import default_bounds  # noqa: E402

TOL = t2.SUCCESS_TOL


def np_fk_jac(model, pre, x):
    """Vectorised numpy FK and residual Jacobian (M*3, 6) of spec sections 1-3 (peer side):
    the numpy peer of ``bench_kinematics``, reshaped for least squares."""
    q, _, _, jac = numpy_fk_jac(model, pre, x[:3], x[3:])
    return q, jac.reshape(-1, 6)


def np_fk(model, pre, x):
    """Vectorised numpy FK alone (peer side): the boundary bench's numpy FK at X = (p_c, v_c)."""
    return numpy_fk(model, pre, x[:3], x[3:])[0]


def solve_lm(model, pre, tg, x0):
    z = x0[2]
    full = lambda u: np.array([u[0], u[1], z, u[2], u[3], u[4]])  # noqa: E731
    cols = [0, 1, 3, 4, 5]
    fun = lambda u: (np_fk(model, pre, full(u)) - tg).ravel()  # noqa: E731
    jac = lambda u: np_fk_jac(model, pre, full(u))[1][:, cols]  # noqa: E731
    r = least_squares(fun, x0[cols], jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return full(r.x), bool(r.success)


def solve_slsqp(model, pre, tg, x0, bounds):
    def fg(x):
        q, j = np_fk_jac(model, pre, x)
        r = (q - tg).ravel()
        return r @ r, 2.0 * (j.T @ r)

    z = x0[2]
    cons = [{"type": "eq", "fun": lambda x: x[2] - z, "jac": lambda x: np.array([0, 0, 1.0, 0, 0, 0])}]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = minimize(fg, x0, jac=True, method="SLSQP", bounds=bounds, constraints=cons, options={"ftol": 1e-15, "maxiter": 300})
    return r.x, bool(r.success)


class Ipopt:
    """IPOPT via casadi for one model and surface; targets are parameters."""

    def __init__(self, model, pre):
        import casadi as ca

        self.ca = ca
        m = pre.shape[0]
        x = ca.SX.sym("x", 6)
        p = ca.SX.sym("p", 3 * m)
        smin, smax = model.s_range
        dmin, dmax = model.d_range
        c, v = x[:3], x[3:]
        P = ca.DM(pre)
        a = P - ca.repmat(c.T, m, 1)
        t = ca.mtimes(a, v) / ca.dot(v, v)
        e = a - ca.mtimes(t, v.T)
        s = ca.sqrt(ca.sum2(e * e))
        xs = (s - smin) * (2.0 / (smax - smin)) - 1.0
        y = model.b2
        for h in range(model.hidden):
            y = y + model.w2[h] * ca.tanh(model.w1[h] * xs + model.b1[h])
        d = (y + 1.0) * 0.5 * (dmax - dmin) + dmin
        q = P + ca.mtimes(d, v.T)
        r = ca.reshape((q - ca.reshape(p, 3, m).T).T, 3 * m, 1)
        f = ca.dot(r, r)
        J = ca.jacobian(r, x)
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", 0)
        hess = ca.Function(
            "nlp_hess_l", [x, p, lam_f, lam_g], [ca.triu(lam_f * 2 * ca.mtimes(J.T, J))],
            ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"],
        )  # fmt: skip
        opts = {
            "hess_lag": hess,
            "print_time": False,
            "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-12, "max_iter": 300},
        }
        self.solver = ca.nlpsol("s", "ipopt", {"x": x, "p": p, "f": f}, opts)

    def __call__(self, tg, x0, lo, hi):
        lo = lo.copy()
        hi = hi.copy()
        lo[2] = hi[2] = x0[2]
        r = self.solver(x0=x0, p=tg.ravel(), lbx=lo, ubx=hi)
        ok = self.solver.stats()["success"]
        return np.array(r["x"]).ravel(), bool(ok)


def run(models, protocols, seed=0, limit=None, order="blocked"):
    pre = t2.default_surface(seed)
    lo, hi = default_bounds(pre)
    bounds = [(lo[i] if np.isfinite(lo[i]) else None, hi[i] if np.isfinite(hi[i]) else None) for i in range(6)]
    rows = []
    for prot in protocols:
        x_gt, x0, _ = t2.cases(prot, seed)
        if limit:
            pick = np.linspace(0, len(x0) - 1, limit).astype(int)
            x_gt, x0 = x_gt[pick], x0[pick]
        for name in models:
            model = t2.reference_models()[name]
            tg = t2._targets(pre, x_gt, model)
            ip = Ipopt(model, pre)
            cavityplan.plan(pre, tg[0], model, x0[0])  # warm-up
            solvers = {
                "cavityplan": lambda t, x, m=model: (lambda r: (r.x, bool(r.success)))(cavityplan.plan(pre, t, m, x)),
                "scipy LM": lambda t, x, m=model: solve_lm(m, pre, t, x),
                "SLSQP": lambda t, x, m=model: solve_slsqp(m, pre, t, x, bounds),
                "IPOPT (GN)": lambda t, x, s=ip: s(t, x, lo, hi),
            }
            times = {k: [] for k in solvers}
            ok = {k: [] for k in solvers}
            flag = {k: [] for k in solvers}

            if order == "interleaved":
                # each case solved by every solver in turn: a changing load hits all alike, and
                # every solve starts with caches the other solvers have just used
                schedule = [(sname, i) for i in range(len(x0)) for sname in solvers]
            else:
                # each solver runs the cases in a row (a planning loop)
                schedule = [(sname, i) for sname in solvers for i in range(len(x0))]
            for sname, i in schedule:
                t0 = time.perf_counter()
                xs, f = solvers[sname](tg[i], x0[i])
                times[sname].append(time.perf_counter() - t0)
                ok[sname].append(bool(np.all(np.isfinite(xs)) and np.linalg.norm(xs - x_gt[i]) <= TOL))
                flag[sname].append(f)
            for sname in solvers:
                o, fl = np.array(ok[sname]), np.array(flag[sname])
                rows.append(
                    {
                        "protocol": prot,
                        "model": name,
                        "solver": sname,
                        "cases": len(o),
                        "success": float(o.mean()),
                        "false_success": int(np.sum(fl & ~o)),
                        "median_s": float(np.median(times[sname])),
                    }
                )
                print(
                    f"  {prot:<6} {name:<20} {sname:<11} {100 * o.mean():7.2f}%  median {1e3 * rows[-1]['median_s']:8.3f} ms"
                    f"  false+ {rows[-1]['false_success']}",
                    flush=True,
                )
    return rows


def report(rows):
    print("\n| protocol | solver | success (all models) | worst model | false successes | median time per solve | planner speed-up |")
    print("|---|---|---|---|---|---|---|")
    for prot in dict.fromkeys(r["protocol"] for r in rows):
        sub = [r for r in rows if r["protocol"] == prot]
        ours = [r for r in sub if r["solver"] == "cavityplan"]
        t_ours = np.median([r["median_s"] for r in ours])
        for sname in dict.fromkeys(r["solver"] for r in sub):
            rs = [r for r in sub if r["solver"] == sname]
            n = sum(r["cases"] for r in rs)
            succ = sum(r["success"] * r["cases"] for r in rs) / n
            worst = min(r["success"] for r in rs)
            fp = sum(r["false_success"] for r in rs)
            tm = np.median([r["median_s"] for r in rs])
            ratio = "1" if sname == "cavityplan" else f"{tm / t_ours:.0f}x"
            print(f"| {prot} | {sname} | {100 * succ:.2f} % | {100 * worst:.2f} % | {fp} | {1e3 * tm:.3f} ms | {ratio} |")
    print("\n(median time: median over models of the per-model median; speed-up = peer / cavityplan)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="*", default=list(t2.reference_models()))
    ap.add_argument("--protocols", nargs="*", default=["paper", "stress"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="25 cases per protocol and model")
    ap.add_argument(
        "--order", choices=["blocked", "interleaved"], default="blocked",
        help="blocked: each solver runs a model's cases in a row; interleaved: case by case, all solvers in turn",
    )  # fmt: skip
    args = ap.parse_args(argv)
    print(f"order: {args.order}; numpy threads pinned to 1")
    rows = run(args.models, args.protocols, args.seed, limit=25 if args.quick else None, order=args.order)
    report(rows)


if __name__ == "__main__":
    main()
