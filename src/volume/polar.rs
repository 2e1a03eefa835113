//! The polar method for two radial fields ([`Method::Polar`]).
//!
//! The outer integral runs over the angle phi about one field's centre c (inside the ROI),
//! the inner one along each ray r in [0, rmax(phi)], with weight r. When both centres are
//! inside the ROI and apart, the disk is cut along their bisector and each half is
//! integrated about its own centre, so neither field's tip lies off a polar centre.
//!
//! What makes it cheap is that the line integral J(phi) is made smooth on every outer piece:
//!
//! * breaks where a ray is tangent to the other field's kink circles and where a crossing
//!   curve D_pred = D_truth is tangent to the rays (both |phi - phi0|^(3/2) singularities,
//!   mapped out by the driver's t^2 substitution, [`quad::outer_mapped`]); the crossing
//!   tangencies are located by following the extremum of D_pred - D_truth along the ray
//!   that dips through 0 (a secant on its value in phi, each value a few evaluations along
//!   one ray), not by bisection with line integrals;
//! * breaks where the end of the ray (the ROI circle, or the bisector) passes a kink of the
//!   integrand: a kink circle of either field, or a crossing of the two fields (on the ROI
//!   circle found by a sign scan along the circle; on the bisector, where both distances are
//!   equal, the crossing radii of the two profiles), and where two kink circles meet;
//! * on each ray, breaks at the centre field's kink radii, the other field's kink circles,
//!   the ray's nearest point to the other centre, and every crossing found by the line's
//!   sign scan ([`quad::line`]).

use super::field::{self, DepthField, RadialField};
use super::quad::{self, Budget, Lines, Q, ZERO};
use super::{pilot_scale, sort_dedup, Integrals, Method};
use std::f64::consts::PI;

/// Whether the polar method applies: one of the two centres lies well inside the ROI.
pub(super) fn polar_centre(p: &RadialField, t: &RadialField, roi: f64) -> Option<[f64; 2]> {
    let (np, nt) = (
        p.offset[0].hypot(p.offset[1]),
        t.offset[0].hypot(t.offset[1]),
    );
    let (c, n) = if np <= nt {
        (p.offset, np)
    } else {
        (t.offset, nt)
    };
    (n < 0.999 * roi).then_some(c)
}

/// Ray from the origin along unit `e` against the circle |x - d| = k: the r where it enters
/// and leaves (none when it misses).
fn ray_circle(d: [f64; 2], e: [f64; 2], k: f64) -> Option<(f64, f64)> {
    let de = d[0] * e[0] + d[1] * e[1];
    let disc = de * de - (d[0] * d[0] + d[1] * d[1]) + k * k;
    if disc <= 0.0 {
        return None;
    }
    let s = disc.sqrt();
    Some((de - s, de + s))
}

/// Intersections of the circles |x - p| = a and |x - q| = b.
pub(super) fn circle_circle(p: [f64; 2], a: f64, q: [f64; 2], b: f64) -> Vec<[f64; 2]> {
    let d = [q[0] - p[0], q[1] - p[1]];
    let n = d[0].hypot(d[1]);
    if n.is_nan() || n <= 0.0 || n >= a + b || n <= (a - b).abs() {
        return vec![];
    }
    let x = (n * n + a * a - b * b) / (2.0 * n);
    let h = (a * a - x * x).max(0.0).sqrt();
    let (ex, ey) = (d[0] / n, d[1] / n);
    let m = [p[0] + x * ex, p[1] + x * ey];
    vec![
        [m[0] - h * ey, m[1] + h * ex],
        [m[0] + h * ey, m[1] - h * ex],
    ]
}

/// One polar part: the centre field (its centre `c`, kink radii `kc`), the other field's
/// centre `o` and kink radii `ko`, and whether the disk is cut along the bisector.
struct Part<'a> {
    pred: &'a DepthField,
    truth: &'a DepthField,
    fp: &'a RadialField,
    ft: &'a RadialField,
    /// The previous ray's angle and its crossings (D_pred = D_truth), to start Newton from.
    prev_phi: f64,
    prev_roots: Vec<f64>,
    c: [f64; 2],
    kc: Vec<f64>,
    ko: Vec<f64>,
    d: [f64; 2],
    nd: f64,
    cut: bool,
    roi: f64,
    eps_line: f64,
    rb: Vec<f64>,
}

impl Part<'_> {
    #[inline]
    fn dir(phi: f64) -> [f64; 2] {
        [phi.cos(), phi.sin()]
    }

    /// Where the ray along `e` leaves the part: the ROI circle or, with the cut, the bisector.
    #[inline]
    fn rmax(&self, e: [f64; 2]) -> f64 {
        let (c, roi) = (self.c, self.roi);
        let ce = c[0] * e[0] + c[1] * e[1];
        let nc2 = c[0] * c[0] + c[1] * c[1];
        let mut rmax = -ce + (ce * ce - nc2 + roi * roi).max(0.0).sqrt();
        if self.cut && self.nd > 0.0 {
            let ed = (e[0] * self.d[0] + e[1] * self.d[1]) / self.nd;
            if ed > 0.0 {
                rmax = rmax.min(0.5 * self.nd / ed);
            }
        }
        rmax
    }

    #[inline]
    fn at(&self, e: [f64; 2], r: f64) -> (f64, f64) {
        let (u, w) = (self.c[0] + r * e[0], self.c[1] + r * e[1]);
        (self.pred.value(u, w), self.truth.value(u, w))
    }

    /// D_pred - D_truth along the ray, charged to the budget (`None`: stopped or NaN).
    fn gap(&mut self, e: [f64; 2], r: f64, budget: &mut Budget) -> Option<f64> {
        if !budget.take(1) {
            return None;
        }
        let (a, b) = self.at(e, r);
        if a.is_nan() || b.is_nan() {
            budget.nan = Some(if a.is_nan() { "pred" } else { "truth" });
            return None;
        }
        Some(a - b)
    }

    /// A crossing D_pred = D_truth on the ray along `e` near `r0` (the previous ray's), by
    /// Newton steps on the gap with its analytic slope; `None` when it does not settle
    /// inside (0, rmax) within 6 steps (the line's sign scan then finds it, if it is there).
    fn track(&mut self, e: [f64; 2], rmax: f64, r0: f64, budget: &mut Budget) -> Option<f64> {
        let mut r = r0;
        for _ in 0..6 {
            if !(r > 0.0 && r < rmax && budget.take(1)) {
                return None;
            }
            let (u, w) = (self.c[0] + r * e[0], self.c[1] + r * e[1]);
            let (a, da) = self.fp.value_and_slope(u, w, e);
            let (b, db) = self.ft.value_and_slope(u, w, e);
            let (g, dg) = (a - b, da - db);
            if !(g.is_finite() && dg.is_finite()) || dg == 0.0 {
                return None;
            }
            let step = g / dg;
            r -= step;
            if step.abs() <= 1e-13 * rmax {
                return (r > 0.0 && r < rmax).then_some(r);
            }
        }
        None
    }

    /// Local extremum of the gap along ray `phi` near `r0` (successive parabolas through
    /// three points, the spacing shrinking to the step): (r*, gap(r*)).
    fn extremum(&mut self, phi: f64, r0: f64, h0: f64, budget: &mut Budget) -> Option<(f64, f64)> {
        let e = Self::dir(phi);
        let rmax = self.rmax(e);
        let (mut r, mut h) = (r0.clamp(0.0, rmax), h0);
        let mut gr = self.gap(e, r, budget)?;
        for _ in 0..12 {
            let (ra, rb) = ((r - h).max(0.0), (r + h).min(rmax));
            if rb <= ra {
                break;
            }
            let ga = self.gap(e, ra, budget)?;
            let gb = self.gap(e, rb, budget)?;
            // Parabola through (ra, ga), (r, gr), (rb, gb).
            let (d1, d2) = (
                (gr - ga) / (r - ra).max(f64::MIN_POSITIVE),
                (gb - gr) / (rb - r).max(f64::MIN_POSITIVE),
            );
            let curv = (d2 - d1) / (rb - ra);
            // The vertex of the parabola: g' = d1 + curv (2 x - ra - r) = 0.
            let mut step = if curv != 0.0 {
                (0.5 * (ra + r) - d1 / (2.0 * curv)) - r
            } else {
                0.0
            };
            step = step.clamp(-2.0 * h, 2.0 * h);
            let rn = (r + step).clamp(0.0, rmax);
            let gn = self.gap(e, rn, budget)?;
            // Keep the more extreme point (towards the side the curvature points to).
            let better = if curv > 0.0 { gn <= gr } else { gn >= gr };
            if better {
                r = rn;
                gr = gn;
            }
            let moved = step.abs();
            h = (0.5 * h).max(0.5 * moved).min(h);
            if h <= 1e-9 * rmax {
                break;
            }
        }
        Some((r, gr))
    }

    /// The extrema of the gap along ray `phi`: (r, value) from a 48-point sample, refined.
    fn extrema(&mut self, phi: f64, budget: &mut Budget) -> Option<Vec<(f64, f64)>> {
        let e = Self::dir(phi);
        let rmax = self.rmax(e);
        let n = 48;
        let mut g = [0.0; 49];
        for (i, gi) in g.iter_mut().enumerate() {
            *gi = self.gap(e, rmax * i as f64 / n as f64, budget)?;
        }
        let mut out = Vec::new();
        for i in 1..n {
            let (a, b, c) = (g[i - 1], g[i], g[i + 1]);
            if (b >= a && b >= c) || (b <= a && b <= c) {
                let h = rmax / n as f64;
                out.push(self.extremum(phi, rmax * i as f64 / n as f64, h, budget)?);
            }
        }
        Some(out)
    }
}

impl Lines for Part<'_> {
    fn line(&mut self, phi: f64, budget: &mut Budget) -> Option<(Q, Q, usize)> {
        let e = Self::dir(phi);
        let rmax = self.rmax(e);
        let mut rb = std::mem::take(&mut self.rb);
        rb.clear();
        rb.push(0.0);
        rb.push(rmax);
        rb.extend(self.kc.iter().copied().filter(|&k| k < rmax));
        let mut hits = 0usize;
        for &k in &self.ko {
            if let Some((r0, r1)) = ray_circle(self.d, e, k) {
                for r in [r0, r1] {
                    if r > 0.0 && r < rmax {
                        rb.push(r);
                        hits += 1;
                    }
                }
            }
        }
        // The ray's nearest point to the other centre, where |x - o| bends (only sharply when
        // the ray passes close: at a distance h the bend's width is h).
        let near = self.d[0] * e[0] + self.d[1] * e[1];
        let h = (self.d[0] * e[1] - self.d[1] * e[0]).abs();
        if near > 0.0 && near < rmax && h < 0.25 * rmax {
            rb.push(near);
        }
        // The previous ray's crossings, followed by Newton, become breaks up front (so the
        // line does not spend a first pass on a piece with a kink, then split it).
        let mut tracked = 0usize;
        if (phi - self.prev_phi).abs() < 0.25 {
            let prev = std::mem::take(&mut self.prev_roots);
            let nstruct = rb.len();
            for &r0 in &prev {
                if let Some(r) = self.track(e, rmax, r0, budget) {
                    // A crossing on a structural break (where one field's rim meets the
                    // other's zero) is that break already: counting it would make the
                    // signature depend on whether the previous ray was near.
                    let gap = 1e-9 * rmax;
                    if rb.iter().all(|&x| (x - r).abs() > gap) {
                        rb.push(r);
                        tracked += 1;
                    }
                }
            }
            debug_assert!(rb.len() == nstruct + tracked);
            self.prev_roots = prev;
        }
        if budget.stopped() {
            self.rb = rb;
            return None;
        }
        let ntracked_start = rb.len() - tracked;
        self.prev_roots.clear();
        self.prev_roots.extend_from_slice(&rb[ntracked_start..]);
        sort_dedup(&mut rb, 1e-14 * self.roi);
        let (pred, truth, c) = (self.pred, self.truth, self.c);
        let mut f = |r: f64| {
            let (u, w) = (c[0] + r * e[0], c[1] + r * e[1]);
            (pred.value(u, w), truth.value(u, w))
        };
        // One ray may refine with at most 1/256 of the limit (its first pass may take more).
        budget.soft = budget.used.saturating_add(budget.max / 256);
        let res = quad::line_qp(
            &mut f,
            &|r| r,
            &rb,
            self.eps_line,
            0.0,
            1e-13 * self.roi,
            budget,
        );
        budget.soft = usize::MAX;
        self.rb = rb;
        if !res.complete {
            return None;
        }
        self.prev_roots
            .extend_from_slice(&res.gap_roots[..res.n_gap]);
        self.prev_phi = phi;
        Some((res.value, res.err, res.roots + hits + tracked))
    }

    /// A crossing curve tangent to the rays between `lo` and `hi`: an extremum of the gap
    /// along the ray whose value changes sign between the two rays; its zero in phi.
    fn locate(&mut self, lo: f64, hi: f64, budget: &mut Budget) -> Option<f64> {
        let xa = self.extrema(lo, budget)?;
        let xb = self.extrema(hi, budget)?;
        let rscale = self.roi;
        // Pair the extrema by radius; the one whose value changes sign is followed.
        let mut best: Option<(f64, f64, f64)> = None;
        for &(ra, ga) in &xa {
            if let Some(&(rb_, gb)) = xb
                .iter()
                .min_by(|p, q| (p.0 - ra).abs().total_cmp(&(q.0 - ra).abs()))
            {
                if (rb_ - ra).abs() < 0.2 * rscale
                    && ga != 0.0
                    && gb != 0.0
                    && (ga < 0.0) != (gb < 0.0)
                {
                    let d = (rb_ - ra).abs();
                    if best.is_none_or(|b| d < (b.1 - b.0).abs()) {
                        best = Some((ra, rb_, ga));
                    }
                }
            }
        }
        let (ra, rbb, _) = best?;
        // Illinois on m(phi) = the extremum's value, the extremum followed from the nearer side.
        let h0 = rscale / 256.0;
        let (mut x0, mut x1) = (lo, hi);
        let (_, mut f0) = self.extremum(lo, ra, h0, budget)?;
        let (mut r1, mut f1) = self.extremum(hi, rbb, h0, budget)?;
        if (f0 < 0.0) == (f1 < 0.0) {
            return None;
        }
        let mut r0 = ra;
        for it in 0..60 {
            if (x1 - x0).abs() <= 1e-12 * (hi - lo).abs().max(1e-300) + 1e-15 {
                break;
            }
            let mut x = x1 - f1 * (x1 - x0) / (f1 - f0);
            let (a, b) = if x0 < x1 { (x0, x1) } else { (x1, x0) };
            if !(x > a && x < b) || it % 6 == 5 {
                x = 0.5 * (x0 + x1);
            }
            let t = (x - x0) / (x1 - x0);
            let guess = r0 + t * (r1 - r0);
            let (rx, fx) =
                self.extremum(x, guess, h0 * (x1 - x0).abs().clamp(1e-6, 1.0), budget)?;
            if fx == 0.0 {
                return Some(x);
            }
            if (fx < 0.0) != (f1 < 0.0) {
                x0 = x1;
                f0 = f1;
                r0 = r1;
            } else {
                f0 *= 0.5;
            }
            x1 = x;
            f1 = fx;
            r1 = rx;
        }
        Some(0.5 * (x0 + x1))
    }
}

/// Angle of the point `x` about `c`, wrapped into [phi0 - pi, phi0 + pi].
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

/// Points on the ROI circle where the two fields cross (a sign scan of D_pred - D_truth over
/// 256 angles, refined by Illinois; a crossing pair closer than the scan is left to the
/// adaptive refinement).
fn rim_crossings(
    pred: &DepthField,
    truth: &DepthField,
    roi: f64,
    budget: &mut Budget,
) -> Vec<[f64; 2]> {
    let n = 256;
    if !budget.take(n + 1) {
        return vec![];
    }
    let pt = |th: f64| [roi * th.cos(), roi * th.sin()];
    let g = |th: f64| {
        let x = pt(th);
        pred.value(x[0], x[1]) - truth.value(x[0], x[1])
    };
    let mut out = Vec::new();
    let mut t0 = 0.0;
    let mut g0 = g(0.0);
    for i in 1..=n {
        let t1 = 2.0 * PI * i as f64 / n as f64;
        let g1 = g(t1);
        if g0 != 0.0 && g1 != 0.0 && (g0 < 0.0) != (g1 < 0.0) {
            let (mut a, mut b) = ((t0, g0), (t1, g1));
            for it in 0..60 {
                if (b.0 - a.0).abs() <= 1e-14 {
                    break;
                }
                if !budget.take(1) {
                    return out;
                }
                let x = quad::secant_step(a, b, it % 8 == 7);
                let fx = g(x);
                if fx == 0.0 {
                    a.0 = x;
                    b.0 = x;
                    break;
                }
                quad::illinois_update(&mut a, &mut b, x, fx);
            }
            out.push(pt(0.5 * (a.0 + b.0)));
        }
        t0 = t1;
        g0 = g1;
    }
    out
}

/// Whether the boundary events are mapped as singular ends: J is piecewise smooth there, but
/// a tangency of the crossing curve just beyond the end of the rays (or the pole of the
/// bisector's rmax(phi) just past a cut end) makes it nearly singular, and the t^2 map moves
/// such a near singularity from a distance delta to sqrt(delta) (relative to the piece).
const SING: bool = true;

/// The outer breaks of one part, with their singular flags.
#[allow(clippy::too_many_arguments)]
fn part_breaks(
    cf: &RadialField,
    of: &RadialField,
    kc: &[f64],
    ko: &[f64],
    cut: bool,
    roi: f64,
    rim: &[[f64; 2]],
) -> Vec<(f64, bool)> {
    let c = cf.offset;
    let o = of.offset;
    let d = [o[0] - c[0], o[1] - c[1]];
    let nd = d[0].hypot(d[1]);
    let phi0 = if nd > 0.0 { d[1].atan2(d[0]) } else { 0.0 };
    let mut out = vec![(phi0 - PI, false), (phi0 + PI, false)];
    let m = [0.5 * (c[0] + o[0]), 0.5 * (c[1] + o[1])];
    // In the part: inside the ROI and, with the cut, on c's side of the bisector.
    let inside = |x: [f64; 2]| {
        x[0].hypot(x[1]) <= roi * (1.0 + 1e-12)
            && (!cut || (x[0] - m[0]) * d[0] + (x[1] - m[1]) * d[1] <= 1e-12 * roi * nd)
    };
    let push = |x: [f64; 2], sing: bool, out: &mut Vec<(f64, bool)>| {
        if inside(x) && (x[0] - c[0]).hypot(x[1] - c[1]) > 1e-12 * roi {
            out.push((angle_about(c, x, phi0), sing));
        }
    };
    if nd > 1e-12 * roi {
        out.push((phi0, false));
        // Rays tangent to the other field's kink circles: singular where the tangent point is in.
        for &k in ko {
            if k < nd {
                let a = (k / nd).asin();
                let l = (nd * nd - k * k).sqrt();
                for s in [-1.0, 1.0] {
                    let phi = phi0 + s * a;
                    let x = [c[0] + l * phi.cos(), c[1] + l * phi.sin()];
                    if inside(x) {
                        out.push((phi, true));
                    } else {
                        out.push((phi, false));
                    }
                }
            }
        }
        // Two kink circles meeting.
        for &a in kc {
            for &b in ko {
                for x in circle_circle(c, a, o, b) {
                    push(x, SING, &mut out);
                }
            }
        }
        if cut {
            let dh = [d[0] / nd, d[1] / nd];
            let th = [-dh[1], dh[0]];
            // Along the bisector x = m + s th: the ROI circle, and where both distances equal a
            // kink radius of either field or a crossing radius of the two profiles.
            let mt = m[0] * th[0] + m[1] * th[1];
            let disc = mt * mt - (m[0] * m[0] + m[1] * m[1]) + roi * roi;
            if disc > 0.0 {
                for sgn in [-1.0, 1.0] {
                    let sv = -mt + sgn * disc.sqrt();
                    out.push((
                        angle_about(c, [m[0] + sv * th[0], m[1] + sv * th[1]], phi0),
                        SING,
                    ));
                }
            }
            let mut radii: Vec<f64> = kc.iter().chain(ko.iter()).copied().collect();
            radii.extend(field::crossing_radii(cf, of, roi + c[0].hypot(c[1]) + nd));
            for rho in radii {
                let h2 = rho * rho - 0.25 * nd * nd;
                if h2 > 0.0 {
                    let h = h2.sqrt();
                    for s in [-1.0, 1.0] {
                        push([m[0] + s * h * th[0], m[1] + s * h * th[1]], SING, &mut out);
                    }
                }
            }
        }
    }
    // The ROI circle: where it meets either field's kink circles, and the fields' crossings on it.
    for &k in kc {
        for x in circle_circle([0.0, 0.0], roi, c, k) {
            push(x, SING, &mut out);
        }
    }
    for &k in ko {
        for x in circle_circle([0.0, 0.0], roi, o, k) {
            push(x, SING, &mut out);
        }
    }
    for &x in rim {
        push(x, SING, &mut out);
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Merge breaks closer than 1e-14 (keeping a singular flag).
    let mut merged: Vec<(f64, bool)> = Vec::with_capacity(out.len());
    for (x, s) in out {
        match merged.last_mut() {
            Some(last) if (x - last.0).abs() <= 1e-14 => last.1 |= s,
            _ => merged.push((x, s)),
        }
    }
    merged.retain(|b| b.0 >= phi0 - PI && b.0 <= phi0 + PI);
    merged
}

/// Both fields radial, at least one centre inside the ROI ([`Method::Polar`]; see the module
/// docs).
pub(super) fn polar(
    pred: &DepthField,
    truth: &DepthField,
    p: &RadialField,
    t: &RadialField,
    roi: f64,
    tol: f64,
    budget: &mut Budget,
) -> Option<Integrals> {
    polar_centre(p, t, roi)?;
    let inside = |f: &RadialField| f.offset[0].hypot(f.offset[1]) < 0.999 * roi;
    let d = [t.offset[0] - p.offset[0], t.offset[1] - p.offset[1]];
    let nd = d[0].hypot(d[1]);
    let scale = pilot_scale(pred, truth, roi, budget).max(1e-12 * PI * roi * roi);
    let kinks = |f: &RadialField| f.profile.kinks(roi + f.offset[0].hypot(f.offset[1]) + nd);
    let (kp, kt) = (kinks(p), kinks(t));
    type P<'a> = (&'a RadialField, &'a [f64], &'a RadialField, &'a [f64], bool);
    let parts: Vec<P> = if inside(p) && inside(t) && nd > 1e-9 * roi {
        vec![(p, &kp, t, &kt, true), (t, &kt, p, &kp, true)]
    } else if inside(p) && (!inside(t) || nd <= 1e-9 * roi) {
        vec![(p, &kp, t, &kt, false)]
    } else {
        vec![(t, &kt, p, &kp, false)]
    };
    let rim = if nd > 1e-12 * roi {
        rim_crossings(pred, truth, roi, budget)
    } else {
        vec![]
    };
    let n = parts.len() as f64;
    // Each part meets tol / n of the volume scale (the pilot's, or its own when larger).
    // The rays' errors, integrated over the 2 pi of angle, take at most a quarter of it (their
    // estimates are QUADPACK's, and part of every outer piece's estimate, so `converged`
    // still checks the sum).
    let eps_line = 0.25 * tol * scale / (2.0 * PI * n);
    let mut value = ZERO;
    let mut err = ZERO;
    let (mut pieces, mut lines, mut converged, mut complete) = (0, 0, true, true);
    for (cf, kc, of, ko, cut) in parts {
        let mut kc = kc.to_vec();
        if nd <= 1e-12 * roi {
            // A common centre: the fields cross on circles, found once in r.
            kc.extend(field::crossing_radii(
                cf,
                of,
                roi + cf.offset[0].hypot(cf.offset[1]),
            ));
            kc.sort_by(|a, b| a.total_cmp(b));
        }
        let breaks = part_breaks(cf, of, &kc, ko, cut, roi, &rim);
        let c = cf.offset;
        let dd = [of.offset[0] - c[0], of.offset[1] - c[1]];
        let mut part = Part {
            pred,
            truth,
            fp: p,
            ft: t,
            prev_phi: f64::NAN,
            prev_roots: Vec::new(),
            c,
            kc,
            ko: ko.to_vec(),
            d: dd,
            nd: dd[0].hypot(dd[1]),
            cut,
            roi,
            eps_line,
            rb: Vec::new(),
        };
        let (res, l) = quad::outer_mapped(
            &mut part,
            &breaks,
            tol / n,
            0.45 * tol * scale / n, // scale <= V_pred + V_truth <= 2 max: the sum stays below tol max
            1e-13,
            quad::Rule::K15,
            budget,
        );
        for i in 0..5 {
            value[i] += res.value[i];
            err[i] += res.err[i];
        }
        pieces += res.pieces;
        lines += l;
        converged &= res.converged;
        complete &= res.complete;
        if !complete {
            break;
        }
    }
    // The parts' targets used the pilot's scale: check the whole against the actual volumes.
    let target = tol * value[0].max(value[1]);
    converged &= err.iter().all(|e| *e <= target);
    Some(Integrals {
        value,
        err,
        nodes: budget.used,
        pieces,
        lines,
        converged,
        method: Method::Polar,
        complete,
    })
}
