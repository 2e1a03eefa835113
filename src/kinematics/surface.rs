//! The forward kinematics and the normal equations with the slope term (a pre-surface of
//! known normals): plain loops, off the planner's hot path.

use super::{
    check_correspondences, check_points, Cavity, Config, NormalEquations, MIN_DIRECTION_NORM, S_EPS,
};
use crate::depth::DepthNet;
use crate::error::{CoreError, Result};
use nalgebra::{Matrix6, Vector3, Vector6};

/// Forward kinematics with the slope term, for a pre-surface of known upward normals n_k:
/// d_k = g(s_k, c_k) with c_k = -v_hat . n_k/|n_k| ([`DepthNet::depth_on_surface`]), and,
/// when `want_jacobian`, dq/dX per point (18 values, row-major 3 x 6):
///
/// ```text
/// dc/dp_c = 0,   dc/dv = -n/|v| + (v.n) v/|v|^3        (n unit)
/// dq/dX   = v (g_s ds/dX + g_c dc/dX) + d [0 | I]
/// ```
///
/// A plain loop (no vector-width dispatch): the planner's hot path stays [`evaluate_into`].
/// With `absorption_length == 0` it gives the numbers of [`forward`] and [`jacobian`] to rounding.
pub fn evaluate_on_surface(
    points: &[[f64; 3]],
    normals: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
    want_jacobian: bool,
) -> Result<(Cavity, Vec<[f64; 18]>)> {
    check_points("pre_points", points)?;
    if normals.len() != points.len() {
        return Err(CoreError::arg(
            "normals",
            format!(
                "expected ({}, 3) to match pre_points, got ({}, 3)",
                points.len(),
                normals.len()
            ),
        ));
    }
    check_points("normals", normals)?;
    let v = cfg.direction;
    let vn2 = v.norm_squared();
    let vn = vn2.sqrt();
    let m = points.len();
    let mut cav = Cavity {
        points: Vec::with_capacity(m),
        depth: Vec::with_capacity(m),
        s: Vec::with_capacity(m),
    };
    let mut jac = Vec::with_capacity(if want_jacobian { m } else { 0 });
    for (p, nr) in points.iter().zip(normals) {
        let n = Vector3::from(*nr);
        let nn = n.norm();
        if nn < MIN_DIRECTION_NORM {
            return Err(CoreError::arg(
                "normals",
                format!("a normal has norm {nn:.3e}: not a direction"),
            ));
        }
        let n = n / nn;
        let a = Vector3::from(*p) - cfg.center;
        let t = v.dot(&a) / vn2;
        let e = a - t * v;
        let s = e.norm();
        let c = -v.dot(&n) / vn;
        let (d, gs, gc) = net.depth_on_surface(s, c);
        if !d.is_finite() {
            return Err(CoreError::Numerical(format!(
                "depth of cut is not finite (s = {s}, cos = {c})"
            )));
        }
        let q = Vector3::from(*p) + d * v;
        cav.points.push([q.x, q.y, q.z]);
        cav.depth.push(d);
        cav.s.push(s);
        if want_jacobian {
            let eh = if s > S_EPS { e / s } else { Vector3::zeros() };
            // dd/dp_c = -g_s e_hat;  dd/dv = -g_s t e_hat + g_c dc/dv
            let dc_dv = -n / vn + v * (v.dot(&n) / (vn2 * vn));
            let dp = -gs * eh;
            let dv = -gs * t * eh + gc * dc_dv;
            let mut b = [0.0; 18];
            for i in 0..3 {
                for j in 0..3 {
                    b[6 * i + j] = v[i] * dp[j];
                    b[6 * i + 3 + j] = v[i] * dv[j] + if i == j { d } else { 0.0 };
                }
            }
            jac.push(b);
        }
    }
    Ok((cav, jac))
}

/// Gauss-Newton products of sum_k |q_k - q*_k|^2 with the slope term ([`evaluate_on_surface`]).
pub fn normal_equations_on_surface(
    points: &[[f64; 3]],
    normals: &[[f64; 3]],
    targets: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
) -> Result<NormalEquations> {
    check_correspondences(points, targets)?;
    let (cav, jac) = evaluate_on_surface(points, normals, cfg, net, true)?;
    let mut jtj = Matrix6::zeros();
    let mut jtr = Vector6::zeros();
    let mut cost = 0.0;
    for ((q, t), b) in cav.points.iter().zip(targets).zip(&jac) {
        for i in 0..3 {
            let r = q[i] - t[i];
            cost += r * r;
            for a in 0..6 {
                jtr[a] += b[6 * i + a] * r;
                for c in 0..6 {
                    jtj[(a, c)] += b[6 * i + a] * b[6 * i + c];
                }
            }
        }
    }
    Ok(NormalEquations { jtj, jtr, cost })
}
