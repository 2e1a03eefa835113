//! Composed prediction of a shot sequence on a height-map grid, with forward-mode derivatives.
//!
//! The surface is carried as Lagrangian points: node (i, j) of the grid starts at
//! P_ij = (x_j, y_i, z_ij) and every shot k moves the points it reaches,
//!
//! ```text
//! s_ij   = |(I - v v^T)(P_ij - c_k)|          distance from the beam axis through c_k along v_k
//! cos_ij = -v_k . n_ij                         n_ij: upward unit normal of the current surface
//! d_ij   = g_m(s_ij, cos_ij)                   depth_on_surface of the shot's model m
//! P_ij  <- P_ij + d_ij v_k                     only where s_ij < R_m (the model's reach)
//! ```
//!
//! with n_ij = normalize((P_i,j+1 - P_i,j-1) x (P_i+1,j - P_i-1,j)) (central differences over the
//! current points; one-sided at the grid edge or next to an unknown node). Because s depends only
//! on the beam axis, the axis point c_k may be any point on it; the planner keeps c_k at a fixed
//! reference height and reports where the axis meets the predicted surface.
//!
//! Vertical beams leave every point on its grid column, so the predicted height map is the
//! points' z. Tilted beams move points sideways; the height map is then the upper envelope of the
//! moved surface (its triangles rasterised onto the grid, the highest crossing of each node's
//! vertical line kept: what a scan from above sees).
//!
//! Derivatives: each shot parameter (axis point x, y and, for tilted shots, the tilt tx, ty of
//! v = (tx, ty, -1)/|(tx, ty, -1)|) gets a tangent field dP/dtheta carried through every later
//! shot (through s, and through the normal when the model has a slope term), on an index box that
//! grows only where a later shot can spread it.

use crate::depth::{log_cos_clamped, DepthNet};
use crate::error::{check_finite, CoreError, Result};
use rayon::prelude::*;

/// Distance from the beam axis below which ds/dP is taken as the zero subgradient (mm).
pub const S_EPS: f64 = 1e-12;

/// Depth below which a model's cut counts as negligible: the reach R_m is the smallest s >= 0
/// with f(s) <= max(REACH_ABS, REACH_REL * f(0)) (mm). Beyond R_m a shot leaves the point alone.
pub const REACH_ABS: f64 = 1e-4;
/// See [`REACH_ABS`].
pub const REACH_REL: f64 = 1e-3;

/// What the composition needs of a depth model.
pub trait SurfaceDepth: Sync {
    /// Depth of cut at distance `s` (mm) from the beam axis on a surface at incidence
    /// `cos_theta`: (d, dd/ds, dd/dcos_theta) (interface 4 of the resection work).
    fn depth_on_surface(&self, s: f64, cos_theta: f64) -> (f64, f64, f64);
    /// Depth on a surface facing the beam (cos theta = 1), mm.
    fn flat_depth(&self, s: f64) -> f64 {
        self.depth_on_surface(s, 1.0).0
    }
    /// Reach radius (mm): beyond it the shot leaves the surface alone.
    fn reach(&self) -> f64;
    /// False when the depth does not depend on cos theta (the normal is then not computed).
    fn has_slope(&self) -> bool {
        true
    }
    /// Lateral scale sigma (mm) over which the surface slope that sets cos theta is averaged
    /// (0: node-scale normals). See [`compose`].
    fn normal_scale(&self) -> f64 {
        0.0
    }
    /// Flat-surface depth and its s-derivative over a slice (`d`, `fp` as long as `s`): the
    /// first two parts of `depth_on_surface(s, 1.0)`. Models may evaluate it vectorised.
    fn flat_batch(&self, s: &[f64], d: &mut [f64], fp: &mut [f64]) {
        for ((sv, dv), gv) in s.iter().zip(d.iter_mut()).zip(fp.iter_mut()) {
            let (a, b, _) = self.depth_on_surface(*sv, 1.0);
            *dv = a;
            *gv = b;
        }
    }
    /// [`Self::depth_on_surface`] over a batch (`cos`, `d`, `ds`, `dc` as long as `s`): the
    /// same three values, bit for bit (the composition's first pass relies on it). Models may
    /// evaluate it vectorised.
    fn surface_batch(&self, s: &[f64], cos: &[f64], d: &mut [f64], ds: &mut [f64], dc: &mut [f64]) {
        for q in 0..s.len() {
            (d[q], ds[q], dc[q]) = self.depth_on_surface(s[q], cos[q]);
        }
    }
}

impl SurfaceDepth for DepthNet {
    #[inline]
    fn depth_on_surface(&self, s: f64, cos_theta: f64) -> (f64, f64, f64) {
        // The slope-aware depth of the model (interface 4, src/depth.rs).
        DepthNet::depth_on_surface(self, s, cos_theta)
    }
    fn reach(&self) -> f64 {
        reach_radius(self)
    }
    fn has_slope(&self) -> bool {
        self.absorption_length() > 0.0
    }
    fn normal_scale(&self) -> f64 {
        DepthNet::normal_scale(self)
    }
    fn flat_batch(&self, s: &[f64], d: &mut [f64], fp: &mut [f64]) {
        // The block-vectorised f, f' (the same operations as `value_and_derivative`).
        self.eval_into(s, d, fp);
    }
    fn surface_batch(&self, s: &[f64], cos: &[f64], d: &mut [f64], ds: &mut [f64], dc: &mut [f64]) {
        // f, f' block-vectorised (the same operations as `value_and_derivative`, so the same
        // bits), then the slope term of `DepthNet::depth_on_surface` node by node, in its order.
        self.eval_into(s, d, ds);
        let l = self.absorption_length();
        for q in 0..s.len() {
            let (f, c) = (d[q], cos[q]);
            if l == 0.0 || c >= 1.0 || f <= 0.0 {
                dc[q] = 0.0;
                continue;
            }
            let (g, dg) = log_cos_clamped(c);
            let dd = f + l * g;
            if dd <= 0.0 {
                (d[q], ds[q], dc[q]) = (0.0, 0.0, 0.0);
            } else {
                d[q] = dd;
                dc[q] = l * dg;
            }
        }
    }
}

/// The reach of a model (mm): smallest s >= 0 with f(s) <= max(REACH_ABS, REACH_REL f(0)),
/// searched up to 20 s_max of the model's transform (then that cap), refined by bisection.
/// 0 when the model cuts nothing at its centre.
pub fn reach_radius(net: &DepthNet) -> f64 {
    let f0 = net.value(0.0);
    let thr = REACH_ABS.max(REACH_REL * f0);
    if f0.is_nan() || f0 <= thr {
        return 0.0;
    }
    let smax = 20.0 * net.s_range()[1].abs().max(net.s_range()[0].abs()).max(0.1);
    let n = 4000;
    let mut prev = 0.0;
    for k in 1..=n {
        let s = smax * k as f64 / n as f64;
        if net.value(s) <= thr {
            let (mut lo, mut hi) = (prev, s);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if net.value(mid) <= thr {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            return hi;
        }
        prev = s;
    }
    smax
}

/// An even grid: node (i, j) at (x0 + j dx, y0 + i dy), row-major (i over y, j over x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    pub x0: f64,
    pub y0: f64,
    pub dx: f64,
    pub dy: f64,
    pub nx: usize,
    pub ny: usize,
}

impl Grid {
    pub fn new(x0: f64, y0: f64, dx: f64, dy: f64, nx: usize, ny: usize) -> Result<Self> {
        check_finite("grid", &[x0, y0, dx, dy])?;
        if !(dx > 0.0 && dy > 0.0) {
            return Err(CoreError::arg(
                "grid",
                format!("spacings must be > 0, got dx={dx}, dy={dy}"),
            ));
        }
        if nx < 2 || ny < 2 {
            return Err(CoreError::arg(
                "grid",
                format!("needs at least 2 x 2 nodes, got {nx} x {ny}"),
            ));
        }
        Ok(Grid {
            x0,
            y0,
            dx,
            dy,
            nx,
            ny,
        })
    }
    #[inline]
    pub fn len(&self) -> usize {
        self.nx * self.ny
    }
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    #[inline]
    pub fn x(&self, j: usize) -> f64 {
        self.x0 + j as f64 * self.dx
    }
    #[inline]
    pub fn y(&self, i: usize) -> f64 {
        self.y0 + i as f64 * self.dy
    }
    pub fn x1(&self) -> f64 {
        self.x(self.nx - 1)
    }
    pub fn y1(&self) -> f64 {
        self.y(self.ny - 1)
    }

    /// Bilinear value and gradient of a nodal field at (x, y) (clamped to the grid).
    /// NaN nodes propagate.
    pub fn bilinear(&self, f: &[f64], x: f64, y: f64) -> (f64, f64, f64) {
        let fx = ((x - self.x0) / self.dx).clamp(0.0, (self.nx - 1) as f64);
        let fy = ((y - self.y0) / self.dy).clamp(0.0, (self.ny - 1) as f64);
        let j = (fx.floor() as usize).min(self.nx - 2);
        let i = (fy.floor() as usize).min(self.ny - 2);
        let (t, u) = (fx - j as f64, fy - i as f64);
        let n = self.nx;
        let (a, b, c, d) = (
            f[i * n + j],
            f[i * n + j + 1],
            f[(i + 1) * n + j],
            f[(i + 1) * n + j + 1],
        );
        let v = (1.0 - t) * (1.0 - u) * a + t * (1.0 - u) * b + (1.0 - t) * u * c + t * u * d;
        let gx = ((1.0 - u) * (b - a) + u * (d - c)) / self.dx;
        let gy = ((1.0 - t) * (c - a) + t * (d - b)) / self.dy;
        (v, gx, gy)
    }
}

/// One shot: a point on the beam axis (mm), the unit incident vector (v_z < 0) and the index of
/// its depth model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shot {
    pub axis_point: [f64; 3],
    pub direction: [f64; 3],
    pub model: usize,
}

impl Shot {
    /// Checks finiteness, a unit direction pointing into the tissue and the model index.
    pub fn validate(&self, k: usize, n_models: usize) -> Result<()> {
        check_finite(&format!("shots[{k}].center_mm"), &self.axis_point)?;
        check_finite(&format!("shots[{k}].incident_vector"), &self.direction)?;
        let v = self.direction;
        let nv = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if (nv - 1.0).abs() > 1e-6 {
            return Err(CoreError::arg(
                format!("shots[{k}].incident_vector"),
                format!("must be a unit vector, got norm {nv:.6}"),
            ));
        }
        if v[2] >= -1e-6 {
            return Err(CoreError::arg(
                format!("shots[{k}].incident_vector"),
                format!("must point into the tissue (v_z < 0), got v_z = {}", v[2]),
            ));
        }
        if self.model >= n_models {
            return Err(CoreError::arg(
                format!("shots[{k}].model"),
                format!("index {} out of range for {n_models} model(s)", self.model),
            ));
        }
        Ok(())
    }
    pub fn is_vertical(&self) -> bool {
        self.direction[0] == 0.0 && self.direction[1] == 0.0
    }
}

/// v = (tx, ty, -1) / |(tx, ty, -1)| and dv/dtx, dv/dty.
pub fn tilt_direction(tx: f64, ty: f64) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let l = (1.0 + tx * tx + ty * ty).sqrt();
    let v = [tx / l, ty / l, -1.0 / l];
    let dx = [(1.0 - v[0] * v[0]) / l, -v[1] * v[0] / l, -v[2] * v[0] / l];
    let dy = [-v[0] * v[1] / l, (1.0 - v[1] * v[1]) / l, -v[2] * v[1] / l];
    (v, dx, dy)
}

/// Inverse of [`tilt_direction`] for a unit v with v_z < 0.
pub fn direction_tilt(v: &[f64; 3]) -> (f64, f64) {
    (-v[0] / v[2], -v[1] / v[2])
}

/// An index box [i0, i1) x [j0, j1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IBox {
    pub i0: usize,
    pub i1: usize,
    pub j0: usize,
    pub j1: usize,
}

impl IBox {
    pub fn is_empty(&self) -> bool {
        self.i0 >= self.i1 || self.j0 >= self.j1
    }
    pub fn intersect(&self, o: &IBox) -> IBox {
        IBox {
            i0: self.i0.max(o.i0),
            i1: self.i1.min(o.i1),
            j0: self.j0.max(o.j0),
            j1: self.j1.min(o.j1),
        }
    }
    pub fn union(&self, o: &IBox) -> IBox {
        if self.is_empty() {
            return *o;
        }
        if o.is_empty() {
            return *self;
        }
        IBox {
            i0: self.i0.min(o.i0),
            i1: self.i1.max(o.i1),
            j0: self.j0.min(o.j0),
            j1: self.j1.max(o.j1),
        }
    }
    pub fn dilate(&self, r: usize, g: &Grid) -> IBox {
        IBox {
            i0: self.i0.saturating_sub(r),
            i1: (self.i1 + r).min(g.ny),
            j0: self.j0.saturating_sub(r),
            j1: (self.j1 + r).min(g.nx),
        }
    }
    pub fn contains(&self, i: usize, j: usize) -> bool {
        i >= self.i0 && i < self.i1 && j >= self.j0 && j < self.j1
    }
    fn width(&self) -> usize {
        self.j1 - self.j0
    }
    pub fn count(&self) -> usize {
        if self.is_empty() {
            0
        } else {
            (self.i1 - self.i0) * (self.j1 - self.j0)
        }
    }
}

/// A tangent field dP/dtheta on an index box (zero outside).
#[derive(Debug, Clone)]
pub struct Patch {
    pub b: IBox,
    pub v: Vec<[f64; 3]>,
    /// True once some value has a nonzero x or y component (a vertical shot without a slope
    /// term leaves a purely vertical tangent of another shot unchanged: s does not see it).
    pub lateral: bool,
}

impl Patch {
    /// Zero on `b`, in a buffer taken from `pool` when it has one (the same values).
    fn new(b: IBox, pool: &mut Vec<Vec<[f64; 3]>>) -> Self {
        let mut v = pool.pop().unwrap_or_default();
        v.clear();
        v.resize(b.count(), [0.0; 3]);
        Patch {
            b,
            v,
            lateral: false,
        }
    }
    #[inline]
    pub fn get(&self, i: usize, j: usize) -> [f64; 3] {
        if self.b.contains(i, j) {
            self.v[(i - self.b.i0) * self.b.width() + (j - self.b.j0)]
        } else {
            [0.0; 3]
        }
    }
    fn grow(&mut self, nb: IBox, pool: &mut Vec<Vec<[f64; 3]>>) {
        let nb = nb.union(&self.b);
        if nb == self.b {
            return;
        }
        let mut out = Patch::new(nb, pool);
        out.lateral = self.lateral;
        for i in self.b.i0..self.b.i1 {
            for j in self.b.j0..self.b.j1 {
                out.v[(i - nb.i0) * nb.width() + (j - nb.j0)] =
                    self.v[(i - self.b.i0) * self.b.width() + (j - self.b.j0)];
            }
        }
        let old = std::mem::replace(self, out);
        pool.push(old.v);
    }
}

/// Which parameters of each shot get tangents.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Params {
    /// None: values only.
    None,
    /// Axis point x, y (2 per shot).
    Position,
    /// Axis point x, y and tilt tx, ty (4 per shot).
    PositionTilt,
    /// Axis point x, y (2 per shot), each shot's tangents through its own cut only: what a later
    /// vertical shot adds to an earlier shot's tangent through the surface normal (the slope
    /// term) is left out. An approximate Jacobian, for a planner that checks every step on the
    /// exact composition; without a slope term it equals `Position`.
    PositionOwn,
}

impl Params {
    pub fn per_shot(&self) -> usize {
        match self {
            Params::None => 0,
            Params::Position | Params::PositionOwn => 2,
            Params::PositionTilt => 4,
        }
    }
}

/// The result of a composed prediction.
#[derive(Debug, Clone)]
pub struct Composition {
    /// Final Lagrangian points, row-major over the grid (NaN z where the surface is unknown).
    pub points: Vec<[f64; 3]>,
    /// Tangents dP/dtheta, `per_shot` per shot in shot order (empty without derivatives).
    pub tangents: Vec<Patch>,
    /// Nodes each shot reached (index box of its reach; empty when it reached none).
    pub reach_boxes: Vec<IBox>,
    /// True when some point moved sideways (a tilted shot cut something).
    pub moved_sideways: bool,
    /// Largest sideways displacement of a point (mm).
    pub max_sideways: f64,
    /// Where each shot's beam axis met the surface it acted on (with `hits`; None when it
    /// missed the surface or hits were not asked for).
    pub hits: Vec<Option<[f64; 3]>>,
    /// The [`PassCache`] generation (its surface and models) this composition was made for;
    /// 0 without a cache. [`PassCache::recycle`] takes the points back only from its own.
    origin: u64,
}

/// A known point `p` reached by the beam through `c` along the unit `v` whose model reaches
/// `r` (`r2` = r^2 (1 + 1e-12), the cheap first test): its offset from the axis
/// (I - v v^T)(p - c), that offset's length s < r and v.(p - c); None for an unknown height
/// or a point out of reach. (The one reach test of every pass over a shot's box.)
#[inline(always)]
fn reached(
    p: &[f64; 3],
    c: &[f64; 3],
    v: &[f64; 3],
    r: f64,
    r2: f64,
) -> Option<([f64; 3], f64, f64)> {
    if !p[2].is_finite() {
        return None;
    }
    let e = sub(p, c);
    let ve = dot(v, &e);
    let u = [e[0] - ve * v[0], e[1] - ve * v[1], e[2] - ve * v[2]];
    let s2 = dot(&u, &u);
    if s2 >= r2 {
        return None;
    }
    let s = s2.sqrt();
    if s >= r {
        return None;
    }
    Some((u, s, ve))
}

fn sub(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// A node a shot reaches, with what the derivative pass needs: row-major index and (i, j), the
/// depth d and its partials dd/ds, dd/dcos, u = (I - v v^T)(P - c), s = |u| and v . (P - c).
#[derive(Debug, Clone, Copy)]
struct Reached {
    idx: usize,
    i: usize,
    j: usize,
    d: f64,
    gs: f64,
    gc: f64,
    u: [f64; 3],
    s: f64,
    ve: f64,
}

impl Reached {
    /// Node (i, j) of a row of `nx` with its axis offset u, s and v . (P - c) (from [`reached`]);
    /// the depth and its partials are filled in after the batched model evaluation.
    #[inline(always)]
    fn pending(i: usize, j: usize, nx: usize, u: [f64; 3], s: f64, ve: f64) -> Self {
        Reached {
            idx: i * nx + j,
            i,
            j,
            d: 0.0,
            gs: 0.0,
            gc: 0.0,
            u,
            s,
            ve,
        }
    }
}

/// Neighbour indices (lo, hi) of index k in 0..n for a central difference, one-sided at the edge
/// or next to an unknown node.
#[inline]
fn nb(k: usize, n: usize, known: impl Fn(usize) -> bool) -> (usize, usize) {
    let lo = if k > 0 && known(k - 1) { k - 1 } else { k };
    let hi = if k + 1 < n && known(k + 1) { k + 1 } else { k };
    (lo, hi)
}

/// (a, b, (j_lo, j_hi), (i_lo, i_hi)).
type Frame = ([f64; 3], [f64; 3], (usize, usize), (usize, usize));

/// The tangent vectors a (along x) and b (along y) of the current surface at node (i, j), and the
/// neighbour indices used.
#[inline]
fn frame(pts: &[[f64; 3]], g: &Grid, i: usize, j: usize) -> Frame {
    let n = g.nx;
    let (jl, jh) = nb(j, g.nx, |jj| pts[i * n + jj][2].is_finite());
    let (il, ih) = nb(i, g.ny, |ii| pts[ii * n + j][2].is_finite());
    let a = if jl == jh {
        [g.dx, 0.0, 0.0]
    } else {
        sub(&pts[i * n + jh], &pts[i * n + jl])
    };
    let b = if il == ih {
        [0.0, g.dy, 0.0]
    } else {
        sub(&pts[ih * n + j], &pts[il * n + j])
    };
    (a, b, (jl, jh), (il, ih))
}

/// Half-widths (kx, ky) in nodes of the slope-averaging window of scale `sigma` (mm): the square
/// box whose standard deviation is sigma, k = round(sqrt(3) sigma / spacing); (0, 0) = node scale.
pub fn smoothing_halfwidths(sigma: f64, g: &Grid) -> (usize, usize) {
    if sigma.is_nan() || sigma <= 0.0 {
        return (0, 0);
    }
    let k = |h: f64| ((3.0f64.sqrt() * sigma / h).round().min(1e6)) as usize;
    (k(g.dx), k(g.dy))
}

/// The per-node-spacing surface tangents (a, b) at node (i, j): the central (one-sided at an
/// edge) differences of [`frame`] divided by the number of spacings they span.
#[inline]
fn unit_frame(pts: &[[f64; 3]], g: &Grid, i: usize, j: usize) -> ([f64; 3], [f64; 3]) {
    let (a, b, (jl, jh), (il, ih)) = frame(pts, g, i, j);
    let sa = if jh > jl { 1.0 / (jh - jl) as f64 } else { 1.0 };
    let sb = if ih > il { 1.0 / (ih - il) as f64 } else { 1.0 };
    (
        [a[0] * sa, a[1] * sa, a[2] * sa],
        [b[0] * sb, b[1] * sb, b[2] * sb],
    )
}

/// Summed-area table over an index box of two per-node 3-vectors and a count, for window means.
struct BoxSums {
    b: IBox,
    s: Vec<[f64; 7]>,
}

impl BoxSums {
    /// `f(i, j)`: the two vectors of node (i, j), None where it does not count.
    fn build(b: IBox, f: impl Fn(usize, usize) -> Option<([f64; 3], [f64; 3])>) -> Self {
        let (h, w) = (b.i1 - b.i0, b.j1 - b.j0);
        let mut s = vec![[0.0; 7]; (h + 1) * (w + 1)];
        for ii in 0..h {
            let mut row = [0.0; 7];
            for jj in 0..w {
                if let Some((a, c)) = f(b.i0 + ii, b.j0 + jj) {
                    for q in 0..3 {
                        row[q] += a[q];
                        row[3 + q] += c[q];
                    }
                    row[6] += 1.0;
                }
                let up = s[ii * (w + 1) + jj + 1];
                let cell = &mut s[(ii + 1) * (w + 1) + jj + 1];
                for q in 0..7 {
                    cell[q] = up[q] + row[q];
                }
            }
        }
        BoxSums { b, s }
    }
    /// Means of the two vectors over the window |i' - i| <= ky, |j' - j| <= kx within the box
    /// (None when no node in it counts).
    fn mean(&self, i: usize, j: usize, kx: usize, ky: usize) -> Option<([f64; 3], [f64; 3])> {
        let w = self.b.j1 - self.b.j0;
        let i0 = i.saturating_sub(ky).max(self.b.i0) - self.b.i0;
        let i1 = (i + ky + 1).min(self.b.i1) - self.b.i0;
        let j0 = j.saturating_sub(kx).max(self.b.j0) - self.b.j0;
        let j1 = (j + kx + 1).min(self.b.j1) - self.b.j0;
        if i1 <= i0 || j1 <= j0 {
            return None;
        }
        let at = |ii: usize, jj: usize| self.s[ii * (w + 1) + jj];
        let (p, q, r, t) = (at(i1, j1), at(i0, j1), at(i1, j0), at(i0, j0));
        let mut m = [0.0; 7];
        for k in 0..7 {
            m[k] = p[k] - q[k] - r[k] + t[k];
        }
        if m[6] <= 0.0 {
            return None;
        }
        let n = m[6];
        Some((
            [m[0] / n, m[1] / n, m[2] / n],
            [m[3] / n, m[4] / n, m[5] / n],
        ))
    }
}

/// Index box of the nodes a shot can reach: the beam axis over the surface's z range, widened
/// by R / |v_z| and by the largest sideways displacement so far.
fn reach_box(g: &Grid, shot: &Shot, r: f64, zr: (f64, f64), side: f64) -> IBox {
    let v = shot.direction;
    let c = shot.axis_point;
    let mut xs = [0.0; 2];
    let mut ys = [0.0; 2];
    for (k, z) in [zr.0, zr.1].iter().enumerate() {
        let t = (z - c[2]) / v[2];
        xs[k] = c[0] + t * v[0];
        ys[k] = c[1] + t * v[1];
    }
    let w = r / v[2].abs() + side + 1e-9;
    let (xl, xh) = (xs[0].min(xs[1]) - w, xs[0].max(xs[1]) + w);
    let (yl, yh) = (ys[0].min(ys[1]) - w, ys[0].max(ys[1]) + w);
    let jf = |x: f64| ((x - g.x0) / g.dx).clamp(-1.0, g.nx as f64 + 1.0);
    let ifn = |y: f64| ((y - g.y0) / g.dy).clamp(-1.0, g.ny as f64 + 1.0);
    let j0 = jf(xl).floor().max(0.0) as usize;
    let j1 = ((jf(xh).ceil() + 1.0).max(0.0) as usize).min(g.nx);
    let i0 = ifn(yl).floor().max(0.0) as usize;
    let i1 = ((ifn(yh).ceil() + 1.0).max(0.0) as usize).min(g.ny);
    IBox { i0, i1, j0, j1 }
}

/// Parameters of one shot as used by the derivative pass: dc/dtheta and dv/dtheta per parameter.
fn shot_param_derivs(shot: &Shot, params: Params) -> Vec<([f64; 3], [f64; 3])> {
    let mut out = Vec::new();
    if params == Params::None {
        return out;
    }
    out.push(([1.0, 0.0, 0.0], [0.0; 3]));
    out.push(([0.0, 1.0, 0.0], [0.0; 3]));
    if params == Params::PositionTilt {
        let (tx, ty) = direction_tilt(&shot.direction);
        let (_, dvx, dvy) = tilt_direction(tx, ty);
        out.push(([0.0; 3], dvx));
        out.push(([0.0; 3], dvy));
    }
    out
}

/// Predicts the surface after `shots` (in firing order) from the heights `z` (row-major
/// ny x nx, NaN where unknown) on `grid`, with tangents for `params`.
///
/// `reach` holds each model's reach radius (mm, see [`reach_radius`]).
pub fn compose<M: SurfaceDepth>(
    grid: &Grid,
    z: &[f64],
    shots: &[Shot],
    nets: &[&M],
    reach: &[f64],
    params: Params,
    hits: bool,
) -> Result<Composition> {
    compose_cached(grid, z, shots, nets, reach, params, hits, None)
}

/// What the first pass of one shot found on the surface before it (the nodes it reaches, their
/// depths and partials, the window-mean tangents): a function of that surface and the shot
/// alone, so a later composition whose shots begin with the same shots can take it as it is.
#[derive(Debug, Clone, Default)]
struct FirstPass {
    dep: Vec<Reached>,
    frames: Vec<([f64; 3], [f64; 3])>,
    any_slope: bool,
}

/// What a [`PassCache`] was filled for: grid, the heights' address and length, the models'
/// addresses and the bits of their reach radii.
type CacheKey = (Grid, usize, usize, Vec<usize>, Vec<u64>);

/// The first passes of the last composition's shots, for [`compose_cached`]: a composition
/// whose shots begin with the same shots (bit for bit) on the same surface and models skips
/// the first pass (the model evaluations, normals and depths) of that common prefix and replays
/// the rest (moves, tangents) exactly as [`compose`] does, so it gives the same bits. What a
/// planner gains: an appended shot, a removed one and the final composition cost only the
/// shots after the first that changed.
#[derive(Debug)]
pub struct PassCache {
    /// The surface and models the passes were computed for: grid, the heights' address and
    /// length, the models' addresses and reach radii (a mismatch empties the cache).
    key: Option<CacheKey>,
    shots: Vec<Shot>,
    passes: Vec<FirstPass>,
    /// Shots whose first pass was taken from the cache, over all compositions (a statistic).
    pub reused: usize,
    /// Evaluate the first pass of a shot with a slope term over rayon's pool when its reach box
    /// holds at least `parallel_min_nodes` nodes (rows in fixed chunks, joined in order: the
    /// same bits with any number of threads). On in [`PassCache::new`] (the planner's cache).
    pub parallel: bool,
    pub parallel_min_nodes: usize,
    /// The surface's starting points (grid x, y and the heights) and their z range (finite
    /// heights), for the key's surface: every composition starts from a copy.
    base: Vec<[f64; 3]>,
    base_zrange: (f64, f64),
    /// Counts the surfaces (keys) the cache was filled for: the generation of its compositions.
    generation: u64,
    /// Points of a recycled composition of this generation and the boxes its shots moved
    /// (every other node still holds the starting point): the next composition starts from
    /// them, restored on those boxes only, instead of a fresh copy of the whole grid.
    spare: Option<(Vec<[f64; 3]>, Vec<IBox>)>,
    /// Buffers of recycled tangent patches, for the next compositions' patches.
    patch_pool: Vec<Vec<[f64; 3]>>,
    /// cos theta of a vertical beam (direction (0, 0, -1)) at every node of the starting
    /// surface, as the first pass computes it from the node's [`frame`] (NaN where the height is
    /// unknown; empty unless a model has a slope term): a node whose frame no earlier shot of
    /// the composition changed takes it from here (the same bits).
    base_cos: Vec<f64>,
    /// Per node, the serial of the last composition in which a shot moved its point: a node
    /// whose stamp and whose four neighbours' stamps differ from the current serial still has
    /// the starting surface's frame.
    stamp: Vec<u32>,
    serial: u32,
    /// Scratch points of [`PassCache::vertical_heights_at`] (the starting points outside the
    /// window it last worked on).
    window: Vec<[f64; 3]>,
    /// Buffers of dropped first passes and the composition's scratch, for the next ones (pure
    /// speed: no fresh allocation, no first touch of new pages per composition).
    dep_pool: Vec<Vec<Reached>>,
    scratch: Scratch,
}

/// The per-shot scratch buffers of [`compose_cached`].
#[derive(Debug, Default)]
struct Scratch {
    radial: Vec<[f64; 3]>,
    upd: Vec<[f64; 3]>,
    bdist: Vec<f64>,
    bd: Vec<f64>,
    bg: Vec<f64>,
    bcos: Vec<f64>,
    bc: Vec<f64>,
}

/// Most patch buffers a [`PassCache`] keeps for reuse.
const PATCH_POOL: usize = 64;

/// Rows per task of the parallel first pass.
const PARALLEL_ROWS: usize = 8;

impl Default for PassCache {
    fn default() -> Self {
        PassCache {
            key: None,
            shots: Vec::new(),
            passes: Vec::new(),
            reused: 0,
            parallel: true,
            parallel_min_nodes: 4096,
            base: Vec::new(),
            base_zrange: (f64::INFINITY, f64::NEG_INFINITY),
            generation: 0,
            spare: None,
            patch_pool: Vec::new(),
            base_cos: Vec::new(),
            stamp: Vec::new(),
            serial: 0,
            window: Vec::new(),
            dep_pool: Vec::new(),
            scratch: Scratch::default(),
        }
    }
}

impl PassCache {
    pub fn new() -> Self {
        Self::default()
    }

    /// Hands a composition that is no longer needed back to the cache, whose buffers the next
    /// compositions reuse (pure speed: no fresh zeroed allocation per trial; the same values).
    /// Its points are kept only when it was composed through this cache for its current
    /// surface and models, unchanged since (the cache restores the nodes its shots moved).
    pub fn recycle(&mut self, c: Composition) {
        for t in c.tangents {
            if self.patch_pool.len() < PATCH_POOL {
                self.patch_pool.push(t.v);
            }
        }
        if c.origin != 0
            && c.origin == self.generation
            && !self.base.is_empty()
            && c.points.len() == self.base.len()
        {
            self.spare = Some((c.points, c.reach_boxes));
        }
    }
}

impl PassCache {
    /// The final heights at `nodes` (row-major indices) of the composition of `shots` on the
    /// surface and models this cache holds, bit for bit the z of [`compose_cached`]'s points
    /// there, computed on the nodes they depend on only: a shot's cut at a node depends on the
    /// node's column (vertical beam) and, through the normal, on the points of its four
    /// neighbours before the shot, so shot k of n is evaluated on the nodes' bounding box
    /// widened by n - 1 - k (and the points on one more). For what a planner needs of a trial
    /// at a few nodes (the floor rows) without composing the whole crop. None (compose
    /// instead) unless every shot is vertical (direction (0, 0, -1)), every model has
    /// node-scale normals, and the cache holds this surface and these models (a composition
    /// through it came first).
    #[allow(clippy::too_many_arguments)]
    pub fn vertical_heights_at<M: SurfaceDepth>(
        &mut self,
        grid: &Grid,
        z: &[f64],
        shots: &[Shot],
        nets: &[&M],
        reach: &[f64],
        nodes: &[usize],
    ) -> Option<Vec<f64>> {
        let same_key = self.key.as_ref().is_some_and(|k| {
            k.0 == *grid
                && k.1 == z.as_ptr() as usize
                && k.2 == z.len()
                && k.3.len() == nets.len()
                && k.3
                    .iter()
                    .zip(nets)
                    .all(|(a, m)| *a == *m as *const M as usize)
                && k.4.len() == reach.len()
                && k.4.iter().zip(reach).all(|(a, r)| *a == r.to_bits())
        });
        if !same_key || self.base.len() != grid.len() || nodes.iter().any(|&i| i >= grid.len()) {
            return None;
        }
        let vertical = |s: &Shot| {
            s.direction[0].to_bits() == 0 && s.direction[1].to_bits() == 0 && s.direction[2] == -1.0
        };
        if !shots.iter().all(vertical)
            || nets
                .iter()
                .any(|m| m.has_slope() && smoothing_halfwidths(m.normal_scale(), grid) != (0, 0))
            || shots.iter().any(|s| s.model >= nets.len())
        {
            return None;
        }
        if nodes.is_empty() {
            return Some(Vec::new());
        }
        let nx = grid.nx;
        let mut bb = IBox {
            i0: usize::MAX,
            i1: 0,
            j0: usize::MAX,
            j1: 0,
        };
        for &idx in nodes {
            let (i, j) = (idx / nx, idx % nx);
            bb = IBox {
                i0: bb.i0.min(i),
                i1: bb.i1.max(i + 1),
                j0: bb.j0.min(j),
                j1: bb.j1.max(j + 1),
            };
        }
        let n = shots.len();
        if self.window.len() != grid.len() {
            self.window = self.base.clone();
        }
        let win = bb.dilate(n, grid);
        let pts = &mut self.window;
        let (mut bidx, mut bdist, mut bcos) = (Vec::new(), Vec::new(), Vec::new());
        let (mut bd, mut bg, mut bc) = (Vec::new(), Vec::new(), Vec::new());
        for (k, shot) in shots.iter().enumerate() {
            let net = nets[shot.model];
            let r = reach[shot.model];
            if r <= 0.0 {
                continue;
            }
            let (v, c) = (shot.direction, shot.axis_point);
            // The composition's reach box (for a vertical beam it does not depend on the z
            // range or on sideways moves), cut to the nodes the result depends on.
            let bx = reach_box(grid, shot, r, self.base_zrange, 0.0)
                .intersect(&bb.dilate(n - 1 - k, grid));
            if bx.is_empty() {
                continue;
            }
            let slope = net.has_slope();
            let r2 = r * r * (1.0 + 1e-12);
            bidx.clear();
            bdist.clear();
            bcos.clear();
            for i in bx.i0..bx.i1 {
                for j in bx.j0..bx.j1 {
                    let Some((_, s, _)) = reached(&pts[i * nx + j], &c, &v, r, r2) else {
                        continue;
                    };
                    if slope {
                        let (a, b, _, _) = frame(pts, grid, i, j);
                        let m = cross(&a, &b);
                        bcos.push(-dot(&v, &m) / dot(&m, &m).sqrt());
                    }
                    bidx.push(i * nx + j);
                    bdist.push(s);
                }
            }
            let m = bdist.len();
            bd.resize(m, 0.0);
            bg.resize(m, 0.0);
            if slope {
                bc.resize(m, 0.0);
                net.surface_batch(&bdist, &bcos, &mut bd, &mut bg, &mut bc);
            } else {
                net.flat_batch(&bdist, &mut bd, &mut bg);
            }
            for q in 0..m {
                let (p, d) = (&mut pts[bidx[q]], bd[q]);
                p[0] += d * v[0];
                p[1] += d * v[1];
                p[2] += d * v[2];
            }
        }
        let out = nodes.iter().map(|&idx| pts[idx][2]).collect();
        // Back to the starting points on the window.
        for i in win.i0..win.i1 {
            let row = i * nx;
            pts[row + win.j0..row + win.j1].copy_from_slice(&self.base[row + win.j0..row + win.j1]);
        }
        Some(out)
    }
}

/// The same shot, bit for bit (model, axis point, direction).
pub fn same_shot(a: &Shot, b: &Shot) -> bool {
    a.model == b.model
        && a.axis_point
            .iter()
            .chain(a.direction.iter())
            .zip(b.axis_point.iter().chain(b.direction.iter()))
            .all(|(x, y)| x.to_bits() == y.to_bits())
}

/// [`compose`], reusing (and updating) `cache`'s first passes of the shots this composition
/// shares, as a prefix, with the last one composed through the same cache. The cache must be
/// used with one surface `z` and one set of models: it checks the grid, the heights' address
/// and the models' addresses and reach radii, and starts afresh when they differ (the caller
/// keeps `z` and the models alive and unchanged while it uses the cache, as a planner does).
#[allow(clippy::too_many_arguments)]
pub fn compose_cached<M: SurfaceDepth>(
    grid: &Grid,
    z: &[f64],
    shots: &[Shot],
    nets: &[&M],
    reach: &[f64],
    params: Params,
    hits: bool,
    mut cache: Option<&mut PassCache>,
) -> Result<Composition> {
    if z.len() != grid.len() {
        return Err(CoreError::arg(
            "surface",
            format!(
                "expected {} heights ({} x {}), got {}",
                grid.len(),
                grid.ny,
                grid.nx,
                z.len()
            ),
        ));
    }
    if nets.is_empty() {
        return Err(CoreError::arg("models", "needs at least one depth model"));
    }
    if reach.len() != nets.len() {
        return Err(CoreError::arg("reach", "one reach radius per model"));
    }
    // A cache that already holds this surface's starting points checked it when it took them.
    let checked = cache.as_deref().is_some_and(|pc| {
        !pc.base.is_empty()
            && pc
                .key
                .as_ref()
                .is_some_and(|k| k.0 == *grid && k.1 == z.as_ptr() as usize && k.2 == z.len())
    });
    if !checked && z.iter().any(|v| v.is_infinite()) {
        return Err(CoreError::arg("surface", "contains an infinite height"));
    }
    for (k, s) in shots.iter().enumerate() {
        s.validate(k, nets.len())?;
    }
    let reuse = match cache.as_deref_mut() {
        Some(pc) => {
            let key = (
                *grid,
                z.as_ptr() as usize,
                z.len(),
                nets.iter()
                    .map(|m| *m as *const M as usize)
                    .collect::<Vec<_>>(),
                reach.iter().map(|r| r.to_bits()).collect::<Vec<_>>(),
            );
            if pc.key.as_ref() != Some(&key) {
                pc.key = Some(key);
                pc.shots.clear();
                pc.passes.clear();
                pc.base.clear();
                pc.base_cos.clear();
                pc.window.clear();
                pc.spare = None;
                pc.generation += 1;
            }
            let n = pc
                .shots
                .iter()
                .zip(shots)
                .take_while(|(a, b)| same_shot(a, b))
                .count()
                .min(pc.passes.len());
            pc.shots.truncate(n);
            for fp in pc.passes.drain(n.min(pc.passes.len())..) {
                if pc.dep_pool.len() < PATCH_POOL {
                    pc.dep_pool.push(fp.dep);
                }
            }
            pc.reused += n;
            n
        }
        None => 0,
    };
    let (parallel, parallel_min) = cache
        .as_deref()
        .map_or((false, 0), |pc| (pc.parallel, pc.parallel_min_nodes));
    let (nx, ny) = (grid.nx, grid.ny);
    // The starting points and their z range: the cache's copy when it has one for this surface
    // (the same values, computed once per surface instead of once per composition).
    let base = cache
        .as_deref_mut()
        .filter(|pc| !pc.base.is_empty())
        .map(|pc| {
            let pts = match pc.spare.take() {
                Some((mut p, boxes)) => {
                    for b in boxes.iter().filter(|b| !b.is_empty()) {
                        for i in b.i0..b.i1 {
                            let r = i * nx;
                            p[r + b.j0..r + b.j1].copy_from_slice(&pc.base[r + b.j0..r + b.j1]);
                        }
                    }
                    p
                }
                None => pc.base.clone(),
            };
            (pts, pc.base_zrange)
        });
    let (mut pts, (mut zmin, zmax)) = match base {
        Some(b) => b,
        None => {
            let mut pts: Vec<[f64; 3]> = Vec::with_capacity(grid.len());
            let (mut zmin, mut zmax) = (f64::INFINITY, f64::NEG_INFINITY);
            for i in 0..ny {
                for j in 0..nx {
                    let h = z[i * nx + j];
                    if h.is_finite() {
                        zmin = zmin.min(h);
                        zmax = zmax.max(h);
                    }
                    pts.push([grid.x(j), grid.y(i), h]);
                }
            }
            if !zmin.is_finite() {
                return Err(CoreError::arg("surface", "has no known height (all NaN)"));
            }
            if let Some(pc) = cache.as_deref_mut() {
                pc.base = pts.clone();
                pc.base_zrange = (zmin, zmax);
                if nets.iter().any(|m| m.has_slope()) {
                    // The expression of the first pass with v = (0, 0, -1), so the same bits.
                    let vv = [0.0, 0.0, -1.0];
                    pc.base_cos = (0..grid.len())
                        .map(|idx| {
                            if !pts[idx][2].is_finite() {
                                return f64::NAN;
                            }
                            let (a, b, _, _) = frame(&pts, grid, idx / nx, idx % nx);
                            let m = cross(&a, &b);
                            -dot(&vv, &m) / dot(&m, &m).sqrt()
                        })
                        .collect();
                }
            }
            (pts, (zmin, zmax))
        }
    };
    let per = params.per_shot();
    let mut pool = cache
        .as_deref_mut()
        .map(|pc| std::mem::take(&mut pc.patch_pool))
        .unwrap_or_default();
    // Which frames are still the starting surface's (with a cache only): the stamps of the
    // nodes this composition moved, and the starting surface's vertical cos theta.
    let (base_cos, mut stamp, serial) = match cache.as_deref_mut() {
        Some(pc) => {
            let mut st = std::mem::take(&mut pc.stamp);
            if st.len() != grid.len() || pc.serial == u32::MAX {
                st.clear();
                st.resize(grid.len(), 0);
                pc.serial = 0;
            }
            pc.serial += 1;
            (std::mem::take(&mut pc.base_cos), st, pc.serial)
        }
        None => (Vec::new(), Vec::new(), 0),
    };
    let track = !stamp.is_empty() && base_cos.len() == grid.len();
    let mut tangents: Vec<Patch> = Vec::with_capacity(per * shots.len());
    let mut owner: Vec<usize> = Vec::new(); // shot of each tangent
    let mut boxes = Vec::with_capacity(shots.len());
    let mut side = 0.0f64;
    let mut sideways = false;
    let mut hit_list = Vec::new();
    // Scratch per shot (the cache's buffers when there is one).
    let mut dep: Vec<Reached> = cache
        .as_deref_mut()
        .and_then(|pc| pc.dep_pool.pop())
        .unwrap_or_default();
    let Scratch {
        // Scratch of the derivative pass: the unit radial direction (I - v v^T)(P - c) / s of
        // each entry of `dep` (zero where s <= S_EPS), and one tangent's new values.
        mut radial,
        mut upd,
        // Scratch of the batched evaluation: s, f(s), f'(s) ...
        mut bdist,
        mut bd,
        mut bg,
        // ... and, with a slope term, cos theta and dd/dcos.
        mut bcos,
        mut bc,
    } = cache
        .as_deref_mut()
        .map(|pc| std::mem::take(&mut pc.scratch))
        .unwrap_or_default();
    // Window-mean tangents (a, b) of each entry of `dep` when the slope is averaged.
    let mut frames: Vec<([f64; 3], [f64; 3])> = Vec::new();
    for (k, shot) in shots.iter().enumerate() {
        let net = nets[shot.model];
        let r = reach[shot.model];
        let v = shot.direction;
        let c = shot.axis_point;
        let bx = if r > 0.0 {
            reach_box(grid, shot, r, (zmin, zmax), side)
        } else {
            IBox {
                i0: 0,
                i1: 0,
                j0: 0,
                j1: 0,
            }
        };
        if hits {
            hit_list.push(axis_hit(grid, &pts, &c, &v, side));
        }
        // Pass 1 on the surface before the shot: depth and partials at every reached node
        // (or the cache's, computed on the same surface for the same shot).
        let slope = net.has_slope();
        let r2 = r * r * (1.0 + 1e-12);
        let cached = k < reuse;
        dep.clear();
        frames.clear();
        let mut any_slope = false;
        if cached {
            if let Some(pc) = cache.as_deref_mut() {
                let fp = &mut pc.passes[k];
                std::mem::swap(&mut dep, &mut fp.dep);
                std::mem::swap(&mut frames, &mut fp.frames);
                any_slope = fp.any_slope;
            }
        }
        // Slope averaged over the model's lateral scale: window means of the per-spacing
        // tangents over the reach box widened by the window (summed-area tables).
        let (kx, ky) = if slope {
            smoothing_halfwidths(net.normal_scale(), grid)
        } else {
            (0, 0)
        };
        let smooth = (kx > 0 || ky > 0) && !bx.is_empty();
        let eb = IBox {
            i0: bx.i0.saturating_sub(ky),
            i1: (bx.i1 + ky).min(ny),
            j0: bx.j0.saturating_sub(kx),
            j1: (bx.j1 + kx).min(nx),
        };
        let sums = if smooth && !cached {
            Some(BoxSums::build(eb, |i, j| {
                if pts[i * nx + j][2].is_finite() {
                    Some(unit_frame(&pts, grid, i, j))
                } else {
                    None
                }
            }))
        } else {
            None
        };
        if !cached {
            dep.reserve(bx.count());
        }
        if !slope && !cached {
            // No slope term: d = f(s) wherever the surface faces; gather the reached nodes,
            // then evaluate the model over them in one vectorised batch.
            bdist.clear();
            for i in bx.i0..bx.i1 {
                for j in bx.j0..bx.j1 {
                    let Some((u, s, ve)) = reached(&pts[i * nx + j], &c, &v, r, r2) else {
                        continue;
                    };
                    dep.push(Reached::pending(i, j, nx, u, s, ve));
                    bdist.push(s);
                }
            }
            bd.resize(bdist.len(), 0.0);
            bg.resize(bdist.len(), 0.0);
            net.flat_batch(&bdist, &mut bd, &mut bg);
            for (q, rd) in dep.iter_mut().enumerate() {
                (rd.d, rd.gs) = (bd[q], bg[q]);
            }
        }
        // One row of the reach box (the slope path): its reached nodes and window-mean tangents.
        let row = |i: usize, dep: &mut Vec<Reached>, frames: &mut Vec<([f64; 3], [f64; 3])>| {
            let mut any = false;
            for j in bx.j0..bx.j1 {
                let Some((u, s, ve)) = reached(&pts[i * nx + j], &c, &v, r, r2) else {
                    continue;
                };
                let cos = if let Some(bs) = &sums {
                    let (a, b) = bs
                        .mean(i, j, kx, ky)
                        .unwrap_or_else(|| unit_frame(&pts, grid, i, j));
                    frames.push((a, b));
                    let m = cross(&a, &b);
                    -dot(&v, &m) / dot(&m, &m).sqrt()
                } else {
                    let (a, b, _, _) = frame(&pts, grid, i, j);
                    let m = cross(&a, &b);
                    -dot(&v, &m) / dot(&m, &m).sqrt()
                };
                let (d, ds, dc) = net.depth_on_surface(s, cos);
                if dc != 0.0 {
                    any = true;
                }
                dep.push(Reached {
                    idx: i * nx + j,
                    i,
                    j,
                    d,
                    gs: ds,
                    gc: dc,
                    u,
                    s,
                    ve,
                });
            }
            any
        };
        let pooled = parallel && bx.count() >= parallel_min && rayon::current_num_threads() > 1;
        if slope && !cached && sums.is_none() && !pooled {
            // Node-scale normals on one thread: gather the reached nodes and their cos theta
            // (the starting surface's where no earlier shot changed the node's frame and the
            // beam is vertical), then the model over them in one batch: the entries of the
            // row loop below, bit for bit (`surface_batch` is `depth_on_surface`).
            let vert = track && v[0].to_bits() == 0 && v[1].to_bits() == 0 && v[2] == -1.0;
            let st = &stamp;
            let clean = |i: usize, j: usize| -> bool {
                let idx = i * nx + j;
                st[idx] != serial
                    && (j == 0 || st[idx - 1] != serial)
                    && (j + 1 >= nx || st[idx + 1] != serial)
                    && (i == 0 || st[idx - nx] != serial)
                    && (i + 1 >= ny || st[idx + nx] != serial)
            };
            bdist.clear();
            bcos.clear();
            for i in bx.i0..bx.i1 {
                for j in bx.j0..bx.j1 {
                    let Some((u, s, ve)) = reached(&pts[i * nx + j], &c, &v, r, r2) else {
                        continue;
                    };
                    let cos = if vert && clean(i, j) {
                        base_cos[i * nx + j]
                    } else {
                        let (a, b, _, _) = frame(&pts, grid, i, j);
                        let m = cross(&a, &b);
                        -dot(&v, &m) / dot(&m, &m).sqrt()
                    };
                    dep.push(Reached::pending(i, j, nx, u, s, ve));
                    bdist.push(s);
                    bcos.push(cos);
                }
            }
            let n = bdist.len();
            bd.resize(n, 0.0);
            bg.resize(n, 0.0);
            bc.resize(n, 0.0);
            net.surface_batch(&bdist, &bcos, &mut bd, &mut bg, &mut bc);
            for (q, rd) in dep.iter_mut().enumerate() {
                any_slope |= bc[q] != 0.0;
                (rd.d, rd.gs, rd.gc) = (bd[q], bg[q], bc[q]);
            }
        } else if slope && !cached {
            // (One thread: the serial loop, without the chunks' copies; the same entries.)
            if pooled {
                // Rows in fixed chunks on rayon's pool, joined in row order: the same entries
                // in the same order as the serial loop, whatever the thread count.
                let rows: Vec<usize> = (bx.i0..bx.i1).collect();
                let parts: Vec<_> = rows
                    .par_chunks(PARALLEL_ROWS)
                    .map(|chunk| {
                        let (mut d, mut f, mut any) = (Vec::new(), Vec::new(), false);
                        for &i in chunk {
                            any |= row(i, &mut d, &mut f);
                        }
                        (d, f, any)
                    })
                    .collect();
                for (d, f, any) in parts {
                    dep.extend_from_slice(&d);
                    frames.extend_from_slice(&f);
                    any_slope |= any;
                }
            } else {
                for i in bx.i0..bx.i1 {
                    any_slope |= row(i, &mut dep, &mut frames);
                }
            }
        }
        // Tangents of this shot's own parameters start at zero on its reach box.
        if per > 0 {
            for _ in 0..per {
                tangents.push(Patch::new(bx, &mut pool));
                owner.push(k);
            }
        }
        // Derivative pass (reads the points before the move).
        let vertical = v[0] == 0.0 && v[1] == 0.0;
        if per > 0 && !dep.is_empty() {
            let pd = shot_param_derivs(shot, params);
            radial.clear();
            radial.extend(dep.iter().map(|r| {
                if r.s > S_EPS {
                    [r.u[0] / r.s, r.u[1] / r.s, r.u[2] / r.s]
                } else {
                    [0.0; 3]
                }
            }));
            for (t, patch) in tangents.iter_mut().enumerate() {
                let own = owner[t] == k;
                let inter = patch.b.intersect(&bx);
                if !own
                    && (inter.is_empty()
                        || (!any_slope && vertical && !patch.lateral)
                        || (params == Params::PositionOwn && vertical && !patch.lateral))
                {
                    continue;
                }
                if any_slope {
                    // The normal spreads a tangent by one node (plus the averaging window).
                    let grown = patch.b.dilate(1 + kx.max(ky), grid).intersect(&bx);
                    patch.grow(grown, &mut pool);
                }
                let (dcp, dvp) = if own {
                    pd[t % per]
                } else {
                    ([0.0; 3], [0.0; 3])
                };
                // A shot's own tangent is zero on the surface it lands on, so the normal's
                // derivative vanishes there; with a fixed direction (dv = 0) cos theta then does
                // not move with the shot's own parameters at all.
                let still_normal = own && dvp == [0.0; 3];
                // Window means of the tangent's per-spacing differences (same nodes, same
                // counts as the values: the mean of the derivative is the derivative of the mean).
                let dsums = if smooth && any_slope && !still_normal {
                    let pr = &*patch;
                    Some(BoxSums::build(eb, |i, j| {
                        if !pts[i * nx + j][2].is_finite() {
                            return None;
                        }
                        let (_, _, (jl, jh), (il, ih)) = frame(&pts, grid, i, j);
                        let da = if jh > jl {
                            let t = sub(&pr.get(i, jh), &pr.get(i, jl));
                            let f = 1.0 / (jh - jl) as f64;
                            [t[0] * f, t[1] * f, t[2] * f]
                        } else {
                            [0.0; 3]
                        };
                        let db = if ih > il {
                            let t = sub(&pr.get(ih, j), &pr.get(il, j));
                            let f = 1.0 / (ih - il) as f64;
                            [t[0] * f, t[1] * f, t[2] * f]
                        } else {
                            [0.0; 3]
                        };
                        Some((da, db))
                    }))
                } else {
                    None
                };
                if still_normal {
                    // A shot's own position tangent (dv = 0): zero before the shot, so
                    // tp = 0 and cos theta does not move; written straight into its patch
                    // (its box is the reach box, which holds every reached node). The same
                    // operations as the general loop below, so the same bits.
                    let (b, w) = (patch.b, patch.b.width());
                    let tp = [0.0f64; 3];
                    let mut lateral = false;
                    for (r, sh) in dep.iter().zip(radial.iter()) {
                        let mut dsv = 0.0;
                        if r.s > S_EPS {
                            dsv = dot(sh, &sub(&tp, &dcp)) - r.ve * dot(sh, &dvp);
                        }
                        let dcos = 0.0;
                        let dd = r.gs * dsv + r.gc * dcos;
                        let nt = [
                            tp[0] + dd * v[0] + r.d * dvp[0],
                            tp[1] + dd * v[1] + r.d * dvp[1],
                            tp[2] + dd * v[2] + r.d * dvp[2],
                        ];
                        lateral |= nt[0] != 0.0 || nt[1] != 0.0;
                        patch.v[(r.i - b.i0) * w + (r.j - b.j0)] = nt;
                    }
                    patch.lateral |= lateral;
                    continue;
                }
                upd.clear();
                for (e_k, (r, sh)) in dep.iter().zip(radial.iter()).enumerate() {
                    let (i, j, d, gs, gc, s) = (r.i, r.j, r.d, r.gs, r.gc, r.s);
                    let tp = patch.get(i, j);
                    let ve = r.ve;
                    let mut dsv = 0.0;
                    if s > S_EPS {
                        dsv = dot(sh, &sub(&tp, &dcp)) - ve * dot(sh, &dvp);
                    }
                    let mut dcos = 0.0;
                    if gc != 0.0 && !still_normal {
                        let (a, b, da, db) = if let (Some(ds), Some(&(a, b))) =
                            (&dsums, frames.get(e_k))
                        {
                            let (da, db) = ds.mean(i, j, kx, ky).unwrap_or(([0.0; 3], [0.0; 3]));
                            (a, b, da, db)
                        } else {
                            let (a, b, (jl, jh), (il, ih)) = frame(&pts, grid, i, j);
                            let da = if jl == jh {
                                [0.0; 3]
                            } else {
                                sub(&patch.get(i, jh), &patch.get(i, jl))
                            };
                            let db = if il == ih {
                                [0.0; 3]
                            } else {
                                sub(&patch.get(ih, j), &patch.get(il, j))
                            };
                            (a, b, da, db)
                        };
                        let m = cross(&a, &b);
                        let mn = dot(&m, &m).sqrt();
                        let n = [m[0] / mn, m[1] / mn, m[2] / mn];
                        let x1 = cross(&da, &b);
                        let x2 = cross(&a, &db);
                        let dm = [x1[0] + x2[0], x1[1] + x2[1], x1[2] + x2[2]];
                        let ndm = dot(&n, &dm);
                        let dn = [
                            (dm[0] - n[0] * ndm) / mn,
                            (dm[1] - n[1] * ndm) / mn,
                            (dm[2] - n[2] * ndm) / mn,
                        ];
                        dcos = -(dot(&dvp, &n) + dot(&v, &dn));
                    }
                    let dd = gs * dsv + gc * dcos;
                    let nt = [
                        tp[0] + dd * v[0] + d * dvp[0],
                        tp[1] + dd * v[1] + d * dvp[1],
                        tp[2] + dd * v[2] + d * dvp[2],
                    ];
                    upd.push(nt);
                }
                for (r, nt) in dep.iter().zip(upd.iter()) {
                    let (i, j) = (r.i, r.j);
                    if nt[0] != 0.0 || nt[1] != 0.0 {
                        patch.lateral = true;
                    }
                    if patch.b.contains(i, j) {
                        let w = patch.b.width();
                        patch.v[(i - patch.b.i0) * w + (j - patch.b.j0)] = *nt;
                    }
                }
            }
        }
        // Move the points.
        let lat = (v[0] * v[0] + v[1] * v[1]).sqrt();
        for &Reached { idx, d, .. } in dep.iter() {
            if track && d != 0.0 {
                stamp[idx] = serial;
            }
            let p = &mut pts[idx];
            p[0] += d * v[0];
            p[1] += d * v[1];
            p[2] += d * v[2];
            if p[2] < zmin {
                zmin = p[2];
            }
            if lat > 0.0 && d != 0.0 {
                sideways = true;
                side = side.max(d.abs() * lat);
            }
        }
        boxes.push(if dep.is_empty() {
            IBox {
                i0: 0,
                i1: 0,
                j0: 0,
                j1: 0,
            }
        } else {
            bx
        });
        if let Some(pc) = cache.as_deref_mut() {
            if cached {
                // Back into the cache (the scratch buffers come back too).
                let fp = &mut pc.passes[k];
                std::mem::swap(&mut dep, &mut fp.dep);
                std::mem::swap(&mut frames, &mut fp.frames);
            } else {
                let spare = pc.dep_pool.pop().unwrap_or_default();
                pc.passes.push(FirstPass {
                    dep: std::mem::replace(&mut dep, spare),
                    frames: std::mem::take(&mut frames),
                    any_slope,
                });
                pc.shots.push(*shot);
            }
        }
    }
    let origin = match cache {
        Some(pc) => {
            pc.patch_pool = pool;
            pc.base_cos = base_cos;
            pc.stamp = stamp;
            if pc.dep_pool.len() < PATCH_POOL {
                pc.dep_pool.push(dep);
            }
            pc.scratch = Scratch {
                radial,
                upd,
                bdist,
                bd,
                bg,
                bcos,
                bc,
            };
            pc.generation
        }
        None => 0,
    };
    Ok(Composition {
        points: pts,
        tangents,
        reach_boxes: boxes,
        moved_sideways: sideways,
        max_sideways: side,
        hits: hit_list,
        origin,
    })
}

/// The height map of the Lagrangian surface on the grid: the points' z when nothing moved
/// sideways, else the upper envelope of the moved surface's triangles at every node (NaN at a
/// node no triangle covers, e.g. where the edge of the surface moved inwards).
pub fn height_map(grid: &Grid, comp: &Composition) -> Vec<f64> {
    let pts = &comp.points;
    if !comp.moved_sideways {
        return pts.iter().map(|p| p[2]).collect();
    }
    let (nx, ny) = (grid.nx, grid.ny);
    let mut out = vec![f64::NEG_INFINITY; grid.len()];
    let eps = 1e-9;
    let mut tri = |a: [f64; 3], b: [f64; 3], c: [f64; 3]| {
        if !(a[2].is_finite() && b[2].is_finite() && c[2].is_finite()) {
            return;
        }
        let det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
        if det.abs() < 1e-18 {
            return;
        }
        let xl = a[0].min(b[0]).min(c[0]);
        let xh = a[0].max(b[0]).max(c[0]);
        let yl = a[1].min(b[1]).min(c[1]);
        let yh = a[1].max(b[1]).max(c[1]);
        let j0 = (((xl - grid.x0) / grid.dx - eps).ceil().max(0.0)) as usize;
        let j1 = (((xh - grid.x0) / grid.dx + eps)
            .floor()
            .min((nx - 1) as f64)) as isize;
        let i0 = (((yl - grid.y0) / grid.dy - eps).ceil().max(0.0)) as usize;
        let i1 = (((yh - grid.y0) / grid.dy + eps)
            .floor()
            .min((ny - 1) as f64)) as isize;
        if j1 < 0 || i1 < 0 {
            return;
        }
        for i in i0..=(i1 as usize) {
            for j in j0..=(j1 as usize) {
                let (x, y) = (grid.x(j), grid.y(i));
                let l1 = ((b[0] - x) * (c[1] - y) - (c[0] - x) * (b[1] - y)) / det;
                let l2 = ((c[0] - x) * (a[1] - y) - (a[0] - x) * (c[1] - y)) / det;
                let l3 = 1.0 - l1 - l2;
                let tol = -1e-9;
                if l1 >= tol && l2 >= tol && l3 >= tol {
                    let h = l1 * a[2] + l2 * b[2] + l3 * c[2];
                    let o = &mut out[i * nx + j];
                    if h > *o {
                        *o = h;
                    }
                }
            }
        }
    };
    for i in 0..ny - 1 {
        for j in 0..nx - 1 {
            let p00 = pts[i * nx + j];
            let p01 = pts[i * nx + j + 1];
            let p10 = pts[(i + 1) * nx + j];
            let p11 = pts[(i + 1) * nx + j + 1];
            tri(p00, p01, p11);
            tri(p00, p11, p10);
        }
    }
    out.iter()
        .map(|v| if v.is_finite() { *v } else { f64::NAN })
        .collect()
}

/// Where the beam axis through `c` along `v` first meets the Lagrangian surface `pts` (the
/// highest crossing along the axis), searched among the cells near the axis (`pad`: the largest
/// sideways displacement of a point, mm).
/// None when the axis misses the surface.
pub fn axis_hit(
    grid: &Grid,
    pts: &[[f64; 3]],
    c: &[f64; 3],
    v: &[f64; 3],
    pad: f64,
) -> Option<[f64; 3]> {
    let (nx, ny) = (grid.nx, grid.ny);
    let mut best: Option<(f64, [f64; 3])> = None;
    let mut test = |a: [f64; 3], b: [f64; 3], cc: [f64; 3]| {
        if !(a[2].is_finite() && b[2].is_finite() && cc[2].is_finite()) {
            return;
        }
        // Moller-Trumbore with the ray c + t v, t over the reals.
        let e1 = sub(&b, &a);
        let e2 = sub(&cc, &a);
        let pv = cross(v, &e2);
        let det = dot(&e1, &pv);
        if det.abs() < 1e-18 {
            return;
        }
        let tv = sub(c, &a);
        let uu = dot(&tv, &pv) / det;
        if !(-1e-9..=1.0 + 1e-9).contains(&uu) {
            return;
        }
        let qv = cross(&tv, &e1);
        let vv = dot(v, &qv) / det;
        if vv < -1e-9 || uu + vv > 1.0 + 1e-9 {
            return;
        }
        let t = dot(&e2, &qv) / det;
        // Highest crossing = smallest t (v points down).
        if best.map(|(bt, _)| t < bt).unwrap_or(true) {
            best = Some((t, [c[0] + t * v[0], c[1] + t * v[1], c[2] + t * v[2]]));
        }
    };
    // Candidate cells: those whose points' xy bounding box can contain the axis's xy at their z,
    // within the axis's footprint over the surface's z range widened by `pad` (sideways moves).
    let (mut zl, mut zh) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in pts {
        if p[2].is_finite() {
            zl = zl.min(p[2]);
            zh = zh.max(p[2]);
        }
    }
    if !zl.is_finite() {
        return None;
    }
    let probe = Shot {
        axis_point: *c,
        direction: *v,
        model: 0,
    };
    let bx = reach_box(grid, &probe, 2.0 * grid.dx.max(grid.dy), (zl, zh), pad);
    for i in bx.i0..bx.i1.min(ny - 1) {
        for j in bx.j0..bx.j1.min(nx - 1) {
            let q = [
                pts[i * nx + j],
                pts[i * nx + j + 1],
                pts[(i + 1) * nx + j],
                pts[(i + 1) * nx + j + 1],
            ];
            let zl = q.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
            let zh = q.iter().map(|p| p[2]).fold(f64::NEG_INFINITY, f64::max);
            if !(zl.is_finite() && zh.is_finite()) {
                continue;
            }
            let t0 = (zl - c[2]) / v[2];
            let t1 = (zh - c[2]) / v[2];
            let (xa, xb) = (c[0] + t0 * v[0], c[0] + t1 * v[0]);
            let (ya, yb) = (c[1] + t0 * v[1], c[1] + t1 * v[1]);
            let xl = q.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min);
            let xh = q.iter().map(|p| p[0]).fold(f64::NEG_INFINITY, f64::max);
            let yl = q.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min);
            let yh = q.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max);
            if xa.max(xb) < xl - 1e-9
                || xa.min(xb) > xh + 1e-9
                || ya.max(yb) < yl - 1e-9
                || ya.min(yb) > yh + 1e-9
            {
                continue;
            }
            test(q[0], q[1], q[3]);
            test(q[0], q[3], q[2]);
        }
    }
    best.map(|(_, p)| p)
}
