//! The Gauss-Newton products J^T J, J^T r and F of all points in one pass, without J.

use super::block::{poison, Block};
use super::simd::simd_dispatch;
use super::{check_correspondences, par_fold, use_parallel, Config, NormalEquations, CHUNK};
use crate::depth::{DepthNet, BLOCK};
use crate::error::{CoreError, Result};
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// Partial sums of the normal equations over a run of points.
#[derive(Clone, Copy)]
pub(crate) struct Accum {
    pub a1: Matrix3<f64>,   // sum f'^2 e e^T
    pub a2: Matrix3<f64>,   // sum f'^2 t e e^T
    pub a3: Matrix3<f64>,   // sum f'^2 t^2 e e^T
    pub gsum: Vector6<f64>, // sum d G
    pub d2: f64,            // sum d^2
    pub jtr: Vector6<f64>,
    pub cost: f64,
}

impl Accum {
    fn zero() -> Self {
        Accum {
            a1: Matrix3::zeros(),
            a2: Matrix3::zeros(),
            a3: Matrix3::zeros(),
            gsum: Vector6::zeros(),
            d2: 0.0,
            jtr: Vector6::zeros(),
            cost: 0.0,
        }
    }
    fn add(mut self, o: &Accum) -> Self {
        self.a1 += o.a1;
        self.a2 += o.a2;
        self.a3 += o.a3;
        self.gsum += o.gsum;
        self.d2 += o.d2;
        self.jtr += o.jtr;
        self.cost += o.cost;
        self
    }
}

simd_dispatch! {
    /// [`accumulate_body`] at the widest vector width the CPU offers.
    pub(crate) fn accumulate => accumulate_body(
        points: &[[f64; 3]],
        targets: &[[f64; 3]],
        c: &Vector3<f64>,
        v: &Vector3<f64>,
        net: &DepthNet,
    ) -> Accum
}

/// Lanes of the sums in [`accumulate_body`]: two AVX2 registers' worth per sum.
const LANES: usize = 8;
/// Sums per point: f'^2 (1, t, t^2) e e^T (3 x 6 unique entries), d G (6), d^2,
/// v.r G (6), d r (3) and |r|^2.
const NSUM: usize = 35;

/// acc[l] += sum of a[i] b[i] over i = l mod LANES (a, b: whole lanes). No dependence
/// between lanes, so it vectorises; the lanes are added in a fixed order at the end.
#[inline(always)]
fn dot_lanes(acc: &mut [f64; LANES], a: &[f64], b: &[f64]) {
    for (ca, cb) in a.chunks_exact(LANES).zip(b.chunks_exact(LANES)) {
        for l in 0..LANES {
            acc[l] += ca[l] * cb[l];
        }
    }
}

#[inline(always)]
pub(crate) fn accumulate_body(
    points: &[[f64; 3]],
    targets: &[[f64; 3]],
    c: &Vector3<f64>,
    v: &Vector3<f64>,
    net: &DepthNet,
) -> Accum {
    let inv_vv = 1.0 / v.norm_squared();
    // Per block, the per-point factors in structure-of-arrays form, then each of the
    // NSUM sums as a lane-wise dot product. The result does not depend on the split of
    // M over threads (fixed chunks) and is the same in both vector-width builds.
    let mut acc = [[0.0; LANES]; NSUM];
    let mut b = Block::new();
    let z = [0.0; BLOCK];
    let (mut r, mut e6, mut g) = ([z; 3], [z; 6], [z; 6]);
    let (mut w, mut wt, mut wtt, mut vr) = (z, z, z, z);
    // poison(s) is 0 for a finite s and NaN otherwise: an overflowing distance (points far out)
    // turns F into NaN, so that no caller takes its finite-looking sums for a result.
    let mut bad = 0.0;
    for (pb, tb) in points.chunks(BLOCK).zip(targets.chunks(BLOCK)) {
        b.fill(pb, c, v, inv_vv, net);
        let n = b.n;
        for i in 0..n {
            bad += poison(b.s[i]);
        }
        // Pad the last lanes with a zero-weight point: every sum has a factor f', d or r.
        let nn = n.next_multiple_of(LANES);
        for i in n..nn {
            (b.fp[i], b.d[i], b.t[i]) = (0.0, 0.0, 0.0);
            (b.ex[i], b.ey[i], b.ez[i]) = (0.0, 0.0, 0.0);
        }
        for i in 0..n {
            let (p, q, d) = (&pb[i], &tb[i], b.d[i]);
            r[0][i] = p[0] + d * v.x - q[0];
            r[1][i] = p[1] + d * v.y - q[1];
            r[2][i] = p[2] + d * v.z - q[2];
        }
        for rk in r.iter_mut() {
            rk[n..nn].fill(0.0);
        }
        // Structure-of-arrays only from here on, so that the loop vectorises.
        for i in 0..nn {
            let (fp, t) = (b.fp[i], b.t[i]);
            let (ex, ey, ez) = (b.ex[i], b.ey[i], b.ez[i]);
            w[i] = fp * fp;
            wt[i] = w[i] * t;
            wtt[i] = wt[i] * t;
            let ee = [ex * ex, ex * ey, ex * ez, ey * ey, ey * ez, ez * ez];
            // G = -f' (e_hat, t e_hat)
            let gg = [
                -fp * ex,
                -fp * ey,
                -fp * ez,
                -fp * t * ex,
                -fp * t * ey,
                -fp * t * ez,
            ];
            for k in 0..6 {
                e6[k][i] = ee[k];
                g[k][i] = gg[k];
            }
            vr[i] = v.x * r[0][i] + v.y * r[1][i] + v.z * r[2][i];
        }
        let d = &b.d[..nn];
        for k in 0..6 {
            let e = &e6[k][..nn];
            dot_lanes(&mut acc[k], &w[..nn], e);
            dot_lanes(&mut acc[6 + k], &wt[..nn], e);
            dot_lanes(&mut acc[12 + k], &wtt[..nn], e);
            dot_lanes(&mut acc[18 + k], d, &g[k][..nn]);
            dot_lanes(&mut acc[25 + k], &vr[..nn], &g[k][..nn]);
        }
        dot_lanes(&mut acc[24], d, d);
        for k in 0..3 {
            let rk = &r[k][..nn];
            dot_lanes(&mut acc[31 + k], d, rk);
            dot_lanes(&mut acc[34], rk, rk);
        }
    }
    let mut sum = [0.0; NSUM];
    for (s, a) in sum.iter_mut().zip(&acc) {
        *s = a.iter().sum();
    }
    let sym = |o: usize| {
        Matrix3::new(
            sum[o],
            sum[o + 1],
            sum[o + 2],
            sum[o + 1],
            sum[o + 3],
            sum[o + 4],
            sum[o + 2],
            sum[o + 4],
            sum[o + 5],
        )
    };
    let six = |o: usize| Vector6::from_column_slice(&sum[o..o + 6]);
    let mut jtr = six(25);
    jtr[3] += sum[31];
    jtr[4] += sum[32];
    jtr[5] += sum[33];
    Accum {
        a1: sym(0),
        a2: sym(6),
        a3: sym(12),
        gsum: six(18),
        d2: sum[24],
        jtr,
        cost: sum[34] + bad,
    }
}

/// J^T J, J^T r and F in one pass over the points, without materialising J.
pub fn normal_equations(
    points: &[[f64; 3]],
    targets: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
    parallel: bool,
) -> Result<NormalEquations> {
    check_correspondences(points, targets)?;
    let ne = normal_equations_unchecked(points, targets, cfg, net, parallel);
    if !(ne.cost.is_finite()
        && ne.jtr.iter().all(|x| x.is_finite())
        && ne.jtj.iter().all(|x| x.is_finite()))
    {
        return Err(CoreError::Numerical(format!(
            "normal equations are not finite (F = {:e}): the points or targets are too far out for float64 \
             or for the depth model",
            ne.cost
        )));
    }
    Ok(ne)
}

/// As [`normal_equations`], for callers that validated the inputs already (the planner loop).
pub fn normal_equations_unchecked(
    points: &[[f64; 3]],
    targets: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
    parallel: bool,
) -> NormalEquations {
    let (c, v) = (cfg.center, cfg.direction);
    let acc = if use_parallel(points.len(), parallel) {
        let items: Vec<_> = points.chunks(CHUNK).zip(targets.chunks(CHUNK)).collect();
        par_fold(
            items,
            Accum::zero(),
            |(p, q)| accumulate(p, q, &c, &v, net),
            |a, b| a.add(&b),
        )
    } else {
        accumulate(points, targets, &c, &v, net)
    };
    let vv = v.norm_squared();
    let mut jtj = Matrix6::zeros();
    jtj.fixed_view_mut::<3, 3>(0, 0).copy_from(&(acc.a1 * vv));
    jtj.fixed_view_mut::<3, 3>(0, 3).copy_from(&(acc.a2 * vv));
    jtj.fixed_view_mut::<3, 3>(3, 0).copy_from(&(acc.a2 * vv));
    jtj.fixed_view_mut::<3, 3>(3, 3).copy_from(&(acc.a3 * vv));
    let h = Vector6::new(0.0, 0.0, 0.0, v.x, v.y, v.z);
    jtj += acc.gsum * h.transpose() + h * acc.gsum.transpose();
    for i in 3..6 {
        jtj[(i, i)] += acc.d2;
    }
    NormalEquations {
        jtj,
        jtr: acc.jtr,
        cost: acc.cost,
    }
}

simd_dispatch! {
    /// [`cost_part_body`] at the widest vector width the CPU offers.
    pub(crate) fn cost_part => cost_part_body(
        ps: &[[f64; 3]],
        qs: &[[f64; 3]],
        c: &Vector3<f64>,
        v: &Vector3<f64>,
        net: &DepthNet,
    ) -> f64
}

/// sum |q_k - q*_k|^2 over one run of points.
#[inline(always)]
pub(crate) fn cost_part_body(
    ps: &[[f64; 3]],
    qs: &[[f64; 3]],
    c: &Vector3<f64>,
    v: &Vector3<f64>,
    net: &DepthNet,
) -> f64 {
    let inv_vv = 1.0 / v.norm_squared();
    let mut f = 0.0;
    let mut b = Block::new();
    for (pb, tb) in ps.chunks(BLOCK).zip(qs.chunks(BLOCK)) {
        b.fill(pb, c, v, inv_vv, net);
        for i in 0..b.n {
            let (p, q, d) = (&pb[i], &tb[i], b.d[i]);
            let (rx, ry, rz) = (
                p[0] + d * v.x - q[0],
                p[1] + d * v.y - q[1],
                p[2] + d * v.z - q[2],
            );
            f += rx * rx + ry * ry + rz * rz;
        }
    }
    f
}

/// F(X) = sum |q_k(X) - q*_k|^2 alone (line searches need no derivatives).
pub fn cost_unchecked(
    points: &[[f64; 3]],
    targets: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
    parallel: bool,
) -> f64 {
    let (c, v) = (cfg.center, cfg.direction);
    let part = |ps: &[[f64; 3]], qs: &[[f64; 3]]| cost_part(ps, qs, &c, &v, net);
    if use_parallel(points.len(), parallel) {
        let items: Vec<_> = points.chunks(CHUNK).zip(targets.chunks(CHUNK)).collect();
        par_fold(items, 0.0, |(p, q)| part(p, q), |a, b| a + b)
    } else {
        part(points, targets)
    }
}
