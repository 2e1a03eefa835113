//! Tests of the kinematics kernels (closed forms, central differences, the builds' bits).
use super::forward::{run, run_body};
use super::normal::{accumulate, accumulate_body, cost_part, cost_part_body};
use super::*;
use crate::depth::DepthNet;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::mem::MaybeUninit;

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

/// Step of the central differences of the configuration's coordinates.
const FD_STEP: f64 = 1e-6;

/// The cavities at X + h e_j and X - h e_j (X = `cfg.x()`, h = [`FD_STEP`]).
fn at_x_plus_minus(cfg: &Config, j: usize, eval: impl Fn(&Config) -> Cavity) -> (Cavity, Cavity) {
    let (mut xp, mut xm) = (cfg.x(), cfg.x());
    xp[j] += FD_STEP;
    xm[j] -= FD_STEP;
    (
        eval(&Config::from_x(&xp).unwrap()),
        eval(&Config::from_x(&xm).unwrap()),
    )
}

/// dq_k/dX_j by central differences of (`qp`, `qm`) agrees with the analytic `an(i)` in each row i.
fn assert_central_difference(
    qp: &Cavity,
    qm: &Cavity,
    k: usize,
    an: impl Fn(usize) -> f64,
    what: &str,
) {
    for i in 0..3 {
        let fd = (qp.points[k][i] - qm.points[k][i]) / (2.0 * FD_STEP);
        let an = an(i);
        assert!(
            (fd - an).abs() <= 1e-6 * (1.0 + an.abs()),
            "{what} point {k} row {i}: {fd} vs {an}"
        );
    }
}

#[test]
fn jacobian_matches_central_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for h in [1, 3, 6] {
        let n = net(h, &mut rng);
        let (pts, cfg) = setup(&mut rng, 40);
        let jac = jacobian(&pts, &cfg, &n, false).unwrap();
        for j in 0..6 {
            let (qp, qm) = at_x_plus_minus(&cfg, j, |c| forward(&pts, c, &n, false).unwrap());
            for k in 0..pts.len() {
                assert_central_difference(&qp, &qm, k, |i| jac[k][i][j], &format!("H={h} j={j}"));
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

#[test]
fn a_non_finite_point_is_named_on_every_path() {
    // The point check runs only after an output came out non-finite: every non-finite
    // coordinate, along or across the beam (v on an axis: t does not see p_x), must still be
    // reported as the input row it is, for FK alone, the Jacobian and both, serial or not.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let n = net(1, &mut rng);
    for v in [[0.0, 0.0, -1.0], [0.3, -0.2, -0.9]] {
        let cfg = Config::new([0.1, 0.0, 0.0], v).unwrap();
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            for j in 0..3 {
                let mut pts: Vec<[f64; 3]> =
                    (0..100).map(|k| [0.01 * k as f64, 0.2, 0.0]).collect();
                pts[77][j] = bad;
                for (points, jacobian) in
                    [(true, false), (false, true), (true, true), (false, false)]
                {
                    for parallel in [false, true] {
                        let e = evaluate(&pts, &cfg, &n, parallel, Want { points, jacobian })
                            .unwrap_err()
                            .to_string();
                        assert!(e.contains("pre_points") && e.contains("row 77"), "{e}");
                    }
                }
            }
        }
    }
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
    evaluate_into(&pts, &cfg, &n, false, out(&mut b)).unwrap();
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
    let n = DepthNet::new(vec![0.0], vec![0.0], vec![1.0], 0.0, [0.0, 1.0], [0.0, 1.0]).unwrap();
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
        for k in 0..6 {
            let (qp, qm) = at_x_plus_minus(&cfg, k, |c| {
                evaluate_on_surface(&pts, &normals, c, &net, false)
                    .unwrap()
                    .0
            });
            for p in 0..pts.len() {
                // skip the kinks of the threshold gate (one-sided differences there)
                let dp = qp.depth[p];
                let dm = qm.depth[p];
                if (dp == 0.0) != (dm == 0.0) || dp.abs() < 1e-5 || dm.abs() < 1e-5 {
                    continue;
                }
                let an = |i: usize| jac[p][6 * i + k];
                assert_central_difference(&qp, &qm, p, an, &format!("case {case} col {k}"));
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
                    (jac[p][6 * i + k] - jf[p][i][k]).abs() <= 1e-12 * (1.0 + jf[p][i][k].abs())
                );
            }
        }
    }
    let e = evaluate_on_surface(&pts, &normals[..3], &cfg, &n, false);
    assert!(matches!(e, Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "normals"));
}
