//! Integration tests of the planner through the crate's public API, on the shared fixtures
//! (`cavityplan::fixtures`, also used by `benches/planner.rs` and the unit tests).

use cavityplan::fixtures::{paper_box, paper_cases, slp_medium_deep, spiral_disk};
use cavityplan::kinematics::{forward, Config};
use cavityplan::planner::{self, Constraints, Job, Problem, Settings, Status};

/// A fixed stand-in for the protocol's random start offsets (a small LCG in [-0.5, 0.5]).
fn offsets() -> impl FnMut() -> (f64, f64) {
    let mut state: u64 = 12345;
    let mut next = move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    move || (next(), next())
}

fn targets(pts: &[[f64; 3]], x: &[f64; 6]) -> Vec<[f64; 3]> {
    let net = slp_medium_deep().unwrap();
    forward(pts, &Config::from_x(x).unwrap(), &net, false)
        .unwrap()
        .points
}

#[test]
fn paper_cases_converge_to_the_truth_and_batches_match_single_solves() {
    let pts = spiral_disk(660, 1.5);
    let net = slp_medium_deep().unwrap();
    let (lo, hi) = paper_box();
    let cons = Constraints::paper(lo, hi, 0.0).unwrap();
    // Every 16th of the 225 cases (corners, offsets and the QP cases among them).
    let cases: Vec<_> = paper_cases(offsets()).into_iter().step_by(16).collect();
    let tgs: Vec<Vec<[f64; 3]>> = cases.iter().map(|(g, _)| targets(&pts, g)).collect();
    let st = Settings::default();
    let jobs: Vec<Job> = cases
        .iter()
        .zip(&tgs)
        .map(|((_, x0), tg)| Job {
            problem: Problem::new(&pts, tg, &net, &cons).unwrap(),
            x0: *x0,
        })
        .collect();
    let many = planner::plan_many(&jobs, &st);
    for ((job, (gt, _)), batch) in jobs.iter().zip(&cases).zip(many) {
        let one = planner::plan(&job.problem, &job.x0, &st).unwrap();
        let batch = batch.unwrap();
        assert_eq!(one.x, batch.x);
        assert_eq!(one.nit, batch.nit);
        assert!(
            one.success && one.status == Status::Converged,
            "{}",
            one.message
        );
        let err = (0..6)
            .map(|i| (one.x[i] - gt[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(err < 1e-6, "error {err} for truth {gt:?}");
        assert!(one.constraint_violation <= 1e-10);
        assert!(one.nit <= st.max_iter);
    }
}

#[test]
fn iteration_limits_hold_for_the_whole_plan() {
    // Random-looking targets the model cannot cut: every run creeps, the recovery restarts.
    let pts = spiral_disk(256, 1.5);
    let mut off = offsets();
    let tg: Vec<[f64; 3]> = pts
        .iter()
        .map(|p| {
            let (a, b) = off();
            [p[0] + 0.2 * a, p[1] + 0.2 * b, p[2] + 0.2 * a * b]
        })
        .collect();
    let net = slp_medium_deep().unwrap();
    let (lo, hi) = paper_box();
    let cons = Constraints::paper(lo, hi, 0.1).unwrap();
    let p = Problem::new(&pts, &tg, &net, &cons).unwrap();
    let x0 = [0.3, -0.2, 0.1, 0.5, -0.4, -0.6];
    for (max_iter, max_iter_run) in [(1, 100), (7, 100), (40, 5), (150, 30), (10_000, 100)] {
        let st = Settings {
            max_iter,
            max_iter_run,
            ..Settings::default()
        };
        let r = planner::plan(&p, &x0, &st).unwrap();
        assert!(r.nit <= max_iter, "nit {} > max_iter {max_iter}", r.nit);
        // 2 runs (coarse, fine) per start, 1 + max_restarts starts.
        assert!(r.nit <= 2 * (1 + st.max_restarts) * max_iter_run);
        assert!(!r.success);
        if r.status == Status::MaxIterations {
            assert!(r.message.contains("iteration limit"), "{}", r.message);
        }
    }
}

#[test]
fn contradictory_bounds_are_a_status_not_an_error() {
    let pts = spiral_disk(64, 1.0);
    let net = slp_medium_deep().unwrap();
    let (mut lo, hi) = paper_box();
    lo[5] = 2.0;
    let cons = Constraints::paper(lo, hi, 0.0).unwrap();
    let p = Problem::new(&pts, &pts, &net, &cons).unwrap();
    let r = planner::plan(&p, &[0.0, 0.0, 0.0, 0.0, 0.0, -1.0], &Settings::default()).unwrap();
    assert_eq!(r.status, Status::Infeasible);
    assert!(r.x.iter().all(|v| v.is_nan()) && r.message.contains("v_c,z"));
}
