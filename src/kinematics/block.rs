//! The per-block kernel shared by the forward pass and the normal equations: geometry
//! (e_hat, s, t), then f and f' for a block of points in structure-of-arrays form.

use super::S_EPS;
use crate::depth::{DepthNet, BLOCK};
use nalgebra::Vector3;
use std::mem::MaybeUninit;

/// Per-point quantities of one block of points (at most [`BLOCK`]), structure-of-arrays
/// so that the loops over points vectorise: e_hat = P(p - p_c)/s (zero on the axis), s, t,
/// d = f(s) and f'(s).
pub(crate) struct Block {
    pub n: usize,
    pub ex: [f64; BLOCK],
    pub ey: [f64; BLOCK],
    pub ez: [f64; BLOCK],
    pub s: [f64; BLOCK],
    pub t: [f64; BLOCK],
    pub d: [f64; BLOCK],
    pub fp: [f64; BLOCK],
}

impl Block {
    pub fn new() -> Self {
        Block {
            n: 0,
            ex: [0.0; BLOCK],
            ey: [0.0; BLOCK],
            ez: [0.0; BLOCK],
            s: [0.0; BLOCK],
            t: [0.0; BLOCK],
            d: [0.0; BLOCK],
            fp: [0.0; BLOCK],
        }
    }

    /// Fills the block from `pts` (at most BLOCK points): geometry, then f and f' for all.
    #[inline(always)]
    pub fn fill(
        &mut self,
        pts: &[[f64; 3]],
        c: &Vector3<f64>,
        v: &Vector3<f64>,
        inv_vv: f64,
        net: &DepthNet,
    ) {
        let n = pts.len();
        self.n = n;
        // Equal-length slices let the compiler drop bounds checks and vectorise.
        let (exs, eys, ezs) = (&mut self.ex[..n], &mut self.ey[..n], &mut self.ez[..n]);
        let (ss, ts) = (&mut self.s[..n], &mut self.t[..n]);
        for i in 0..n {
            let p = &pts[i];
            let (ax, ay, az) = (p[0] - c.x, p[1] - c.y, p[2] - c.z);
            let t = (v.x * ax + v.y * ay + v.z * az) * inv_vv;
            let (ex, ey, ez) = (ax - t * v.x, ay - t * v.y, az - t * v.z);
            let s = (ex * ex + ey * ey + ez * ez).sqrt();
            let inv = if s > S_EPS { 1.0 / s } else { 0.0 };
            exs[i] = ex * inv;
            eys[i] = ey * inv;
            ezs[i] = ez * inv;
            ss[i] = s;
            ts[i] = t;
        }
        net.eval_into(&self.s[..n], &mut self.d[..n], &mut self.fp[..n]);
    }
}

#[inline(always)]
pub(crate) fn point_q(b: &Block, i: usize, p: &[f64; 3], v: &Vector3<f64>) -> [f64; 3] {
    let d = b.d[i];
    [p[0] + d * v.x, p[1] + d * v.y, p[2] + d * v.z]
}

/// Point i's 3x6 block v G^T + d [0 | I], G = -f' (e_hat, t e_hat), row-major.
#[inline(always)]
pub(crate) fn point_jacobian(b: &Block, i: usize, v: &Vector3<f64>) -> [f64; 18] {
    let (fp, t, d) = (b.fp[i], b.t[i], b.d[i]);
    let g = [
        -fp * b.ex[i],
        -fp * b.ey[i],
        -fp * b.ez[i],
        -fp * t * b.ex[i],
        -fp * t * b.ey[i],
        -fp * t * b.ez[i],
    ];
    let vv = [v.x, v.y, v.z];
    let mut out = [0.0; 18];
    for r in 0..3 {
        for j in 0..6 {
            out[6 * r + j] = vv[r] * g[j];
        }
        out[6 * r + 3 + r] += d;
    }
    out
}

#[inline(always)]
pub(crate) fn put(dst: &mut [MaybeUninit<f64>], src: &[f64]) {
    for (d, &x) in dst.iter_mut().zip(src) {
        d.write(x);
    }
}

/// 0 for a finite x, NaN for an infinite or NaN one (inf * 0 = NaN): summed over outputs,
/// a branch-free finiteness check.
#[inline(always)]
pub(crate) fn poison(x: f64) -> f64 {
    x * 0.0
}

/// 1 for an infinite or NaN x (its exponent bits all set), 0 for a finite one. OR-ed over
/// outputs, a finiteness check whose loops vectorise: an integer OR may be reordered, while a
/// sum of [`poison`]s is one chain of dependent floating-point adds (4 cycles a point).
#[inline(always)]
pub(crate) fn nonfinite(x: f64) -> u64 {
    const EXP: u64 = 0x7ff0_0000_0000_0000;
    ((x.to_bits() & EXP) == EXP) as u64
}
