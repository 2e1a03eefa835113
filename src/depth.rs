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
//!
//! ## Shots on a sloped surface ([`DepthNet::depth_on_surface`])
//!
//! The paper's f(s) is fitted on shots into flat phantoms. Where the shot lands on a
//! surface whose upward unit normal n makes an angle theta with the beam (cos theta =
//! -v.n / |v|), the fluence per unit surface area falls with cos theta. Under a
//! blow-off (threshold) law d = l ln(F / F_th) this subtracts l ln(1 / cos theta) from
//! the depth, with l the absorption length (`absorption_length`, mm, fitted from data;
//! 0 = the paper's model):
//!
//! ```text
//! d(s, c) = f(s)                               where f(s) <= 0 (rim, undisturbed surface)
//!         = max(f(s) + l g(c), 0)              where f(s) > 0 (inside the crater)
//! g(c)    = ln c                               for c >= C_KNEE
//!         = ln C_KNEE + (c - C_KNEE) / C_KNEE  for 0 <= c < C_KNEE  (tangent line: C1)
//!         = g(0) = ln C_KNEE - 1               for c < 0 (surface facing away)
//! ```
//!
//! The gate keeps the slope term out of the rim and the undisturbed surface (a sloped
//! surface is neither cut nor raised there); the clamp at 0 makes a crater point whose
//! reduced fluence falls under threshold uncut, which is where the crater edge moves
//! inward on a slope. d is continuous in (s, c) and piecewise smooth (kinks where
//! f = 0 and f = -l g), as the threshold law itself is; the tangent-line extension of
//! ln below C_KNEE = 0.1 keeps the term bounded (l (ln 0.1 - 1) = -3.3 l) and C1 at
//! near-vertical walls instead of diverging. cos theta >= 1 (flat surface normal to the
//! beam, or rounding above 1) returns exactly (f(s), f'(s), 0).

use crate::error::{check_finite, CoreError, Result};
use serde::{Deserialize, Serialize};

/// expm1(x) for x in [-80, 0], branch-free so that loops over it vectorise.
///
/// Cody-Waite reduction x = k ln2 + r with |r| <= ln2/2, expm1(r) = r + r^2/2 + r^3 R(r)
/// with R a degree-8 polynomial fitted (least squares on 400 Chebyshev nodes of
/// [-0.3466, 0.3466]) to (expm1(r) - r - r^2/2) / r^3, so 11 multiply-adds instead of the
/// 14 of the Taylor series it replaces: the largest relative error on the interval, against
/// an 80-bit expm1, is 2.7e-16 (the Taylor series of degree 14: 2.2e-16, libm's expm1
/// 1.4e-16); tested against libm over [-80, 0] (`expm1_matches_libm`). Then
/// expm1(x) = 2^k expm1(r) + (2^k - 1), which is exact for k = 0 and has no cancellation
/// otherwise. 2^k is built from the bits of k + 1023.
#[inline(always)]
fn expm1_nonpositive(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000); // fdlibm ln2_hi: k * LN2_HI is exact
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76); // ln2 - LN2_HI
    const ROUND: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52: adding it rounds to an integer
    const BIAS: f64 = 4_503_599_627_370_496.0 + 1023.0; // 2^52 + exponent bias
    #[allow(clippy::excessive_precision)]
    const R: [f64; 9] = [
        0.166_666_666_666_666_69,
        0.041_666_666_666_651_114,
        0.008_333_333_333_331_128,
        0.001_388_888_890_601_870_5,
        0.000_198_412_698_635_938_2,
        2.480_153_615_448_391e-05,
        2.755_726_422_440_740_5e-06,
        2.761_392_459_011_213e-07,
        2.510_318_913_084_475_3e-08,
    ];
    let kf = (x * LOG2E + ROUND) - ROUND;
    let r = (x - kf * LN2_HI) - kf * LN2_LO;
    let mut p = R[8];
    p = p * r + R[7];
    p = p * r + R[6];
    p = p * r + R[5];
    p = p * r + R[4];
    p = p * r + R[3];
    p = p * r + R[2];
    p = p * r + R[1];
    p = p * r + R[0];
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

/// Below this cosine of the incidence angle the slope term's ln(cos theta) is continued
/// by its tangent line (bounded and C1 at near-vertical walls; see the module docs).
pub const C_KNEE: f64 = 0.1;

/// g(c) = ln c continued by its tangent line below [`C_KNEE`] and constant below 0,
/// with dg/dc.
#[inline]
pub fn log_cos_clamped(c: f64) -> (f64, f64) {
    if c >= C_KNEE {
        (c.ln(), 1.0 / c)
    } else if c >= 0.0 {
        (C_KNEE.ln() + (c - C_KNEE) / C_KNEE, 1.0 / C_KNEE)
    } else {
        (C_KNEE.ln() - 1.0, 0.0)
    }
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
    /// Absorption length l of the slope term, mm (>= 0; 0 = the paper's flat model).
    #[serde(default)]
    absorption_length: f64,
    /// Lateral scale over which a composed prediction averages the surface slope that sets
    /// cos theta (mm, >= 0; 0 = node-scale normals). Used by `resection::predict` only.
    #[serde(default)]
    normal_scale: f64,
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
        let net = DepthNet {
            w1,
            b1,
            w2,
            b2,
            s_range,
            d_range,
            absorption_length: 0.0,
            normal_scale: 0.0,
            sx,
            ox: -s_range[0] * sx - 1.0,
            dy,
            oy: dy + d_range[0],
        };
        net.check_evaluable()?;
        Ok(net)
    }

    /// Rejects parameters whose f or f' cannot be evaluated in float64 for some finite s.
    ///
    /// Since |tanh| <= 1 and 0 <= 1 - tanh^2 <= 1, for every s
    /// |f(s)| <= |dy| (|b2| + sum |w2|) + |oy| and |f'(s)| <= |dy sx| sum |w2 w1|
    /// (with x = sx s + ox, d = dy y + oy); both bounds, and the transforms' own constants,
    /// must be finite. Hidden units with w1 = 0 are evaluated as tanh(b1) (so that
    /// 0 * inf never arises for s far out), hence f and f' are finite for every finite s.
    fn check_evaluable(&self) -> Result<()> {
        let width_s = self.s_range[1] - self.s_range[0];
        if !(width_s.is_finite() && self.sx.is_finite() && self.ox.is_finite()) {
            return Err(CoreError::arg(
                "s_range",
                format!(
                    "({}, {}) cannot be evaluated in float64: its width {width_s:e} gives a scale 2/width = {:e}",
                    self.s_range[0], self.s_range[1], self.sx
                ),
            ));
        }
        let width_d = self.d_range[1] - self.d_range[0];
        if !(width_d.is_finite() && self.dy.is_finite() && self.oy.is_finite()) {
            return Err(CoreError::arg(
                "d_range",
                format!(
                    "({}, {}) cannot be evaluated in float64: its width {width_d:e} overflows",
                    self.d_range[0], self.d_range[1]
                ),
            ));
        }
        let ybound = self.b2.abs() + self.w2.iter().map(|w| w.abs()).sum::<f64>();
        let dbound = self.dy.abs() * ybound + self.oy.abs();
        if !dbound.is_finite() {
            return Err(CoreError::arg(
                "w2",
                format!(
                    "output weights (sum |w2| + |b2| = {ybound:e}) times the d_range half-width {:e} overflow float64: f(s) would be infinite",
                    self.dy
                ),
            ));
        }
        let gsum: f64 = self
            .w1
            .iter()
            .zip(&self.w2)
            .map(|(a, b)| (a * b).abs())
            .sum();
        let gbound = (self.dy * self.sx).abs() * gsum;
        if !gbound.is_finite() {
            return Err(CoreError::arg(
                "w1",
                format!(
                    "weights (sum |w1 w2| = {gsum:e}) with the range scales (d half-width / s half-width = {:e}) overflow float64: f'(s) would be infinite",
                    self.dy * self.sx
                ),
            ));
        }
        Ok(())
    }

    /// The hidden unit's pre-activation w1 x + b1; b1 alone when w1 = 0 (x may be infinite
    /// for s far outside s_range, and 0 * inf is NaN while the limit is b1).
    #[inline(always)]
    fn pre(w1: f64, x: f64, b1: f64) -> f64 {
        if w1 == 0.0 {
            b1
        } else {
            w1 * x + b1
        }
    }

    /// The same network with the slope term's absorption length `l` (mm, finite, >= 0).
    pub fn with_absorption_length(mut self, l: f64) -> Result<Self> {
        if !(l.is_finite() && l >= 0.0) {
            return Err(CoreError::arg(
                "absorption_length_mm",
                format!("expected a finite value >= 0 (mm), got {l}"),
            ));
        }
        // dd/dcos = l g'(cos) with g' <= 1 / C_KNEE: it must stay finite (issue 13 class 4).
        if !(l / C_KNEE).is_finite() {
            return Err(CoreError::arg(
                "absorption_length_mm",
                format!(
                    "{l:e} mm cannot be evaluated in float64: dd/dcos = l / {C_KNEE} overflows"
                ),
            ));
        }
        self.absorption_length = l;
        Ok(self)
    }

    /// Absorption length of the slope term, mm (0 = no slope term).
    pub fn absorption_length(&self) -> f64 {
        self.absorption_length
    }

    /// The same network with the lateral scale `sigma` (mm, finite, >= 0) over which a
    /// composed prediction (`resection::predict::compose`) averages the surface slope before
    /// taking cos theta: the deposited energy spreads sideways by heat conduction, so the
    /// fluence per area a point receives follows the tilt of the surface at that scale
    /// (`docs/slope-model.md`). 0 (default, every older model file) = node-scale normals.
    /// It does not change [`Self::depth_on_surface`].
    pub fn with_normal_scale(mut self, sigma: f64) -> Result<Self> {
        if !(sigma.is_finite() && (0.0..=1e3).contains(&sigma)) {
            return Err(CoreError::arg(
                "normal_scale_mm",
                format!("expected a finite value in [0, 1000] (mm), got {sigma}"),
            ));
        }
        self.normal_scale = sigma;
        Ok(self)
    }

    /// Lateral scale of the slope averaging of a composed prediction, mm (0 = node scale).
    pub fn normal_scale(&self) -> f64 {
        self.normal_scale
    }

    /// Depth of cut of a shot landing on a surface at incidence cos theta (module docs):
    /// `(d, dd/ds, dd/dcos_theta)`, mm, mm/mm, mm. Exactly `(f(s), f'(s), 0.0)` when
    /// `cos_theta >= 1` or the model has no slope term (`absorption_length == 0`).
    #[inline]
    pub fn depth_on_surface(&self, s: f64, cos_theta: f64) -> (f64, f64, f64) {
        let (f, fp) = self.value_and_derivative(s);
        let l = self.absorption_length;
        if l == 0.0 || cos_theta >= 1.0 || f <= 0.0 {
            return (f, fp, 0.0);
        }
        let (g, dg) = log_cos_clamped(cos_theta);
        let d = f + l * g;
        if d <= 0.0 {
            return (0.0, 0.0, 0.0);
        }
        (d, fp, l * dg)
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
            y += self.w2[h] * tanh_fast(Self::pre(self.w1[h], x, self.b1[h]));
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
            let t = tanh_fast(Self::pre(self.w1[h], x, self.b1[h]));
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
                if w1 == 0.0 {
                    // A constant unit (see `pre`): no 0 * inf for far-out s.
                    let t = tanh_fast(b1);
                    for i in 0..n {
                        db[i] += w2 * t;
                    }
                    continue;
                }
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

    /// f over a slice into `d` (same length), without f': the arithmetic of [`Self::eval_into`]'s
    /// value in the same order, so the bits are the same. For the forward kinematics alone.
    #[inline(always)]
    pub fn values_into(&self, s: &[f64], d: &mut [f64]) {
        let mut x = [0.0; BLOCK];
        for (sb, db) in s.chunks(BLOCK).zip(d.chunks_mut(BLOCK)) {
            let n = sb.len();
            let (x, db) = (&mut x[..n], &mut db[..n]);
            for i in 0..n {
                x[i] = self.sx * sb[i] + self.ox;
                db[i] = self.b2;
            }
            for h in 0..self.w1.len() {
                let (w1, b1, w2) = (self.w1[h], self.b1[h], self.w2[h]);
                if w1 == 0.0 {
                    let t = tanh_fast(b1);
                    for v in db.iter_mut() {
                        *v += w2 * t;
                    }
                    continue;
                }
                for i in 0..n {
                    db[i] += w2 * tanh_fast(w1 * x[i] + b1);
                }
            }
            for v in db.iter_mut() {
                *v = self.dy * *v + self.oy;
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
        assert_eval_into_matches_scalar(&n, &s);
    }

    #[test]
    fn expm1_matches_libm() {
        // Over the whole range the kernels use, and densely on the reduced interval.
        let mut worst: f64 = 0.0;
        for i in 0..400_001 {
            for x in [-80.0 * i as f64 / 400_000.0, -0.35 * i as f64 / 400_000.0] {
                let (a, b) = (x.exp_m1(), expm1_nonpositive(x));
                if a != 0.0 {
                    worst = worst.max(((a - b) / a).abs());
                }
            }
        }
        assert!(worst <= 1e-15, "worst relative error {worst:e}");
        assert_eq!(expm1_nonpositive(0.0), 0.0);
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
    fn depth_on_surface_is_f_where_flat_or_without_slope_term() {
        let plain = net();
        let sloped = net().with_absorption_length(0.15).unwrap();
        for i in 0..80 {
            let s = -0.3 + 0.025 * i as f64;
            let (f, fp) = plain.value_and_derivative(s);
            for m in [&plain, &sloped] {
                let (d, dds, ddc) = m.depth_on_surface(s, 1.0);
                assert_eq!(d.to_bits(), f.to_bits());
                assert_eq!(dds.to_bits(), fp.to_bits());
                assert_eq!(ddc, 0.0);
            }
            for c in [0.99, 0.7, 0.3, 0.05, -0.2] {
                let (d, dds, ddc) = plain.depth_on_surface(s, c);
                assert_eq!(
                    (d.to_bits(), dds.to_bits(), ddc),
                    (f.to_bits(), fp.to_bits(), 0.0)
                );
            }
        }
    }

    #[test]
    fn depth_on_surface_gates_and_clamps() {
        let l = 0.15;
        let m = net().with_absorption_length(l).unwrap();
        for i in 0..200 {
            let s = -0.5 + 0.012 * i as f64;
            let f = m.value(s);
            for c in [0.95, 0.6, 0.2, 0.1, 0.04, 0.0, -0.3] {
                let (d, _, _) = m.depth_on_surface(s, c);
                if f <= 0.0 {
                    assert_eq!(d, f, "outside the crater the surface is unchanged");
                } else {
                    let g = if c >= C_KNEE {
                        c.ln()
                    } else {
                        C_KNEE.ln() + (c.max(0.0) - C_KNEE) / C_KNEE
                    };
                    assert!((d - (f + l * g).max(0.0)).abs() < 1e-15, "s={s} c={c}");
                    assert!(d <= f && d >= 0.0);
                }
            }
        }
        // bounded at vertical walls
        assert!(
            log_cos_clamped(0.0).0 > -3.31 && log_cos_clamped(-1.0).0 == log_cos_clamped(0.0).0
        );
    }

    #[test]
    fn depth_on_surface_derivatives_match_central_difference() {
        let m = net().with_absorption_length(0.12).unwrap();
        let h = 1e-6;
        let mut checked = 0;
        for i in 0..60 {
            let s = -0.3 + 0.03 * i as f64;
            for j in 0..40 {
                let c = -0.1 + 0.028 * j as f64;
                let (d, dds, ddc) = m.depth_on_surface(s, c);
                let fds =
                    (m.depth_on_surface(s + h, c).0 - m.depth_on_surface(s - h, c).0) / (2.0 * h);
                let fdc =
                    (m.depth_on_surface(s, c + h).0 - m.depth_on_surface(s, c - h).0) / (2.0 * h);
                // skip the kinks (f = 0, f + l g = 0, c = 0, c = 1): one-sided there
                let f = m.value(s);
                let near_kink =
                    f.abs() < 1e-4 || d.abs() < 1e-4 || c.abs() < 1e-4 || (c - 1.0).abs() < 1e-4;
                if near_kink {
                    continue;
                }
                assert!(
                    (fds - dds).abs() <= 1e-6 * (1.0 + dds.abs()),
                    "s={s} c={c}: {fds} vs {dds}"
                );
                assert!(
                    (fdc - ddc).abs() <= 1e-6 * (1.0 + ddc.abs()),
                    "s={s} c={c}: {fdc} vs {ddc}"
                );
                checked += 1;
            }
        }
        assert!(checked > 1500, "{checked}");
    }

    #[test]
    fn rejects_an_absorption_length_float64_cannot_carry() {
        let e = net().with_absorption_length(f64::MAX);
        assert!(
            matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "absorption_length_mm")
        );
        let m = net().with_absorption_length(1e300).unwrap();
        for c in [-1.0, 0.0, 0.05, 0.5, 0.999] {
            let (d, a, b) = m.depth_on_surface(0.1, c);
            assert!(d.is_finite() && a.is_finite() && b.is_finite());
        }
    }

    #[test]
    fn rejects_bad_absorption_length() {
        for l in [-0.1, f64::NAN, f64::INFINITY] {
            let e = net().with_absorption_length(l);
            assert!(
                matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "absorption_length_mm")
            );
        }
    }

    /// A one-unit network (b2 = 0) from the parameters a rejection test varies.
    fn one_unit(
        w1: Vec<f64>,
        b1: Vec<f64>,
        w2: Vec<f64>,
        s_range: [f64; 2],
        d_range: [f64; 2],
    ) -> Result<DepthNet> {
        DepthNet::new(w1, b1, w2, 0.0, s_range, d_range)
    }

    fn arg_of(e: Result<DepthNet>) -> String {
        match e {
            Err(CoreError::InvalidArgument { arg, .. }) => arg,
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    }

    /// `eval_into` on `s` equals the scalar path point by point, and both are finite.
    fn assert_eval_into_matches_scalar(n: &DepthNet, s: &[f64]) {
        let (mut d, mut g) = (vec![0.0; s.len()], vec![0.0; s.len()]);
        n.eval_into(s, &mut d, &mut g);
        for i in 0..s.len() {
            let (a, b) = n.value_and_derivative(s[i]);
            assert!(d[i].is_finite() && g[i].is_finite() && a.is_finite() && b.is_finite());
            assert!((a - d[i]).abs() <= 1e-15 * (1.0 + a.abs()), "s={}", s[i]);
            assert!((b - g[i]).abs() <= 1e-14 * (1.0 + b.abs()), "s={}", s[i]);
        }
    }

    #[test]
    fn rejects_bad_shapes_and_ranges() {
        let (unit, v1) = ([0.0, 1.0], || vec![1.0]);
        let cases = [
            (one_unit(v1(), vec![1.0, 2.0], v1(), unit, unit), "b1"),
            (one_unit(v1(), v1(), v1(), [1.0, 1.0], unit), "s_range"),
            (one_unit(v1(), v1(), vec![f64::NAN], unit, unit), "w2"),
        ];
        for (e, arg) in cases {
            assert_eq!(arg_of(e), arg);
        }
        assert!(one_unit(vec![], vec![], vec![], unit, unit).is_err());
    }

    #[test]
    fn rejects_parameters_that_cannot_be_evaluated() {
        // Issue 13 class 4: s_range of width 5e-324, d_range of +-1e308, weights of 1e300.
        let unit = [0.0, 1.0];
        let cases = [
            (vec![1.0], vec![1.0], [0.0, 5e-324], unit, "s_range"),
            (vec![1.0], vec![1.0], [-1e308, 1e308], unit, "s_range"),
            (vec![1.0], vec![1.0], unit, [-1e308, 1e308], "d_range"),
            (vec![1.0], vec![1e300], unit, [0.0, 1e10], "w2"),
            (vec![1e300], vec![1e10], [0.0, 1e-10], unit, "w1"),
        ];
        for (w1, w2, s_range, d_range, arg) in cases {
            assert_eq!(arg_of(one_unit(w1, vec![0.0], w2, s_range, d_range)), arg);
        }
        // Extreme but evaluable: accepted, and finite everywhere.
        let n = one_unit(vec![1e300], vec![0.0], vec![1.0], unit, unit).unwrap();
        for s in [-1e308, -1.0, 0.0, 0.5, 1e308, f64::MAX] {
            let (d, g) = n.value_and_derivative(s);
            assert!(d.is_finite() && g.is_finite(), "s={s}: {d} {g}");
        }
    }

    #[test]
    fn zero_input_weight_is_finite_far_out() {
        let n = DepthNet::new(
            vec![0.0, 2.0],
            vec![0.3, 0.0],
            vec![1.0, 0.5],
            0.0,
            [0.0, 1.0],
            [0.0, 1.0],
        )
        .unwrap();
        assert_eval_into_matches_scalar(&n, &[f64::MAX, -f64::MAX, 1e300, 0.25]);
    }
}
