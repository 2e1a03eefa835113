//! One local run: the projected Gauss-Newton iteration from a feasible start (the damped QP
//! step, the ratio test, trust-region acceptance with Levenberg-Marquardt damping, the
//! no-progress rule and the iteration limits) and the coarse-to-fine schedule of a start.

use super::problem::{Constraints, Problem};
use super::qp::{self, StepQp};
use super::settings::{Mode, Settings};
use super::state::{config, Chart, State};
use crate::error::{CoreError, Result};
use crate::kinematics::{normal_equations_unchecked, MIN_DIRECTION_NORM};
use nalgebra::{DMatrix, DVector};

/// Rows whose slack is below this (relative) count as active in the projected gradient.
const NEAR_ACTIVE: f64 = 1e-9;
/// Iterates may violate a row by at most this (relative to 1 + |h_i|).
const FEAS_TOL: f64 = 1e-13;
/// Damping limit: beyond it the run is stalled.
const MU_MAX: f64 = 1e16;
const MU_MIN: f64 = 1e-10;
/// Coarse stage: used when the cloud has at least this many points ...
const COARSE_MIN_POINTS: usize = 256;
/// ... with about this many points of the target crater (displaced by more than 10 % of the
/// largest displacement) ...
const COARSE_CRATER: usize = 24;
/// ... and about this many points off it.
const COARSE_BACKGROUND: usize = 16;

/// A run ends as [`Status::NoProgress`] when, over the last `NO_PROGRESS_ITER` iterations,
/// its cost has fallen by less than a relative `NO_PROGRESS_REL` and its projected gradient
/// has not halved (a run creeping along the no-crater plateau: 1e-10 to 1e-6 per 50
/// iterations on random hostile problems, where a converging run's gradient keeps falling).
pub const NO_PROGRESS_ITER: usize = 100;
/// See [`NO_PROGRESS_ITER`].
pub const NO_PROGRESS_REL: f64 = 1e-5;

/// How one local run ended.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum RunEnd {
    Converged(&'static str),
    MaxIterations(Limit),
    NoProgress(f64),
    Stalled(String),
    Numerical(String),
}

/// Which iteration limit ended a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Limit {
    /// `max_iter_run`, the limit of one local run.
    Run,
    /// `max_iter`, the limit of the whole plan (what the earlier runs left of it).
    Plan,
}

impl Limit {
    /// The limit's value and what it counts, for messages.
    pub(super) fn describe(self, settings: &Settings) -> String {
        match self {
            Limit::Run => format!(
                "iteration limit {} reached (max_iter_run, one local run)",
                settings.max_iter_run
            ),
            Limit::Plan => format!(
                "iteration limit {} reached (max_iter, all runs of the plan together)",
                settings.max_iter
            ),
        }
    }
}

/// The iteration limit of the next local run when `used` iterations of the plan are spent.
fn run_limit(settings: &Settings, used: usize) -> (usize, Limit) {
    let left = settings.max_iter.saturating_sub(used);
    if left <= settings.max_iter_run {
        (left, Limit::Plan)
    } else {
        (settings.max_iter_run, Limit::Run)
    }
}

pub(super) struct Run {
    pub state: State,
    pub end: RunEnd,
    pub grad_norm: f64,
}

fn dot6(a: &[f64; 6], x: &[f64; 6]) -> f64 {
    (0..6).map(|j| a[j] * x[j]).sum()
}

fn norm6(x: &[f64; 6]) -> f64 {
    x.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// min_{y >= 0} |g + A_N^T y| over the near-active rows N (enumerating their subsets: N is tiny).
fn projected_gradient(g: &DVector<f64>, a: &DMatrix<f64>, near: &[usize]) -> f64 {
    if near.is_empty() {
        return g.norm();
    }
    let k = near.len().min(8);
    let mut best = g.norm();
    for mask in 1u32..(1u32 << k) {
        let rows: Vec<usize> = (0..k)
            .filter(|b| mask & (1 << b) != 0)
            .map(|b| near[b])
            .collect();
        // Least-squares multipliers: min |g + B^T y|, B = A_rows.
        let b = DMatrix::from_fn(rows.len(), g.len(), |i, j| a[(rows[i], j)]);
        let bbt = &b * b.transpose();
        let Some(y) = bbt.lu().solve(&(-(&b * g))) else {
            continue;
        };
        if y.iter().all(|v| *v >= 0.0) {
            let r = (g + b.transpose() * y).norm();
            best = best.min(r);
        }
    }
    best
}

/// The damped step of one iteration in X-space, with how it was found (for tests and runs).
pub struct Step {
    pub du: [f64; 6],
    pub active: Vec<usize>,
    pub kind: qp::StepKind,
    /// Projected gradient norm of F at x.
    pub grad_norm: f64,
}

/// Computes the damped Gauss-Newton step at `x` for damping `lambda` (absolute).
fn step_at(
    chart: &Chart,
    cons: &Constraints,
    x: &[f64; 6],
    ne: &crate::kinematics::NormalEquations,
    lambda: Option<f64>,
    mu: f64,
    qp: &mut StepQp,
) -> std::result::Result<Step, String> {
    // Fixed-size fast path: R is 6 x 6 with zero columns beyond nz, so H0 and g are zero
    // there; the padded block of H is set to I and the padded part of w stays 0.
    let (r, nz) = chart.reduced_basis6(x);
    let h0 = r.transpose() * ne.jtj * r;
    let g = r.transpose() * ne.jtr;
    let m = cons.ineq_g.len();
    let slack: Vec<f64> = (0..m)
        .map(|i| (cons.ineq_h[i] - dot6(&cons.ineq_g[i], x)).max(0.0))
        .collect();
    let near: Vec<usize> = (0..m)
        .filter(|&i| slack[i] <= NEAR_ACTIVE * (1.0 + cons.ineq_h[i].abs()))
        .collect();
    let dyn_a = || {
        DMatrix::from_fn(m, nz, |i, j| {
            (0..6).map(|k| cons.ineq_g[i][k] * r[(k, j)]).sum::<f64>()
        })
    };
    let g_dyn = DVector::from_fn(nz, |i, _| g[i]);
    let grad_norm = if near.is_empty() {
        2.0 * g.norm()
    } else {
        2.0 * projected_gradient(&g_dyn, &dyn_a(), &near)
    };
    let lam = match lambda {
        Some(l) => l,
        None => {
            let dmax = (0..nz).map(|i| h0[(i, i)]).fold(0.0_f64, f64::max);
            mu * grad_norm + 1e-14 * dmax.max(1e-300)
        }
    };
    let mut h = h0;
    for i in 0..6 {
        if i < nz {
            h[(i, i)] += lam;
        } else {
            h[(i, i)] = 1.0;
        }
    }
    let chol = h
        .cholesky()
        .ok_or("damped Gauss-Newton matrix is not positive definite")?;
    let w = chol.solve(&(-g));
    let du = r * w;
    let du6 = [du[0], du[1], du[2], du[3], du[4], du[5]];
    let inside = (0..m).all(|i| dot6(&cons.ineq_g[i], &du6) - slack[i] <= 0.0);
    if inside {
        return Ok(Step {
            du: du6,
            active: vec![],
            kind: qp::StepKind::Unconstrained,
            grad_norm,
        });
    }
    // A constraint could become active: the QP (Clarabel, then the active-set polish).
    let hd = DMatrix::from_fn(nz, nz, |i, j| h[(i, j)]);
    let b = DVector::from_vec(slack);
    let sol = qp.solve(&hd, &g_dyn, &dyn_a(), &b)?;
    let mut d = [0.0; 6];
    for k in 0..6 {
        d[k] = (0..nz).map(|j| r[(k, j)] * sol.w[j]).sum();
    }
    Ok(Step {
        du: d,
        active: sol.active,
        kind: sol.kind,
        grad_norm,
    })
}

/// The damped step for an explicit lambda in free mode (exposed for tests of the QP step).
pub fn damped_step(problem: &Problem, x: &[f64; 6], lambda: f64) -> Result<Step> {
    let cons = problem.constraints;
    if cons.violation(x) > 1e-10 {
        return Err(CoreError::arg(
            "x",
            format!("violates the constraints by {:.3e}", cons.violation(x)),
        ));
    }
    if !(lambda.is_finite() && lambda >= 0.0) {
        return Err(CoreError::arg(
            "lam",
            format!("must be finite and >= 0, got {lambda}"),
        ));
    }
    let chart = Chart::new(Mode::Free, &cons.eq_a);
    let ne = normal_equations_unchecked(
        problem.points,
        problem.targets,
        &config(x),
        problem.net,
        false,
    );
    let mut qp = StepQp::new();
    step_at(&chart, cons, x, &ne, Some(lambda), 0.0, &mut qp).map_err(CoreError::Numerical)
}

/// Largest t in (0, 1] keeping G (x + t du) <= h (rows already within FEAS_TOL are ignored).
fn ratio_test(cons: &Constraints, x: &[f64; 6], du: &[f64; 6]) -> f64 {
    let mut t: f64 = 1.0;
    for (g, h) in cons.ineq_g.iter().zip(&cons.ineq_h) {
        let slack = (h - dot6(g, x)).max(0.0);
        let ad = dot6(g, du);
        if ad - slack > FEAS_TOL * (1.0 + h.abs()) && ad > 0.0 {
            t = t.min(slack / ad);
        }
    }
    t
}

fn feasible(cons: &Constraints, x: &[f64; 6]) -> bool {
    cons.ineq_g
        .iter()
        .zip(&cons.ineq_h)
        .all(|(g, h)| dot6(g, x) - h <= 10.0 * FEAS_TOL * (1.0 + h.abs()))
}

/// Hook to observe every iterate (tests check feasibility at each one).
pub type Observer<'o> = Option<&'o mut dyn FnMut(&[f64; 6])>;

/// One projected Gauss-Newton run on the points given, from a feasible x.
#[allow(clippy::too_many_arguments)]
fn local_run(
    pts: &[[f64; 3]],
    tgs: &[[f64; 3]],
    problem: &Problem,
    chart: &Chart,
    settings: &Settings,
    x: [f64; 6],
    weight: f64,
    (max_iter, limit): (usize, Limit),
    qp: &mut StepQp,
    observer: &mut Observer,
    g_ref: &mut f64,
) -> Run {
    let net = problem.net;
    let cons = problem.constraints;
    let ne = normal_equations_unchecked(pts, tgs, &config(&x), net, false);
    let mut st = State {
        x,
        ne,
        mu: settings.mu0,
        nu: 2.0,
        nit: 0,
        nfev: weight,
        last_step: f64::INFINITY,
    };
    if !st.ne.cost.is_finite() {
        return Run {
            state: st,
            end: RunEnd::Numerical("non-finite cost at the start".into()),
            grad_norm: f64::NAN,
        };
    }
    if let Some(f) = observer.as_mut() {
        f(&st.x);
    }
    let mut first = true;
    let mut grad_norm;
    // Cost, gradient and iteration at the last sign of progress (see NO_PROGRESS_ITER).
    let (mut f_mark, mut g_mark, mut it_mark) = (st.ne.cost, f64::INFINITY, 0usize);
    loop {
        let step = match step_at(chart, cons, &st.x, &st.ne, None, st.mu, qp) {
            Ok(s) => s,
            Err(msg) => {
                // A failed step QP: more damping, then give up at the limit (checked before
                // counting the iteration, so that nit never passes max_iter).
                if st.nit >= max_iter {
                    return Run {
                        state: st,
                        end: RunEnd::Numerical(msg),
                        grad_norm: f64::NAN,
                    };
                }
                st.mu *= st.nu;
                st.nu *= 2.0;
                st.nit += 1;
                if st.mu > MU_MAX {
                    return Run {
                        state: st,
                        end: RunEnd::Numerical(msg),
                        grad_norm: f64::NAN,
                    };
                }
                continue;
            }
        };
        grad_norm = step.grad_norm;
        if first {
            // Gradient scale of the whole plan: the largest start gradient seen, in full-cloud
            // units (a coarse run sees `weight` of the points).
            *g_ref = g_ref.max(grad_norm / weight);
            first = false;
        }
        let scale = 1.0 + *g_ref;
        if grad_norm <= settings.gtol * scale {
            return Run {
                state: st,
                end: RunEnd::Converged("projected gradient below gtol"),
                grad_norm,
            };
        }
        let xnorm = norm6(&st.x);
        if st.last_step <= settings.tol * (1.0 + xnorm) && grad_norm <= 1e3 * settings.gtol * scale
        {
            return Run {
                state: st,
                end: RunEnd::Converged("step below tol"),
                grad_norm,
            };
        }
        if st.nit >= max_iter {
            return Run {
                state: st,
                end: RunEnd::MaxIterations(limit),
                grad_norm,
            };
        }
        if st.ne.cost < f_mark * (1.0 - NO_PROGRESS_REL) || grad_norm < 0.5 * g_mark {
            (f_mark, g_mark, it_mark) = (st.ne.cost, grad_norm, st.nit);
        } else if st.nit - it_mark >= NO_PROGRESS_ITER {
            return Run {
                state: st,
                end: RunEnd::NoProgress(f_mark),
                grad_norm,
            };
        }
        st.nit += 1;
        // Feasible trial point: ratio test on the linear rows, then (unit mode) backtracking
        // until the retracted point satisfies them.
        let mut t = ratio_test(cons, &st.x, &step.du);
        let mut xt = chart.retract(&st.x, &step.du, t);
        let mut tries = 0;
        while !feasible(cons, &xt) && tries < 40 {
            t *= 0.5;
            xt = chart.retract(&st.x, &step.du, t);
            tries += 1;
        }
        let f = st.ne.cost;
        // Model decrease along the (possibly shortened) step: m(t) = F + 2 t g.du + t^2 du^T J^T J du.
        let (gw, whw) = model_terms(&st.ne, &step.du);
        let predicted = -(2.0 * t * gw + t * t * whw);
        let vnorm = (xt[3] * xt[3] + xt[4] * xt[4] + xt[5] * xt[5]).sqrt();
        let ok_point = feasible(cons, &xt) && vnorm >= MIN_DIRECTION_NORM;
        let dx: f64 = (0..6)
            .map(|i| (xt[i] - st.x[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        if ok_point && predicted <= 4.0 * f64::EPSILON * f.max(1e-300) {
            // The model promises nothing above rounding: stationary to working precision.
            let end = if grad_norm <= 1e3 * settings.gtol * scale {
                RunEnd::Converged("step below tol")
            } else {
                RunEnd::Stalled(format!(
                    "no descent left above rounding, projected gradient {grad_norm:.3e}"
                ))
            };
            return Run {
                state: st,
                end,
                grad_norm,
            };
        }
        let mut accepted = false;
        if ok_point {
            let ne_t = normal_equations_unchecked(pts, tgs, &config(&xt), net, false);
            st.nfev += weight;
            let rho = (f - ne_t.cost) / predicted;
            if ne_t.cost.is_finite() && rho > 1e-4 {
                accepted = true;
                st.x = xt;
                st.ne = ne_t;
                st.last_step = dx;
                if rho > 0.75 {
                    st.mu = (st.mu / 3.0).max(MU_MIN);
                } else if rho < 0.25 {
                    st.mu *= 2.0;
                }
                st.nu = 2.0;
                if let Some(obs) = observer.as_mut() {
                    obs(&st.x);
                }
            }
        }
        if !accepted {
            st.mu *= st.nu;
            st.nu *= 2.0;
            if st.mu > MU_MAX {
                return Run {
                    state: st,
                    end: RunEnd::Stalled(format!(
                        "no acceptable step at damping limit, projected gradient {grad_norm:.3e}"
                    )),
                    grad_norm,
                };
            }
        }
    }
}

/// (g.w, w^T H w) of a step du in X-space for the undamped model (du lies in the range of R).
fn model_terms(ne: &crate::kinematics::NormalEquations, du: &[f64; 6]) -> (f64, f64) {
    let d = nalgebra::Vector6::from_column_slice(du);
    (ne.jtr.dot(&d), d.dot(&(ne.jtj * d)))
}

/// Points and targets of the coarse stage.
pub(super) type Subset = (Vec<[f64; 3]>, Vec<[f64; 3]>);

/// The subsample of the coarse stage: an evenly strided share of the target crater and of the
/// points off it (about [`COARSE_CRATER`] + [`COARSE_BACKGROUND`] points).
pub(super) fn coarse_subset(problem: &Problem, disp: &[f64]) -> Option<Subset> {
    let m = problem.points.len();
    if m < COARSE_MIN_POINTS {
        return None;
    }
    let dmax = disp.iter().cloned().fold(0.0_f64, f64::max);
    if dmax <= 0.0 {
        return None;
    }
    let crater = disp.iter().filter(|d| **d > 0.1 * dmax).count();
    let stride_bg = ((m - crater) / COARSE_BACKGROUND).max(1);
    let stride_cr = (crater / COARSE_CRATER).max(1);
    let mut pts = Vec::with_capacity(COARSE_CRATER + COARSE_BACKGROUND + 2);
    let mut tgs = Vec::with_capacity(COARSE_CRATER + COARSE_BACKGROUND + 2);
    let (mut bg, mut cr) = (0usize, 0usize);
    for k in 0..m {
        let keep = if disp[k] > 0.1 * dmax {
            cr += 1;
            cr.is_multiple_of(stride_cr)
        } else {
            bg += 1;
            bg.is_multiple_of(stride_bg)
        };
        if keep {
            pts.push(problem.points[k]);
            tgs.push(problem.targets[k]);
        }
    }
    if pts.len() * 2 > m {
        return None;
    }
    Some((pts, tgs))
}

/// Coarse run on the subsample (if any), then the run on all points.
#[allow(clippy::too_many_arguments)]
pub(super) fn coarse_to_fine(
    problem: &Problem,
    chart: &Chart,
    settings: &Settings,
    x: [f64; 6],
    subset: &Option<Subset>,
    used: usize,
    qp: &mut StepQp,
    observer: &mut Observer,
    g_ref: &mut f64,
) -> (Run, usize, f64) {
    let m = problem.points.len() as f64;
    let mut nit = 0;
    let mut nfev = 0.0;
    let mut start = x;
    if let (true, Some((ps, ts))) = (settings.coarse, subset.as_ref()) {
        let c = local_run(
            ps,
            ts,
            problem,
            chart,
            settings,
            x,
            ps.len() as f64 / m,
            run_limit(settings, used),
            qp,
            observer,
            g_ref,
        );
        nit += c.state.nit;
        nfev += c.state.nfev;
        if matches!(c.end, RunEnd::Converged(_)) {
            start = c.state.x;
        }
    }
    let run = local_run(
        problem.points,
        problem.targets,
        problem,
        chart,
        settings,
        start,
        1.0,
        run_limit(settings, used + nit),
        qp,
        observer,
        g_ref,
    );
    nit += run.state.nit;
    nfev += run.state.nfev;
    (run, nit, nfev)
}
