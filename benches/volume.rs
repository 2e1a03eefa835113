//! Criterion benches of the volumetric metrics: time per `volume_metrics` call.
//!
//! * `radial`: two H = 1 / H = 3 network fields on the beam axis (the planning-loop case),
//!   default tolerance 1e-10.
//! * `offset`: the same networks, the prediction shifted by (0.1, -0.05) mm (2-D path).
//! * `grid`: a gridded paraboloid (step 0.02 mm) against a network field (2-D path).
use cavityplan::volume::{self, DepthField, GridField, Profile, RadialField, VolumeSettings};
use cavityplan::DepthNet;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use std::hint::black_box;

fn net(h: usize) -> DepthNet {
    let (w1, b1, w2) = match h {
        1 => (vec![-2.5], vec![0.3], vec![1.1]),
        _ => (
            vec![-2.5, 1.3, 0.7],
            vec![0.3, -0.4, 0.1],
            vec![1.1, -0.3, 0.2],
        ),
    };
    DepthNet::new(w1, b1, w2, 0.05, [0.0, 1.5], [0.0, 0.8]).expect("valid net")
}

fn radial(h: usize, offset: [f64; 2], scale: f64) -> DepthField {
    DepthField::Radial(RadialField::new(Profile::Net(net(h)), offset, scale).expect("field"))
}

fn grid(step: f64) -> DepthField {
    let n = (2.4 / step).round() as usize + 1;
    let mut v = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            let (u, w) = (-1.2 + j as f64 * step, -1.2 + i as f64 * step);
            v.push((0.35 * (1.0 - (u * u + w * w) / 0.64)).max(0.0));
        }
    }
    DepthField::Grid(GridField::new(v, n, n, [-1.2, -1.2], step).expect("grid"))
}

fn bench(c: &mut Criterion) {
    let s = VolumeSettings::default();
    let mut g = c.benchmark_group("volume_metrics");
    for &h in &[1usize, 3] {
        let (p, t) = (radial(h, [0.0, 0.0], 1.1), radial(h, [0.0, 0.0], 1.0));
        let m = volume::volume_metrics(&p, &t, 1.0, &s).expect("metrics");
        eprintln!(
            "radial H={h}: {} nodes, rel err {:.1e}",
            m.nodes,
            m.error_estimate / m.v_pred
        );
        g.bench_with_input(BenchmarkId::new("radial_tol1e-10", h), &h, |b, _| {
            b.iter(|| volume::volume_metrics(black_box(&p), &t, 1.0, &s).expect("metrics"))
        });
    }
    g.sample_size(10);
    for &tol in &[1e-6, 1e-10] {
        let st = VolumeSettings { tol, ..s };
        let (p, t) = (radial(3, [0.1, -0.05], 1.1), radial(1, [0.0, 0.0], 1.0));
        let m = volume::volume_metrics(&p, &t, 1.0, &st).expect("metrics");
        eprintln!("offset tol={tol:e}: {} nodes", m.nodes);
        g.bench_with_input(BenchmarkId::new("offset_H3_vs_H1", tol), &tol, |b, _| {
            b.iter(|| volume::volume_metrics(black_box(&p), &t, 1.0, &st).expect("metrics"))
        });
        let gr = grid(0.02);
        let m = volume::volume_metrics(&gr, &t, 1.0, &st).expect("metrics");
        eprintln!("grid tol={tol:e}: {} nodes", m.nodes);
        g.bench_with_input(BenchmarkId::new("grid0.02_vs_H1", tol), &tol, |b, _| {
            b.iter(|| volume::volume_metrics(black_box(&gr), &t, 1.0, &st).expect("metrics"))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
