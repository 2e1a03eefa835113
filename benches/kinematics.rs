//! Criterion benches of the forward kinematics and its Jacobian products.
use cavityplan::kinematics::{self, Config, Want};
use cavityplan::DepthNet;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::hint::black_box;

fn surface(m: usize) -> Vec<[f64; 3]> {
    // A deterministic quasi-random disk of radius 1.5 mm (golden-angle spiral).
    (0..m)
        .map(|k| {
            let r = 1.5 * ((k as f64 + 0.5) / m as f64).sqrt();
            let a = k as f64 * 2.399_963_229_728_653;
            [r * a.cos(), r * a.sin(), 0.02 * (r * a.cos()).sin()]
        })
        .collect()
}

fn net() -> DepthNet {
    cavityplan::fixtures::bench_net().expect("valid net")
}

fn bench(c: &mut Criterion) {
    let n = net();
    let cfg = Config::new([0.1, -0.05, 0.0], [0.2, -0.1, -0.97]).expect("valid config");
    for &(label, parallel) in &[("serial", false), ("parallel", true)] {
        let mut g = c.benchmark_group(format!("kinematics_{label}"));
        for &m in &[660usize, 10_000, 100_000, 1_000_000] {
            let pts = surface(m);
            let tg = kinematics::forward(&pts, &cfg, &n, false)
                .expect("fk")
                .points;
            g.throughput(Throughput::Elements(m as u64));
            if m >= 100_000 {
                g.sample_size(10);
            }
            for (name, want) in [
                (
                    "forward",
                    Want {
                        points: true,
                        jacobian: false,
                    },
                ),
                (
                    "jacobian",
                    Want {
                        points: false,
                        jacobian: true,
                    },
                ),
                (
                    "forward_jacobian",
                    Want {
                        points: true,
                        jacobian: true,
                    },
                ),
            ] {
                g.bench_with_input(BenchmarkId::new(name, m), &pts, |b, p| {
                    b.iter(|| {
                        kinematics::evaluate(black_box(p), &cfg, &n, parallel, want).expect("fk")
                    })
                });
            }
            g.bench_with_input(BenchmarkId::new("normal_equations", m), &pts, |b, p| {
                b.iter(|| {
                    kinematics::normal_equations(black_box(p), &tg, &cfg, &n, parallel).expect("ne")
                })
            });
        }
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
