//! Forward kinematics of one laser shot and its analytical Jacobian.
//!
//! Laser configuration X = (p_c, v_c). For a pre-ablation point p_k (spec section 1):
//!
//! ```text
//! p_o    = p_c - L v_c                      (L = 1)
//! p_proj = p_k - [v.(p_k - p_o) / |v|^2] v  (projection on the laser incident plane)
//! s_k    = |p_proj - p_o| = |P (p_k - p_c)|,  P = I - v v^T / |v|^2
//! d_k    = f(s_k)
//! q_k    = p_k + d_k v_c
//! ```
//!
//! With a = p_k - p_c, t = v.a / |v|^2, e = a - t v, s = |e| and e_hat = e / s:
//!
//! ```text
//! ds/dp_c = -e_hat^T            ds/dv_c = -t e_hat^T
//! dq/dX   = v G^T + d [0 | I],  G = -f'(s) (e_hat, t e_hat)   (3 x 6, X = (p_c, v_c))
//! ```
//!
//! (the paper's appendix has the opposite sign for ds/dp_c: it leaves out that
//! p_o moves with p_c). At s below [`S_EPS`] the distance is not differentiable
//! and the zero subgradient is used (e_hat = 0).
//!
//! Each 3x6 block is a rank-one term plus d [0 | I], so the Gauss-Newton
//! products J^T J and J^T r are accumulated in one O(M) pass without building J.
//!
//! Layout: [`block`] (the per-block kernel: geometry, f and f' in structure-of-arrays form),
//! [`forward`] (q, d, s and the Jacobian into caller buffers), [`normal`] (J^T J, J^T r and F
//! in one pass), [`surface`] (the slope-aware variants), [`simd`] (the run-time vector-width
//! dispatch) and [`par_fold`], the one parallel fold they share.

mod block;
mod forward;
mod normal;
mod simd;
mod surface;

pub use forward::{evaluate, evaluate_into, forward, jacobian, Evaluation, Outputs, Want};
pub use normal::{cost_unchecked, normal_equations, normal_equations_unchecked};
pub use surface::{evaluate_on_surface, normal_equations_on_surface};

use crate::error::{check_finite, CoreError, Result};
use nalgebra::{Matrix6, Vector3, Vector6};
use rayon::prelude::*;

/// Lever length L between the laser origin p_o and the centre p_c (mm).
pub const LEVER: f64 = 1.0;
/// Below this distance to the beam axis (mm) ds/dX is taken as the zero subgradient.
pub const S_EPS: f64 = 1e-12;
/// Incident vectors shorter than this are rejected as degenerate.
pub const MIN_DIRECTION_NORM: f64 = 1e-8;
/// Point counts from which the kernels split work over rayon's pool.
pub const PARALLEL_THRESHOLD: usize = 32_768;
/// Fixed chunk size for parallel reductions: results do not depend on the thread count.
pub(crate) const CHUNK: usize = 8_192;

/// A validated laser configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    pub center: Vector3<f64>,
    pub direction: Vector3<f64>,
}

impl Config {
    pub fn new(center: [f64; 3], direction: [f64; 3]) -> Result<Self> {
        check_finite("center", &center)?;
        check_finite("direction", &direction)?;
        let v = Vector3::from(direction);
        let vv = v.norm_squared();
        if !vv.is_finite() {
            return Err(CoreError::arg(
                "direction",
                format!(
                    "incident vector {direction:?} is too long for float64 (|v|^2 overflows); pass a unit vector"
                ),
            ));
        }
        if v.norm() < MIN_DIRECTION_NORM {
            return Err(CoreError::arg(
                "direction",
                format!(
                    "incident vector has norm {:.3e}, below {MIN_DIRECTION_NORM:e}: no beam axis",
                    v.norm()
                ),
            ));
        }
        Ok(Config {
            center: Vector3::from(center),
            direction: v,
        })
    }

    /// From X = (p_c, v_c) as a 6-vector.
    pub fn from_x(x: &[f64; 6]) -> Result<Self> {
        Config::new([x[0], x[1], x[2]], [x[3], x[4], x[5]])
    }

    pub fn x(&self) -> [f64; 6] {
        let (c, v) = (self.center, self.direction);
        [c.x, c.y, c.z, v.x, v.y, v.z]
    }
}

/// Output of the forward kinematics.
#[derive(Debug, Clone, Default)]
pub struct Cavity {
    /// Post-ablation points q_k.
    pub points: Vec<[f64; 3]>,
    /// Depth of cut d_k = f(s_k).
    pub depth: Vec<f64>,
    /// Distance to the laser centre (beam axis) s_k.
    pub s: Vec<f64>,
}

/// Gauss-Newton products for F(X) = sum_k |q_k(X) - q*_k|^2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalEquations {
    /// J^T J (6x6).
    pub jtj: Matrix6<f64>,
    /// J^T r (6); the gradient of F is 2 J^T r.
    pub jtr: Vector6<f64>,
    /// F = sum |r_k|^2 (no factor 1/2).
    pub cost: f64,
}

/// Validates a point set: non-empty, finite.
pub fn check_points(arg: &str, points: &[[f64; 3]]) -> Result<()> {
    if points.is_empty() {
        return Err(CoreError::arg(
            arg,
            "expected (M, 3) with M >= 1, got M = 0",
        ));
    }
    // One branch-free pass (x * 0 is NaN exactly for non-finite x, and NaN survives the sum),
    // then a search for the row only when something is not finite.
    let flat = points.as_flattened();
    let mut acc = [0.0_f64; 8];
    let chunks = flat.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            acc[i] += c[i] * 0.0;
        }
    }
    let probe = acc.iter().sum::<f64>() + rest.iter().map(|v| v * 0.0).sum::<f64>();
    if probe == 0.0 {
        return Ok(());
    }
    for (k, p) in points.iter().enumerate() {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            return Err(CoreError::arg(
                arg,
                format!("row {k} holds a non-finite value {p:?}"),
            ));
        }
    }
    Ok(())
}

/// Validates pre-ablation points and their targets q*_k: both non-empty and finite, one target per point.
pub fn check_correspondences(points: &[[f64; 3]], targets: &[[f64; 3]]) -> Result<()> {
    check_points("pre_points", points)?;
    check_points("targets", targets)?;
    if points.len() != targets.len() {
        return Err(CoreError::arg(
            "targets",
            format!(
                "expected ({}, 3) like pre_points, got ({}, 3)",
                points.len(),
                targets.len()
            ),
        ));
    }
    Ok(())
}

pub(crate) fn use_parallel(m: usize, parallel: bool) -> bool {
    parallel && m >= PARALLEL_THRESHOLD
}

/// The one parallel fold of the kernels: `f` over `items` (fixed chunks of the points, so the
/// numbers do not depend on the thread count), on rayon's pool, the parts combined by `add` in
/// chunk order (a fixed order: the same sums whatever the split over threads).
pub(crate) fn par_fold<I, T, F, A>(items: Vec<I>, zero: T, f: F, add: A) -> T
where
    I: Send,
    T: Send,
    F: Fn(I) -> T + Sync + Send,
    A: Fn(T, T) -> T,
{
    let parts: Vec<T> = items.into_par_iter().map(f).collect();
    parts.into_iter().fold(zero, add)
}

#[cfg(test)]
mod tests;
