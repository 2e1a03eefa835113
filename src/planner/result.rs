//! The outcome of a planning run, with the fields a scipy `OptimizeResult` user expects.

use super::status::Status;

#[derive(Debug, Clone, PartialEq)]
pub struct PlanResult {
    /// X = (p_c, v_c) (mm, and the incident vector). Feasible to 1e-10; NaN when infeasible.
    pub x: [f64; 6],
    pub status: Status,
    /// True only for [`Status::Converged`].
    pub success: bool,
    pub message: String,
    /// Iterations over all runs (the first and the restarts).
    pub nit: usize,
    /// Evaluations of F (each with J^T J and J^T r, one pass over the points), counted in
    /// full-cloud equivalents when the coarse stage runs on a subsample.
    pub nfev: f64,
    /// F(X) = sum_k |q_k(X) - q*_k|^2 (mm^2) on all points.
    pub cost: f64,
    /// Norm of the projected gradient of F at X.
    pub grad_norm: f64,
    /// max(|A1 X + b1|, max(A X + b, 0)) over all constraints.
    pub constraint_violation: f64,
    /// F_flat = sum_k |p_k - q*_k|^2, the cost of predicting no crater (the plateau level).
    pub flat_cost: f64,
    /// Restarts the recovery used (0 when the first run was good).
    pub restarts: usize,
    /// Step QPs handed to Clarabel (the other steps were unconstrained and feasible).
    pub qp_solves: usize,
    /// Wall time of the call (s).
    pub time_s: f64,
}
