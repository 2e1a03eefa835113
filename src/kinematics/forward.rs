//! The forward kinematics q, d, s and (on request) the Jacobian dq/dX of all points in one
//! pass, into caller-owned (possibly uninitialised) buffers.

use super::block::{nonfinite, point_jacobian, point_q, poison, put, Block};
use super::simd::simd_dispatch;
use super::{check_points, par_fold, use_parallel, Cavity, Config, CHUNK};
use crate::depth::{DepthNet, BLOCK};
use crate::error::{CoreError, Result};
use nalgebra::Vector3;
use std::mem::MaybeUninit;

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

/// One serial run over `pts` into outputs of matching length; false if any output is not finite.
#[inline(always)]
pub(crate) fn run_body(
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
    let mut bad = 0u64;
    let mut sb = [0.0; BLOCK];
    let mut db = [0.0; BLOCK];
    let mut d3 = [0.0; 3 * BLOCK];
    let mut vrep = [0.0; 3 * BLOCK];
    for r in vrep.as_chunks_mut::<3>().0 {
        *r = [v.x, v.y, v.z];
    }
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
            bad |= nonfinite(ds[i]) | nonfinite(ss[i]);
        }
        put(&mut depth[k0..k0 + n], ds);
        put(&mut s[k0..k0 + n], ss);
        if !q.is_empty() {
            // q = p + d v over the flat (3n) rows, so that the loop vectorises: d is spread
            // to each row's three slots and v repeated (the same operations per value).
            for (i, &d) in ds.iter().enumerate() {
                d3[3 * i..3 * i + 3].fill(d);
            }
            let (pf, qf) = (pb.as_flattened(), &mut q[3 * k0..3 * (k0 + n)]);
            let (d3, vp) = (&d3[..3 * n], &vrep[..3 * n]);
            for k in 0..3 * n {
                let r = pf[k] + d3[k] * vp[k];
                bad |= nonfinite(r);
                qf[k].write(r);
            }
        }
    }
    bad == 0
}

simd_dispatch! {
    /// [`run_body`] at the widest vector width the CPU offers.
    pub(crate) fn run => run_body(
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
    if points.is_empty() {
        // The rest of the point check runs only when an output is not finite (below): a
        // non-finite p_k makes s_k non-finite, and s is checked on every path.
        check_points("pre_points", points)?;
    }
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
        let items: Vec<_> = points
            .chunks(CHUNK)
            .zip(out.depth.chunks_mut(CHUNK))
            .zip(out.s.chunks_mut(CHUNK))
            .zip(q_chunks)
            .zip(j_chunks)
            .map(|((((pc, depth), s), points), jacobian)| {
                (
                    pc,
                    Outputs {
                        depth,
                        s,
                        points,
                        jacobian,
                    },
                )
            })
            .collect();
        par_fold(
            items,
            true,
            |(pc, o)| run(pc, &c, &v, inv_vv, net, o),
            |a, b| a && b,
        )
    } else {
        run(points, &c, &v, inv_vv, net, out)
    };
    if !finite {
        // A non-finite input is named as such (row and values), not as a numerical failure.
        check_points("pre_points", points)?;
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
