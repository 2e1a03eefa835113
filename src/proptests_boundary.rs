//! Property tests of the planner and the volumetric metrics (issue 13, helper boundary),
//! with proptest: fixed seed, fixed case counts (stated on each property), no persistence.
//!
//! Planner: on random valid problems (any tilt, start, box, equality and inequality rows
//! written at any scale 1e-20..1e20) the result keeps its promises: a finite X satisfying
//! every constraint (normalised rows, to 1e-9) unless the status is Infeasible, success only
//! for Converged, iterations within the limit; hostile input is a named InvalidArgument.
//! Volume metrics: ratios in [0, 1], pred/truth symmetry, nodes within max_nodes whatever
//! the limit (or the error naming max_nodes), never NaN.

use crate::depth::DepthNet;
use crate::error::CoreError;
use crate::kinematics::{forward, Config};
use crate::planner::{self, Constraints, Mode, Problem, Settings, Status};
use crate::volume::{volume_metrics, DepthField, GridField, Profile, RadialField, VolumeSettings};
use proptest::prelude::*;
use proptest::test_runner::{Config as PtConfig, RngAlgorithm, RngSeed};

fn cfg(cases: u32) -> PtConfig {
    PtConfig {
        cases,
        rng_seed: RngSeed::Fixed(0xb0_0d_a7),
        rng_algorithm: RngAlgorithm::ChaCha,
        failure_persistence: None,
        ..PtConfig::default()
    }
}

fn net() -> DepthNet {
    crate::fixtures::bench_net().expect("the bench's model is valid")
}

fn patch() -> Vec<[f64; 3]> {
    let mut p = Vec::new();
    for i in 0..10 {
        for j in 0..10 {
            p.push([-1.5 + i as f64 / 3.0, -1.5 + j as f64 / 3.0, 0.0]);
        }
    }
    p
}

fn arg_is(e: &CoreError, names: &[&str]) -> bool {
    matches!(e, CoreError::InvalidArgument { arg, .. } if names.contains(&arg.as_str()))
}

#[derive(Debug, Clone)]
struct PlanCase {
    x_true: [f64; 6],
    x0: [f64; 6],
    half: f64,
    eq_scale: f64,
    ineq: Option<(f64, f64)>,
    z: f64,
    mode_unit: bool,
    max_iter: usize,
}

fn plan_case() -> impl Strategy<Value = PlanCase> {
    (
        (
            -1.0f64..1.0,
            -1.0f64..1.0,
            0.0f64..0.6,
            0.0f64..6.3,
            0.5f64..1.2,
        ),
        proptest::array::uniform6(-1.0f64..1.0),
        0.05f64..2.5,
        -20i32..21,
        proptest::option::of((-20i32..21, 0.3f64..0.95)),
        -0.3f64..0.3,
        any::<bool>(),
        prop_oneof![Just(5usize), Just(40), Just(100)],
    )
        .prop_map(
            |((cx, cy, tilt, az, n), x0, half, ke, ineq, z, unit, mi)| PlanCase {
                x_true: [
                    cx,
                    cy,
                    0.0,
                    n * tilt.sin() * az.cos(),
                    n * tilt.sin() * az.sin(),
                    -n * tilt.cos(),
                ],
                x0,
                half,
                eq_scale: 10f64.powi(ke),
                ineq: ineq.map(|(k, b)| (10f64.powi(k), b)),
                z,
                mode_unit: unit,
                max_iter: mi,
            },
        )
}

proptest! {
    #![proptest_config(cfg(32))]

    /// 32 cases: every returned X satisfies the constraints, success only when converged,
    /// iterations within 2 (1 + max_restarts) max_iter, whatever the rows' scale.
    #[test]
    fn plan_keeps_its_promises(c in plan_case()) {
        let pts = patch();
        let n = net();
        let cfg_true = Config::new(
            [c.x_true[0], c.x_true[1], c.x_true[2]],
            [c.x_true[3], c.x_true[4], c.x_true[5]],
        ).unwrap();
        let tgs = forward(&pts, &cfg_true, &n, false).unwrap().points;
        let h = c.half;
        let lo = [-h, -h, f64::NEG_INFINITY, -1.0, -1.0, -1.0];
        let hi = [h, h, f64::INFINITY, 1.0, 1.0, 1.0];
        let s = c.eq_scale;
        let eq = [([0.0, 0.0, -s, 0.0, 0.0, 0.0], s * c.z)];
        let ineq: Vec<([f64; 6], f64)> = match (c.ineq, c.mode_unit) {
            (Some((k, b)), false) => vec![([0.0, 0.0, 0.0, 0.0, 0.0, k], k * b)], // v_z <= -b
            _ => vec![],
        };
        let cons = Constraints::new(lo, hi, &eq, &ineq).unwrap();
        let problem = Problem::new(&pts, &tgs, &n, &cons).unwrap();
        let st = Settings {
            mode: if c.mode_unit { Mode::Unit } else { Mode::Free },
            max_iter: c.max_iter,
            max_restarts: 2,
            ..Settings::default()
        };
        let r = planner::plan(&problem, &c.x0, &st).unwrap();
        prop_assert_eq!(r.success, r.status == Status::Converged);
        prop_assert!(r.nit <= 2 * 3 * c.max_iter, "nit {}", r.nit);
        if r.status != Status::Infeasible {
            prop_assert!(r.x.iter().all(|v| v.is_finite()) && r.cost.is_finite(), "{:?}", r);
            prop_assert!(cons.violation(&r.x) <= 1e-9, "violation {}", cons.violation(&r.x));
            prop_assert!((r.x[2] - c.z).abs() <= 1e-9, "z {} vs {}", r.x[2], c.z);
            if c.mode_unit {
                let vn = (r.x[3] * r.x[3] + r.x[4] * r.x[4] + r.x[5] * r.x[5]).sqrt();
                prop_assert!((vn - 1.0).abs() <= 1e-9);
            }
        } else {
            prop_assert!(r.x.iter().all(|v| v.is_nan()));
        }
    }

    /// 32 cases: a non-finite point, target or start, or bad settings, are named errors.
    #[test]
    fn plan_hostile_input_is_named(
        which in 0usize..5, k in 0usize..300, bad in prop_oneof![Just(f64::NAN), Just(f64::INFINITY)]
    ) {
        let mut pts = patch();
        let mut tgs = patch();
        let mut x0 = [0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        let mut st = Settings::default();
        let n = net();
        let cons = Constraints::new(
            [-2.0, -2.0, f64::NEG_INFINITY, -1.0, -1.0, -1.0],
            [2.0, 2.0, f64::INFINITY, 1.0, 1.0, 1.0],
            &[],
            &[],
        ).unwrap();
        match which {
            0 => pts[k % 100][k % 3] = bad,
            1 => tgs[k % 100][k % 3] = bad,
            2 => x0[k % 6] = bad,
            3 => st.max_iter = 0,
            _ => st.tol = bad,
        }
        let res = Problem::new(&pts, &tgs, &n, &cons)
            .and_then(|p| planner::plan(&p, &x0, &st));
        let e = res.expect_err("hostile input must be refused");
        prop_assert!(
            arg_is(&e, &["pre_points", "points", "targets", "x0", "max_iter", "tol"]),
            "{:?}", e
        );
    }
}

fn radial() -> impl Strategy<Value = DepthField> {
    (
        0usize..3,
        0.05f64..1.0,
        0.1f64..1.5,
        (-0.7f64..0.7, -0.7f64..0.7),
        any::<bool>(),
        0.2f64..2.0,
    )
        .prop_map(|(kind, h, a, (u, w), centred, scale)| {
            let off = if centred { [0.0, 0.0] } else { [u, w] };
            let prof = match kind {
                0 => Profile::cone(h, a).unwrap(),
                1 => Profile::paraboloid(h, a).unwrap(),
                _ => Profile::Net(net()),
            };
            DepthField::Radial(RadialField::new(prof, off, scale).unwrap())
        })
}

proptest! {
    #![proptest_config(cfg(16))]

    /// 16 cases (the debug build's quadrature is slow): ratios in [0, 1] and the swap of pred
    /// and truth swaps the volumes; or the V_truth = 0 (or max_nodes) error naming it.
    #[test]
    fn volume_metrics_ranges_and_symmetry(p in radial(), t in radial(), roi in 0.3f64..1.5) {
        let s = VolumeSettings { tol: 1e-6, max_nodes: 300_000, method: None };
        let (a, b) = match (volume_metrics(&p, &t, roi, &s), volume_metrics(&t, &p, roi, &s)) {
            (Ok(a), Ok(b)) => (a, b),
            (Err(e), _) | (_, Err(e)) => {
                prop_assert!(arg_is(&e, &["truth", "max_nodes"]), "{:?}", e);
                return Ok(());
            }
        };
        for m in [&a, &b] {
            prop_assert!(m.nodes <= 300_000);
            prop_assert!((0.0..=1.0 + 1e-12).contains(&m.dice), "{:?}", m);
            prop_assert!((0.0..=1.0 + 1e-12).contains(&m.jaccard), "{:?}", m);
            prop_assert!(m.undercut >= 0.0 && m.undercut <= 1.0 + 1e-9 && m.overcut >= 0.0);
        }
        if a.converged && b.converged {
            let sc = 1e-6 * a.v_pred.max(a.v_truth) + 1e-15;
            prop_assert!((a.v_pred - b.v_truth).abs() <= sc && (a.v_truth - b.v_pred).abs() <= sc);
            prop_assert!((a.v_overlap - b.v_overlap).abs() <= sc);
        }
    }

    /// 16 cases: whatever max_nodes (1000 to 100 000) on a noisy grid against a cone, the
    /// work stays within it, or the error names max_nodes; a NaN never comes back.
    #[test]
    fn volume_metrics_limit_holds(max_nodes in 1000usize..100_000, n in 8usize..40, seed in 0u64..1000) {
        let step = 2.4 / (n - 1) as f64;
        let mut vals = Vec::with_capacity(n * n);
        let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        for i in 0..n {
            for j in 0..n {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let noise = ((x >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 1e-3;
                let (u, w) = (-1.2 + j as f64 * step, -1.2 + i as f64 * step);
                vals.push((0.3 - 0.3 * (u * u + w * w)).max(0.0) + noise);
            }
        }
        let grid = DepthField::Grid(GridField::new(vals, n, n, [-1.2, -1.2], step).unwrap());
        let cone = DepthField::Radial(RadialField::new(Profile::cone(0.4, 0.6).unwrap(), [0.0, 0.0], 1.0).unwrap());
        let s = VolumeSettings { tol: 1e-6, max_nodes, method: None };
        match volume_metrics(&cone, &grid, 1.0, &s) {
            Ok(m) => {
                prop_assert!(m.nodes <= max_nodes, "{} > {}", m.nodes, max_nodes);
                prop_assert!(m.dice.is_finite() && m.v_pred.is_finite());
            }
            Err(e) => prop_assert!(arg_is(&e, &["max_nodes"]), "{:?}", e),
        }
    }
}
