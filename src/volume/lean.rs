//! The lean polar rule for two radial fields with offset centres ([`Method::LeanPolar`], polar4).
//!
//! With m = min(a+, b+): V_ovl = V_X - int (X+ - Y+)+ for either choice of X among the two
//! fields, and undercut / overcut follow from V_ovl and the volumes. So only one 2-D integral
//! is computed, T = int (X+ - Y+)+, with X chosen so that T vanishes near the other field's
//! centre o (X is the field that is the smaller of the two at o): the other field's tip, the
//! one non-smooth point of a radial field off the polar centre, then lies outside T's support.
//!
//! * V_pred, V_truth: 1-D integrals in the distance rho to the field's own centre, with the
//!   angle of the ROI disk the circle of radius rho spans (a cosine substitution removes its
//!   square-root ends), adaptive Gauss-Kronrod on the pieces between the profile's zero.
//! * T in polar coordinates (r, phi) about the centre c of the field A inside the ROI (the
//!   other field is B): along each ray, T = X+ - Y+ on the pieces where X > Y+, and 0 elsewhere;
//!   int A+ r dr is F_A(r2) - F_A(r1), with the antiderivative F_A(r) = int_0^r A+(s) s ds the
//!   same on every ray, tabulated once (piecewise Chebyshev); only B is integrated along rays
//!   (Gauss-Kronrod on each support piece, bisected only if its estimate asks).
//! * The crossings A = B: with both profiles decreasing where positive, the crossing curve is
//!   rho = B^-1(A(r)), a curve in the two-centre coordinates (r, rho) that costs only profile
//!   evaluations; on it, cos psi = (r^2 + |o - c|^2 - rho^2) / (2 r |o - c|) gives the angle about c.
//!   The rays tangent to the curve are where psi is stationary along it, and the curve meets the
//!   ROI circle where r = rmax(phi0 +- psi(r)); both are breaks of the outer integral, which
//!   is the mapped Gauss-Kronrod driver [`quad::outer_mapped`] (t^2 at the singular ends)
//!   with the 21-point rule: between its breaks the outer integrand is smooth, so K21/G10's
//!   higher degree settles a piece that K15/G7's rescaled estimate (~1e5 times the actual
//!   error here) would bisect: 84 rays instead of 120 on the bench pair at tol 1e-8. On
//!   a ray, each monotone branch of psi(r) brackets at most one crossing: safeguarded Newton.
//!
//! Applies when both fields are radial, one centre lies inside the ROI, the centres are apart,
//! both profiles are non-increasing where positive over the reach of the ROI (checked on 128
//! radii, value and slope), and the fields differ at o by more than 1e-3 of the larger depth (else the crossing
//! curve passes near o); otherwise the caller uses [`super::polar`].

use super::field::RadialField;
use super::polar::circle_circle;
use super::quad::{self, Budget, Lines, Rule, Q, ZERO};
use super::{Integrals, Method};
use std::f64::consts::PI;

/// One profile evaluation of a radial field at distance `s` from its centre, charged.
#[inline]
fn prof(f: &RadialField, s: f64, budget: &mut Budget, name: &'static str) -> Option<f64> {
    if !budget.take(1) {
        return None;
    }
    let v = f.scale * f.profile.value(s);
    if v.is_nan() {
        budget.nan = Some(name);
        return None;
    }
    Some(v)
}

#[inline]
fn prof_d(f: &RadialField, s: f64, budget: &mut Budget, name: &'static str) -> Option<(f64, f64)> {
    if !budget.take(1) {
        return None;
    }
    let (v, d) = f.profile.value_and_derivative(s);
    let (v, d) = (f.scale * v, f.scale * d);
    if v.is_nan() || d.is_nan() {
        budget.nan = Some(name);
        return None;
    }
    Some((v, d))
}

/// Gauss-Kronrod 15 on [a, b] of a scalar function: (K15, QUADPACK's rescaled error).
fn gk15<F: FnMut(f64) -> Option<f64>>(f: &mut F, a: f64, b: f64) -> Option<(f64, f64)> {
    let r = quad::Rule::K15.nodes();
    let hl = 0.5 * (b - a);
    let mid = 0.5 * (a + b);
    let mut fv = [0.0; 15];
    let (mut k, mut g) = (0.0, 0.0);
    for (i, n) in r.iter().enumerate() {
        let v = f(mid + hl * n.0)?;
        fv[i] = v;
        k += n.1 * v;
        g += n.2 * v;
    }
    let mean = 0.5 * k;
    let asc: f64 = r.iter().zip(&fv).map(|(n, v)| n.1 * (v - mean).abs()).sum();
    let (k, g, asc) = (k * hl, g * hl, asc * hl.abs());
    let kg = (k - g).abs();
    let mut e = kg;
    if asc > 0.0 && kg > 0.0 {
        e = asc * (200.0 * kg / asc).powf(1.5).min(1.0);
    }
    Some((k, e.max(50.0 * f64::EPSILON * asc)))
}

/// Adaptive [`gk15`]: bisects until the summed estimate meets `eps` (depth at most `depth`).
fn adapt<F: FnMut(f64) -> Option<f64>>(
    f: &mut F,
    a: f64,
    b: f64,
    eps: f64,
    depth: u32,
) -> Option<(f64, f64)> {
    let (k, e) = gk15(f, a, b)?;
    if e <= eps || depth == 0 || (b - a).abs() <= 1e-12 * a.abs().max(b.abs()).max(1e-300) {
        return Some((k, e));
    }
    let m = 0.5 * (a + b);
    let (k1, e1) = adapt(f, a, m, 0.5 * eps, depth - 1)?;
    let (k2, e2) = adapt(f, m, b, 0.5 * eps, depth - 1)?;
    Some((k1 + k2, e1 + e2))
}

/// A profile on [0, reach]: whether it is non-increasing where positive (value and slope at 128 radii), and its zero radius (sup of the radii with f > 0 below the first f <= 0).
/// `None` when the budget stopped; `Some(None)` when it is not monotone.
#[allow(clippy::type_complexity)]
fn scan(
    f: &RadialField,
    reach: f64,
    budget: &mut Budget,
    name: &'static str,
) -> Option<Option<Option<f64>>> {
    let n = 128;
    let (f0, _) = prof_d(f, 0.0, budget, name)?;
    if f0 <= 0.0 {
        // Not positive at its centre: non-increasing where positive only if nowhere positive.
        for i in 1..=n {
            if prof(f, reach * i as f64 / n as f64, budget, name)? > 0.0 {
                return Some(None);
            }
        }
        return Some(Some(Some(0.0)));
    }
    let mut prev = f0;
    let mut r0 = 0.0;
    for i in 1..=n {
        let r = reach * i as f64 / n as f64;
        let (v, d) = prof_d(f, r, budget, name)?;
        if v <= 0.0 {
            // The zero: bisection on f > 0 in (r0, r].
            let (mut lo, mut hi) = (r0, r);
            for _ in 0..100 {
                let m = 0.5 * (lo + hi);
                if m <= lo || m >= hi {
                    break;
                }
                if prof(f, m, budget, name)? > 0.0 {
                    lo = m;
                } else {
                    hi = m;
                }
            }
            return Some(Some(Some(hi)));
        }
        if v > prev + 1e-14 * f0 || d > 1e-12 * f0 / reach {
            return Some(None);
        }
        prev = v;
        r0 = r;
    }
    Some(Some(None))
}

/// Volume of a radial field inside the ROI disk: int f+(rho) rho theta(rho) d rho, theta the
/// angle of the circle of radius rho about the field's centre (at distance n from the ROI's)
/// inside the disk. (value, error estimate)
fn disk_volume(
    f: &RadialField,
    zero: Option<f64>,
    roi: f64,
    eps: f64,
    budget: &mut Budget,
    name: &'static str,
) -> Option<(f64, f64)> {
    let n = f.offset[0].hypot(f.offset[1]);
    let hi_all = zero.map_or(roi + n, |z| z.min(roi + n));
    let (mut v, mut e) = (0.0, 0.0);
    // The full circles: rho < R - n.
    let full = (roi - n).max(0.0).min(hi_all);
    if full > 0.0 {
        let mut g = |s: f64| Some(2.0 * PI * s * prof(f, s, budget, name)?.max(0.0));
        let (a, b) = adapt(&mut g, 0.0, full, 0.5 * eps, 12)?;
        v += a;
        e += b;
    }
    // The partial circles: rho in [|R - n|, R + n], rho = m - h cos s.
    let (lo, hi) = ((roi - n).abs(), roi + n);
    if n > 0.0 && lo < hi_all {
        let (m, h) = (0.5 * (lo + hi), 0.5 * (hi - lo));
        let s_end = if hi_all < hi {
            ((m - hi_all) / h).clamp(-1.0, 1.0).acos()
        } else {
            PI
        };
        let mut g = |s: f64| {
            let rho = m - h * s.cos();
            let x = ((rho * rho + n * n - roi * roi) / (2.0 * rho * n)).clamp(-1.0, 1.0);
            let th = 2.0 * x.acos();
            Some(prof(f, rho, budget, name)?.max(0.0) * rho * th * h * s.sin())
        };
        let (a, b) = adapt(&mut g, 0.0, s_end, 0.5 * eps, 12)?;
        v += a;
        e += b;
    }
    Some((v, e))
}

/// F(r) = int_0^r A+(s) s ds, piecewise Chebyshev (degree [`CH`] - 1 per panel).
struct Antider {
    /// Panels (a, b, F(a), Chebyshev coefficients of F - F(a) on [a, b]).
    panels: Vec<(f64, f64, f64, [f64; CH + 1])>,
    end: f64,
    total: f64,
    err: f64,
}

const CH: usize = 24;

impl Antider {
    fn new(
        f: &RadialField,
        reach: f64,
        zero: Option<f64>,
        tol: f64,
        budget: &mut Budget,
        name: &'static str,
    ) -> Option<Self> {
        let thr = (1e-3 * tol).max(4e-15);
        let end = zero.map_or(reach, |z| z.min(reach));
        let mut panels = Vec::new();
        let mut stack = vec![(0.0, end, 0u32)];
        let mut pieces: Vec<(f64, f64, [f64; CH + 1], f64)> = Vec::new();
        let mut err = 0.0;
        // Chebyshev points of the first kind and the DCT matrix, computed once per process.
        let (xs, dct) = cheb_tables();
        let mut fscale = 0.0f64;
        while let Some((a, b, depth)) = stack.pop() {
            if b <= a {
                continue;
            }
            let (hl, mid) = (0.5 * (b - a), 0.5 * (a + b));
            let mut gv = [0.0; CH];
            for (k, x) in xs.iter().enumerate() {
                let s = mid + hl * x;
                gv[k] = prof(f, s, budget, name)?.max(0.0) * s;
            }
            let mut c = [0.0; CH];
            for (j, cj) in c.iter_mut().enumerate() {
                let acc: f64 = gv.iter().zip(&dct[j]).map(|(g, w)| g * w).sum();
                *cj = 2.0 * acc / CH as f64;
            }
            c[0] *= 0.5;
            let amax = gv.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            fscale = fscale.max(amax);
            let tail = c[CH - 1].abs() + c[CH - 2].abs() + c[CH - 3].abs();
            if tail > thr * fscale.max(1e-300) && depth < 30 && b - a > 1e-9 * end {
                stack.push((mid, b, depth + 1));
                stack.push((a, mid, depth + 1));
                continue;
            }
            err += tail * (b - a);
            // Antiderivative coefficients in t (dt = ds / hl): C_{j} = (c_{j-1} - c_{j+1}) / (2 j).
            let mut ci = [0.0; CH + 1];
            for j in 1..=CH {
                let cm = if j == 1 { 2.0 * c[0] } else { c[j - 1] };
                let cp = if j + 1 < CH { c[j + 1] } else { 0.0 };
                ci[j] = hl * (cm - cp) / (2.0 * j as f64);
            }
            // F(a) - value at t = -1 fixes C_0: sum ci_j (-1)^j + C0 = 0.
            let at_m1: f64 = (1..=CH)
                .map(|j| if j % 2 == 0 { ci[j] } else { -ci[j] })
                .sum();
            ci[0] = -at_m1;
            pieces.push((a, b, ci, tail));
        }
        pieces.sort_by(|x, y| x.0.total_cmp(&y.0));
        let mut acc = 0.0;
        for (a, b, ci, _) in pieces {
            panels.push((a, b, acc, ci));
            acc += clenshaw(&ci, 1.0);
        }
        Some(Antider {
            panels,
            end,
            total: acc,
            err,
        })
    }

    #[inline]
    fn at(&self, r: f64) -> f64 {
        if r >= self.end {
            return self.total;
        }
        if r <= 0.0 {
            return 0.0;
        }
        // Few panels: a linear scan from the one that holds r.
        let i = self.panels.partition_point(|p| p.1 <= r);
        let (a, b, f0, ci) = &self.panels[i.min(self.panels.len() - 1)];
        let t = ((2.0 * r - a - b) / (b - a)).clamp(-1.0, 1.0);
        f0 + clenshaw(ci, t)
    }
}

/// Chebyshev points of the first kind on [-1, 1] and cos(pi j (k + 1/2) / CH), built once.
#[allow(clippy::type_complexity)]
fn cheb_tables() -> &'static ([f64; CH], [[f64; CH]; CH]) {
    static T: std::sync::OnceLock<([f64; CH], [[f64; CH]; CH])> = std::sync::OnceLock::new();
    T.get_or_init(|| {
        let xs = std::array::from_fn(|k| (PI * (k as f64 + 0.5) / CH as f64).cos());
        let m = std::array::from_fn(|j| {
            std::array::from_fn(|k| (PI * j as f64 * (k as f64 + 0.5) / CH as f64).cos())
        });
        (xs, m)
    })
}

#[inline]
fn clenshaw(c: &[f64; CH + 1], t: f64) -> f64 {
    let (mut b1, mut b2) = (0.0, 0.0);
    for j in (1..=CH).rev() {
        let b0 = c[j] + 2.0 * t * b1 - b2;
        b2 = b1;
        b1 = b0;
    }
    c[0] + t * b1 - b2
}

/// rho = B^-1(v) on [lo, hi] for a decreasing B (B(lo) >= v >= B(hi)), safeguarded Newton
/// from `x0`: (rho, B'(rho)).
fn invert(
    b: &RadialField,
    name: &'static str,
    v: f64,
    mut lo: f64,
    mut hi: f64,
    x0: f64,
    budget: &mut Budget,
) -> Option<(f64, f64)> {
    let mut x = if x0 > lo && x0 < hi {
        x0
    } else {
        0.5 * (lo + hi)
    };
    let mut d = 0.0;
    for _ in 0..60 {
        let (fx, dx) = prof_d(b, x, budget, name)?;
        d = dx;
        let g = fx - v;
        if g > 0.0 {
            lo = x;
        } else {
            hi = x;
        }
        let mut xn = if dx < 0.0 { x - g / dx } else { f64::NAN };
        // Newton converges quadratically: a step of 1e-10 leaves ~1e-20.
        if (xn - x).abs() <= 1e-10 * x.abs().max(1e-300) {
            x = xn.clamp(lo, hi);
            break;
        }
        if !(xn > lo && xn < hi) {
            xn = 0.5 * (lo + hi);
        }
        x = xn;
        if hi - lo <= 1e-15 * hi.abs() {
            break;
        }
    }
    Some((x, d))
}

/// The geometry and tables of one lean polar integral.
struct Lean<'a> {
    /// The centre field (centre c inside the ROI) and the other field (centre o).
    a: &'a RadialField,
    b: &'a RadialField,
    na: &'static str,
    nb: &'static str,
    c: [f64; 2],
    d: [f64; 2],
    nd: f64,
    roi: f64,
    /// T = (B+ - A+)+ (true) or (A+ - B+)+.
    x_is_b: bool,
    ka: Option<f64>,
    kb: Option<f64>,
    fa: Antider,
    /// Monotone branches of cos psi along the crossing curve: (r0, r1, kappa0, kappa1).
    branches: Vec<(f64, f64, f64, f64)>,
    eps_line: f64,
    prev_roots: Vec<(usize, f64)>,
    rb: Vec<f64>,
}

impl Lean<'_> {
    #[inline]
    fn rmax(&self, e: [f64; 2]) -> f64 {
        let (c, roi) = (self.c, self.roi);
        let ce = c[0] * e[0] + c[1] * e[1];
        let nc2 = c[0] * c[0] + c[1] * c[1];
        -ce + (ce * ce - nc2 + roi * roi).max(0.0).sqrt()
    }

    /// A(r) - B at c + r e, with its derivative in r.
    #[inline]
    fn gap(&self, e: [f64; 2], r: f64, budget: &mut Budget) -> Option<(f64, f64)> {
        let (av, ad) = prof_d(self.a, r, budget, self.na)?;
        let (u, w) = (self.c[0] + r * e[0], self.c[1] + r * e[1]);
        let (bv, bd) = self.b.value_and_slope(u, w, e);
        if bv.is_nan() || bd.is_nan() {
            budget.nan = Some(self.nb);
            return None;
        }
        Some((av - bv, ad - bd))
    }

    /// The crossing on branch `j` of the ray along `e` (cos psi = `cp`), in (0, rmax).
    fn crossing(
        &mut self,
        j: usize,
        e: [f64; 2],
        cp: f64,
        rmax: f64,
        budget: &mut Budget,
    ) -> Option<Option<f64>> {
        let (r0, r1, k0, k1) = self.branches[j];
        let prod = (k0 - cp) * (k1 - cp);
        if prod.is_nan() || prod >= 0.0 {
            return Some(None);
        }
        // gap > 0 where kappa(r) > cos psi (the ray is farther from o than the curve).
        let pos_at_r0 = k0 > cp;
        let (mut lo, mut hi) = (r0, r1.min(rmax));
        if hi <= lo {
            return Some(None);
        }
        if r1 > rmax {
            // The branch runs past the ray's end: is the crossing before it?
            let (g, _) = self.gap(e, rmax, budget)?;
            if (g > 0.0) == pos_at_r0 {
                return Some(None);
            }
        }
        let guess = self
            .prev_roots
            .iter()
            .find(|p| p.0 == j)
            .map(|p| p.1)
            .unwrap_or(f64::NAN);
        let mut x = if guess > lo && guess < hi {
            guess
        } else {
            0.5 * (lo + hi)
        };
        for _ in 0..60 {
            let (g, dg) = self.gap(e, x, budget)?;
            if (g > 0.0) == pos_at_r0 {
                lo = x;
            } else {
                hi = x;
            }
            let mut xn = x - g / dg;
            // Quadratic convergence: a step of 1e-8 rmax leaves ~1e-16.
            if (xn - x).abs() <= 1e-8 * rmax {
                x = xn.clamp(lo, hi);
                break;
            }
            if !(xn > lo && xn < hi) {
                xn = 0.5 * (lo + hi);
            }
            x = xn;
            if hi - lo <= 1e-14 * rmax {
                break;
            }
        }
        Some(Some(x))
    }
}

impl Lines for Lean<'_> {
    fn line(&mut self, phi: f64, budget: &mut Budget) -> Option<(Q, Q, usize)> {
        let e = [phi.cos(), phi.sin()];
        let rmax = self.rmax(e);
        let mut rb = std::mem::take(&mut self.rb);
        rb.clear();
        rb.push(0.0);
        rb.push(rmax);
        if let Some(k) = self.ka {
            if k < rmax {
                rb.push(k);
            }
        }
        let mut sig = 0usize;
        let de = self.d[0] * e[0] + self.d[1] * e[1];
        if let Some(k) = self.kb {
            let disc = de * de - self.nd * self.nd + k * k;
            if disc > 0.0 {
                let s = disc.sqrt();
                for r in [de - s, de + s] {
                    if r > 0.0 && r < rmax {
                        rb.push(r);
                        sig += 1;
                    }
                }
            }
        }
        let h = (self.d[0] * e[1] - self.d[1] * e[0]).abs();
        if de > 0.0 && de < rmax && h < 0.25 * rmax {
            rb.push(de);
        }
        let cp = (de / self.nd).clamp(-1.0, 1.0);
        let mut roots: Vec<(usize, f64)> = Vec::new();
        for j in 0..self.branches.len() {
            if let Some(r) = self.crossing(j, e, cp, rmax, budget)? {
                rb.push(r);
                roots.push((j, r));
                sig += 1 << 8;
            }
        }
        self.prev_roots = roots;
        super::sort_dedup(&mut rb, 1e-14 * self.roi);
        let (mut v, mut err) = (0.0, 0.0);
        let (a, b, c, nb) = (self.a, self.b, self.c, self.nb);
        let total = rmax.max(f64::MIN_POSITIVE);
        for k in 0..rb.len() - 1 {
            let (r1, r2) = (rb[k], rb[k + 1]);
            if r2 <= r1 {
                continue;
            }
            let m = 0.5 * (r1 + r2);
            let av = prof(a, m, budget, self.na)?;
            let bv = b.value(c[0] + m * e[0], c[1] + m * e[1]);
            if bv.is_nan() {
                budget.nan = Some(nb);
                return None;
            }
            let support = if self.x_is_b {
                bv > av.max(0.0)
            } else {
                av > bv.max(0.0)
            };
            if !support {
                continue;
            }
            let fa = self.fa.at(r2) - self.fa.at(r1);
            let ib = if bv > 0.0 {
                let mut g = |r: f64| {
                    if !budget.take(1) {
                        return None;
                    }
                    let x = b.value(c[0] + r * e[0], c[1] + r * e[1]);
                    if x.is_nan() {
                        budget.nan = Some(nb);
                        return None;
                    }
                    Some(x.max(0.0) * r)
                };
                adapt(&mut g, r1, r2, self.eps_line * (r2 - r1) / total, 8)?
            } else {
                (0.0, 0.0)
            };
            if self.x_is_b {
                v += ib.0 - fa;
            } else {
                v += fa - ib.0;
            }
            err += ib.1;
        }
        self.rb = rb;
        let mut q = ZERO;
        q[0] = v;
        let mut eq = ZERO;
        eq[0] = err;
        Some((q, eq, sig))
    }
}

/// Angle of `x` about `c`, wrapped into [phi0 - pi, phi0 + pi].
fn angle_about(c: [f64; 2], x: [f64; 2], phi0: f64) -> f64 {
    let mut a = (x[1] - c[1]).atan2(x[0] - c[0]);
    while a < phi0 - PI {
        a += 2.0 * PI;
    }
    while a > phi0 + PI {
        a -= 2.0 * PI;
    }
    a
}

/// Illinois (modified regula falsi) on a sign change of `f` between `a` and `b` (each
/// (x, f(x))): `f(x)` returns (a value carried along, f(x)). Stops after 40 steps, when a
/// step moves x by at most `tol.0` or the bracket is at most `tol.1` wide. Returns the last x
/// and its carried value (`k0`, `a`'s, if no step was taken); `None` when `f` stopped.
fn illinois<F: FnMut(f64) -> Option<(f64, f64)>>(
    a: (f64, f64),
    b: (f64, f64),
    k0: f64,
    tol: (f64, f64),
    mut f: F,
) -> Option<(f64, f64)> {
    let (mut a, mut b) = (a, b);
    let mut kx = k0;
    let mut xr = f64::INFINITY;
    for _ in 0..40 {
        let x = quad::secant_step(a, b, false);
        let (k, fx) = f(x)?;
        kx = k;
        let moved = (x - xr).abs();
        xr = x;
        if fx == 0.0 || moved <= tol.0 || (b.0 - a.0).abs() <= tol.1 {
            break;
        }
        quad::illinois_update(&mut a, &mut b, x, fx);
    }
    Some((xr, kx))
}

/// The lean polar rule; `None` when it does not apply (see the module docs).
pub(super) fn lean(
    p: &RadialField,
    t: &RadialField,
    roi: f64,
    tol: f64,
    budget: &mut Budget,
) -> Option<Integrals> {
    let (np, nt) = (
        p.offset[0].hypot(p.offset[1]),
        t.offset[0].hypot(t.offset[1]),
    );
    // A: the field whose centre is nearer the ROI's centre (inside the ROI).
    let a_is_p = np <= nt;
    let (a, b, na, nb) = if a_is_p {
        (p, t, "pred", "truth")
    } else {
        (t, p, "truth", "pred")
    };
    let c = a.offset;
    let nc = c[0].hypot(c[1]);
    let d = [b.offset[0] - c[0], b.offset[1] - c[1]];
    let nd = d[0].hypot(d[1]);
    let no = b.offset[0].hypot(b.offset[1]);
    if nc >= 0.999 * roi || nd <= 1e-6 * roi {
        return None;
    }
    let reach_a = roi + nc;
    let reach_b = roi + no;
    let sa = scan(a, reach_a.max(nd), budget, na)?;
    let sb = scan(b, reach_b, budget, nb)?;
    let (Some(ka), Some(kb)) = (sa, sb) else {
        return None;
    };
    let a0 = prof(a, 0.0, budget, na)?;
    let b0 = prof(b, 0.0, budget, nb)?;
    let a_at_o = prof(a, nd, budget, na)?;
    // T's support must avoid o when o is inside the ROI and B is positive there.
    // (o outside but near the ROI: its tip is a near singularity of the rays next to it.)
    let o_near = no < 1.25 * roi;
    if o_near && b0 > 0.0 && (b0 - a_at_o.max(0.0)).abs() <= 1e-3 * a0.max(b0) {
        return None;
    }
    let x_is_b = b0 <= a_at_o.max(0.0);
    // The volume scale from the 1-D volumes (cheap and accurate), tolerances from it.
    let vol_eps0 = 0.02 * tol * PI * roi * roi * a0.max(b0).max(1e-300);
    let (va, ea) = disk_volume(a, ka, roi, vol_eps0, budget, na)?;
    let (vb, eb) = disk_volume(b, kb, roi, vol_eps0, budget, nb)?;
    let scale = va.max(vb).max(1e-12 * PI * roi * roi);
    let fa = Antider::new(a, reach_a, ka, tol, budget, na)?;
    let phi0 = d[1].atan2(d[0]);
    let mut breaks: Vec<(f64, bool)> = vec![(phi0 - PI, false), (phi0, false), (phi0 + PI, false)];
    let inside = |x: [f64; 2]| x[0].hypot(x[1]) <= roi * (1.0 + 1e-12);
    let rmax_at = |phi: f64| {
        let e = [phi.cos(), phi.sin()];
        let ce = c[0] * e[0] + c[1] * e[1];
        -ce + (ce * ce - nc * nc + roi * roi).max(0.0).sqrt()
    };
    let mut branches = Vec::new();
    if a0 > 0.0 && b0 > 0.0 {
        // The crossing curve rho(r) = B^-1(A(r)) on r in [r_lo, r_hi] where 0 < A(r) <= B(0)
        // and A(r) > B(rho_end).
        let rho_end = kb.unwrap_or(reach_b).min(reach_b);
        let b_end = if kb.is_some_and(|k| k <= rho_end) {
            0.0
        } else {
            prof(b, rho_end, budget, nb)?.max(0.0)
        };
        let a_end_r = ka.unwrap_or(reach_a).min(reach_a);
        // A^-1 (A decreasing), by the safeguarded Newton of `invert`.
        let a_inv = |v: f64, budget: &mut Budget| -> Option<f64> {
            Some(invert(a, na, v, 0.0, a_end_r, f64::NAN, budget)?.0)
        };
        let r_lo = if a0 > b0 { a_inv(b0, budget)? } else { 0.0 };
        let a_hi = prof(a, a_end_r, budget, na)?;
        let r_hi = if a_hi > b_end {
            a_end_r
        } else {
            a_inv(b_end, budget)?
        };
        if r_hi > r_lo {
            // kappa(r), tau(r) (the tangency function, sign-flipped by B' < 0) along the curve.
            // Newton starts from the line through the last two points of the curve.
            let mut last: [(f64, f64); 2] = [(f64::NAN, f64::NAN); 2];
            let mut point = |r: f64, budget: &mut Budget| -> Option<(f64, f64)> {
                let (av, ad) = prof_d(a, r, budget, na)?;
                let [(r1, p1), (r2, p2)] = last;
                let guess = if r2 != r1 && (r2 - r1).abs() > 0.0 {
                    p2 + (p2 - p1) * (r - r2) / (r2 - r1)
                } else {
                    p2
                };
                let (rho, bd) = invert(b, nb, av, 0.0, rho_end, guess, budget)?;
                last = [last[1], (r, rho)];
                let kap = (r * r + nd * nd - rho * rho) / (2.0 * r.max(1e-300) * nd);
                let tau = bd * (r * r + rho * rho - nd * nd) - 2.0 * r * rho * ad;
                Some((kap, tau))
            };
            let n = 64;
            let r_first = r_lo.max(1e-9 * roi);
            let rs: Vec<f64> = (0..=n)
                .map(|i| r_first + (r_hi - r_first) * i as f64 / n as f64)
                .collect();
            let mut kt = Vec::with_capacity(rs.len());
            for &r in &rs {
                kt.push(point(r, budget)?);
            }
            // Stationary points of kappa: sign changes of tau, by Illinois.
            let mut ends: Vec<(f64, f64)> = vec![(rs[0], kt[0].0)];
            for i in 0..n {
                let (t0, t1) = (kt[i].1, kt[i + 1].1);
                if t0 == 0.0 || (t0 < 0.0) == (t1 < 0.0) {
                    continue;
                }
                // kappa is stationary here: r to 1e-9 gives kappa to ~1e-18.
                let (xr, kx) = illinois(
                    (rs[i], t0),
                    (rs[i + 1], t1),
                    kt[i].0,
                    (1e-9 * roi, 1e-13 * roi),
                    |x| point(x, budget),
                )?;
                ends.push((xr, kx));
                if kx.abs() < 1.0 {
                    let psi = kx.acos();
                    for s in [-1.0, 1.0] {
                        let phi = phi0 + s * psi;
                        breaks.push((phi, xr < rmax_at(phi)));
                    }
                }
            }
            ends.push((rs[n], kt[n].0));
            for w in ends.windows(2) {
                branches.push((w[0].0, w[1].0, w[0].1, w[1].1));
            }
            // Where the curve meets the ROI circle, on each side: r = rmax(phi0 +- psi(r)).
            for s in [-1.0, 1.0] {
                let hfun = |r: f64, k: f64| r - rmax_at(phi0 + s * k.clamp(-1.0, 1.0).acos());
                for i in 0..n {
                    let (h0, h1) = (hfun(rs[i], kt[i].0), hfun(rs[i + 1], kt[i + 1].0));
                    if h0 == 0.0 || (h0 < 0.0) == (h1 < 0.0) {
                        continue;
                    }
                    let (_, kx) = illinois(
                        (rs[i], h0),
                        (rs[i + 1], h1),
                        kt[i].0,
                        (1e-12 * roi, 1e-14 * roi),
                        |x| {
                            let (k, _) = point(x, budget)?;
                            Some((k, hfun(x, k)))
                        },
                    )?;
                    if kx.abs() <= 1.0 {
                        breaks.push((phi0 + s * kx.acos(), true));
                    }
                }
            }
        }
    }
    // Structural events: rays tangent to B's zero circle, the zero circles meeting each
    // other and the ROI circle.
    let o = b.offset;
    if let Some(k) = kb {
        if k < nd {
            let al = (k / nd).asin();
            let l = (nd * nd - k * k).sqrt();
            for s in [-1.0, 1.0] {
                let phi = phi0 + s * al;
                let x = [c[0] + l * phi.cos(), c[1] + l * phi.sin()];
                breaks.push((phi, inside(x)));
            }
        }
        for x in circle_circle([0.0, 0.0], roi, o, k) {
            breaks.push((angle_about(c, x, phi0), true));
        }
        if let Some(ka_) = ka {
            for x in circle_circle(c, ka_, o, k) {
                if inside(x) {
                    breaks.push((angle_about(c, x, phi0), true));
                }
            }
        }
    }
    if let Some(ka_) = ka {
        for x in circle_circle([0.0, 0.0], roi, c, ka_) {
            breaks.push((angle_about(c, x, phi0), true));
        }
    }
    breaks.retain(|x| x.0 >= phi0 - PI && x.0 <= phi0 + PI);
    breaks.sort_by(|x, y| x.0.total_cmp(&y.0));
    let mut merged: Vec<(f64, bool)> = Vec::with_capacity(breaks.len());
    for (x, s) in breaks {
        match merged.last_mut() {
            Some(last) if (x - last.0).abs() <= 1e-14 => last.1 |= s,
            _ => merged.push((x, s)),
        }
    }
    let mut lean = Lean {
        a,
        b,
        na,
        nb,
        c,
        d,
        nd,
        roi,
        x_is_b,
        ka,
        kb,
        fa,
        branches,
        // The rays' errors, integrated over 2 pi, take a quarter of the target.
        eps_line: 0.25 * tol * scale / (2.0 * PI),
        prev_roots: Vec::new(),
        rb: Vec::new(),
    };
    let (res, lines) = quad::outer_mapped(
        &mut lean,
        &merged,
        0.0,
        0.7 * tol * scale,
        1e-13,
        Rule::K21,
        budget,
    );
    let it = res.value[0];
    let et = res.err[0] + 4.0 * PI * lean.fa.err;
    let (vx, ex, vy) = if x_is_b { (vb, eb, va) } else { (va, ea, vb) };
    let m = (vx - it).max(0.0).min(vx.min(vy));
    let em = ex + et;
    let (vp, ep, vt, et_) = if a_is_p {
        (va, ea, vb, eb)
    } else {
        (vb, eb, va, ea)
    };
    let value = [vp, vt, m, (vt - m).max(0.0), (vp - m).max(0.0)];
    let err = [ep, et_, em, em + et_, em + ep];
    let target = tol * vp.max(vt);
    let converged = res.converged && err.iter().all(|e| *e <= target);
    Some(Integrals {
        value,
        err,
        nodes: budget.used,
        pieces: res.pieces,
        lines,
        converged,
        method: Method::LeanPolar,
        complete: res.complete,
    })
}
