//! The depth model f: distance-to-laser-centre s (mm) -> depth of cut d (mm).
//!
//! A one-hidden-layer tansig network with H hidden units wrapped in
//! MATLAB-style `mapminmax` transforms (spec section 2):
//!
//! ```text
//! x = (s - s_min) / (s_max - s_min) * 2 - 1
//! z = W1 x + b1                  (W1, b1 in R^H)
//! y = W2 . tanh(z) + b2          (W2 in R^H, b2 scalar)
//! d = (y + 1) / 2 * (d_max - d_min) + d_min
//! ```
//!
//! Evaluation outside `[s_min, s_max]` is allowed: the network extrapolates.
//! The output is not clamped at 0, so that value and derivative stay consistent.

use crate::error::{check_finite, CoreError, Result};
use serde::{Deserialize, Serialize};

/// expm1(x) for x in [-80, 0], branch-free so that loops over it vectorise.
///
/// Cody-Waite reduction x = k ln2 + r with |r| <= ln2/2, expm1(r) by its Taylor
/// series to degree 14 (truncation below 1e-17 relative), and
/// expm1(x) = 2^k expm1(r) + (2^k - 1), which is exact for k = 0 and has no
/// cancellation otherwise. 2^k is built from the bits of k + 1023.
#[inline(always)]
fn expm1_nonpositive(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000); // fdlibm ln2_hi: k * LN2_HI is exact
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76); // ln2 - LN2_HI
    const ROUND: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52: adding it rounds to an integer
    const BIAS: f64 = 4_503_599_627_370_496.0 + 1023.0; // 2^52 + exponent bias
    let kf = (x * LOG2E + ROUND) - ROUND;
    let r = (x - kf * LN2_HI) - kf * LN2_LO;
    let mut p = 1.0 / 87_178_291_200.0; // 1/14!
    p = p * r + 1.0 / 6_227_020_800.0;
    p = p * r + 1.0 / 479_001_600.0;
    p = p * r + 1.0 / 39_916_800.0;
    p = p * r + 1.0 / 3_628_800.0;
    p = p * r + 1.0 / 362_880.0;
    p = p * r + 1.0 / 40_320.0;
    p = p * r + 1.0 / 5_040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    let em_r = p * r;
    let two_k = f64::from_bits((kf + BIAS).to_bits() << 52);
    two_k * em_r + (two_k - 1.0)
}

/// tanh within a few ulp of libm's, branch-free (vectorisable) and about twice as fast:
/// tanh |z| = -m / (2 + m) with m = expm1(-2|z|) in (-1, 0], so neither part cancels.
/// |z| is capped at 40, beyond which tanh is 1 to double precision; NaN stays NaN.
#[inline(always)]
pub fn tanh_fast(z: f64) -> f64 {
    let a = z.abs();
    let a = if a > 40.0 { 40.0 } else { a };
    let m = expm1_nonpositive(-2.0 * a);
    (-m / (2.0 + m)).copysign(z)
}

/// Points per block of the vectorised evaluation.
pub const BLOCK: usize = 64;

/// A validated depth network. Immutable once built; `Send + Sync`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthNet {
    w1: Vec<f64>,
    b1: Vec<f64>,
    w2: Vec<f64>,
    b2: f64,
    s_range: [f64; 2],
    d_range: [f64; 2],
    // Derived once: x = sx * s + ox and d = dy * y + oy.
    #[serde(skip)]
    sx: f64,
    #[serde(skip)]
    ox: f64,
    #[serde(skip)]
    dy: f64,
    #[serde(skip)]
    oy: f64,
}

impl DepthNet {
    /// Builds a network; every length and range is checked, naming the argument.
    pub fn new(
        w1: Vec<f64>,
        b1: Vec<f64>,
        w2: Vec<f64>,
        b2: f64,
        s_range: [f64; 2],
        d_range: [f64; 2],
    ) -> Result<Self> {
        let h = w1.len();
        if h == 0 {
            return Err(CoreError::arg(
                "w1",
                "needs at least one hidden unit, got 0",
            ));
        }
        if b1.len() != h {
            return Err(CoreError::arg(
                "b1",
                format!(
                    "expected {h} values (one per hidden unit, as w1), got {}",
                    b1.len()
                ),
            ));
        }
        if w2.len() != h {
            return Err(CoreError::arg(
                "w2",
                format!(
                    "expected {h} values (one per hidden unit, as w1), got {}",
                    w2.len()
                ),
            ));
        }
        check_finite("w1", &w1)?;
        check_finite("b1", &b1)?;
        check_finite("w2", &w2)?;
        check_finite("b2", &[b2])?;
        check_finite("s_range", &s_range)?;
        check_finite("d_range", &d_range)?;
        if s_range[1] - s_range[0] <= 0.0 {
            return Err(CoreError::arg(
                "s_range",
                format!("max must exceed min, got ({}, {})", s_range[0], s_range[1]),
            ));
        }
        if d_range[1] - d_range[0] <= 0.0 {
            return Err(CoreError::arg(
                "d_range",
                format!("max must exceed min, got ({}, {})", d_range[0], d_range[1]),
            ));
        }
        let sx = 2.0 / (s_range[1] - s_range[0]);
        let dy = 0.5 * (d_range[1] - d_range[0]);
        Ok(DepthNet {
            w1,
            b1,
            w2,
            b2,
            s_range,
            d_range,
            sx,
            ox: -s_range[0] * sx - 1.0,
            dy,
            oy: dy + d_range[0],
        })
    }

    pub fn hidden(&self) -> usize {
        self.w1.len()
    }
    pub fn w1(&self) -> &[f64] {
        &self.w1
    }
    pub fn b1(&self) -> &[f64] {
        &self.b1
    }
    pub fn w2(&self) -> &[f64] {
        &self.w2
    }
    pub fn b2(&self) -> f64 {
        self.b2
    }
    pub fn s_range(&self) -> [f64; 2] {
        self.s_range
    }
    pub fn d_range(&self) -> [f64; 2] {
        self.d_range
    }

    /// Depth of cut f(s), mm.
    #[inline]
    pub fn value(&self, s: f64) -> f64 {
        let x = self.sx * s + self.ox;
        let mut y = self.b2;
        for h in 0..self.w1.len() {
            y += self.w2[h] * tanh_fast(self.w1[h] * x + self.b1[h]);
        }
        self.dy * y + self.oy
    }

    /// f(s) and df/ds together (one tanh per hidden unit).
    #[inline]
    pub fn value_and_derivative(&self, s: f64) -> (f64, f64) {
        let x = self.sx * s + self.ox;
        let mut y = self.b2;
        let mut dydx = 0.0;
        for h in 0..self.w1.len() {
            let t = tanh_fast(self.w1[h] * x + self.b1[h]);
            y += self.w2[h] * t;
            dydx += self.w2[h] * self.w1[h] * (1.0 - t * t);
        }
        (self.dy * y + self.oy, self.dy * self.sx * dydx)
    }

    /// f(s) and df/ds over a slice, into `d` and `fp` (same length as `s`).
    /// Evaluates hidden unit by hidden unit over blocks of points so that the loops vectorise;
    /// gives the same numbers as [`DepthNet::value_and_derivative`] to rounding.
    /// Always inlined, so that it takes the vector width of the kernel that calls it.
    #[inline(always)]
    pub fn eval_into(&self, s: &[f64], d: &mut [f64], fp: &mut [f64]) {
        let mut x = [0.0; BLOCK];
        for ((sb, db), gb) in s
            .chunks(BLOCK)
            .zip(d.chunks_mut(BLOCK))
            .zip(fp.chunks_mut(BLOCK))
        {
            let n = sb.len();
            // Equal-length slices let the compiler drop bounds checks and vectorise.
            let (x, db, gb) = (&mut x[..n], &mut db[..n], &mut gb[..n]);
            for i in 0..n {
                x[i] = self.sx * sb[i] + self.ox;
                db[i] = self.b2;
                gb[i] = 0.0;
            }
            for h in 0..self.w1.len() {
                let (w1, b1, w2) = (self.w1[h], self.b1[h], self.w2[h]);
                let w21 = w2 * w1;
                for i in 0..n {
                    let t = tanh_fast(w1 * x[i] + b1);
                    db[i] += w2 * t;
                    gb[i] += w21 * (1.0 - t * t);
                }
            }
            let gs = self.dy * self.sx;
            for i in 0..n {
                db[i] = self.dy * db[i] + self.oy;
                gb[i] *= gs;
            }
        }
    }

    /// df/ds, mm per mm.
    #[inline]
    pub fn derivative(&self, s: f64) -> f64 {
        self.value_and_derivative(s).1
    }

    /// Vectorised value over a slice.
    pub fn values(&self, s: &[f64]) -> Vec<f64> {
        s.iter().map(|&v| self.value(v)).collect()
    }

    /// Vectorised derivative over a slice.
    pub fn derivatives(&self, s: &[f64]) -> Vec<f64> {
        s.iter().map(|&v| self.derivative(v)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net() -> DepthNet {
        DepthNet::new(
            vec![1.3, -0.7, 2.1],
            vec![0.2, 0.5, -1.0],
            vec![-0.9, 0.4, 0.3],
            0.1,
            [0.0, 1.2],
            [0.0, 0.8],
        )
        .unwrap()
    }

    #[test]
    fn derivative_matches_central_difference() {
        let n = net();
        for i in 0..50 {
            let s = -0.3 + 0.04 * i as f64;
            let h = 1e-6;
            let fd = (n.value(s + h) - n.value(s - h)) / (2.0 * h);
            let an = n.derivative(s);
            assert!(
                (fd - an).abs() <= 1e-7 * (1.0 + an.abs()),
                "s={s}: {fd} vs {an}"
            );
        }
    }

    #[test]
    fn eval_into_equals_scalar_path() {
        let n = net();
        let s: Vec<f64> = (0..150).map(|i| -0.5 + 0.017 * i as f64).collect();
        let (mut d, mut g) = (vec![0.0; s.len()], vec![0.0; s.len()]);
        n.eval_into(&s, &mut d, &mut g);
        for i in 0..s.len() {
            let (a, b) = n.value_and_derivative(s[i]);
            assert!((a - d[i]).abs() <= 1e-15 * (1.0 + a.abs()));
            assert!((b - g[i]).abs() <= 1e-14 * (1.0 + b.abs()));
        }
    }

    #[test]
    fn tanh_fast_matches_libm() {
        let mut worst: f64 = 0.0;
        for i in 0..400_001 {
            let z = -45.0 + 90.0 * i as f64 / 400_000.0;
            let (a, b) = (z.tanh(), tanh_fast(z));
            if a != 0.0 {
                worst = worst.max(((a - b) / a).abs());
            }
        }
        for k in 1..300 {
            let z = 10f64.powf(-(k as f64) / 10.0); // tiny arguments: relative accuracy near 0
            let (a, b) = (z.tanh(), tanh_fast(z));
            worst = worst.max(((a - b) / a).abs());
        }
        assert!(worst <= 2e-15, "worst relative error {worst:e}");
        assert_eq!(tanh_fast(1e3), 1.0);
        assert_eq!(tanh_fast(-1e3), -1.0);
        assert!(tanh_fast(f64::NAN).is_nan());
    }

    #[test]
    fn matches_the_written_formula() {
        let n = net();
        let s = 0.37;
        let x = (s - 0.0) / 1.2 * 2.0 - 1.0;
        let z: Vec<f64> = (0..3).map(|h| n.w1[h] * x + n.b1[h]).collect();
        let y: f64 = (0..3).map(|h| n.w2[h] * z[h].tanh()).sum::<f64>() + n.b2;
        let d = (y + 1.0) / 2.0 * 0.8;
        assert!((n.value(s) - d).abs() < 1e-15);
    }

    #[test]
    fn rejects_bad_shapes_and_ranges() {
        let e = DepthNet::new(
            vec![1.0],
            vec![1.0, 2.0],
            vec![1.0],
            0.0,
            [0.0, 1.0],
            [0.0, 1.0],
        );
        assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "b1"));
        let e = DepthNet::new(vec![1.0], vec![1.0], vec![1.0], 0.0, [1.0, 1.0], [0.0, 1.0]);
        assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "s_range"));
        let e = DepthNet::new(
            vec![1.0],
            vec![1.0],
            vec![f64::NAN],
            0.0,
            [0.0, 1.0],
            [0.0, 1.0],
        );
        assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "w2"));
        let e = DepthNet::new(vec![], vec![], vec![], 0.0, [0.0, 1.0], [0.0, 1.0]);
        assert!(e.is_err());
    }
}
