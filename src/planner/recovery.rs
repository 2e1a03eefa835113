//! The plan of one problem: the feasible start, the first coarse-to-fine run, the no-crater
//! plateau test and the recovery (data-driven restarts, the best run kept), and the result
//! with its status and message.

use super::local::{
    coarse_subset, coarse_to_fine, Observer, Run, RunEnd, NO_PROGRESS_ITER, NO_PROGRESS_REL,
};
use super::problem::{Constraints, Problem};
use super::qp::{self, Projection, StepQp};
use super::result::PlanResult;
use super::settings::{Mode, Settings};
use super::state::{config, Chart};
use super::status::Status;
use crate::error::{CoreError, Result};
use crate::kinematics::{cost_unchecked, forward, MIN_DIRECTION_NORM};
use nalgebra::Vector3;
use std::time::Instant;

/// Is the end point of a run the no-crater plateau?
fn on_plateau(
    problem: &Problem,
    settings: &Settings,
    x: &[f64; 6],
    cost: f64,
    flat: f64,
    target_span: f64,
    v_start: f64,
) -> bool {
    if flat <= 0.0 || cost < settings.suspicious_ratio * flat {
        return false;
    }
    if cost >= settings.plateau_ratio * flat {
        return true;
    }
    let vn = (x[3] * x[3] + x[4] * x[4] + x[5] * x[5]).sqrt();
    if settings.mode == Mode::Free && vn < settings.collapse_ratio * v_start {
        return true;
    }
    // Depth contrast of the predicted crater against the target's.
    let Ok(cav) = forward(problem.points, &config(x), problem.net, false) else {
        return true;
    };
    vn * span(&cav.depth) < 0.05 * target_span
}

/// Target displacements |q*_k - p_k|, computed once per solve: the plateau level F_flat,
/// the crater contrast of the plateau test and the coarse subsample all derive from them.
fn target_displacements(problem: &Problem) -> Vec<f64> {
    problem
        .points
        .iter()
        .zip(problem.targets)
        .map(|(p, q)| {
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .collect()
}

/// max - min of a slice.
fn span(xs: &[f64]) -> f64 {
    let (lo, hi) = xs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), d| {
            (a.min(*d), b.max(*d))
        });
    hi - lo
}

/// Data-driven restarts: centre at the mean of the most displaced target points, direction
/// along their mean displacement, then that direction tilted by 20 degrees four ways, then the
/// caller's direction at the data-driven centre.
fn restart_starts(problem: &Problem, x0: &[f64; 6], mode: Mode, n: usize) -> Vec<[f64; 6]> {
    let m = problem.points.len();
    let mut idx: Vec<(f64, usize)> = problem
        .points
        .iter()
        .zip(problem.targets)
        .enumerate()
        .map(|(k, (p, q))| {
            (
                ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt(),
                k,
            )
        })
        .collect();
    idx.sort_by(|a, b| b.0.total_cmp(&a.0));
    let top = ((m as f64 * 0.15).ceil() as usize).clamp(1, m);
    let mut c = Vector3::zeros();
    let mut d = Vector3::zeros();
    let mut mean_disp = 0.0;
    for &(n_k, k) in &idx[..top] {
        let p = problem.points[k];
        let q = problem.targets[k];
        c += Vector3::new(p[0], p[1], p[2]);
        d += Vector3::new(q[0] - p[0], q[1] - p[1], q[2] - p[2]);
        mean_disp += n_k;
    }
    c /= top as f64;
    mean_disp /= top as f64;
    let v0 = Vector3::new(x0[3], x0[4], x0[5]);
    let u = if d.norm() > 1e-12 {
        d.normalize()
    } else {
        v0.normalize()
    };
    let scale = match mode {
        Mode::Unit => 1.0,
        Mode::Free => {
            let f0 = problem.net.value(0.0);
            if f0 > 1e-9 && idx[0].0 > 0.0 {
                (idx[0].0 / f0).clamp(1e-3, 1e3)
            } else if mean_disp > 0.0 {
                v0.norm()
            } else {
                1.0
            }
        }
    };
    let tb = super::state::tangent_basis(&u);
    let b1 = Vector3::new(tb[(0, 0)], tb[(1, 0)], tb[(2, 0)]);
    let b2 = Vector3::new(tb[(0, 1)], tb[(1, 1)], tb[(2, 1)]);
    let tilt = 20f64.to_radians();
    let mut dirs = vec![u];
    for e in [b1, -b1, b2, -b2] {
        dirs.push(u * tilt.cos() + e * tilt.sin());
    }
    dirs.push(v0.normalize());
    dirs.into_iter()
        .take(n)
        .map(|w| {
            let v = w * scale;
            [c.x, c.y, x0[2], v.x, v.y, v.z]
        })
        .collect()
}

/// Projection onto the feasible set; in unit mode also onto the sphere (alternating).
fn feasible_start(
    cons: &Constraints,
    x0: &[f64; 6],
    mode: Mode,
) -> std::result::Result<[f64; 6], String> {
    let mut x = *x0;
    for _ in 0..20 {
        match qp::project(&x, &cons.eq_a, &cons.eq_e, &cons.ineq_g, &cons.ineq_h) {
            Projection::Infeasible(msg) => return Err(msg),
            Projection::Feasible(p) => x = p,
        }
        if mode == Mode::Free {
            return Ok(x);
        }
        let n = (x[3] * x[3] + x[4] * x[4] + x[5] * x[5]).sqrt();
        if n < MIN_DIRECTION_NORM {
            return Err("unit mode: the direction constraints only admit v_c near 0".into());
        }
        for v in &mut x[3..] {
            *v /= n;
        }
        if cons.violation(&x) <= 1e-12 {
            return Ok(x);
        }
    }
    Err("unit mode: found no unit direction satisfying the direction constraints".into())
}

/// Plans X for one problem from `x0`. Bad input is an `Err` (`InvalidArgument`); every way a
/// run ends, infeasible constraints included, is a [`PlanResult`] status.
pub fn plan(problem: &Problem, x0: &[f64; 6], settings: &Settings) -> Result<PlanResult> {
    plan_observed(problem, x0, settings, None)
}

/// As [`plan`], calling `observer` at every iterate (accepted point) of every run.
pub fn plan_observed(
    problem: &Problem,
    x0: &[f64; 6],
    settings: &Settings,
    mut observer: Observer,
) -> Result<PlanResult> {
    let t0 = Instant::now();
    settings.validate()?;
    crate::error::check_finite("x0", x0)?;
    let cons = problem.constraints;
    if settings.mode == Mode::Unit && cons.eq_touches_direction() {
        return Err(CoreError::arg(
            "equality",
            "in mode \"unit\" equality rows may involve p_c only (v_c lives on the unit sphere)",
        ));
    }
    // In unit mode a row on v_c alone with |a| <= h holds on the whole sphere: drop it, so that
    // the paper's box [-1, 1]^3 does not cut tangent steps near the poles.
    let unit_cons;
    let problem_u;
    let problem = if settings.mode == Mode::Unit {
        unit_cons = cons.without_sphere_redundant();
        problem_u = Problem {
            constraints: &unit_cons,
            ..*problem
        };
        &problem_u
    } else {
        problem
    };
    let disp = target_displacements(problem);
    let target_span = span(&disp);
    let flat: f64 = disp.iter().map(|d| d * d).sum();
    let infeasible = |msg: String| PlanResult {
        x: [f64::NAN; 6],
        status: Status::Infeasible,
        success: false,
        message: msg,
        nit: 0,
        nfev: 0.0,
        cost: f64::NAN,
        grad_norm: f64::NAN,
        constraint_violation: f64::NAN,
        flat_cost: flat,
        restarts: 0,
        qp_solves: 0,
        time_s: t0.elapsed().as_secs_f64(),
    };
    if let Some(msg) = cons.contradiction() {
        return Ok(infeasible(msg));
    }
    let start = match feasible_start(cons, x0, settings.mode) {
        Ok(x) => x,
        Err(msg) => return Ok(infeasible(msg)),
    };
    let chart = Chart::new(settings.mode, &cons.eq_a);
    let subset = coarse_subset(problem, &disp);
    let mut qp = StepQp::new();
    let mut nit = 0;
    let mut nfev = 0.0;
    let mut g_ref = 0.0_f64;

    let judge = |run: &Run, v_start: f64| -> (bool, bool) {
        let converged = matches!(run.end, RunEnd::Converged(_));
        let plateau = on_plateau(
            problem,
            settings,
            &run.state.x,
            run.state.ne.cost,
            flat,
            target_span,
            v_start,
        );
        (converged, plateau)
    };
    let vnorm = |x: &[f64; 6]| (x[3] * x[3] + x[4] * x[4] + x[5] * x[5]).sqrt();

    let (run, i, f) = coarse_to_fine(
        problem,
        &chart,
        settings,
        start,
        &subset,
        0,
        &mut qp,
        &mut observer,
        &mut g_ref,
    );
    nit += i;
    nfev += f;
    let (conv, plat) = judge(&run, vnorm(&start));
    let mut best = (run, conv, plat);
    let good = |b: &(Run, bool, bool)| {
        b.1 && !b.2 && (flat <= 0.0 || b.0.state.ne.cost < settings.suspicious_ratio * flat)
    };
    let mut restarts = 0;
    if settings.recover && !good(&best) {
        for s in restart_starts(problem, &start, settings.mode, settings.max_restarts) {
            if nit >= settings.max_iter {
                break; // the plan's iteration limit is used up: no more restarts
            }
            let Ok(xs) = feasible_start(cons, &s, settings.mode) else {
                continue;
            };
            restarts += 1;
            let (run, i, f) = coarse_to_fine(
                problem,
                &chart,
                settings,
                xs,
                &subset,
                nit,
                &mut qp,
                &mut observer,
                &mut g_ref,
            );
            nit += i;
            nfev += f;
            let (conv, plat) = judge(&run, vnorm(&xs));
            let cand = (run, conv, plat);
            // Prefer a converged run off the plateau, then the lower cost.
            let rank = |b: &(Run, bool, bool)| (!b.1 || b.2, b.0.state.ne.cost);
            let (rc, rb) = (rank(&cand), rank(&best));
            if (!rc.0 && rb.0) || (rc.0 == rb.0 && rc.1 < rb.1) {
                best = cand;
            }
            if good(&best) {
                break;
            }
        }
    }
    let (run, conv, plat) = best;
    let x = run.state.x;
    let ended = match &run.end {
        RunEnd::Converged(why) => format!("converged: {why}"),
        RunEnd::MaxIterations(limit) => limit.describe(settings),
        RunEnd::NoProgress(_) => format!("no progress over {NO_PROGRESS_ITER} iterations"),
        RunEnd::Stalled(m) => format!("stalled: {m}"),
        RunEnd::Numerical(m) => format!("numerical failure: {m}"),
    };
    let (status, message) = if plat {
        (
            Status::Plateau,
            format!(
                "stalled on the no-crater plateau: cost {:.6e} against the flat-prediction cost {:.6e}, |v_c| = {:.3e}{}; the run ended by: {ended}",
                run.state.ne.cost,
                flat,
                vnorm(&x),
                if settings.recover { " (recovery found nothing better)" } else { " (recovery off)" }
            ),
        )
    } else {
        match run.end {
            RunEnd::Converged(why) => (Status::Converged, format!("converged: {why}")),
            RunEnd::MaxIterations(limit) => (
                Status::MaxIterations,
                format!(
                    "{}, projected gradient {:.3e}",
                    limit.describe(settings),
                    run.grad_norm
                ),
            ),
            RunEnd::NoProgress(f) => (
                Status::NoProgress,
                format!(
                    "no progress: the cost stayed within a relative {NO_PROGRESS_REL:e} of {f:.6e} over the last {NO_PROGRESS_ITER} iterations, projected gradient {:.3e}",
                    run.grad_norm
                ),
            ),
            RunEnd::Stalled(m) => (Status::Stalled, format!("stalled: {m}")),
            RunEnd::Numerical(m) => (Status::NumericalFailure, format!("numerical failure: {m}")),
        }
    };
    let _ = conv;
    Ok(PlanResult {
        x,
        success: status == Status::Converged,
        status,
        message,
        nit,
        nfev,
        cost: run.state.ne.cost,
        grad_norm: run.grad_norm,
        constraint_violation: cons.violation(&x),
        flat_cost: flat,
        restarts,
        qp_solves: qp.clarabel_calls,
        time_s: t0.elapsed().as_secs_f64(),
    })
}

/// F at x on all points (for callers that want the cost of a start).
pub fn cost_at(problem: &Problem, x: &[f64; 6]) -> f64 {
    cost_unchecked(
        problem.points,
        problem.targets,
        &config(x),
        problem.net,
        false,
    )
}
