//! Fixtures shared by the unit tests, the integration tests (`tests/`) and the benches
//! (`benches/`): the Table II surface, model, box and cases. Not part of the API.

use crate::depth::DepthNet;

/// `m` points on the disk of radius `radius` (mm) at z = 0, on a golden-angle spiral (evenly
/// spread and deterministic; the Table II surface is a 1.5 mm disk of 660 points).
pub fn spiral_disk(m: usize, radius: f64) -> Vec<[f64; 3]> {
    (0..m)
        .map(|k| {
            let r = radius * ((k as f64 + 0.5) / m as f64).sqrt();
            let a = k as f64 * 2.399_963_229_728_653;
            [r * a.cos(), r * a.sin(), 0.0]
        })
        .collect()
}

/// slp_medium_deep of the Python reference models: half-depth radius 0.5 mm, 0.6 mm deep.
pub fn slp_medium_deep() -> crate::Result<DepthNet> {
    let (w1, b1) = (6.0f64, 2.0f64);
    let alpha = 2.0 / (1.0 - (b1 - w1).tanh());
    DepthNet::new(
        vec![w1],
        vec![b1],
        vec![-alpha],
        alpha - 1.0,
        [0.0, 1.5],
        [0.0, 0.6],
    )
}

/// The paper's box: p_c,x and p_c,y in [-2, 2] mm, p_c,z free, v_c in [-1, 1]^3.
pub fn paper_box() -> ([f64; 6], [f64; 6]) {
    (
        [-2.0, -2.0, f64::NEG_INFINITY, -1.0, -1.0, -1.0],
        [2.0, 2.0, f64::INFINITY, 1.0, 1.0, 1.0],
    )
}

/// R_x(tx) R_y(ty) (0, 0, -1), angles in degrees.
pub fn tilted(tx: f64, ty: f64) -> [f64; 3] {
    let (a, b) = (tx.to_radians(), ty.to_radians());
    [-b.sin(), a.sin() * b.cos(), -a.cos() * b.cos()]
}

/// The 225 cases of the paper protocol as (truth X, start X): truths tilted by 0, +-15, +-30
/// degrees about x and y, starts tilted 0 or +-15 degrees further, start centres offset by
/// `offset()` (the caller's random source, e.g. uniform in [-0.5, 0.5]^2 mm).
pub fn paper_cases(mut offset: impl FnMut() -> (f64, f64)) -> Vec<([f64; 6], [f64; 6])> {
    let ang = [-30.0, -15.0, 0.0, 15.0, 30.0];
    let off = [-15.0, 0.0, 15.0];
    let mut out = Vec::with_capacity(225);
    for &tx in &ang {
        for &ty in &ang {
            let g = tilted(tx, ty);
            for &dx in &off {
                for &dy in &off {
                    let v = tilted(tx + dx, ty + dy);
                    let (sx, sy) = offset();
                    out.push((
                        [0.0, 0.0, 0.0, g[0], g[1], g[2]],
                        [sx, sy, 0.0, v[0], v[1], v[2]],
                    ));
                }
            }
        }
    }
    out
}

/// The one-unit network of the kinematics benches, the boundary benches
/// (`benches/bench_boundary.py`'s model, also `cavityplan demo`'s) and the resection
/// prediction tests: w1 = -2.5, b1 = 0.3, w2 = 1.1, b2 = 0.05, s in [0, 1.5] mm,
/// d in [0, 0.8] mm.
pub fn bench_net() -> crate::Result<DepthNet> {
    DepthNet::new(
        vec![-2.5],
        vec![0.3],
        vec![1.1],
        0.05,
        [0.0, 1.5],
        [0.0, 0.8],
    )
}
