//! Depth fields on the laser incident plane: D(u, w) in mm at plane coordinates (u, w) in mm.
//!
//! A field's raw value may be negative (a recast rim above the pre-ablation plane, or a
//! network extrapolating below 0); the metrics use D+ = max(D, 0) for both fields of a
//! comparison. Each field also reports where its own kinks lie, so that the quadrature
//! can put breakpoints there: circles around a radial field's centre (its profile's
//! kinks and zero crossings, and the tip at the centre) and the lines of a grid.

use crate::depth::DepthNet;
use crate::error::{check_finite, CoreError, Result};

/// Radial profile d = f(r), r >= 0 the distance to the field's centre (mm).
#[derive(Debug, Clone, PartialEq)]
pub enum Profile {
    /// The depth network of a fitted model.
    Net(DepthNet),
    /// `depth * (1 - r / radius)` for r < radius, 0 beyond.
    Cone { depth: f64, radius: f64 },
    /// `depth * (1 - (r / radius)^2)` for r < radius, 0 beyond.
    Paraboloid { depth: f64, radius: f64 },
}

impl Profile {
    pub fn cone(depth: f64, radius: f64) -> Result<Self> {
        check_shape("depth", depth, "radius", radius)?;
        Ok(Profile::Cone { depth, radius })
    }
    pub fn paraboloid(depth: f64, radius: f64) -> Result<Self> {
        check_shape("depth", depth, "radius", radius)?;
        Ok(Profile::Paraboloid { depth, radius })
    }

    #[inline]
    pub fn value(&self, r: f64) -> f64 {
        match self {
            Profile::Net(n) => n.value(r),
            Profile::Cone { depth, radius } => {
                if r < *radius {
                    depth * (1.0 - r / radius)
                } else {
                    0.0
                }
            }
            Profile::Paraboloid { depth, radius } => {
                if r < *radius {
                    let t = r / radius;
                    depth * (1.0 - t * t)
                } else {
                    0.0
                }
            }
        }
    }

    /// f(r) and df/dr (one-sided outside a closed-form profile's rim: 0).
    #[inline]
    pub fn value_and_derivative(&self, r: f64) -> (f64, f64) {
        match self {
            Profile::Net(n) => n.value_and_derivative(r),
            Profile::Cone { depth, radius } => {
                if r < *radius {
                    (depth * (1.0 - r / radius), -depth / radius)
                } else {
                    (0.0, 0.0)
                }
            }
            Profile::Paraboloid { depth, radius } => {
                if r < *radius {
                    let t = r / radius;
                    (depth * (1.0 - t * t), -2.0 * depth * t / radius)
                } else {
                    (0.0, 0.0)
                }
            }
        }
    }

    /// Radii in (0, r_max) where f or max(f, 0) is not smooth: a closed-form profile's rim, a
    /// network's zero crossings (found by sampling 256 radii and refining; a crossing pair
    /// closer than the sampling is left to the adaptive quadrature).
    pub fn kinks(&self, r_max: f64) -> Vec<f64> {
        match self {
            Profile::Cone { radius, .. } | Profile::Paraboloid { radius, .. } => {
                if *radius < r_max {
                    vec![*radius]
                } else {
                    vec![]
                }
            }
            Profile::Net(n) => {
                let m = 256;
                let mut out = Vec::new();
                let mut r0 = 0.0;
                let mut f0 = n.value(0.0);
                for i in 1..=m {
                    let r1 = r_max * i as f64 / m as f64;
                    let f1 = n.value(r1);
                    if f0 != 0.0 && f1 != 0.0 && (f0 < 0.0) != (f1 < 0.0) {
                        out.push(bisect(|r| n.value(r), r0, f0, r1));
                    }
                    r0 = r1;
                    f0 = f1;
                }
                out
            }
        }
    }
}

/// Radii in (0, r_max) where two radial fields of the same centre cross (sign changes of
/// D_a - D_b over 256 samples, bisected): with a common centre the crossing curves are
/// these circles, so they become structural breakpoints of both fields.
pub fn crossing_radii(a: &RadialField, b: &RadialField, r_max: f64) -> Vec<f64> {
    let g = |r: f64| a.scale * a.profile.value(r) - b.scale * b.profile.value(r);
    let m = 256;
    let mut out = Vec::new();
    let (mut r0, mut g0) = (0.0, g(0.0));
    for i in 1..=m {
        let r1 = r_max * i as f64 / m as f64;
        let g1 = g(r1);
        if g0 != 0.0 && g1 != 0.0 && (g0 < 0.0) != (g1 < 0.0) {
            out.push(bisect(g, r0, g0, r1));
        }
        r0 = r1;
        g0 = g1;
    }
    out
}

fn bisect(f: impl Fn(f64) -> f64, mut a: f64, fa: f64, mut b: f64) -> f64 {
    for _ in 0..200 {
        let m = 0.5 * (a + b);
        if m <= a || m >= b {
            break;
        }
        let fm = f(m);
        if fm == 0.0 {
            return m;
        }
        if (fm < 0.0) == (fa < 0.0) {
            a = m;
        } else {
            b = m;
        }
    }
    0.5 * (a + b)
}

fn check_shape(dn: &str, depth: f64, rn: &str, radius: f64) -> Result<()> {
    check_finite(dn, &[depth])?;
    check_finite(rn, &[radius])?;
    if depth < 0.0 {
        return Err(CoreError::arg(dn, format!("must be >= 0 mm, got {depth}")));
    }
    if radius <= 0.0 {
        return Err(CoreError::arg(rn, format!("must be > 0 mm, got {radius}")));
    }
    Ok(())
}

/// D(u, w) = scale * f(|(u, w) - offset|).
#[derive(Debug, Clone, PartialEq)]
pub struct RadialField {
    pub profile: Profile,
    pub offset: [f64; 2],
    pub scale: f64,
}

impl RadialField {
    pub fn new(profile: Profile, offset: [f64; 2], scale: f64) -> Result<Self> {
        check_finite("offset", &offset)?;
        check_finite("scale", &[scale])?;
        if scale < 0.0 {
            return Err(CoreError::arg(
                "scale",
                format!("must be >= 0, got {scale}"),
            ));
        }
        Ok(RadialField {
            profile,
            offset,
            scale,
        })
    }

    #[inline]
    pub fn value(&self, u: f64, w: f64) -> f64 {
        let du = u - self.offset[0];
        let dw = w - self.offset[1];
        self.scale * self.profile.value((du * du + dw * dw).sqrt())
    }

    /// D at (u, w) and its derivative along the unit direction `e`.
    #[inline]
    pub fn value_and_slope(&self, u: f64, w: f64, e: [f64; 2]) -> (f64, f64) {
        let du = u - self.offset[0];
        let dw = w - self.offset[1];
        let rho = (du * du + dw * dw).sqrt();
        let (v, dv) = self.profile.value_and_derivative(rho);
        let dr = if rho > 0.0 {
            (du * e[0] + dw * e[1]) / rho
        } else {
            1.0
        };
        (self.scale * v, self.scale * dv * dr)
    }
}

/// Bilinear interpolation of `values[i, j]` at (u, w) = (origin[0] + j step, origin[1] + i step);
/// 0 outside the grid's rectangle.
#[derive(Debug, Clone, PartialEq)]
pub struct GridField {
    values: Vec<f64>,
    rows: usize,
    cols: usize,
    origin: [f64; 2],
    step: f64,
}

impl GridField {
    /// `values` row-major, `rows` x `cols` (rows along w, columns along u).
    pub fn new(
        values: Vec<f64>,
        rows: usize,
        cols: usize,
        origin: [f64; 2],
        step: f64,
    ) -> Result<Self> {
        if rows < 2 || cols < 2 {
            return Err(CoreError::arg(
                "values",
                format!("grid needs at least 2 x 2 nodes for bilinear interpolation, got ({rows}, {cols})"),
            ));
        }
        if values.len() != rows * cols {
            return Err(CoreError::arg(
                "values",
                format!(
                    "expected {rows} x {cols} = {} values, got {}",
                    rows * cols,
                    values.len()
                ),
            ));
        }
        check_finite("values", &values)?;
        check_finite("origin", &origin)?;
        check_finite("step", &[step])?;
        if step <= 0.0 {
            return Err(CoreError::arg(
                "step",
                format!("must be > 0 mm, got {step}"),
            ));
        }
        // Node positions and the inverse step used by the interpolation must be finite.
        let far = [
            origin[0] + step * (cols - 1) as f64,
            origin[1] + step * (rows - 1) as f64,
        ];
        // ... and the nodes distinguishable: a step below 1e-9 of the coordinates' magnitude
        // (e.g. 1e-308 at 1e263) puts several nodes on one float, and (u - o) / step off by cells.
        let span = origin
            .iter()
            .chain(&far)
            .fold(0.0f64, |m, x| m.max(x.abs()));
        if !(1.0 / step).is_finite() || !far.iter().all(|x| x.is_finite()) || step < 1e-9 * span {
            return Err(CoreError::arg(
                "step",
                format!(
                    "a grid of {cols} x {rows} nodes of {step:e} mm from {origin:?} is not representable in float64"
                ),
            ));
        }
        Ok(GridField {
            values,
            rows,
            cols,
            origin,
            step,
        })
    }

    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }
    pub fn origin(&self) -> [f64; 2] {
        self.origin
    }
    pub fn step(&self) -> f64 {
        self.step
    }
    pub fn values(&self) -> &[f64] {
        &self.values
    }

    #[inline]
    pub fn value(&self, u: f64, w: f64) -> f64 {
        let x = (u - self.origin[0]) / self.step;
        let y = (w - self.origin[1]) / self.step;
        let xm = (self.cols - 1) as f64;
        let ym = (self.rows - 1) as f64;
        // A node on the far edge, origin + k step, maps back to k only to rounding: points
        // within EDGE_CELLS of the grid count as on it (clamped), so every node the grid
        // reports evaluates to its value.
        const EDGE_CELLS: f64 = 1e-6;
        if !(x >= -EDGE_CELLS && x <= xm + EDGE_CELLS && y >= -EDGE_CELLS && y <= ym + EDGE_CELLS) {
            return 0.0;
        }
        let (x, y) = (x.clamp(0.0, xm), y.clamp(0.0, ym));
        let j = (x.floor() as usize).min(self.cols - 2);
        let i = (y.floor() as usize).min(self.rows - 2);
        let fx = x - j as f64;
        let fy = y - i as f64;
        let k = i * self.cols + j;
        let v00 = self.values[k];
        let v01 = self.values[k + 1];
        let v10 = self.values[k + self.cols];
        let v11 = self.values[k + self.cols + 1];
        (1.0 - fy) * ((1.0 - fx) * v00 + fx * v01) + fy * ((1.0 - fx) * v10 + fx * v11)
    }

    /// Grid coordinates `origin[axis] + k step` in the open interval (lo, hi).
    fn lines(&self, axis: usize, lo: f64, hi: f64, out: &mut Vec<f64>) {
        let n = if axis == 0 { self.cols } else { self.rows };
        let o = self.origin[axis];
        let k0 = ((lo - o) / self.step).floor().max(0.0) as usize;
        for k in k0..n {
            let x = o + k as f64 * self.step;
            if x >= hi {
                break;
            }
            if x > lo {
                out.push(x);
            }
        }
    }
}

/// A depth field on the laser plane.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthField {
    Radial(RadialField),
    Grid(GridField),
}

/// A field with its kink radii worked out for one ROI (see [`DepthField::prepare`]).
pub(crate) struct Prepared<'a> {
    pub field: &'a DepthField,
    pub kinks: Vec<f64>,
}

impl DepthField {
    /// Raw depth D(u, w), mm (may be negative; the metrics clamp it at 0).
    #[inline]
    pub fn value(&self, u: f64, w: f64) -> f64 {
        match self {
            DepthField::Radial(r) => r.value(u, w),
            DepthField::Grid(g) => g.value(u, w),
        }
    }

    pub(crate) fn prepare(&self, roi_radius: f64) -> Prepared<'_> {
        let kinks = match self {
            DepthField::Radial(r) => {
                let o = (r.offset[0].powi(2) + r.offset[1].powi(2)).sqrt();
                r.profile.kinks(roi_radius + o)
            }
            DepthField::Grid(_) => vec![],
        };
        Prepared { field: self, kinks }
    }
}

impl Prepared<'_> {
    /// Values of w in (lo, hi) where the field's line integrals along u are not smooth.
    pub fn outer_breaks(&self, lo: f64, hi: f64, out: &mut Vec<f64>) {
        match self.field {
            DepthField::Radial(r) => {
                let ow = r.offset[1];
                let mut push = |x: f64| {
                    if x > lo && x < hi {
                        out.push(x)
                    }
                };
                push(ow);
                for &k in &self.kinks {
                    push(ow - k);
                    push(ow + k);
                }
            }
            DepthField::Grid(g) => g.lines(1, lo, hi, out),
        }
    }

    /// Values of u in (lo, hi) where the field is not smooth along the line at height w.
    pub fn inner_breaks(&self, w: f64, lo: f64, hi: f64, out: &mut Vec<f64>) {
        match self.field {
            DepthField::Radial(r) => {
                let (ou, dw) = (r.offset[0], w - r.offset[1]);
                let mut push = |x: f64| {
                    if x > lo && x < hi {
                        out.push(x)
                    }
                };
                push(ou);
                for &k in &self.kinks {
                    let h2 = k * k - dw * dw;
                    if h2 > 0.0 {
                        let h = h2.sqrt();
                        push(ou - h);
                        push(ou + h);
                    }
                }
            }
            DepthField::Grid(g) => g.lines(0, lo, hi, out),
        }
    }
}

/// Linear interpolation of scattered values on a triangulation, sampled at grid nodes.
///
/// Node (i, j) at (origin[0] + j step, origin[1] + i step) takes the barycentric
/// interpolation of the triangle containing it (nodes on a shared edge get the same value
/// from either side) and `fill` when no triangle contains it. With a Delaunay
/// triangulation this is `scipy.interpolate.griddata(..., method="linear")`, computed by
/// scanning each triangle's bounding box instead of locating every node.
#[allow(clippy::too_many_arguments)]
pub fn rasterize(
    points: &[[f64; 2]],
    values: &[f64],
    triangles: &[[usize; 3]],
    origin: [f64; 2],
    step: f64,
    rows: usize,
    cols: usize,
    fill: f64,
) -> Result<Vec<f64>> {
    if values.len() != points.len() {
        return Err(CoreError::arg(
            "depth",
            format!(
                "expected {} values (one per point), got {}",
                points.len(),
                values.len()
            ),
        ));
    }
    check_finite("depth", values)?;
    check_finite("origin", &origin)?;
    check_finite("fill", &[fill])?;
    if !(step.is_finite() && step > 0.0) {
        return Err(CoreError::arg(
            "step",
            format!("must be > 0 mm, got {step}"),
        ));
    }
    let n = points.len();
    if let Some(k) = triangles.iter().position(|t| t.iter().any(|&i| i >= n)) {
        return Err(CoreError::arg(
            "triangles",
            format!("row {k} has a vertex index >= the {n} points"),
        ));
    }
    let mut out = vec![f64::NAN; rows * cols];
    for t in triangles {
        let (a, b, c) = (points[t[0]], points[t[1]], points[t[2]]);
        let det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
        if det == 0.0 || !det.is_finite() {
            continue;
        }
        let lo = [a[0].min(b[0]).min(c[0]), a[1].min(b[1]).min(c[1])];
        let hi = [a[0].max(b[0]).max(c[0]), a[1].max(b[1]).max(c[1])];
        let j0 = ((lo[0] - origin[0]) / step).ceil().max(0.0);
        let i0 = ((lo[1] - origin[1]) / step).ceil().max(0.0);
        let j1 = ((hi[0] - origin[0]) / step).floor().min(cols as f64 - 1.0);
        let i1 = ((hi[1] - origin[1]) / step).floor().min(rows as f64 - 1.0);
        if j1 < j0 || i1 < i0 {
            continue;
        }
        // Barycentric tolerance: a node on an edge belongs to both triangles.
        let eps = 1e-12;
        for i in (i0 as usize)..=(i1 as usize) {
            let y = origin[1] + i as f64 * step;
            for j in (j0 as usize)..=(j1 as usize) {
                let x = origin[0] + j as f64 * step;
                let l1 = ((x - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (y - a[1])) / det;
                let l2 = ((b[0] - a[0]) * (y - a[1]) - (x - a[0]) * (b[1] - a[1])) / det;
                let l0 = 1.0 - l1 - l2;
                if l0 >= -eps && l1 >= -eps && l2 >= -eps {
                    out[i * cols + j] = l0 * values[t[0]] + l1 * values[t[1]] + l2 * values[t[2]];
                }
            }
        }
    }
    for v in out.iter_mut() {
        if v.is_nan() {
            *v = fill;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_reproduces_a_bilinear_function() {
        let (rows, cols, step, o) = (4, 5, 0.5, [-1.0, -0.75]);
        let f = |u: f64, w: f64| 0.3 + 0.2 * u - 0.1 * w + 0.05 * u * w;
        let mut v = vec![];
        for i in 0..rows {
            for j in 0..cols {
                v.push(f(o[0] + j as f64 * step, o[1] + i as f64 * step));
            }
        }
        let g = GridField::new(v, rows, cols, o, step).unwrap();
        for &(u, w) in &[
            (-1.0, -0.75),
            (0.99, 0.75),
            (1.0, 0.75),
            (0.1, 0.2),
            (-0.3, 0.7),
        ] {
            assert!((g.value(u, w) - f(u, w)).abs() < 1e-14, "({u}, {w})");
        }
        assert_eq!(g.value(1.0001, 0.0), 0.0);
        assert_eq!(g.value(0.0, -0.76), 0.0);
    }

    #[test]
    fn grid_rejects_bad_input() {
        let e = GridField::new(vec![0.0; 2], 1, 2, [0.0, 0.0], 0.1);
        assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "values"));
        let e = GridField::new(vec![0.0; 5], 2, 2, [0.0, 0.0], 0.1);
        assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "values"));
        let e = GridField::new(vec![0.0, f64::NAN, 0.0, 0.0], 2, 2, [0.0, 0.0], 0.1);
        assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "values"));
        let e = GridField::new(vec![0.0; 4], 2, 2, [0.0, 0.0], 0.0);
        assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "step"));
    }
}
