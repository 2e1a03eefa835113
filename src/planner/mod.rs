//! Projected Gauss-Newton planning of the laser configuration (spec sections 4-5).
//!
//! ```text
//! min_X  F(X) = sum_k |q_k(X; p_k) - q*_k|^2,   X = (p_c, v_c)
//! s.t.   A1 X + b1 = 0            (default: p_c,z fixed, the paper's A1 = [0 0 -1 0 0 0], b1 = alpha)
//!        A X + b <= 0             (bounds and linear limits on p_c and v_c)
//! ```
//!
//! Each iteration takes J^T J, J^T r and F from one O(M) pass of the kinematics core, solves
//! the damped Gauss-Newton QP on the step
//!
//! ```text
//! min_dX 1/2 |J dX + r|^2 + 1/2 lambda |dX|^2   s.t. the linear constraints on X + dX,
//! ```
//!
//! with Clarabel whenever the unconstrained minimiser would leave the feasible set ([`qp`]),
//! and accepts it by the trust-region ratio rho = actual / predicted decrease with
//! Levenberg-Marquardt damping lambda = mu |grad F| (mu adapted by rho; lambda -> 0 at a
//! zero-residual solution, so the local rate is quadratic). The equalities are eliminated by a
//! null-space basis, so iterates satisfy them to rounding; a ratio test keeps every iterate
//! inside the inequalities (violation <= 1e-13 relative).
//!
//! Globalisation against the no-crater plateau (|v_c| collapsing, or the crater pushed off the
//! cloud: the cost then sits near F_flat = sum |p_k - q*_k|^2): a run that ends there, stalls,
//! or ends with F above `suspicious_ratio * F_flat` is restarted from data-driven starts (centre
//! at the most displaced target points, direction along their displacement, and tilts of it);
//! the best converged non-plateau run wins. A plateau is never reported as success.
//!
//! Speed: on clouds of >= 256 points each run first converges on a subsample (the target
//! crater plus about 64 background points) and then finishes on all points; for exact targets
//! the finish is one or two passes.

pub mod local;
pub mod problem;
pub mod qp;
pub mod recovery;
pub mod result;
pub mod settings;
pub mod state;
pub mod status;

pub use local::{damped_step, Observer, Step, NO_PROGRESS_ITER, NO_PROGRESS_REL};
pub use problem::{Constraints, Problem};
pub use recovery::{cost_at, plan, plan_observed};
pub use result::PlanResult;
pub use settings::{Mode, Settings};
pub use status::Status;

use crate::error::Result;
use rayon::prelude::*;

/// One job of a batch: a problem and its start.
#[derive(Debug, Clone, Copy)]
pub struct Job<'a> {
    pub problem: Problem<'a>,
    pub x0: [f64; 6],
}

/// Plans many problems in parallel on rayon's pool; results in job order.
pub fn plan_many(jobs: &[Job<'_>], settings: &Settings) -> Vec<Result<PlanResult>> {
    jobs.par_iter()
        .map(|j| plan(&j.problem, &j.x0, settings))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::DepthNet;
    use crate::kinematics::{forward, Config};

    fn surface() -> Vec<[f64; 3]> {
        crate::fixtures::spiral_disk(660, 1.5)
    }

    fn net() -> DepthNet {
        crate::fixtures::slp_medium_deep().unwrap()
    }

    fn bounds() -> ([f64; 6], [f64; 6]) {
        crate::fixtures::paper_box()
    }

    #[test]
    fn recovers_the_truth_on_and_off_the_bound() {
        let pts = surface();
        let n = net();
        let (lo, hi) = bounds();
        let cons = Constraints::paper(lo, hi, 0.0).unwrap();
        let s = 0.25f64.sin();
        for gt in [
            [0.0, 0.0, 0.0, 0.0, 0.0, -1.0],
            [0.0, 0.0, 0.0, s, 0.0, -0.25f64.cos()],
        ] {
            let tg = forward(&pts, &Config::from_x(&gt).unwrap(), &n, false)
                .unwrap()
                .points;
            let p = Problem::new(&pts, &tg, &n, &cons).unwrap();
            let r = plan(&p, &[0.3, -0.2, 0.0, 0.2, 0.1, -0.9], &Settings::default()).unwrap();
            assert!(r.success, "{}", r.message);
            let err: f64 = (0..6).map(|i| (r.x[i] - gt[i]).powi(2)).sum::<f64>().sqrt();
            assert!(err < 1e-8, "error {err}");
            assert!(r.constraint_violation <= 1e-12);
        }
    }

    #[test]
    fn contradictions_give_status_infeasible() {
        let pts = surface();
        let n = net();
        let (mut lo, hi) = bounds();
        lo[4] = 2.0;
        let cons = Constraints::paper(lo, hi, 0.0).unwrap();
        let p = Problem::new(&pts, &pts, &n, &cons).unwrap();
        let r = plan(&p, &[0.0, 0.0, 0.0, 0.0, 0.0, -1.0], &Settings::default()).unwrap();
        assert_eq!(r.status, Status::Infeasible);
        assert!(r.message.contains("v_c,y"), "{}", r.message);
        assert!(r.x.iter().all(|v| v.is_nan()));
    }

    #[test]
    fn settings_are_validated() {
        let s = Settings {
            tol: 0.0,
            ..Settings::default()
        };
        assert!(s.validate().unwrap_err().to_string().starts_with("tol"));
        let s = Settings {
            plateau_ratio: 1.5,
            ..Settings::default()
        };
        assert!(s
            .validate()
            .unwrap_err()
            .to_string()
            .starts_with("plateau_ratio"));
    }
}
