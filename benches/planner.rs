//! Criterion benches of the planner: one solve of a Table II case, and the 225 cases of the
//! paper protocol batched over all cores (throughput in solves per second).
use cavityplan::fixtures::{paper_box, paper_cases, slp_medium_deep};
use cavityplan::kinematics::{forward, Config};
use cavityplan::planner::{self, Constraints, Job, Problem, Settings};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

/// 660 points uniform on the disk of radius 1.5 mm at z = 0 (as the Table II surface).
fn surface(rng: &mut ChaCha8Rng) -> Vec<[f64; 3]> {
    (0..660)
        .map(|_| {
            let r = 1.5 * rng.random_range(0.0f64..1.0).sqrt();
            let a = rng.random_range(0.0..std::f64::consts::TAU);
            [r * a.cos(), r * a.sin(), 0.0]
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let pts = surface(&mut rng);
    let n = slp_medium_deep().expect("valid net");
    let (lo, hi) = paper_box();
    let cons = Constraints::paper(lo, hi, 0.0).expect("constraints");
    let cs = paper_cases(|| (rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5)));
    let targets: Vec<Vec<[f64; 3]>> = cs
        .iter()
        .map(|(g, _)| {
            forward(&pts, &Config::from_x(g).expect("cfg"), &n, false)
                .expect("fk")
                .points
        })
        .collect();
    let st = Settings::default();
    let mut g = c.benchmark_group("planner");
    // One solve: truth (-30, -30) degrees from a (-15, -15) degree offset start (no QP needed).
    let one = Problem::new(&pts, &targets[0], &n, &cons).expect("problem");
    let x0 = cs[0].1;
    g.bench_function("plan_one_paper_case_m660", |b| {
        b.iter(|| planner::plan(black_box(&one), &x0, &st).expect("plan"))
    });
    let jobs: Vec<Job> = cs
        .iter()
        .zip(&targets)
        .map(|((_, x0), tg)| Job {
            problem: Problem::new(&pts, tg, &n, &cons).expect("problem"),
            x0: *x0,
        })
        .collect();
    g.throughput(Throughput::Elements(jobs.len() as u64));
    g.sample_size(20);
    // All 225 cases one after the other on one thread (includes the QP and restart cases).
    g.bench_function("plan_225_paper_cases_serial_m660", |b| {
        b.iter(|| {
            for j in &jobs {
                black_box(planner::plan(&j.problem, &j.x0, &st).expect("plan"));
            }
        })
    });
    // The same 225 cases batched on all cores.
    g.bench_function("plan_many_225_paper_cases_m660", |b| {
        b.iter(|| planner::plan_many(black_box(&jobs), &st))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
