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

/// tanh through one `exp` (about twice as fast as libm's `tanh`, within 1e-15 relative):
/// tanh z = sign(z) (1 - e) / (1 + e) with e = exp(-2|z|), which has no cancellation for
/// |z| >= 0.25; below that libm's `tanh` keeps full relative accuracy near 0.
#[inline(always)]
pub fn tanh_fast(z: f64) -> f64 {
    let a = z.abs();
    if a < 0.25 {
        return z.tanh();
    }
    let e = (-2.0 * a).exp();
    ((1.0 - e) / (1.0 + e)).copysign(z)
}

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
    fn tanh_fast_matches_libm() {
        let mut worst: f64 = 0.0;
        for i in 0..200_001 {
            let z = -40.0 + 80.0 * i as f64 / 200_000.0;
            let (a, b) = (z.tanh(), tanh_fast(z));
            if a != 0.0 {
                worst = worst.max(((a - b) / a).abs());
            }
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
