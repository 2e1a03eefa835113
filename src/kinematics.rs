//! Forward kinematics of one laser shot and its analytical Jacobian.
//!
//! Laser configuration X = (p_c, v_c). For a pre-ablation point p_k (spec section 1):
//!
//! ```text
//! p_o    = p_c - L v_c                      (L = 1)
//! p_proj = p_k - [v.(p_k - p_o) / |v|^2] v  (projection on the laser incident plane)
//! s_k    = |p_proj - p_o| = |P (p_k - p_c)|,  P = I - v v^T / |v|^2
//! d_k    = f(s_k)
//! q_k    = p_k + d_k v_c
//! ```
//!
//! With a = p_k - p_c, t = v.a / |v|^2, e = a - t v, s = |e| and e_hat = e / s:
//!
//! ```text
//! ds/dp_c = -e_hat^T            ds/dv_c = -t e_hat^T
//! dq/dX   = v G^T + d [0 | I],  G = -f'(s) (e_hat, t e_hat)   (3 x 6, X = (p_c, v_c))
//! ```
//!
//! (the paper's appendix has the opposite sign for ds/dp_c: it leaves out that
//! p_o moves with p_c). At s below [`S_EPS`] the distance is not differentiable
//! and the zero subgradient is used (e_hat = 0).
//!
//! Each 3x6 block is a rank-one term plus d [0 | I], so the Gauss-Newton
//! products J^T J and J^T r are accumulated in one O(M) pass without building J.

use crate::depth::{DepthNet, BLOCK};
use crate::error::{check_finite, CoreError, Result};
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Lever length L between the laser origin p_o and the centre p_c (mm).
pub const LEVER: f64 = 1.0;
/// Below this distance to the beam axis (mm) ds/dX is taken as the zero subgradient.
pub const S_EPS: f64 = 1e-12;
/// Incident vectors shorter than this are rejected as degenerate.
pub const MIN_DIRECTION_NORM: f64 = 1e-8;
/// Point counts from which the kernels split work over rayon's pool.
pub const PARALLEL_THRESHOLD: usize = 32_768;
/// Fixed chunk size for parallel reductions: results do not depend on the thread count.
const CHUNK: usize = 8_192;

/// A validated laser configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    pub center: Vector3<f64>,
    pub direction: Vector3<f64>,
}

impl Config {
    pub fn new(center: [f64; 3], direction: [f64; 3]) -> Result<Self> {
        check_finite("center", &center)?;
        check_finite("direction", &direction)?;
        let v = Vector3::from(direction);
        let vv = v.norm_squared();
        if !vv.is_finite() {
            return Err(CoreError::arg(
                "direction",
                format!(
                    "incident vector {direction:?} is too long for float64 (|v|^2 overflows); pass a unit vector"
                ),
            ));
        }
        if v.norm() < MIN_DIRECTION_NORM {
            return Err(CoreError::arg(
                "direction",
                format!(
                    "incident vector has norm {:.3e}, below {MIN_DIRECTION_NORM:e}: no beam axis",
                    v.norm()
                ),
            ));
        }
        Ok(Config {
            center: Vector3::from(center),
            direction: v,
        })
    }

    /// From X = (p_c, v_c) as a 6-vector.
    pub fn from_x(x: &[f64; 6]) -> Result<Self> {
        Config::new([x[0], x[1], x[2]], [x[3], x[4], x[5]])
    }

    pub fn x(&self) -> [f64; 6] {
        let (c, v) = (self.center, self.direction);
        [c.x, c.y, c.z, v.x, v.y, v.z]
    }
}

/// Output of the forward kinematics.
#[derive(Debug, Clone, Default)]
pub struct Cavity {
    /// Post-ablation points q_k.
    pub points: Vec<[f64; 3]>,
    /// Depth of cut d_k = f(s_k).
    pub depth: Vec<f64>,
    /// Distance to the laser centre (beam axis) s_k.
    pub s: Vec<f64>,
}

/// Gauss-Newton products for F(X) = sum_k |q_k(X) - q*_k|^2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalEquations {
    /// J^T J (6x6).
    pub jtj: Matrix6<f64>,
    /// J^T r (6); the gradient of F is 2 J^T r.
    pub jtr: Vector6<f64>,
    /// F = sum |r_k|^2 (no factor 1/2).
    pub cost: f64,
}

/// Validates a point set: non-empty, finite.
pub fn check_points(arg: &str, points: &[[f64; 3]]) -> Result<()> {
    if points.is_empty() {
        return Err(CoreError::arg(
            arg,
            "expected (M, 3) with M >= 1, got M = 0",
        ));
    }
    // One branch-free pass (x * 0 is NaN exactly for non-finite x, and NaN survives the sum),
    // then a search for the row only when something is not finite.
    let flat = points.as_flattened();
    let mut acc = [0.0_f64; 8];
    let chunks = flat.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            acc[i] += c[i] * 0.0;
        }
    }
    let probe = acc.iter().sum::<f64>() + rest.iter().map(|v| v * 0.0).sum::<f64>();
    if probe == 0.0 {
        return Ok(());
    }
    for (k, p) in points.iter().enumerate() {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            return Err(CoreError::arg(
                arg,
                format!("row {k} holds a non-finite value {p:?}"),
            ));
        }
    }
    Ok(())
}

/// Validates pre-ablation points and their targets q*_k: both non-empty and finite, one target per point.
pub fn check_correspondences(points: &[[f64; 3]], targets: &[[f64; 3]]) -> Result<()> {
    check_points("pre_points", points)?;
    check_points("targets", targets)?;
    if points.len() != targets.len() {
        return Err(CoreError::arg(
            "targets",
            format!(
                "expected ({}, 3) like pre_points, got ({}, 3)",
                points.len(),
                targets.len()
            ),
        ));
    }
    Ok(())
}

/// Per-point quantities of one block of points (at most [`BLOCK`]), structure-of-arrays
/// so that the loops over points vectorise: e_hat = P(p - p_c)/s (zero on the axis), s, t,
/// d = f(s) and f'(s).
struct Block {
    n: usize,
    ex: [f64; BLOCK],
    ey: [f64; BLOCK],
    ez: [f64; BLOCK],
    s: [f64; BLOCK],
    t: [f64; BLOCK],
    d: [f64; BLOCK],
    fp: [f64; BLOCK],
}

impl Block {
    fn new() -> Self {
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
    fn fill(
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

fn use_parallel(m: usize, parallel: bool) -> bool {
    parallel && m >= PARALLEL_THRESHOLD
}

/// What [`evaluate`] computes: depth and s always, q and the Jacobian on request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Want {
    pub points: bool,
    pub jacobian: bool,
}

/// Output of [`evaluate`], flat row-major buffers ready to hand to numpy without a copy.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Evaluation {
    /// q_k, (M, 3) row-major; empty unless asked for.
    pub points: Vec<f64>,
    /// d_k = f(s_k), (M,).
    pub depth: Vec<f64>,
    /// s_k, (M,).
    pub s: Vec<f64>,
    /// dq_k/dX, (M, 3, 6) row-major; empty unless asked for.
    pub jacobian: Vec<f64>,
}

#[inline(always)]
fn point_q(b: &Block, i: usize, p: &[f64; 3], v: &Vector3<f64>) -> [f64; 3] {
    let d = b.d[i];
    [p[0] + d * v.x, p[1] + d * v.y, p[2] + d * v.z]
}

/// Point i's 3x6 block v G^T + d [0 | I], G = -f' (e_hat, t e_hat), row-major.
#[inline(always)]
fn point_jacobian(b: &Block, i: usize, v: &Vector3<f64>) -> [f64; 18] {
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

/// Output buffers of [`evaluate_into`], possibly uninitialised (numpy's `empty`, a Vec's
/// spare capacity): when it returns `Ok`, every element has been written. `depth` and `s`
/// hold M values; `points` is empty or 3M long (q, (M, 3) row-major); `jacobian` is empty
/// or 18M long (dq/dX, (M, 3, 6) row-major).
pub struct Outputs<'a> {
    pub depth: &'a mut [MaybeUninit<f64>],
    pub s: &'a mut [MaybeUninit<f64>],
    pub points: &'a mut [MaybeUninit<f64>],
    pub jacobian: &'a mut [MaybeUninit<f64>],
}

#[inline(always)]
fn put(dst: &mut [MaybeUninit<f64>], src: &[f64]) {
    for (d, &x) in dst.iter_mut().zip(src) {
        d.write(x);
    }
}

/// 0 for a finite x, NaN for an infinite or NaN one (inf * 0 = NaN): summed over outputs,
/// a branch-free finiteness check that vectorises.
#[inline(always)]
fn poison(x: f64) -> f64 {
    x * 0.0
}

/// One serial run over `pts` into outputs of matching length; false if any output is not finite.
#[inline(always)]
fn run_body(
    pts: &[[f64; 3]],
    c: &Vector3<f64>,
    v: &Vector3<f64>,
    inv_vv: f64,
    net: &DepthNet,
    out: Outputs<'_>,
) -> bool {
    let Outputs {
        depth,
        s,
        points: q,
        jacobian: jac,
    } = out;
    if jac.is_empty() {
        return fk_body(pts, c, v, inv_vv, net, depth, s, q);
    }
    // poison(x) is 0 for a finite x and NaN otherwise: one branch-free sum per output checks
    // every value returned (s, d, q, J), not only the depth.
    let mut chk = 0.0;
    let mut b = Block::new();
    for (k0, pb) in pts.chunks(BLOCK).enumerate().map(|(n, pb)| (n * BLOCK, pb)) {
        b.fill(pb, c, v, inv_vv, net);
        let n = b.n;
        for i in 0..n {
            chk += poison(b.d[i]) + poison(b.s[i]);
        }
        put(&mut depth[k0..k0 + n], &b.d[..n]);
        put(&mut s[k0..k0 + n], &b.s[..n]);
        // Fixed-size rows, so that each point is a few stores rather than a memcpy call.
        if !q.is_empty() {
            let rows = q[3 * k0..3 * (k0 + n)].as_chunks_mut::<3>().0;
            for (i, (row, p)) in rows.iter_mut().zip(pb).enumerate() {
                let r = point_q(&b, i, p, v);
                chk += poison(r[0]) + poison(r[1]) + poison(r[2]);
                *row = r.map(MaybeUninit::new);
            }
        }
        if !jac.is_empty() {
            let rows = jac[18 * k0..18 * (k0 + n)].as_chunks_mut::<18>().0;
            for (i, row) in rows.iter_mut().enumerate() {
                let r = point_jacobian(&b, i, v);
                chk += r.iter().map(|&x| poison(x)).sum::<f64>();
                *row = r.map(MaybeUninit::new);
            }
        }
    }
    chk == 0.0
}

/// The forward kinematics alone (no Jacobian): only s and f(s) per point (no unit vector
/// e_hat, no f'), the same arithmetic as [`run_body`]'s for d, s and q, so the same bits.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn fk_body(
    pts: &[[f64; 3]],
    c: &Vector3<f64>,
    v: &Vector3<f64>,
    inv_vv: f64,
    net: &DepthNet,
    depth: &mut [MaybeUninit<f64>],
    s: &mut [MaybeUninit<f64>],
    q: &mut [MaybeUninit<f64>],
) -> bool {
    let mut chk = 0.0;
    let mut sb = [0.0; BLOCK];
    let mut db = [0.0; BLOCK];
    for (k0, pb) in pts.chunks(BLOCK).enumerate().map(|(n, pb)| (n * BLOCK, pb)) {
        let n = pb.len();
        let (ss, ds) = (&mut sb[..n], &mut db[..n]);
        for i in 0..n {
            let p = &pb[i];
            let (ax, ay, az) = (p[0] - c.x, p[1] - c.y, p[2] - c.z);
            let t = (v.x * ax + v.y * ay + v.z * az) * inv_vv;
            let (ex, ey, ez) = (ax - t * v.x, ay - t * v.y, az - t * v.z);
            ss[i] = (ex * ex + ey * ey + ez * ez).sqrt();
        }
        net.values_into(ss, ds);
        for i in 0..n {
            chk += poison(ds[i]) + poison(ss[i]);
        }
        put(&mut depth[k0..k0 + n], ds);
        put(&mut s[k0..k0 + n], ss);
        if !q.is_empty() {
            let rows = q[3 * k0..3 * (k0 + n)].as_chunks_mut::<3>().0;
            for ((row, p), &d) in rows.iter_mut().zip(pb).zip(ds.iter()) {
                let r = [p[0] + d * v.x, p[1] + d * v.y, p[2] + d * v.z];
                chk += poison(r[0]) + poison(r[1]) + poison(r[2]);
                *row = r.map(MaybeUninit::new);
            }
        }
    }
    chk == 0.0
}

/// Defines `$name`, which runs `$body` compiled for AVX2 when the CPU has it (checked at
/// run time, once per call) and the baseline build otherwise. No FMA is enabled and no
/// sum is reordered, so both builds give the same bits; only the vector width differs.
macro_rules! simd_dispatch {
    ($(#[$m:meta])* fn $name:ident => $body:ident ($($a:ident: $t:ty),* $(,)?) -> $r:ty) => {
        $(#[$m])*
        fn $name($($a: $t),*) -> $r {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn avx2($($a: $t),*) -> $r {
                    $body($($a),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports AVX2, checked on the line above.
                    return unsafe { avx2($($a),*) };
                }
            }
            $body($($a),*)
        }
    };
}

simd_dispatch! {
    /// [`run_body`] at the widest vector width the CPU offers.
    fn run => run_body(
        pts: &[[f64; 3]],
        c: &Vector3<f64>,
        v: &Vector3<f64>,
        inv_vv: f64,
        net: &DepthNet,
        out: Outputs<'_>,
    ) -> bool
}

fn check_len(arg: &str, got: usize, want: &[usize]) -> Result<()> {
    if want.contains(&got) {
        return Ok(());
    }
    let w: Vec<String> = want.iter().map(|n| n.to_string()).collect();
    Err(CoreError::arg(
        arg,
        format!(
            "output buffer holds {got} values, expected {}",
            w.join(" or ")
        ),
    ))
}

/// Forward kinematics (and, if asked, the Jacobian) of all points in one pass into
/// caller-owned buffers: they share s, f and f'. Large M with `parallel` splits the work
/// over rayon's pool in fixed chunks (the numbers do not depend on the thread count).
pub fn evaluate_into(
    points: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
    parallel: bool,
    out: Outputs<'_>,
) -> Result<()> {
    check_points("pre_points", points)?;
    let m = points.len();
    check_len("depth", out.depth.len(), &[m])?;
    check_len("s", out.s.len(), &[m])?;
    check_len("points", out.points.len(), &[0, 3 * m])?;
    check_len("jacobian", out.jacobian.len(), &[0, 18 * m])?;
    let (c, v) = (cfg.center, cfg.direction);
    let inv_vv = 1.0 / v.norm_squared();
    let finite = if use_parallel(m, parallel) {
        let qw = out.points.len() / m;
        let jw = out.jacobian.len() / m;
        // Chunks of empty buffers are never yielded, so zip them through padded iterators.
        let mut q_chunks: Vec<_> = out.points.chunks_mut((qw * CHUNK).max(1)).collect();
        let mut j_chunks: Vec<_> = out.jacobian.chunks_mut((jw * CHUNK).max(1)).collect();
        q_chunks.resize_with(m.div_ceil(CHUNK), || &mut []);
        j_chunks.resize_with(m.div_ceil(CHUNK), || &mut []);
        points
            .par_chunks(CHUNK)
            .zip(out.depth.par_chunks_mut(CHUNK))
            .zip(out.s.par_chunks_mut(CHUNK))
            .zip(q_chunks.into_par_iter())
            .zip(j_chunks.into_par_iter())
            .map(|((((pc, depth), s), points), jacobian)| {
                let o = Outputs {
                    depth,
                    s,
                    points,
                    jacobian,
                };
                run(pc, &c, &v, inv_vv, net, o)
            })
            .reduce(|| true, |a, b| a && b)
    } else {
        run(points, &c, &v, inv_vv, net, out)
    };
    if !finite {
        return Err(CoreError::Numerical(
            "result is not finite (s, depth, q or Jacobian): the points are too far from the beam axis for float64 \
             (|p - p_c| above ~1e154 mm) or for the depth model"
                .into(),
        ));
    }
    Ok(())
}

/// [`evaluate_into`] into fresh buffers (nothing is zero-filled first).
pub fn evaluate(
    points: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
    parallel: bool,
    want: Want,
) -> Result<Evaluation> {
    let m = points.len();
    let nq = if want.points { 3 * m } else { 0 };
    let nj = if want.jacobian { 18 * m } else { 0 };
    let mut e = Evaluation {
        points: Vec::with_capacity(nq),
        depth: Vec::with_capacity(m),
        s: Vec::with_capacity(m),
        jacobian: Vec::with_capacity(nj),
    };
    evaluate_into(
        points,
        cfg,
        net,
        parallel,
        Outputs {
            depth: &mut e.depth.spare_capacity_mut()[..m],
            s: &mut e.s.spare_capacity_mut()[..m],
            points: &mut e.points.spare_capacity_mut()[..nq],
            jacobian: &mut e.jacobian.spare_capacity_mut()[..nj],
        },
    )?;
    // SAFETY: evaluate_into returned Ok, so it wrote the first m, nq and nj elements of
    // these buffers, whose capacities are at least that.
    unsafe {
        e.depth.set_len(m);
        e.s.set_len(m);
        e.points.set_len(nq);
        e.jacobian.set_len(nj);
    }
    Ok(e)
}

/// Forward kinematics for all points. `parallel` lets large M use rayon's pool.
pub fn forward(
    points: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
    parallel: bool,
) -> Result<Cavity> {
    let e = evaluate(
        points,
        cfg,
        net,
        parallel,
        Want {
            points: true,
            jacobian: false,
        },
    )?;
    Ok(Cavity {
        points: e
            .points
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect(),
        depth: e.depth,
        s: e.s,
    })
}

/// The full Jacobian dq/dX, one 3x6 block per point (columns p_c x, y, z, v_c x, y, z).
pub fn jacobian(
    points: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
    parallel: bool,
) -> Result<Vec<[[f64; 6]; 3]>> {
    let e = evaluate(
        points,
        cfg,
        net,
        parallel,
        Want {
            points: false,
            jacobian: true,
        },
    )?;
    Ok(e.jacobian
        .chunks_exact(18)
        .map(|b| {
            let mut o = [[0.0; 6]; 3];
            for i in 0..3 {
                o[i].copy_from_slice(&b[6 * i..6 * i + 6]);
            }
            o
        })
        .collect())
}

/// Partial sums of the normal equations over a run of points.
#[derive(Clone, Copy)]
struct Accum {
    a1: Matrix3<f64>,   // sum f'^2 e e^T
    a2: Matrix3<f64>,   // sum f'^2 t e e^T
    a3: Matrix3<f64>,   // sum f'^2 t^2 e e^T
    gsum: Vector6<f64>, // sum d G
    d2: f64,            // sum d^2
    jtr: Vector6<f64>,
    cost: f64,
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
    fn accumulate => accumulate_body(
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
fn accumulate_body(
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
        let parts: Vec<Accum> = points
            .par_chunks(CHUNK)
            .zip(targets.par_chunks(CHUNK))
            .map(|(p, q)| accumulate(p, q, &c, &v, net))
            .collect();
        parts.iter().fold(Accum::zero(), |a, b| a.add(b))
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
    fn cost_part => cost_part_body(
        ps: &[[f64; 3]],
        qs: &[[f64; 3]],
        c: &Vector3<f64>,
        v: &Vector3<f64>,
        net: &DepthNet,
    ) -> f64
}

/// sum |q_k - q*_k|^2 over one run of points.
#[inline(always)]
fn cost_part_body(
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
        let parts: Vec<f64> = points
            .par_chunks(CHUNK)
            .zip(targets.par_chunks(CHUNK))
            .map(|(p, q)| part(p, q))
            .collect();
        parts.iter().sum()
    } else {
        part(points, targets)
    }
}

/// Forward kinematics with the slope term, for a pre-surface of known upward normals n_k:
/// d_k = g(s_k, c_k) with c_k = -v_hat . n_k/|n_k| ([`DepthNet::depth_on_surface`]), and,
/// when `want_jacobian`, dq/dX per point (18 values, row-major 3 x 6):
///
/// ```text
/// dc/dp_c = 0,   dc/dv = -n/|v| + (v.n) v/|v|^3        (n unit)
/// dq/dX   = v (g_s ds/dX + g_c dc/dX) + d [0 | I]
/// ```
///
/// A plain loop (no vector-width dispatch): the planner's hot path stays [`evaluate_into`].
/// With `absorption_length == 0` it gives the numbers of [`forward`] and [`jacobian`] to rounding.
pub fn evaluate_on_surface(
    points: &[[f64; 3]],
    normals: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
    want_jacobian: bool,
) -> Result<(Cavity, Vec<[f64; 18]>)> {
    check_points("pre_points", points)?;
    if normals.len() != points.len() {
        return Err(CoreError::arg(
            "normals",
            format!(
                "expected ({}, 3) to match pre_points, got ({}, 3)",
                points.len(),
                normals.len()
            ),
        ));
    }
    check_points("normals", normals)?;
    let v = cfg.direction;
    let vn2 = v.norm_squared();
    let vn = vn2.sqrt();
    let m = points.len();
    let mut cav = Cavity {
        points: Vec::with_capacity(m),
        depth: Vec::with_capacity(m),
        s: Vec::with_capacity(m),
    };
    let mut jac = Vec::with_capacity(if want_jacobian { m } else { 0 });
    for (p, nr) in points.iter().zip(normals) {
        let n = Vector3::from(*nr);
        let nn = n.norm();
        if nn < MIN_DIRECTION_NORM {
            return Err(CoreError::arg(
                "normals",
                format!("a normal has norm {nn:.3e}: not a direction"),
            ));
        }
        let n = n / nn;
        let a = Vector3::from(*p) - cfg.center;
        let t = v.dot(&a) / vn2;
        let e = a - t * v;
        let s = e.norm();
        let c = -v.dot(&n) / vn;
        let (d, gs, gc) = net.depth_on_surface(s, c);
        if !d.is_finite() {
            return Err(CoreError::Numerical(format!(
                "depth of cut is not finite (s = {s}, cos = {c})"
            )));
        }
        let q = Vector3::from(*p) + d * v;
        cav.points.push([q.x, q.y, q.z]);
        cav.depth.push(d);
        cav.s.push(s);
        if want_jacobian {
            let eh = if s > S_EPS { e / s } else { Vector3::zeros() };
            // dd/dp_c = -g_s e_hat;  dd/dv = -g_s t e_hat + g_c dc/dv
            let dc_dv = -n / vn + v * (v.dot(&n) / (vn2 * vn));
            let dp = -gs * eh;
            let dv = -gs * t * eh + gc * dc_dv;
            let mut b = [0.0; 18];
            for i in 0..3 {
                for j in 0..3 {
                    b[6 * i + j] = v[i] * dp[j];
                    b[6 * i + 3 + j] = v[i] * dv[j] + if i == j { d } else { 0.0 };
                }
            }
            jac.push(b);
        }
    }
    Ok((cav, jac))
}

/// Gauss-Newton products of sum_k |q_k - q*_k|^2 with the slope term ([`evaluate_on_surface`]).
pub fn normal_equations_on_surface(
    points: &[[f64; 3]],
    normals: &[[f64; 3]],
    targets: &[[f64; 3]],
    cfg: &Config,
    net: &DepthNet,
) -> Result<NormalEquations> {
    check_correspondences(points, targets)?;
    let (cav, jac) = evaluate_on_surface(points, normals, cfg, net, true)?;
    let mut jtj = Matrix6::zeros();
    let mut jtr = Vector6::zeros();
    let mut cost = 0.0;
    for ((q, t), b) in cav.points.iter().zip(targets).zip(&jac) {
        for i in 0..3 {
            let r = q[i] - t[i];
            cost += r * r;
            for a in 0..6 {
                jtr[a] += b[6 * i + a] * r;
                for c in 0..6 {
                    jtj[(a, c)] += b[6 * i + a] * b[6 * i + c];
                }
            }
        }
    }
    Ok(NormalEquations { jtj, jtr, cost })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn net(h: usize, rng: &mut ChaCha8Rng) -> DepthNet {
        let w1 = (0..h).map(|_| rng.random_range(-2.0..2.0)).collect();
        let b1 = (0..h).map(|_| rng.random_range(-1.0..1.0)).collect();
        let w2 = (0..h).map(|_| rng.random_range(-1.0..1.0)).collect();
        DepthNet::new(w1, b1, w2, 0.2, [0.0, 1.0], [0.0, 0.9]).unwrap()
    }

    fn setup(rng: &mut ChaCha8Rng, m: usize) -> (Vec<[f64; 3]>, Config) {
        let pts = (0..m)
            .map(|_| {
                [
                    rng.random_range(-1.5..1.5),
                    rng.random_range(-1.5..1.5),
                    rng.random_range(-0.1..0.1),
                ]
            })
            .collect();
        let tx: f64 = rng.random_range(-1.0..1.0);
        let ty: f64 = rng.random_range(-1.0..1.0);
        let v = [ty.sin() * 0.9, -tx.sin() * 1.1, -1.0];
        let cfg = Config::new(
            [
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.3..0.3),
                0.0,
            ],
            v,
        )
        .unwrap();
        (pts, cfg)
    }

    #[test]
    fn jacobian_matches_central_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for h in [1, 3, 6] {
            let n = net(h, &mut rng);
            let (pts, cfg) = setup(&mut rng, 40);
            let jac = jacobian(&pts, &cfg, &n, false).unwrap();
            let x = cfg.x();
            for j in 0..6 {
                let step = 1e-6;
                let mut xp = x;
                let mut xm = x;
                xp[j] += step;
                xm[j] -= step;
                let qp = forward(&pts, &Config::from_x(&xp).unwrap(), &n, false).unwrap();
                let qm = forward(&pts, &Config::from_x(&xm).unwrap(), &n, false).unwrap();
                for k in 0..pts.len() {
                    for i in 0..3 {
                        let fd = (qp.points[k][i] - qm.points[k][i]) / (2.0 * step);
                        let an = jac[k][i][j];
                        assert!(
                            (fd - an).abs() <= 1e-6 * (1.0 + an.abs()),
                            "H={h} k={k} i={i} j={j}: {fd} vs {an}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn normal_equations_equal_dense_products() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = net(3, &mut rng);
        let (pts, cfg) = setup(&mut rng, 100);
        let targets: Vec<[f64; 3]> = pts
            .iter()
            .map(|p| {
                [
                    p[0] + rng.random_range(-0.1..0.1),
                    p[1],
                    p[2] - rng.random_range(0.0..0.5),
                ]
            })
            .collect();
        let jac = jacobian(&pts, &cfg, &n, false).unwrap();
        let fk = forward(&pts, &cfg, &n, false).unwrap();
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        let mut cost = 0.0;
        for k in 0..pts.len() {
            let r: Vec<f64> = (0..3).map(|i| fk.points[k][i] - targets[k][i]).collect();
            cost += r.iter().map(|x| x * x).sum::<f64>();
            for a in 0..6 {
                for i in 0..3 {
                    jtr[a] += jac[k][i][a] * r[i];
                    for b in 0..6 {
                        jtj[(a, b)] += jac[k][i][a] * jac[k][i][b];
                    }
                }
            }
        }
        let ne = normal_equations(&pts, &targets, &cfg, &n, false).unwrap();
        assert!((ne.jtj - jtj).norm() <= 1e-11 * jtj.norm());
        assert!((ne.jtr - jtr).norm() <= 1e-11 * jtr.norm());
        assert!((ne.cost - cost).abs() <= 1e-12 * cost);
        assert!((cost_unchecked(&pts, &targets, &cfg, &n, false) - cost).abs() <= 1e-12 * cost);
    }

    #[test]
    fn parallel_equals_serial() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = net(1, &mut rng);
        let (pts, cfg) = setup(&mut rng, PARALLEL_THRESHOLD + 1000);
        let a = forward(&pts, &cfg, &n, false).unwrap();
        let b = forward(&pts, &cfg, &n, true).unwrap();
        assert_eq!(a.depth, b.depth);
        let ne1 = normal_equations(&pts, &a.points, &cfg, &n, true).unwrap();
        let ne2 = normal_equations(&pts, &a.points, &cfg, &n, true).unwrap();
        assert_eq!(ne1, ne2);
    }

    #[test]
    fn fused_pass_equals_separate_calls() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = net(6, &mut rng);
        for m in [300, PARALLEL_THRESHOLD + 777] {
            let (pts, cfg) = setup(&mut rng, m);
            let both = Want {
                points: true,
                jacobian: true,
            };
            let serial = evaluate(&pts, &cfg, &n, false, both).unwrap();
            let par = evaluate(&pts, &cfg, &n, true, both).unwrap();
            assert_eq!(serial, par);
            let fk = forward(&pts, &cfg, &n, false).unwrap();
            let jac = jacobian(&pts, &cfg, &n, true).unwrap();
            assert_eq!(fk.depth, serial.depth);
            assert_eq!(fk.s, serial.s);
            let qflat: Vec<f64> = fk.points.iter().flatten().copied().collect();
            assert_eq!(qflat, serial.points);
            let jflat: Vec<f64> = jac
                .iter()
                .flat_map(|b| b.iter().flatten().copied())
                .collect();
            assert_eq!(jflat, serial.jacobian);
            let only_d = evaluate(
                &pts,
                &cfg,
                &n,
                true,
                Want {
                    points: false,
                    jacobian: false,
                },
            )
            .unwrap();
            assert!(only_d.points.is_empty() && only_d.jacobian.is_empty());
            assert_eq!(only_d.depth, serial.depth);
        }
    }

    #[test]
    fn degenerate_direction_is_rejected() {
        assert!(Config::new([0.0; 3], [0.0, 0.0, 1e-12]).is_err());
        assert!(Config::new([f64::NAN, 0.0, 0.0], [0.0, 0.0, -1.0]).is_err());
    }

    /// Fresh output buffers for m points, every slot wanted.
    fn buffers(m: usize) -> [Vec<MaybeUninit<f64>>; 4] {
        [
            vec![MaybeUninit::new(f64::NAN); m],
            vec![MaybeUninit::new(f64::NAN); m],
            vec![MaybeUninit::new(f64::NAN); 3 * m],
            vec![MaybeUninit::new(f64::NAN); 18 * m],
        ]
    }

    fn out(x: &mut [Vec<MaybeUninit<f64>>; 4]) -> Outputs<'_> {
        let [d, s, q, j] = x;
        Outputs {
            depth: d,
            s,
            points: q,
            jacobian: j,
        }
    }

    fn bits(b: &[Vec<MaybeUninit<f64>>; 4]) -> Vec<u64> {
        // SAFETY: the buffers were created initialised (NaN) and written with values only.
        b.iter()
            .flat_map(|v| v.iter().map(|x| unsafe { x.assume_init() }.to_bits()))
            .collect()
    }

    #[test]
    fn vector_width_dispatch_gives_the_baseline_bits() {
        // `run` and friends take the AVX2 build where the CPU has it; the *_body calls
        // below are inlined here, into the baseline build. No FMA, no reordered sums: the
        // two must agree to the last bit, also for a ragged last block and several H.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for (h, m) in [(1, 1), (1, 130), (3, 64), (6, 257)] {
            let n = net(h, &mut rng);
            let (mut pts, cfg) = setup(&mut rng, m);
            pts[0] = [cfg.center.x, cfg.center.y, cfg.center.z]; // on the axis: s = 0
            let (c, v) = (cfg.center, cfg.direction);
            let inv_vv = 1.0 / v.norm_squared();
            let (mut a, mut b) = (buffers(m), buffers(m));
            assert!(run(&pts, &c, &v, inv_vv, &n, out(&mut a)));
            assert!(run_body(&pts, &c, &v, inv_vv, &n, out(&mut b)));
            assert_eq!(bits(&a), bits(&b), "H = {h}, M = {m}");
            let tg: Vec<[f64; 3]> = pts.iter().map(|p| [p[0], p[1], p[2] - 0.3]).collect();
            let (x, y) = (
                accumulate(&pts, &tg, &c, &v, &n),
                accumulate_body(&pts, &tg, &c, &v, &n),
            );
            assert_eq!(x.a1, y.a1);
            assert_eq!(x.a3, y.a3);
            assert_eq!(x.jtr, y.jtr);
            assert_eq!(x.cost.to_bits(), y.cost.to_bits());
            assert_eq!(
                cost_part(&pts, &tg, &c, &v, &n).to_bits(),
                cost_part_body(&pts, &tg, &c, &v, &n).to_bits()
            );
        }
    }

    #[test]
    fn evaluate_into_checks_buffers_and_fills_every_slot() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let n = net(3, &mut rng);
        let (pts, cfg) = setup(&mut rng, 100);
        let mut b = buffers(100);
        let [d, s, q, j] = &mut b;
        let bad = evaluate_into(
            &pts,
            &cfg,
            &n,
            false,
            Outputs {
                depth: d,
                s,
                points: &mut q[..299],
                jacobian: j,
            },
        );
        assert!(
            matches!(bad, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "points"),
            "{bad:?}"
        );
        evaluate_into(
            &pts,
            &cfg,
            &n,
            false,
            Outputs {
                depth: d,
                s,
                points: q,
                jacobian: j,
            },
        )
        .unwrap();
        assert!(bits(&b).iter().all(|&x| f64::from_bits(x).is_finite()));
        let e = evaluate(
            &pts,
            &cfg,
            &n,
            false,
            Want {
                points: true,
                jacobian: true,
            },
        )
        .unwrap();
        let flat: Vec<u64> = [&e.depth, &e.s, &e.points, &e.jacobian]
            .iter()
            .flat_map(|v| v.iter().map(|x| x.to_bits()))
            .collect();
        assert_eq!(flat, bits(&b));
    }

    #[test]
    fn overflowing_depth_is_an_error_not_a_nan() {
        // w1 = 0 with s = inf gives 0 * inf = NaN inside the net.
        let n =
            DepthNet::new(vec![0.0], vec![0.0], vec![1.0], 0.0, [0.0, 1.0], [0.0, 1.0]).unwrap();
        let cfg = Config::new([0.0; 3], [0.0, 0.0, -1.0]).unwrap();
        let e = forward(&[[1e300, 1e300, 0.0]], &cfg, &n, false);
        assert!(matches!(e, Err(CoreError::Numerical(_))), "{e:?}");
    }

    #[test]
    fn on_surface_jacobian_matches_central_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(41);
        for case in 0..6 {
            let net = net(1 + case % 3, &mut rng)
                .with_absorption_length(0.1 + 0.03 * case as f64)
                .unwrap();
            let (pts, cfg) = setup(&mut rng, 80);
            let normals: Vec<[f64; 3]> = (0..pts.len())
                .map(|_| {
                    let a: f64 = rng.random_range(0.0..1.0);
                    let b: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                    [a * b.cos(), a * b.sin(), 1.0]
                })
                .collect();
            let (_, jac) = evaluate_on_surface(&pts, &normals, &cfg, &net, true).unwrap();
            let x = cfg.x();
            let h = 1e-6;
            for k in 0..6 {
                let (mut xp, mut xm) = (x, x);
                xp[k] += h;
                xm[k] -= h;
                let (qp, _) =
                    evaluate_on_surface(&pts, &normals, &Config::from_x(&xp).unwrap(), &net, false)
                        .unwrap();
                let (qm, _) =
                    evaluate_on_surface(&pts, &normals, &Config::from_x(&xm).unwrap(), &net, false)
                        .unwrap();
                for p in 0..pts.len() {
                    // skip the kinks of the threshold gate (one-sided differences there)
                    let dp = qp.depth[p];
                    let dm = qm.depth[p];
                    if (dp == 0.0) != (dm == 0.0) || dp.abs() < 1e-5 || dm.abs() < 1e-5 {
                        continue;
                    }
                    for i in 0..3 {
                        let fd = (qp.points[p][i] - qm.points[p][i]) / (2.0 * h);
                        let an = jac[p][6 * i + k];
                        assert!(
                            (fd - an).abs() <= 1e-6 * (1.0 + an.abs()),
                            "case {case} point {p} row {i} col {k}: {fd} vs {an}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn on_surface_without_slope_term_equals_the_flat_kernel() {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let n = net(3, &mut rng);
        let (pts, cfg) = setup(&mut rng, 200);
        let normals = vec![[0.3, -0.2, 1.0]; pts.len()];
        let (cav, jac) = evaluate_on_surface(&pts, &normals, &cfg, &n, true).unwrap();
        let flat = forward(&pts, &cfg, &n, false).unwrap();
        let jf = jacobian(&pts, &cfg, &n, false).unwrap();
        for p in 0..pts.len() {
            assert!((cav.depth[p] - flat.depth[p]).abs() <= 1e-14 * (1.0 + flat.depth[p].abs()));
            for i in 0..3 {
                for k in 0..6 {
                    assert!(
                        (jac[p][6 * i + k] - jf[p][i][k]).abs()
                            <= 1e-12 * (1.0 + jf[p][i][k].abs())
                    );
                }
            }
        }
        let e = evaluate_on_surface(&pts, &normals[..3], &cfg, &n, false);
        assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "normals"));
    }
}
