//! Volumetric metrics on the laser incident plane (spec section 7).
//!
//! Two depth fields D_pred, D_truth (mm) on the laser plane's (u, w) coordinates
//! ([`LaserPlane`]) are compared over the ROI disk of radius R centred on the beam axis
//! (u, w) = (0, 0). With D+ = max(D, 0) applied to both fields (negative depths, a rim
//! above the pre-ablation plane or a network extrapolating below 0, remove no material):
//!
//! ```text
//! V_pred = int D_pred+        V_truth = int D_truth+        V_ovl = int min(D_pred+, D_truth+)
//! undercut = int (D_truth+ - D_pred+)+ / V_truth           overcut = int (D_pred+ - D_truth+)+ / V_truth
//! dice (the paper's "3D-cavity-IoU") = 2 V_ovl / (V_pred + V_truth)
//! jaccard = V_ovl / (V_pred + V_truth - V_ovl)
//! ```
//!
//! Quadrature ([`quad`]): adaptive Gauss-Kronrod (G7/K15, or G3/K7 where structural
//! breakpoints already cut a range into more than 8 pieces) with the kinks of the
//! integrands (where a field crosses 0 or the two fields cross) found by root refinement
//! along each line and used as breakpoints, so smooth pieces converge fast.
//!
//! * Two radial fields centred on the beam axis: the integrals are 2 pi int q(r) r dr over
//!   [0, R], a 1-D problem whose crossing radii are split exactly ([`Method::Radial`]).
//! * Anything else: iterated Cartesian integral, outer over w = R sin(phi) (the substitution
//!   removes the square-root ends of the chords), inner over u on the chord, with
//!   breakpoints at each field's structural kinks (grid lines, the rims and zero-crossing
//!   circles and centre of radial fields) and at the crossings found along each line
//!   ([`Method::Cartesian`]). Where the number of crossings on a line changes between two
//!   outer nodes (a crossing curve tangent to the lines), the outer piece is split there
//!   (for radial fields; see [`quad::outer`]), because both rules of a pair can miss that
//!   (w - w0)^(3/2) singularity alike. Two radial fields with the same centre cross on
//!   circles, found once in r and used as structural breakpoints.
//!
//! The tolerance is relative to max(V_pred, V_truth) and applies to all five integrals.

pub mod field;
mod lean;
pub mod plane;
mod polar;
pub mod quad;

pub use field::{rasterize, DepthField, GridField, Profile, RadialField};
pub use plane::{check_rows, depth_of_cut, LaserPlane};

use crate::error::{check_finite, CoreError, Result};
use quad::{Budget, Q, ZERO};
use std::f64::consts::PI;

/// Quadrature settings, validated by [`VolumeSettings::validate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VolumeSettings {
    /// Requested error of every integral relative to max(V_pred, V_truth); in [1e-14, 0.1].
    pub tol: f64,
    /// Work limit in field-pair evaluations; hitting it ends the run with `converged = false`.
    pub max_nodes: usize,
    /// Which quadrature: `None` picks (radial for two fields centred on the beam axis, the
    /// lean polar rule, or where it does not apply the adaptive polar one, for two radial
    /// fields one of whose centres lies inside the ROI, cartesian otherwise);
    /// `Some(Method::Cartesian)` forces the 2-D Cartesian path and `Some(Method::Polar)` the
    /// adaptive polar path where it applies (for tests and comparisons).
    pub method: Option<Method>,
}

impl Default for VolumeSettings {
    fn default() -> Self {
        VolumeSettings {
            tol: 1e-10,
            max_nodes: 20_000_000,
            method: None,
        }
    }
}

impl VolumeSettings {
    pub fn validate(&self) -> Result<()> {
        if !(self.tol.is_finite() && (1e-14..=0.1).contains(&self.tol)) {
            return Err(CoreError::arg(
                "tol",
                format!("must lie in [1e-14, 0.1], got {}", self.tol),
            ));
        }
        if self.max_nodes < 1000 {
            return Err(CoreError::arg(
                "max_nodes",
                format!("must be at least 1000, got {}", self.max_nodes),
            ));
        }
        Ok(())
    }
}

/// Which quadrature ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// 1-D in r (both fields radial about the beam axis).
    Radial,
    /// Iterated 2-D over the disk.
    Cartesian,
    /// Two radial fields: outer over the angle about one field's centre (inside the ROI),
    /// inner along each ray, with the other field's kink circles and every crossing split out.
    Polar,
    /// The lean polar rule (polar4, `lean.rs`): one 2-D integral, T = int (X+ - Y+)+, with the
    /// centre field's ray antiderivative tabulated and the crossing curve found in two-centre
    /// coordinates; the volumes are 1-D integrals. Chosen where it applies (both profiles
    /// non-increasing where positive), else [`Method::Polar`].
    LeanPolar,
}

impl Method {
    pub fn name(&self) -> &'static str {
        match self {
            Method::Radial => "radial",
            Method::Cartesian => "cartesian",
            Method::Polar => "polar",
            Method::LeanPolar => "lean_polar",
        }
    }
}

/// The metrics of one comparison, volumes in mm^3, ratios as fractions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VolumeMetrics {
    pub v_pred: f64,
    pub v_truth: f64,
    pub v_overlap: f64,
    /// int (D_truth+ - D_pred+)+, mm^3.
    pub v_under: f64,
    /// int (D_pred+ - D_truth+)+, mm^3.
    pub v_over: f64,
    pub undercut: f64,
    pub overcut: f64,
    pub dice: f64,
    pub jaccard: f64,
    pub roi_radius: f64,
    /// Summed error estimate of the five integrals (their max), mm^3.
    pub error_estimate: f64,
    /// Points where both fields were evaluated.
    pub nodes: usize,
    /// Accepted 1-D pieces (of the outer integral for [`Method::Cartesian`]).
    pub pieces: usize,
    /// Inner line integrals computed ([`Method::Cartesian`]; 0 for [`Method::Radial`]).
    pub lines: usize,
    pub tol: f64,
    pub converged: bool,
    pub method: Method,
}

/// Raw integrals of the five quantities with their error estimates.
#[derive(Debug, Clone, Copy)]
pub struct Integrals {
    pub value: Q,
    pub err: Q,
    pub nodes: usize,
    pub pieces: usize,
    pub lines: usize,
    pub converged: bool,
    pub method: Method,
    /// A first pass covered the whole ROI (false: the work limit stopped it; no estimate).
    pub complete: bool,
}

impl Integrals {
    /// No estimate: the work limit (or a NaN) stopped the first pass.
    fn stopped(method: Method, nodes: usize) -> Self {
        Integrals {
            value: ZERO,
            err: ZERO,
            nodes,
            pieces: 0,
            lines: 0,
            converged: false,
            method,
            complete: false,
        }
    }
}

fn check_roi(roi_radius: f64) -> Result<()> {
    check_finite("roi_radius", &[roi_radius])?;
    if roi_radius <= 0.0 {
        return Err(CoreError::arg(
            "roi_radius",
            format!("must be > 0 mm, got {roi_radius}"),
        ));
    }
    Ok(())
}

/// The five integrals over the ROI disk of radius `roi_radius` (see the module docs).
pub fn integrate(
    pred: &DepthField,
    truth: &DepthField,
    roi_radius: f64,
    settings: &VolumeSettings,
) -> Result<Integrals> {
    check_roi(roi_radius)?;
    settings.validate()?;
    let mut budget = Budget::new(settings.max_nodes);
    let forced = settings.method == Some(Method::Cartesian);
    // `Some(Method::Polar)` forces the adaptive polar path of [`polar`] (skipping the lean rule).
    let adaptive_polar = settings.method == Some(Method::Polar);
    let r = match (pred, truth) {
        (DepthField::Radial(p), DepthField::Radial(t))
            if !forced && p.offset == [0.0, 0.0] && t.offset == [0.0, 0.0] =>
        {
            radial(p, t, roi_radius, settings.tol, &mut budget)
        }
        (DepthField::Radial(p), DepthField::Radial(t))
            if !forced && polar::polar_centre(p, t, roi_radius).is_some() =>
        {
            let lean = if adaptive_polar {
                None
            } else {
                lean::lean(p, t, roi_radius, settings.tol, &mut budget)
            };
            match lean {
                Some(r) => r,
                // The work limit (or a NaN) stopped the lean rule's first pass.
                None if budget.stopped() => Integrals::stopped(Method::LeanPolar, budget.used),
                // It does not apply: the adaptive polar path.
                None => polar::polar(pred, truth, p, t, roi_radius, settings.tol, &mut budget)
                    .unwrap_or_else(|| {
                        cartesian(pred, truth, roi_radius, settings.tol, &mut budget)
                    }),
            }
        }
        _ => cartesian(pred, truth, roi_radius, settings.tol, &mut budget),
    };
    if let Some(which) = budget.nan {
        return Err(CoreError::arg(
            which,
            "depth field evaluated to NaN inside the ROI (a depth model or grid that cannot be evaluated in float64)",
        ));
    }
    if !r.complete {
        return Err(CoreError::arg(
            "max_nodes",
            format!(
                "the work limit of {} field evaluations ran out during the first pass over the ROI \
                 (before every piece between the fields' kinks, grid lines and rims was integrated once, \
                 so there is no estimate): raise max_nodes, or coarsen the grid",
                settings.max_nodes,
            ),
        ));
    }
    debug_assert!(budget.used <= settings.max_nodes);
    Ok(r)
}

/// Volumetric metrics of `pred` against `truth` over the ROI disk (spec section 7).
///
/// Errors: `roi_radius` not finite or <= 0, bad settings, a `truth` field with no positive
/// depth inside the ROI (V_truth = 0: undercut and overcut undefined), or a non-finite
/// result (`Numerical`).
pub fn volume_metrics(
    pred: &DepthField,
    truth: &DepthField,
    roi_radius: f64,
    settings: &VolumeSettings,
) -> Result<VolumeMetrics> {
    let r = integrate(pred, truth, roi_radius, settings)?;
    let [vp, vt, vo, vu, vv] = r.value;
    if vt <= 0.0 {
        return Err(CoreError::arg(
            "truth",
            format!("depth field has no positive depth inside the ROI of radius {roi_radius} mm (V_truth = {vt}): undercut, overcut and the overlap ratios are undefined"),
        ));
    }
    let m = VolumeMetrics {
        v_pred: vp,
        v_truth: vt,
        v_overlap: vo,
        v_under: vu,
        v_over: vv,
        undercut: vu / vt,
        overcut: vv / vt,
        dice: 2.0 * vo / (vp + vt),
        jaccard: vo / (vp + vt - vo),
        roi_radius,
        error_estimate: r.err.iter().fold(0.0_f64, |a, b| a.max(*b)),
        nodes: r.nodes,
        pieces: r.pieces,
        lines: r.lines,
        tol: settings.tol,
        converged: r.converged,
        method: r.method,
    };
    let all = [
        m.v_pred,
        m.v_overlap,
        m.v_under,
        m.v_over,
        m.undercut,
        m.overcut,
        m.dice,
        m.jaccard,
        m.error_estimate,
    ];
    if all.iter().any(|v| !v.is_finite()) {
        return Err(CoreError::Numerical(format!(
            "volume metrics are not finite: {m:?}"
        )));
    }
    Ok(m)
}

/// Both fields radial about the beam axis.
fn radial(p: &RadialField, t: &RadialField, roi: f64, tol: f64, budget: &mut Budget) -> Integrals {
    let mut breaks = vec![0.0, roi];
    for prof in [&p.profile, &t.profile] {
        // Closed-form rims are known; a network's crossings are found by the sign scan.
        if !matches!(prof, Profile::Net(_)) {
            breaks.extend(prof.kinks(roi));
        }
    }
    sort_dedup(&mut breaks, 1e-14 * roi);
    let (sp, st) = (p.scale, t.scale);
    let mut f = |r: f64| (sp * p.profile.value(r), st * t.profile.value(r));
    let weight = |r: f64| 2.0 * PI * r;
    let res = quad::line(&mut f, &weight, &breaks, 0.0, tol, 1e-13 * roi, budget);
    Integrals {
        value: res.value,
        err: res.err,
        nodes: budget.used,
        pieces: res.pieces,
        lines: 0,
        converged: res.converged,
        method: Method::Radial,
        complete: res.complete,
    }
}

pub(crate) fn sort_dedup(v: &mut Vec<f64>, gap: f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    v.dedup_by(|b, a| (*b - *a).abs() <= gap);
}

/// An equal-area sample of max(D_pred+, D_truth+) times the ROI area: a volume scale
/// between about max(V_pred, V_truth) and their sum, used to set the inner tolerance.
pub(crate) fn pilot_scale(
    pred: &DepthField,
    truth: &DepthField,
    roi: f64,
    budget: &mut Budget,
) -> f64 {
    let (nr, na) = (16, 32);
    // The smallest max_nodes (1000) always covers the pilot.
    let _ = budget.take(nr * na);
    let mut s = 0.0;
    for i in 0..nr {
        let r = roi * ((i as f64 + 0.5) / nr as f64).sqrt();
        for j in 0..na {
            let a = 2.0 * PI * (j as f64 + 0.5 * (i % 2) as f64) / na as f64;
            let (u, w) = (r * a.cos(), r * a.sin());
            s += pred.value(u, w).max(truth.value(u, w)).max(0.0);
        }
    }
    PI * roi * roi * s / (nr * na) as f64
}

fn cartesian(
    pred: &DepthField,
    truth: &DepthField,
    roi: f64,
    tol: f64,
    budget: &mut Budget,
) -> Integrals {
    let mut pp = pred.prepare(roi);
    let mut pt = truth.prepare(roi);
    if let (DepthField::Radial(a), DepthField::Radial(b)) = (pred, truth) {
        if a.offset == b.offset {
            let o = a.offset[0].hypot(a.offset[1]);
            let rc = field::crossing_radii(a, b, roi + o);
            pp.kinks.extend_from_slice(&rc);
            pt.kinks.extend_from_slice(&rc);
        }
    }
    // Floor: a pair too small for the pilot to see is integrated to 1e-12 mm mean depth.
    let scale = pilot_scale(pred, truth, roi, budget).max(1e-12 * PI * roi * roi);
    // Inner lines: their errors, integrated over w in [-R, R], stay at 5 % of the target.
    let eps_line = 0.05 * tol * scale / (2.0 * roi);
    let mut wb = vec![-roi, roi];
    pp.outer_breaks(-roi, roi, &mut wb);
    pt.outer_breaks(-roi, roi, &mut wb);
    let mut phib: Vec<f64> = wb
        .iter()
        .map(|w| (w / roi).clamp(-1.0, 1.0).asin())
        .collect();
    sort_dedup(&mut phib, 1e-14);
    let mut ub: Vec<f64> = Vec::new();
    let mut inner_pieces = 0usize;
    let mut g = |phi: f64, budget: &mut Budget| -> Option<(Q, Q, usize)> {
        let w = roi * phi.sin();
        let c = roi * phi.cos();
        if c <= 0.0 {
            return Some((ZERO, ZERO, 0));
        }
        ub.clear();
        ub.push(-c);
        ub.push(c);
        pp.inner_breaks(w, -c, c, &mut ub);
        pt.inner_breaks(w, -c, c, &mut ub);
        sort_dedup(&mut ub, 1e-14 * roi);
        let mut f = |u: f64| (pred.value(u, w), truth.value(u, w));
        // One line may refine with at most 1/256 of the limit (its first pass may take more).
        budget.soft = budget.used.saturating_add(budget.max / 256);
        let r = quad::line(&mut f, &|_| 1.0, &ub, eps_line, 0.0, 1e-13 * roi, budget);
        budget.soft = usize::MAX;
        if !r.complete {
            return None;
        }
        inner_pieces += r.pieces;
        let mut v = r.value;
        let mut e = r.err;
        for i in 0..5 {
            v[i] *= c;
            e[i] *= c;
        }
        Some((v, e, r.roots))
    };
    let topology = !matches!(pred, DepthField::Grid(_)) && !matches!(truth, DepthField::Grid(_));
    let (res, lines) = quad::outer(&mut g, &phib, tol, 0.0, 1e-13, topology, budget);
    Integrals {
        value: res.value,
        err: res.err,
        nodes: budget.used,
        pieces: res.pieces,
        lines,
        converged: res.converged,
        method: Method::Cartesian,
        complete: res.complete,
    }
}

/// Evaluates a field at plane points (raw, unclamped), mm.
pub fn evaluate(field: &DepthField, uw: &[[f64; 2]]) -> Vec<f64> {
    uw.iter().map(|p| field.value(p[0], p[1])).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cone(h: f64, a: f64, o: [f64; 2]) -> DepthField {
        DepthField::Radial(RadialField::new(Profile::cone(h, a).unwrap(), o, 1.0).unwrap())
    }

    #[test]
    fn concentric_cones_closed_form() {
        // Cone (h, a) inside the ROI: V = pi a^2 h / 3.
        let (p, t) = (cone(0.5, 0.6, [0.0; 2]), cone(0.3, 0.9, [0.0; 2]));
        let m = volume_metrics(&p, &t, 1.0, &VolumeSettings::default()).unwrap();
        let vp = PI * 0.36 * 0.5 / 3.0;
        let vt = PI * 0.81 * 0.3 / 3.0;
        assert!((m.v_pred - vp).abs() < 1e-12 * vp, "{m:?}");
        assert!((m.v_truth - vt).abs() < 1e-12 * vt, "{m:?}");
        assert!(m.converged && m.method == Method::Radial);
    }

    #[test]
    fn offset_cone_volume_in_2d() {
        let p = cone(0.5, 0.3, [0.4, -0.2]);
        let t = cone(0.4, 0.3, [-0.4, 0.3]);
        let s = VolumeSettings {
            tol: 1e-10,
            ..Default::default()
        };
        for (method, expect) in [
            (Some(Method::Cartesian), Method::Cartesian),
            (None, Method::LeanPolar),
            (Some(Method::Polar), Method::Polar),
        ] {
            let m = volume_metrics(&p, &t, 1.0, &VolumeSettings { method, ..s }).unwrap();
            let vp = PI * 0.09 * 0.5 / 3.0;
            assert!((m.v_pred - vp).abs() < 1e-9 * vp, "{m:?}");
            assert_eq!(m.v_overlap, 0.0);
            assert!(m.converged && m.method == expect, "{m:?}");
        }
    }

    #[test]
    fn rejects_bad_roi_and_zero_truth() {
        let c = cone(0.5, 0.3, [0.0; 2]);
        let s = VolumeSettings::default();
        for r in [0.0, -1.0, f64::NAN] {
            let e = volume_metrics(&c, &c, r, &s);
            assert!(
                matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "roi_radius")
            );
        }
        let far = cone(0.5, 0.3, [5.0, 0.0]);
        let e = volume_metrics(&c, &far, 1.0, &s);
        assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "truth"));
    }
}
