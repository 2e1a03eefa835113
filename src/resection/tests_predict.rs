//! Tests of the composed prediction and its tangents against central finite differences.

use super::predict::*;
use crate::depth::DepthNet;

/// Compact-support test model: d = D (1 - (s/R)^2)^3 (1 + kappa (1 - cos)) for s < R, else 0
/// (C^2 at the reach, so central differences keep their O(h^2) error), with a slope term when
/// kappa != 0.
pub struct Bump {
    pub depth: f64,
    pub radius: f64,
    pub kappa: f64,
}

impl SurfaceDepth for Bump {
    fn depth_on_surface(&self, s: f64, c: f64) -> (f64, f64, f64) {
        if s >= self.radius {
            return (0.0, 0.0, 0.0);
        }
        let q = 1.0 - (s / self.radius).powi(2);
        let f = self.depth * q * q * q;
        let fp = self.depth * 3.0 * q * q * (-2.0 * s / (self.radius * self.radius));
        let w = 1.0 + self.kappa * (1.0 - c);
        (f * w, fp * w, -f * self.kappa)
    }
    fn reach(&self) -> f64 {
        self.radius
    }
}

/// A model with a slope-averaging scale (mm) around another.
pub struct Smoothed<'a, M: SurfaceDepth> {
    pub inner: &'a M,
    pub sigma: f64,
}

impl<M: SurfaceDepth> SurfaceDepth for Smoothed<'_, M> {
    fn depth_on_surface(&self, s: f64, c: f64) -> (f64, f64, f64) {
        self.inner.depth_on_surface(s, c)
    }
    fn reach(&self) -> f64 {
        self.inner.reach()
    }
    fn normal_scale(&self) -> f64 {
        self.sigma
    }
}

pub fn wavy(g: &Grid) -> Vec<f64> {
    let mut z = Vec::with_capacity(g.len());
    for i in 0..g.ny {
        for j in 0..g.nx {
            let (x, y) = (g.x(j), g.y(i));
            z.push(0.05 * (1.3 * x).sin() * (0.9 * y).cos() + 0.02 * x - 0.01 * y);
        }
    }
    z
}

fn grid() -> Grid {
    Grid::new(-1.5, -1.2, 0.05, 0.05, 61, 49).unwrap()
}

fn shots(n: usize, tilted: bool, apart: bool) -> Vec<Shot> {
    (0..n)
        .map(|k| {
            let a = k as f64 * 2.399_963;
            let r = if apart { 0.9 } else { 0.25 };
            let (tx, ty) = if tilted {
                (
                    0.3 * (1.7 * k as f64).sin(),
                    0.25 * (1.1 * k as f64 + 0.5).cos(),
                )
            } else {
                (0.0, 0.0)
            };
            let (v, _, _) = tilt_direction(tx, ty);
            let (cx, cy) = if apart && n <= 2 {
                (-0.7 + 1.4 * k as f64, 0.1)
            } else {
                (
                    r * a.cos() * (k as f64 / n as f64).sqrt(),
                    r * a.sin() * (k as f64 / n as f64).sqrt(),
                )
            };
            Shot {
                axis_point: [cx, cy, 0.1],
                direction: if tilted { v } else { [0.0, 0.0, -1.0] },
                model: k % 2,
            }
        })
        .collect()
}

fn perturb(s: &[Shot], k: usize, p: usize, h: f64) -> Vec<Shot> {
    let mut out = s.to_vec();
    match p {
        0 => out[k].axis_point[0] += h,
        1 => out[k].axis_point[1] += h,
        _ => {
            let (mut tx, mut ty) = direction_tilt(&out[k].direction);
            if p == 2 {
                tx += h
            } else {
                ty += h
            }
            out[k].direction = tilt_direction(tx, ty).0;
        }
    }
    out
}

fn check_tangents(n: usize, tilted: bool, apart: bool, kappa: f64) {
    check_tangents_smoothed(n, tilted, apart, kappa, 0.0)
}

fn check_tangents_smoothed(n: usize, tilted: bool, apart: bool, kappa: f64, sigma: f64) {
    let g = grid();
    let z = wavy(&g);
    let m0 = Bump {
        depth: 0.3,
        radius: 0.45,
        kappa,
    };
    let m1 = Bump {
        depth: 0.15,
        radius: 0.3,
        kappa,
    };
    let (s0, s1) = (
        Smoothed { inner: &m0, sigma },
        Smoothed { inner: &m1, sigma },
    );
    let nets = [&s0, &s1];
    let reach = [m0.reach(), m1.reach()];
    let sh = shots(n, tilted, apart);
    let params = if tilted {
        Params::PositionTilt
    } else {
        Params::Position
    };
    let c = compose(&g, &z, &sh, &nets, &reach, params, false).unwrap();
    let per = params.per_shot();
    assert_eq!(c.tangents.len(), per * n);
    let h = 1e-6;
    let mut worst: f64 = 0.0;
    let mut scale: f64 = 0.0;
    for k in 0..n {
        for p in 0..per {
            let cp = compose(
                &g,
                &z,
                &perturb(&sh, k, p, h),
                &nets,
                &reach,
                Params::None,
                false,
            )
            .unwrap();
            let cm = compose(
                &g,
                &z,
                &perturb(&sh, k, p, -h),
                &nets,
                &reach,
                Params::None,
                false,
            )
            .unwrap();
            let t = &c.tangents[k * per + p];
            for i in 0..g.ny {
                for j in 0..g.nx {
                    let idx = i * g.nx + j;
                    let an = t.get(i, j);
                    for a in 0..3 {
                        let fd = (cp.points[idx][a] - cm.points[idx][a]) / (2.0 * h);
                        worst = worst.max((fd - an[a]).abs());
                        scale = scale.max(fd.abs());
                    }
                }
            }
        }
    }
    assert!(
        scale > 1e-2,
        "derivatives all zero: the test would not see anything"
    );
    assert!(
        worst <= 1e-6 * (1.0 + scale),
        "n={n} tilted={tilted} apart={apart} kappa={kappa} sigma={sigma}: worst |fd - an| = {worst:e} (scale {scale:e})"
    );
}

#[test]
fn tangents_match_central_differences_vertical() {
    for &(n, apart) in &[(1, false), (2, false), (2, true), (10, false), (10, true)] {
        check_tangents(n, false, apart, 0.0);
        check_tangents(n, false, apart, 0.8);
    }
}

#[test]
fn tangents_match_central_differences_tilted() {
    for &(n, apart) in &[(1, false), (2, false), (2, true), (10, false), (10, true)] {
        check_tangents(n, true, apart, 0.0);
        check_tangents(n, true, apart, 0.8);
    }
}

#[test]
fn tangents_match_central_differences_with_slope_averaging() {
    // sigma 0.06 / 0.1 mm on the 0.05 mm grid: windows of half-width 2 and 3 nodes.
    for &sigma in &[0.06, 0.1] {
        for &(n, apart) in &[(2, false), (6, false), (2, true)] {
            check_tangents_smoothed(n, false, apart, 0.8, sigma);
            check_tangents_smoothed(n, true, apart, 0.8, sigma);
        }
    }
}

#[test]
fn slope_averaging_window_is_the_box_of_that_standard_deviation() {
    let g = grid();
    assert_eq!(smoothing_halfwidths(0.0, &g), (0, 0));
    assert_eq!(smoothing_halfwidths(0.01, &g), (0, 0));
    assert_eq!(smoothing_halfwidths(0.1, &g), (3, 3));
    // A box of half-width k nodes has standard deviation sqrt(k (k + 1) / 3) spacings.
    let k = smoothing_halfwidths(0.2, &g).0 as f64;
    let sd = (k * (k + 1.0) / 3.0).sqrt() * g.dx;
    assert!((sd - 0.2).abs() < 0.5 * g.dx, "sd {sd}");
}

#[test]
fn slope_averaging_keeps_a_plane_and_flattens_a_pit() {
    // On a tilted plane the averaged slope is the plane's: the same cut with and without it.
    let g = grid();
    let a = 0.4;
    let z: Vec<f64> = (0..g.len()).map(|k| a * g.x(k % g.nx)).collect();
    let m = Bump {
        depth: 0.3,
        radius: 0.45,
        kappa: 0.8,
    };
    let sm = Smoothed {
        inner: &m,
        sigma: 0.1,
    };
    let shot = [Shot {
        axis_point: [0.0, 0.0, 0.5],
        direction: [0.0, 0.0, -1.0],
        model: 0,
    }];
    let plain = compose(&g, &z, &shot, &[&m], &[m.reach()], Params::None, false).unwrap();
    let avg = compose(&g, &z, &shot, &[&sm], &[m.reach()], Params::None, false).unwrap();
    for (p, q) in plain.points.iter().zip(avg.points.iter()) {
        assert!((p[2] - q[2]).abs() < 1e-12, "{} vs {}", p[2], q[2]);
    }
    // A narrow pit (one node wide, steep walls): node-scale normals see its walls steep and cut
    // them less; averaged over 3 nodes each side the walls are gentler and cut deeper.
    // (Physical sign: a steeper surface is cut less, kappa < 0.)
    let m = Bump {
        depth: 0.3,
        radius: 0.45,
        kappa: -0.8,
    };
    let sm = Smoothed {
        inner: &m,
        sigma: 0.1,
    };
    let mut z = vec![0.0; g.len()];
    let (ic, jc) = (g.ny / 2, g.nx / 2);
    z[ic * g.nx + jc + 1] = -0.1;
    let at = [Shot {
        axis_point: [g.x(jc), g.y(ic), 0.5],
        direction: [0.0, 0.0, -1.0],
        model: 0,
    }];
    let plain = compose(&g, &z, &at, &[&m], &[m.reach()], Params::None, false).unwrap();
    let avg = compose(&g, &z, &at, &[&sm], &[m.reach()], Params::None, false).unwrap();
    let wall = ic * g.nx + jc + 2;
    assert!(
        avg.points[wall][2] < plain.points[wall][2] - 1e-3,
        "wall of the pit: averaged {} vs node-scale {}",
        avg.points[wall][2],
        plain.points[wall][2]
    );
}

#[test]
fn one_vertical_shot_on_a_plane_is_the_model() {
    let g = Grid::new(-1.0, -1.0, 0.02, 0.02, 101, 101).unwrap();
    let z = vec![0.25; g.len()];
    let net = crate::fixtures::bench_net().unwrap();
    let r = reach_radius(&net);
    assert!(r > 0.0 && net.value(r) <= 1e-4f64.max(1e-3 * net.value(0.0)) + 1e-12);
    let sh = [Shot {
        axis_point: [0.1, -0.2, 0.0],
        direction: [0.0, 0.0, -1.0],
        model: 0,
    }];
    let c = compose(&g, &z, &sh, &[&net], &[r], Params::None, false).unwrap();
    let hm = height_map(&g, &c);
    for i in 0..g.ny {
        for j in 0..g.nx {
            let s = ((g.x(j) - 0.1).powi(2) + (g.y(i) + 0.2).powi(2)).sqrt();
            let want = if s < r { 0.25 - net.value(s) } else { 0.25 };
            assert!((hm[i * g.nx + j] - want).abs() < 1e-14);
        }
    }
}

#[test]
fn tilted_height_map_is_the_upper_envelope_and_axis_hit_is_on_it() {
    let g = grid();
    let z = vec![0.0; g.len()];
    let m = Bump {
        depth: 0.3,
        radius: 0.45,
        kappa: 0.0,
    };
    let (v, _, _) = tilt_direction(0.4, -0.2);
    let sh = [Shot {
        axis_point: [0.05, 0.1, 0.0],
        direction: v,
        model: 0,
    }];
    let c = compose(&g, &z, &sh, &[&m], &[m.reach()], Params::None, false).unwrap();
    assert!(c.moved_sideways);
    let hm = height_map(&g, &c);
    // Unreached nodes keep their height; the deepest point of the cut is about D |v_z| deep.
    let mut lo = 0.0f64;
    for (k, h) in hm.iter().enumerate() {
        assert!(h.is_finite(), "node {k} uncovered");
        assert!(*h <= 1e-12);
        lo = lo.min(*h);
    }
    assert!((lo + 0.3 * v[2].abs()).abs() < 0.02, "deepest {lo}");
    let hit = axis_hit(&g, &c.points, &sh[0].axis_point, &v, c.max_sideways).unwrap();
    // On the axis: the cut at s = 0 is the full depth along v.
    assert!((hit[2] - 0.3 * v[2]).abs() < 1e-3, "{hit:?}");
}

#[test]
fn bad_shots_are_refused_with_the_argument_named() {
    let g = grid();
    let z = wavy(&g);
    let m = Bump {
        depth: 0.3,
        radius: 0.45,
        kappa: 0.0,
    };
    let bad = [Shot {
        axis_point: [0.0, 0.0, 0.0],
        direction: [0.0, 0.0, 1.0],
        model: 0,
    }];
    let e = compose(&g, &z, &bad, &[&m], &[0.45], Params::None, false).unwrap_err();
    assert!(e.to_string().contains("shots[0].incident_vector"), "{e}");
    let bad = [Shot {
        axis_point: [0.0, 0.0, 0.0],
        direction: [0.0, 0.0, -1.0],
        model: 3,
    }];
    let e = compose(&g, &z, &bad, &[&m], &[0.45], Params::None, false).unwrap_err();
    assert!(e.to_string().contains("shots[0].model"), "{e}");
    let e = compose(&g, &z[1..], &[], &[&m], &[0.45], Params::None, false).unwrap_err();
    assert!(e.to_string().starts_with("surface"), "{e}");
}

#[test]
fn a_slope_term_cuts_by_the_incidence_on_a_tilted_plane() {
    // z = a x: the central-difference normal is exact, cos theta = 1 / sqrt(1 + a^2).
    let g = Grid::new(-1.0, -1.0, 0.02, 0.02, 101, 101).unwrap();
    let a = 0.4;
    let z: Vec<f64> = (0..g.len()).map(|k| a * g.x(k % g.nx)).collect();
    let plain = crate::fixtures::bench_net().unwrap();
    let sloped = plain.clone().with_absorption_length(0.05).unwrap();
    assert!(sloped.has_slope() && !plain.has_slope());
    let sh = [Shot {
        axis_point: [0.0, 0.0, 0.0],
        direction: [0.0, 0.0, -1.0],
        model: 0,
    }];
    let r = reach_radius(&plain);
    let cp = compose(&g, &z, &sh, &[&plain], &[r], Params::None, false).unwrap();
    let cs = compose(&g, &z, &sh, &[&sloped], &[r], Params::None, false).unwrap();
    let cos = 1.0 / (1.0 + a * a).sqrt();
    let mut differs = 0;
    for i in 1..g.ny - 1 {
        for j in 1..g.nx - 1 {
            let k = i * g.nx + j;
            let s = (g.x(j).powi(2) + g.y(i).powi(2)).sqrt();
            if s >= r {
                continue;
            }
            assert!((z[k] - cp.points[k][2] - plain.value(s)).abs() < 1e-13);
            let want = sloped.depth_on_surface(s, cos).0;
            assert!((z[k] - cs.points[k][2] - want).abs() < 1e-12, "node {k}");
            if (cs.points[k][2] - cp.points[k][2]).abs() > 1e-6 {
                differs += 1;
            }
        }
    }
    assert!(differs > 100);
}

#[test]
fn flat_batch_matches_depth_on_surface() {
    // The vectorised flat-surface evaluation the composition uses without a slope term gives
    // the per-point depth_on_surface(s, 1) (over more than one block, beyond the reach too).
    let net = DepthNet::new(
        vec![6.0, -2.0],
        vec![2.0, 0.5],
        vec![-1.3, 0.4],
        0.2,
        [0.0, 0.9],
        [0.0, 0.3],
    )
    .unwrap();
    let s: Vec<f64> = (0..300).map(|k| k as f64 * 0.004).collect();
    let (mut d, mut fp) = (vec![0.0; s.len()], vec![0.0; s.len()]);
    net.flat_batch(&s, &mut d, &mut fp);
    for (k, &sv) in s.iter().enumerate() {
        let (d0, g0, _) = SurfaceDepth::depth_on_surface(&net, sv, 1.0);
        assert!(
            (d[k] - d0).abs() <= 1e-14 * (1.0 + d0.abs()),
            "s {sv}: {} vs {d0}",
            d[k]
        );
        assert!(
            (fp[k] - g0).abs() <= 1e-13 * (1.0 + g0.abs()),
            "s {sv}: {} vs {g0}",
            fp[k]
        );
    }
}

#[test]
fn own_tangents_equal_the_full_ones_without_a_slope_term() {
    // PositionOwn leaves out only what a later vertical shot adds to an earlier shot's tangent
    // through the normal: without a slope term that is nothing, so the tangents agree exactly;
    // with one, the shots' own tangents are those of Position where no later shot overlaps.
    let g = Grid::new(-1.0, -1.0, 0.02, 0.02, 101, 101).unwrap();
    let z = wavy(&g);
    let flat = Bump {
        depth: 0.1,
        radius: 0.4,
        kappa: 0.0,
    };
    let shots: Vec<Shot> = [[0.0, 0.0], [0.25, 0.1], [-0.3, 0.2]]
        .iter()
        .map(|c| Shot {
            axis_point: [c[0], c[1], 0.5],
            direction: [0.0, 0.0, -1.0],
            model: 0,
        })
        .collect();
    let r = [flat.reach()];
    let a = compose(&g, &z, &shots, &[&flat], &r, Params::Position, false).unwrap();
    let b = compose(&g, &z, &shots, &[&flat], &r, Params::PositionOwn, false).unwrap();
    assert_eq!(a.tangents.len(), b.tangents.len());
    for (ta, tb) in a.tangents.iter().zip(&b.tangents) {
        for i in 0..g.ny {
            for j in 0..g.nx {
                assert_eq!(ta.get(i, j), tb.get(i, j));
            }
        }
    }
    let sloped = Bump {
        depth: 0.1,
        radius: 0.4,
        kappa: 0.5,
    };
    let last = &shots[2..];
    let a = compose(&g, &z, last, &[&sloped], &r, Params::Position, false).unwrap();
    let b = compose(&g, &z, last, &[&sloped], &r, Params::PositionOwn, false).unwrap();
    for (ta, tb) in a.tangents.iter().zip(&b.tangents) {
        for i in 0..g.ny {
            for j in 0..g.nx {
                assert_eq!(ta.get(i, j), tb.get(i, j));
            }
        }
    }
}

fn assert_same_composition(a: &Composition, b: &Composition, what: &str) {
    let bits = |p: &[f64; 3]| p.map(f64::to_bits);
    assert!(
        a.points
            .iter()
            .zip(&b.points)
            .all(|(p, q)| bits(p) == bits(q)),
        "{what}: points differ"
    );
    assert_eq!(a.tangents.len(), b.tangents.len(), "{what}: tangent count");
    for (ta, tb) in a.tangents.iter().zip(&b.tangents) {
        assert_eq!(ta.b, tb.b, "{what}: tangent box");
        assert_eq!(ta.lateral, tb.lateral, "{what}: lateral flag");
        assert!(
            ta.v.iter().zip(&tb.v).all(|(p, q)| bits(p) == bits(q)),
            "{what}: tangent values differ"
        );
    }
    assert_eq!(a.reach_boxes, b.reach_boxes, "{what}: reach boxes");
    assert_eq!(a.moved_sideways, b.moved_sideways);
    assert_eq!(a.max_sideways.to_bits(), b.max_sideways.to_bits());
    assert_eq!(a.hits, b.hits, "{what}: hits");
}

fn check_cache_sequence<M: SurfaceDepth>(
    g: &Grid,
    z: &[f64],
    nets: &[&M],
    seqs: &[Vec<Shot>],
    params: &[Params],
    tilted: bool,
) -> usize {
    let r: Vec<f64> = nets.iter().map(|m| m.reach()).collect();
    let mut cache = PassCache::new();
    // Every first pass with a slope term on the pool (rows in chunks), alternately serial.
    cache.parallel_min_nodes = 0;
    for (q, s) in seqs.iter().enumerate() {
        cache.parallel = q % 3 != 2;
        let p = params[q % params.len()];
        let a = compose(g, z, s, nets, &r, p, true).unwrap();
        let b = compose_cached(g, z, s, nets, &r, p, true, Some(&mut cache)).unwrap();
        assert_same_composition(&a, &b, &format!("tilted {tilted}, step {q}, {p:?}"));
        // Recycled buffers (the points of the cache's own composition, restored on the boxes
        // its shots moved; tangent buffers; a foreign composition's points are not taken):
        // the next compositions still give the bits of a fresh one.
        if q % 2 == 0 {
            cache.recycle(b);
        } else if q % 3 == 0 {
            cache.recycle(a);
        }
    }
    cache.reused
}

/// The two bump models of the cache tests: a deeper one with a slope term, a shallower one without.
fn two_bumps() -> (Bump, Bump) {
    (
        Bump {
            depth: 0.12,
            radius: 0.35,
            kappa: 0.6,
        },
        Bump {
            depth: 0.08,
            radius: 0.3,
            kappa: 0.0,
        },
    )
}

#[test]
fn cached_first_passes_give_the_bits_of_a_fresh_composition() {
    // A sequence of compositions through one cache (appending, removing, moving a middle shot,
    // the same shots again, with and without tangents) equals composing each afresh, bit for bit:
    // vertical and tilted, with and without a slope term, with slope averaging.
    let g = Grid::new(-1.0, -1.0, 0.02, 0.02, 101, 91).unwrap();
    let z = wavy(&g);
    let (m0, m1) = two_bumps();
    let sm = Smoothed {
        inner: &m0,
        sigma: 0.05,
    };
    for tilted in [false, true] {
        let base = shots(5, tilted, false);
        let mut moved = base.clone();
        moved[2].axis_point[0] += 0.013;
        let mut removed = base.clone();
        removed.remove(1);
        let seqs: Vec<Vec<Shot>> = vec![
            base[..3].to_vec(),
            base[..4].to_vec(),
            base.clone(),
            base.clone(),
            moved.clone(),
            base.clone(),
            removed,
            base[..2].to_vec(),
            vec![],
            base.clone(),
        ];
        let params = if tilted {
            [Params::None, Params::Position, Params::PositionTilt]
        } else {
            [Params::None, Params::Position, Params::PositionOwn]
        };
        let n0 = check_cache_sequence(&g, &z, &[&m0, &m1], &seqs, &params, tilted);
        let n1 = check_cache_sequence(&g, &z, &[&sm, &sm], &seqs, &params, tilted);
        // Appends, repeats and the prefix of a moved or removed shot came from the cache.
        assert!(n0 >= 15 && n1 >= 15, "reused {n0}, {n1}");
    }
}

#[test]
fn a_cache_used_on_another_surface_starts_afresh() {
    let g = Grid::new(-1.0, -1.0, 0.02, 0.02, 101, 91).unwrap();
    let z = wavy(&g);
    let z2: Vec<f64> = z.iter().map(|v| v + 0.01 * v * v).collect();
    let m = Bump {
        depth: 0.1,
        radius: 0.35,
        kappa: 0.5,
    };
    let r = [m.reach()];
    let s: Vec<Shot> = shots(3, false, false)
        .into_iter()
        .map(|mut s| {
            s.model = 0;
            s
        })
        .collect();
    let mut cache = PassCache::new();
    compose_cached(&g, &z, &s, &[&m], &r, Params::None, false, Some(&mut cache)).unwrap();
    let b = compose_cached(
        &g,
        &z2,
        &s,
        &[&m],
        &r,
        Params::None,
        false,
        Some(&mut cache),
    )
    .unwrap();
    let a = compose(&g, &z2, &s, &[&m], &r, Params::None, false).unwrap();
    assert_same_composition(&a, &b, "other surface");
    assert_eq!(cache.reused, 0);
    // A warm cache does not skip the check of another surface (the starting points it keeps
    // are the checked surface's only).
    let mut z3 = z2.clone();
    z3[7] = f64::INFINITY;
    let e = compose_cached(
        &g,
        &z3,
        &s,
        &[&m],
        &r,
        Params::None,
        false,
        Some(&mut cache),
    );
    assert!(e.is_err_and(|e| e.to_string().contains("infinite")));
    // And the same surface again after it: the bits of a fresh composition.
    let c = compose_cached(&g, &z, &s, &[&m], &r, Params::None, false, Some(&mut cache)).unwrap();
    let d = compose(&g, &z, &s, &[&m], &r, Params::None, false).unwrap();
    assert_same_composition(&d, &c, "back to the first surface");
}

/// A depth network with a slope term (the planner's models are of this kind).
fn slope_net(l: f64) -> DepthNet {
    DepthNet::new(
        vec![-2.8, 1.1],
        vec![-0.2, 0.4],
        vec![0.89, -0.05],
        -0.02,
        [0.01, 0.6],
        [-0.03, 0.2],
    )
    .unwrap()
    .with_absorption_length(l)
    .unwrap()
}

#[test]
fn surface_batch_is_depth_on_surface_bit_for_bit() {
    // The batched evaluation of the composition's first pass (f, f' vectorised, then the slope
    // term) against the per-node `depth_on_surface`, bit for bit: inside and beyond the reach
    // (f <= 0), cos theta above 1, at 1, on the log, at and below the knee, negative, NaN,
    // a cut the slope term cancels (d <= 0), over more than one block; and without the term.
    for l in [0.11, 0.0, 3.0] {
        let net = slope_net(l);
        let mut s = Vec::new();
        let mut c = Vec::new();
        for k in 0..700 {
            s.push(-0.05 + k as f64 * 0.0011);
            c.push(match k % 9 {
                0 => 1.0,
                1 => 1.0 + 1e-9,
                2 => 0.1,
                3 => 0.05,
                4 => -0.3,
                5 => f64::NAN,
                6 => 0.999_999,
                _ => 0.2 + 0.8 * ((k as f64 * 0.37).sin().abs()),
            });
        }
        let n = s.len();
        let (mut d, mut ds, mut dc) = (vec![9.0; n], vec![9.0; n], vec![9.0; n]);
        SurfaceDepth::surface_batch(&net, &s, &c, &mut d, &mut ds, &mut dc);
        let mut cancelled = 0;
        for q in 0..n {
            let (a, b, e) = SurfaceDepth::depth_on_surface(&net, s[q], c[q]);
            assert_eq!(
                [d[q].to_bits(), ds[q].to_bits(), dc[q].to_bits()],
                [a.to_bits(), b.to_bits(), e.to_bits()],
                "l {l}, s {}, cos {}",
                s[q],
                c[q]
            );
            cancelled += usize::from(net.value(s[q]) > 0.0 && a == 0.0);
        }
        if l == 3.0 {
            assert!(
                cancelled > 10,
                "the slope term cancels some cuts: {cancelled}"
            );
        }
    }
}

#[test]
fn vertical_heights_at_give_the_bits_of_the_composition() {
    // The heights of a composition at a few nodes, computed on the nodes they depend on, equal
    // the full composition's there bit for bit: overlapping vertical shots with a slope term
    // (Bump and a depth network), unknown nodes, nodes in two clusters, at the grid's edge and
    // under no shot; the cache's own compositions (starting frames reused) agree too.
    let g = Grid::new(-1.0, -1.0, 0.02, 0.02, 101, 91).unwrap();
    let mut z = wavy(&g);
    for idx in [g.nx * 40 + 50, g.nx * 41 + 50, g.nx * 12 + 3] {
        z[idx] = f64::NAN;
    }
    let (m0, m1) = two_bumps();
    let (n0, n1) = (slope_net(0.11), slope_net(0.3));
    let nodes: Vec<usize> = (0..g.len())
        .filter(|&idx| {
            let (i, j) = (idx / g.nx, idx % g.nx);
            (i.abs_diff(40) <= 2 && j.abs_diff(48) <= 3)
                || (i.abs_diff(55) <= 1 && j.abs_diff(60) <= 1)
                || (i == 0 && j < 4)
                || idx % 97 == 0
        })
        .collect();
    fn check<M: SurfaceDepth>(g: &Grid, z: &[f64], nets: &[&M], nodes: &[usize]) {
        let r: Vec<f64> = nets.iter().map(|m| m.reach()).collect();
        let mut cache = PassCache::new();
        for n in [1usize, 2, 5, 7] {
            let s = shots(n, false, false);
            let full = compose(g, z, &s, nets, &r, Params::None, false).unwrap();
            let via =
                compose_cached(g, z, &s, nets, &r, Params::None, false, Some(&mut cache)).unwrap();
            assert_same_composition(&full, &via, &format!("{n} shots through the cache"));
            for _ in 0..2 {
                // (twice: the scratch window is restored after use)
                let h = cache
                    .vertical_heights_at(g, z, &s, nets, &r, nodes)
                    .expect("vertical shots, node-scale normals, a filled cache");
                for (q, &idx) in nodes.iter().enumerate() {
                    assert_eq!(
                        h[q].to_bits(),
                        full.points[idx][2].to_bits(),
                        "{n} shots, node {idx}"
                    );
                }
            }
            let moved = full
                .points
                .iter()
                .zip(z)
                .filter(|(p, z)| p[2].to_bits() != z.to_bits())
                .count();
            assert!(moved > 100, "the shots cut: {moved}");
        }
        let bits = |v: Vec<f64>| v.into_iter().map(f64::to_bits).collect::<Vec<_>>();
        assert_eq!(
            bits(
                cache
                    .vertical_heights_at(g, z, &[], nets, &r, nodes)
                    .unwrap()
            ),
            bits(nodes.iter().map(|&i| z[i]).collect())
        );
        let s = shots(3, false, false);
        assert!(cache
            .vertical_heights_at(g, z, &s, nets, &r, &[])
            .unwrap()
            .is_empty());
    }
    check(&g, &z, &[&m0, &m1], &nodes);
    check(&g, &z, &[&n0, &n1], &nodes);
    // Not for what it cannot do: tilted beams, averaged normals, a cache of another surface.
    let r = [m0.reach(), m1.reach()];
    let mut cache = PassCache::new();
    let tilted = shots(3, true, false);
    compose_cached(
        &g,
        &z,
        &tilted,
        &[&m0, &m1],
        &r,
        Params::None,
        false,
        Some(&mut cache),
    )
    .unwrap();
    assert!(cache
        .vertical_heights_at(&g, &z, &tilted, &[&m0, &m1], &r, &nodes)
        .is_none());
    let z2 = z.clone();
    assert!(cache
        .vertical_heights_at(&g, &z2, &shots(2, false, false), &[&m0, &m1], &r, &nodes)
        .is_none());
    let sm = Smoothed {
        inner: &m0,
        sigma: 0.05,
    };
    let mut cache = PassCache::new();
    let s = shots(2, false, false);
    let rs = [sm.reach(), sm.reach()];
    compose_cached(
        &g,
        &z,
        &s,
        &[&sm, &sm],
        &rs,
        Params::None,
        false,
        Some(&mut cache),
    )
    .unwrap();
    assert!(cache
        .vertical_heights_at(&g, &z, &s, &[&sm, &sm], &rs, &nodes)
        .is_none());
}
