//! Planner settings: documented defaults, validated when built (errors name the field).

use crate::error::{CoreError, Result};

/// How the incident vector v_c is parameterised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// v_c is a free 3-vector held only by the linear constraints (the paper's formulation).
    Free,
    /// v_c stays on the unit sphere: each step moves in the tangent plane of v_c and is
    /// retracted by normalisation (a manifold Gauss-Newton step).
    Unit,
}

impl Mode {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "free" => Ok(Mode::Free),
            "unit" => Ok(Mode::Unit),
            _ => Err(CoreError::arg(
                "mode",
                format!("expected \"free\" or \"unit\", got {s:?}"),
            )),
        }
    }
    pub fn name(&self) -> &'static str {
        match self {
            Mode::Free => "free",
            Mode::Unit => "unit",
        }
    }
}

/// Settings of one planning run.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// Parameterisation of v_c. Default [`Mode::Free`].
    pub mode: Mode,
    /// Step tolerance: converged when an accepted step |dX| <= tol (1 + |X|) and the projected
    /// gradient is below `1e3 * gtol` (a step at the rounding floor). Default 1e-10.
    pub tol: f64,
    /// Gradient tolerance: converged when the projected gradient of F (2 J^T r less the part the
    /// active constraints absorb with multipliers >= 0) has norm <= gtol * (1 + |grad F(X_start)|).
    /// Default 1e-10.
    pub gtol: f64,
    /// Iteration limit of the whole plan: iterations over every local run together (the coarse
    /// and the fine stage of the first start and of every restart; each iteration costs one
    /// pass over the points). The plan ends when it is used up. Default 1000.
    pub max_iter: usize,
    /// Iteration limit of one local run (one stage from one start). Default 100.
    pub max_iter_run: usize,
    /// Restart from data-driven starts when a run stalls, lands on the no-crater plateau or ends
    /// at a suspicious cost (see `suspicious_ratio`). Default true.
    pub recover: bool,
    /// Number of restarts tried by the recovery. Default 6.
    pub max_restarts: usize,
    /// A run whose final cost F exceeds `suspicious_ratio * F_flat` (F_flat = sum |p_k - q*_k|^2,
    /// the cost of predicting no crater at all) triggers the recovery. Default 1e-2.
    pub suspicious_ratio: f64,
    /// The plateau test: F >= `plateau_ratio * F_flat`, or |v_c| below `collapse_ratio` times its
    /// starting norm, or a predicted crater whose depth contrast is below 5 % of the target's.
    /// Default 0.5.
    pub plateau_ratio: f64,
    /// See `plateau_ratio`. Default 0.05.
    pub collapse_ratio: f64,
    /// Initial Levenberg-Marquardt factor mu; the damping is lambda = mu |J^T r| (so it vanishes
    /// at a zero-residual solution and the local rate is quadratic). Default 1e-3.
    pub mu0: f64,
    /// Solve on a subsample of the points first and finish on all of them. Default true.
    pub coarse: bool,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            mode: Mode::Free,
            tol: 1e-10,
            gtol: 1e-10,
            max_iter: 1000,
            max_iter_run: 100,
            recover: true,
            max_restarts: 6,
            suspicious_ratio: 1e-2,
            plateau_ratio: 0.5,
            collapse_ratio: 0.05,
            mu0: 1e-3,
            coarse: true,
        }
    }
}

fn positive(field: &str, v: f64) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        return Err(CoreError::arg(
            field,
            format!("must be finite and > 0, got {v}"),
        ));
    }
    Ok(())
}

impl Settings {
    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<()> {
        positive("tol", self.tol)?;
        positive("gtol", self.gtol)?;
        positive("mu0", self.mu0)?;
        if self.max_iter == 0 {
            return Err(CoreError::arg("max_iter", "must be >= 1, got 0"));
        }
        if self.max_iter_run == 0 {
            return Err(CoreError::arg("max_iter_run", "must be >= 1, got 0"));
        }
        for (f, v) in [
            ("suspicious_ratio", self.suspicious_ratio),
            ("plateau_ratio", self.plateau_ratio),
            ("collapse_ratio", self.collapse_ratio),
        ] {
            if !(v.is_finite() && v > 0.0 && v < 1.0) {
                return Err(CoreError::arg(f, format!("must lie in (0, 1), got {v}")));
            }
        }
        Ok(())
    }
}
