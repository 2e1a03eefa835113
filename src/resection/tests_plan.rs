//! Tests of the resection planner.

use super::plan::*;
use super::predict::*;
use crate::depth::DepthNet;

pub fn crater(depth: f64, width: f64) -> DepthNet {
    let (w1, b1) = (6.0f64, 2.0f64);
    let t0 = (b1 - w1).tanh();
    let alpha = 2.0 / (1.0 - t0);
    DepthNet::new(
        vec![w1],
        vec![b1],
        vec![-alpha],
        alpha - 1.0,
        [0.0, width],
        [0.0, depth],
    )
    .unwrap()
}

/// Dice of the removed volume against the wanted one (spec metrics, same grid).
pub fn dice(pre: &[f64], post: &[f64], target: &[f64]) -> f64 {
    let (mut vr, mut vt, mut vo) = (0.0, 0.0, 0.0);
    for i in 0..pre.len() {
        let r = (pre[i] - post[i]).max(0.0);
        let t = if target[i].is_finite() {
            (pre[i] - target[i]).max(0.0)
        } else {
            0.0
        };
        vr += r;
        vt += t;
        vo += r.min(t);
    }
    2.0 * vo / (vr + vt)
}

/// The problem of cutting `target` out of `surface` with `models` and no floor.
fn without_floor<'a>(
    grid: Grid,
    surface: &'a [f64],
    target: &'a [f64],
    models: Vec<&'a DepthNet>,
) -> Problem<'a, DepthNet> {
    Problem {
        grid,
        surface,
        target,
        floor: None,
        models,
    }
}

/// Target and floor on `setup()`'s surface (z = 0.1): the target `depth` below it inside
/// |x| < half[0], |y| < half[1], the floor `floor_depth` below it where `under(x)`; NaN elsewhere.
fn pocket_over_floor(
    g: &Grid,
    half: [f64; 2],
    depth: f64,
    under: impl Fn(f64) -> bool,
    floor_depth: f64,
) -> (Vec<f64>, Vec<f64>) {
    let mut target = vec![f64::NAN; g.len()];
    let mut floor = vec![f64::NAN; g.len()];
    for i in 0..g.ny {
        for j in 0..g.nx {
            let (x, y) = (g.x(j), g.y(i));
            if x.abs() < half[0] && y.abs() < half[1] {
                target[i * g.nx + j] = 0.1 - depth;
            }
            if under(x) {
                floor[i * g.nx + j] = 0.1 - floor_depth;
            }
        }
    }
    (target, floor)
}

/// The plan of `target` with `models` keeping the surface above `floor` + `margin` (default
/// settings otherwise).
fn plan_above_floor(
    grid: Grid,
    surface: &[f64],
    target: &[f64],
    floor: &[f64],
    models: Vec<&DepthNet>,
    margin: f64,
) -> PlanOutcome {
    let p = Problem {
        floor: Some(floor),
        ..without_floor(grid, surface, target, models)
    };
    let s = Settings {
        floor_margin: margin,
        ..Settings::default()
    };
    plan(&p, &s).unwrap()
}

fn setup() -> (Grid, Vec<f64>) {
    let g = Grid::new(-1.5, -1.5, 0.025, 0.025, 121, 121).unwrap();
    let z = vec![0.1; g.len()];
    (g, z)
}

#[test]
fn recovers_a_target_made_by_the_model() {
    let (g, z) = setup();
    let m0 = crater(0.15, 0.9);
    let m1 = crater(0.08, 0.6);
    let truth = [
        ([0.0, 0.0], 0),
        ([0.35, 0.1], 0),
        ([-0.3, 0.25], 1),
        ([0.1, -0.45], 0),
        ([-0.4, -0.3], 1),
    ];
    let shots: Vec<Shot> = truth
        .iter()
        .map(|(c, m)| Shot {
            axis_point: [c[0], c[1], 0.1],
            direction: [0.0, 0.0, -1.0],
            model: *m,
        })
        .collect();
    let nets = [&m0, &m1];
    let reach = [reach_radius(&m0), reach_radius(&m1)];
    let tc = compose(&g, &z, &shots, &nets, &reach, Params::None, false).unwrap();
    let target = height_map(&g, &tc);
    let p = without_floor(g, &z, &target, vec![&m0, &m1]);
    let r = plan(&p, &Settings::default()).unwrap();
    let dc = dice(&z, &r.predicted, &target);
    eprintln!(
        "cost {} empty {} nit {} nfev {} ins {} rem {} t {}",
        r.cost, r.cost_empty, r.nit, r.nfev, r.insertions, r.removals, r.time_s
    );
    for s in &r.shots {
        eprintln!("{:?} {}", s.center, s.shot.model);
    }
    assert!(
        dc >= 0.99,
        "dice {dc}, {} shots, {}",
        r.shots.len(),
        r.message
    );
    assert!(r.success, "{}", r.message);
}

#[test]
fn never_crosses_the_floor_and_reports_what_is_below_it() {
    let (g, z) = setup();
    let m0 = crater(0.15, 0.9);
    // A 0.2 mm deep square pocket; a floor 0.08 mm below the surface over its left half.
    let (target, floor) = pocket_over_floor(&g, [0.6, 0.6], 0.2, |x| x < 0.0, 0.08);
    let margin = 0.01;
    let r = plan_above_floor(g, &z, &target, &floor, vec![&m0], margin);
    assert!(!r.shots.is_empty());
    let mut worst = f64::INFINITY;
    for i in 0..g.len() {
        if floor[i].is_finite() {
            worst = worst.min(r.predicted[i] - floor[i] - margin);
        }
    }
    assert!(worst >= -1e-12, "crossed the floor plus margin by {worst}");
    // Below the floor plus margin: 0.2 - (0.08 - 0.01) = 0.13 mm over the left half of the
    // pocket, left uncut and reported.
    let mut want = 0.0;
    for i in 0..g.len() {
        if floor[i].is_finite() && target[i].is_finite() {
            want += 0.13 * g.dx * g.dy;
        }
    }
    assert!(
        (r.unreachable_mm3 - want).abs() < 1e-9 * want,
        "{} vs {want}",
        r.unreachable_mm3
    );
    // The right half is still cut.
    let mut right = 0.0;
    for i in 0..g.len() {
        if g.x(i % g.nx) > 0.2 && target[i].is_finite() {
            right += z[i] - r.predicted[i];
        }
    }
    assert!(right > 0.0);
}

#[test]
fn target_above_the_surface_gives_the_empty_plan() {
    let (g, z) = setup();
    let m0 = crater(0.15, 0.9);
    let target = vec![0.5; g.len()];
    let p = without_floor(g, &z, &target, vec![&m0]);
    let r = plan(&p, &Settings::default()).unwrap();
    assert!(r.shots.is_empty());
    assert_eq!(r.status, Status::NothingToRemove);
    assert!(r.success);
}

#[test]
fn shot_limit_holds_and_is_reported() {
    let (g, z) = setup();
    let m0 = crater(0.15, 0.9);
    let target: Vec<f64> = (0..g.len())
        .map(|i| {
            if g.x(i % g.nx).abs() < 1.0 {
                -0.1
            } else {
                f64::NAN
            }
        })
        .collect();
    let p = without_floor(g, &z, &target, vec![&m0]);
    let s = Settings {
        max_shots: 3,
        ..Settings::default()
    };
    let r = plan(&p, &s).unwrap();
    assert!(r.shots.len() <= 3);
    assert_eq!(r.status, Status::MaxShots);
    assert!(!r.success);
}

#[test]
fn settings_are_validated_naming_the_field() {
    let cases = [
        (
            Settings {
                max_tilt_deg: 70.0,
                ..Settings::default()
            },
            "max_tilt_deg",
        ),
        (
            Settings {
                floor_margin: f64::NAN,
                ..Settings::default()
            },
            "floor_margin_mm",
        ),
    ];
    for (s, field) in cases {
        let e = s.validate().unwrap_err().to_string();
        assert!(e.starts_with(field), "{field}: {e}");
    }
}

#[test]
fn floor_guard_keeps_the_flat_depth_bound_at_the_floor_nodes() {
    // A slope-term model under a floor: the plan must keep floor + margin also when its shots
    // are composed with the flat depth f(s) (the guard, evaluated at the floor nodes only).
    let (g, z) = setup();
    let slope = crater(0.15, 0.9).with_absorption_length(0.12).unwrap();
    let flat = crater(0.15, 0.9);
    let (target, floor) = pocket_over_floor(&g, [0.7, 0.6], 0.35, |x| x.abs() < 0.15, 0.2);
    let margin = 0.02;
    let r = plan_above_floor(g, &z, &target, &floor, vec![&slope], margin);
    assert!(r.shots.len() >= 2, "{} shots: {}", r.shots.len(), r.message);
    let shots: Vec<Shot> = r.shots.iter().map(|s| s.shot).collect();
    let fc = compose(
        &g,
        &z,
        &shots,
        &[&flat],
        &[reach_radius(&flat)],
        Params::None,
        false,
    )
    .unwrap();
    let mut tight = f64::INFINITY;
    for (k, p) in fc.points.iter().enumerate() {
        if floor[k].is_finite() {
            let slack = p[2] - (floor[k] + margin);
            assert!(
                slack >= -1e-9,
                "node {k}: flat bound {} below floor + margin {}",
                p[2],
                floor[k] + margin
            );
            tight = tight.min(slack);
        }
    }
    // the guard binds (the plan goes close to it), so the check is not vacuous
    assert!(
        tight < 0.05,
        "closest approach of the flat bound to floor + margin: {tight} mm"
    );
}

/// Look-ahead insertions (`Settings::lookahead`): on pockets that the plain greedy leaves with
/// material a lone shot cannot take at a profit, the look-ahead keeps shots that pay once the
/// plan is refined around them and never ends above the plain run's cost (the two runs agree up
/// to the point where the plain one stops); with a floor it keeps the floor plus margin in
/// prediction.
#[test]
fn lookahead_keeps_shots_that_pay_after_refinement_and_the_floor() {
    let (g, z) = setup();
    let m0 = crater(0.15, 0.9);
    let m1 = crater(0.08, 0.6);
    let m2 = crater(0.3, 0.7);
    let mut kept = 0;
    for (models, half, depth) in [
        (vec![&m0], [0.4, 0.8], 0.2),
        (vec![&m0], [0.6, 0.45], 0.3),
        (vec![&m2, &m0], [0.6, 0.45], 0.3),
        (vec![&m0, &m1], [0.45, 0.3], 0.2),
    ] {
        for with_floor in [false, true] {
            let (target, floor) = pocket_over_floor(&g, half, depth, |x| x < -0.2, 0.12);
            let margin = 0.01;
            let p = Problem {
                floor: if with_floor { Some(&floor[..]) } else { None },
                ..without_floor(g, &z, &target, models.clone())
            };
            let base = Settings {
                floor_margin: margin,
                ..Settings::default()
            };
            let look = Settings {
                lookahead: 2,
                ..base.clone()
            };
            let r0 = plan(&p, &base).unwrap();
            let r1 = plan(&p, &look).unwrap();
            assert_eq!(r0.lookaheads, 0);
            assert!(r1.success, "{:?}", r1.status);
            assert!(
                r1.cost <= r0.cost + 1e-12,
                "{half:?} {depth}: look-ahead cost {} above the plain run's {}",
                r1.cost,
                r0.cost
            );
            if r1.lookaheads > 0 {
                kept += 1;
                assert!(
                    r1.cost < r0.cost - r1.min_gain,
                    "{} vs {}",
                    r1.cost,
                    r0.cost
                );
            }
            if with_floor {
                for i in 0..g.len() {
                    if floor[i].is_finite() {
                        assert!(
                            r1.predicted[i] >= floor[i] + margin - 1e-12,
                            "crossed the floor plus margin at node {i}"
                        );
                    }
                }
            }
        }
    }
    assert!(
        kept >= 3,
        "look-ahead insertions kept on {kept} of 8 problems"
    );
}
