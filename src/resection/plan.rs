//! The resection planner: the number, settings, positions (and tilts) of the shots that carve a
//! wanted final surface out of a measured one, never taking the predicted surface below a floor.
//!
//! ## Problem
//!
//! On the surface grid (cell area A), with P_i the final points of the composition
//! ([`super::predict`]), the effective target t_i = min(max(z*_i, f_i + margin), z_i) (nothing is
//! to be removed where the target is absent or above the surface, and nothing below the floor f
//! plus the safety margin) and e_i = P_i,z - t(P_i,xy) (positive: material left, negative: cut
//! too deep):
//!
//! ```text
//! min_theta  C(theta) = A sum_i c_i rho(e_i),   rho(e) = delta (sqrt(1 + (e/delta)^2) - 1)
//!            c_i = 1 where e_i > 0 (undercut), w_over where e_i < 0 (overcut)
//! s.t.       P_i,z >= L(P_i,xy),  L = min(z, f + margin)  (no node is taken below the floor
//!                                   plus margin, nor lowered at all where it is already below)
//!            axis points inside the field, tilt <= max_tilt (a 16-gon inscribed in the cone)
//! ```
//!
//! rho is the pseudo-Huber function: about |e| - delta for |e| >> delta, so C approximates the
//! spec's undercut + w_over overcut (mm^3) and stays smooth at e = 0.
//!
//! ## Method
//!
//! * Greedy insertion: every model is tried as a vertical shot at candidate nodes (a stride of
//!   about a quarter of its reach over the nodes with material left); the candidate with the largest exact
//!   decrease of C on the current predicted surface (flat-surface depth) that keeps the floor
//!   constraint wins and is appended to the sequence, if its gain exceeds `min_gain`.
//! * Joint refinement: projected Gauss-Newton over all shots' axis points (and tilts) with the
//!   IRLS weights of rho (its quadratic majorises rho, as rho is concave in e^2), the floor rows
//!   linearised as inequalities, a trust region, Clarabel when a row is active; a step is accepted
//!   only when the composed prediction is feasible and C decreases (ratio test).
//! * Removal: a shot whose removal does not increase C (within `min_gain`) is dropped.
//! * The loop ends when no insertion pays (converged), at `max_shots` or at `max_iter`
//!   Gauss-Newton iterations; every iterate is feasible, so every returned plan is.

use super::predict::{
    compose_cached, direction_tilt, height_map, same_shot, tilt_direction, Composition, Grid, IBox,
    Params, PassCache, Shot, SurfaceDepth,
};
use crate::error::{CoreError, Result};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT::NonnegativeConeT,
};
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use std::time::Instant;

/// Stride of the insertion candidates, in units of the model's reach.
const INSERT_STRIDE: f64 = 0.25;

/// Insertion candidates are ranked on their depth profile subsampled to about R / INSERT_COARSE
/// node steps; the INSERT_EXACT best per model are scored on the full profile.
const INSERT_COARSE: f64 = 8.0;
const INSERT_EXACT: usize = 8;

/// Floor-row corrections of one Gauss-Newton iteration before its trust region shrinks.
const FLOOR_CORRECTIONS: usize = 3;

/// Insertions between two removal passes.
const PRUNE_EVERY: usize = 5;

/// Settings of the resection planner (documented defaults, validated by [`Settings::validate`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// Most shots in a plan. Default 60.
    pub max_shots: usize,
    /// Largest tilt of a beam from the vertical (degrees, in [0, 60]). Default 0 (vertical).
    pub max_tilt_deg: f64,
    /// Safety margin above the floor (mm, >= 0). Default 0.
    pub floor_margin: f64,
    /// Weight of overcut against undercut in the cost. Default 1.
    pub overcut_weight: f64,
    /// Pseudo-Huber scale delta (mm). Default 0.005.
    pub delta: f64,
    /// Smallest decrease of C (mm^3) for which a shot pays; None = 1e-3 C(empty plan).
    pub min_gain: Option<f64>,
    /// Gauss-Newton iterations over the whole run (the iteration limit). Default 400.
    pub max_iter: usize,
    /// Gauss-Newton iterations of the joint refinement after each insertion. Default 3.
    pub refine_iter: usize,
    /// Passes of re-seating (each shot taken out and the best insertion put in its place) after
    /// convergence (each costs about one insertion and a short refinement per shot). Default 0.
    pub reseat_passes: usize,
    /// Look-ahead insertions when no insertion pays on its own: the best candidate of each of
    /// the `lookahead` best models is inserted anyway and the plan refined jointly; the first
    /// that then lowers C by more than `min_gain` is kept and the greedy insertion resumes.
    /// 0 = off. Default 0.
    pub lookahead: usize,
    /// Initial trust radius on axis-point moves (mm). Default 0.1.
    pub trust_radius: f64,
    /// Refinement convergence: an accepted step whose relative decrease of C is below `ftol`, or
    /// a trust radius below `xtol` (mm). Defaults 1e-3 and 1e-7 (1e-3: on 16 held-out cases,
    /// seeds 1 and 2 of `simulate-resection`, the mean predicted dice of 1e-4 and 1e-3 agree to
    /// 4e-4 with a third fewer Gauss-Newton iterations; docs/resection-planner.md).
    pub ftol: f64,
    pub xtol: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            max_shots: 60,
            max_tilt_deg: 0.0,
            floor_margin: 0.0,
            overcut_weight: 1.0,
            delta: 0.005,
            min_gain: None,
            max_iter: 400,
            refine_iter: 3,
            reseat_passes: 0,
            lookahead: 0,
            trust_radius: 0.1,
            ftol: 1e-3,
            xtol: 1e-7,
        }
    }
}

impl Settings {
    pub fn validate(&self) -> Result<()> {
        let pos = |f: &str, v: f64| -> Result<()> {
            if !(v.is_finite() && v > 0.0) {
                return Err(CoreError::arg(
                    f,
                    format!("must be finite and > 0, got {v}"),
                ));
            }
            Ok(())
        };
        if !(self.max_tilt_deg.is_finite() && (0.0..=60.0).contains(&self.max_tilt_deg)) {
            return Err(CoreError::arg(
                "max_tilt_deg",
                format!("must lie in [0, 60] degrees, got {}", self.max_tilt_deg),
            ));
        }
        if !(self.floor_margin.is_finite() && self.floor_margin >= 0.0) {
            return Err(CoreError::arg(
                "floor_margin_mm",
                format!("must be finite and >= 0, got {}", self.floor_margin),
            ));
        }
        pos("overcut_weight", self.overcut_weight)?;
        pos("delta", self.delta)?;
        pos("trust_radius", self.trust_radius)?;
        pos("ftol", self.ftol)?;
        pos("xtol", self.xtol)?;
        if let Some(g) = self.min_gain {
            pos("min_gain", g)?;
        }
        if self.max_iter == 0 {
            return Err(CoreError::arg("max_iter", "must be >= 1, got 0"));
        }
        Ok(())
    }
}

/// How a planning run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// No insertion pays any more and the last joint refinement met its convergence test.
    Converged,
    /// Nothing can be removed within the constraints (target at or above the surface, or
    /// everything wanted lies below the floor plus margin, or no shot pays): the empty plan.
    NothingToRemove,
    /// `max_shots` shots are in the plan and another one would still pay.
    MaxShots,
    /// The Gauss-Newton iteration limit `max_iter` stopped the run.
    MaxIterations,
}

impl Status {
    pub fn name(&self) -> &'static str {
        match self {
            Status::Converged => "converged",
            Status::NothingToRemove => "nothing_to_remove",
            Status::MaxShots => "max_shots",
            Status::MaxIterations => "max_iterations",
        }
    }
    pub fn success(&self) -> bool {
        matches!(self, Status::Converged | Status::NothingToRemove)
    }
}

/// One planned shot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannedShot {
    pub shot: Shot,
    /// Where the beam axis meets the predicted surface at the moment of the shot (mm); the axis
    /// point at the reference height when it misses.
    pub center: [f64; 3],
}

/// The outcome of [`plan`].
#[derive(Debug, Clone)]
pub struct PlanOutcome {
    pub shots: Vec<PlannedShot>,
    /// Predicted final heights on the grid (row-major).
    pub predicted: Vec<f64>,
    pub status: Status,
    pub success: bool,
    pub message: String,
    /// Gauss-Newton iterations, composed predictions (with or without tangents), insertions,
    /// removals, Clarabel solves.
    pub nit: usize,
    pub nfev: usize,
    pub insertions: usize,
    pub removals: usize,
    pub reseats: usize,
    /// Look-ahead insertions kept.
    pub lookaheads: usize,
    pub qp_solves: usize,
    /// C at the plan and for the empty plan (mm^3).
    pub cost: f64,
    pub cost_empty: f64,
    /// min over the floor nodes of P_z - L (mm), and of the predicted map minus L after tilted
    /// shots: >= 0 by construction.
    pub min_constraint_slack: f64,
    /// Volume wanted below the floor plus margin, left uncut (mm^3).
    pub unreachable_mm3: f64,
    pub min_gain: f64,
    pub time_s: f64,
    /// Where the time went.
    pub phase_s: PhaseTimes,
}

/// A planning problem on one grid. `target` and `floor` are on the surface grid (NaN: absent).
pub struct Problem<'a, M: SurfaceDepth> {
    pub grid: Grid,
    pub surface: &'a [f64],
    pub target: &'a [f64],
    pub floor: Option<&'a [f64]>,
    pub models: Vec<&'a M>,
}

struct Ctx<'a, M: SurfaceDepth> {
    g: Grid,
    z: &'a [f64],
    /// Effective target and lower bound (NaN where the surface is unknown; L = -inf: no floor).
    t: Vec<f64>,
    low: Vec<f64>,
    /// `low` with -1e9 for "no floor", for bilinear sampling at moved points.
    lowf: Vec<f64>,
    has_floor: bool,
    models: Vec<&'a M>,
    reach: Vec<f64>,
    s: Settings,
    /// Box of the axis points: x_lo, x_hi, y_lo, y_hi (mm).
    bounds: [f64; 4],
    zref: f64,
    tilt: bool,
    tan_max: f64,
    nfev: usize,
    nit: usize,
    qp: usize,
    /// Seconds spent per phase (see [`PlanOutcome::phase_s`]).
    times: PhaseTimes,
    /// Floor guard (a floor, a slope term, vertical shots): every composition is also composed
    /// with the flat depths, and a plan is feasible only if that lower bound keeps the floor too
    /// (the slope term may not be what lets a cut approach the floor).
    guard: bool,
    /// min over the floor nodes of (flat composition - L) of the last composition, and its
    /// heights (the floor check of the insertion candidates uses them).
    guard_slack: f64,
    guard_z: Vec<f64>,
    /// Crop nodes with a floor (L finite) and their index box [i0, i1, j0, j1).
    floor_nodes: Vec<usize>,
    floor_box: [usize; 4],
    /// The guard's flat depths of the last composition's shots (the floor nodes each reaches,
    /// and f there): a composition whose shots begin with the same shots (bit for bit) takes
    /// them as they are (pure speed: the same values in the same order).
    guard_shots: Vec<(Shot, Vec<usize>, Vec<f64>)>,
    /// Grid-sized buffers of a Gauss-Newton iteration (residuals, weights, slack, marks),
    /// reused by the next one.
    /// (The last element: the boxes on which they differ from their fill values.)
    scratch: IterScratch,
    /// w(e) rho(e) of every node on the unmoved surface (e = z - t; 0 where z or t is unknown):
    /// `evaluate` takes it at a node whose point has not moved (the same bits as computing it).
    base_terms: Vec<f64>,
    /// First passes of the last composition's shots (`compose_cached`): an appended or removed
    /// shot recomputes only the shots after the first that changed.
    passes: PassCache,
    /// Shots and cost (bits) of the last refinement that stopped as converged in its first
    /// iteration without a step ([`Self::refine`]).
    no_step: Option<(Vec<Shot>, u64)>,
    /// Each model's flat-surface depth on the node offsets within its reach (the insertion
    /// scoring's profile), made on the first insertion.
    profiles: Vec<Vec<(isize, isize, f64)>>,
}

/// A Gauss-Newton iteration's grid-sized buffers: residuals, weights, slack, marks, and the
/// boxes on which they differ from their fill values.
type IterScratch = (Vec<f64>, Vec<f64>, Vec<f64>, Vec<bool>, Vec<IBox>);

/// Wall time of the planner's phases (s): where a run's time goes.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PhaseTimes {
    /// Scoring the insertion candidates.
    pub insertion: f64,
    /// Composed predictions (with and without tangents).
    pub compose: f64,
    /// Cost and constraint evaluation of compositions.
    pub evaluate: f64,
    /// Gauss-Newton normal equations (residuals, weights, J^T W J).
    pub normal_equations: f64,
    /// Step QPs (Cholesky and Clarabel).
    pub qp: f64,
}

/// The floor rows' entries of one Gauss-Newton iteration: for each floor node (in the order of
/// its list), the (parameter, -J_g) pairs of the tangents whose box holds it and are nonzero
/// there, in tangent order.
struct FloorRows {
    ptr: Vec<usize>,
    ent: Vec<(usize, f64)>,
}

impl FloorRows {
    fn new(g: &Grid, comp: &Composition, jg: &[Vec<f64>], nodes: &[usize]) -> Self {
        let mut ptr = Vec::with_capacity(nodes.len() + 1);
        let mut ent = Vec::new();
        ptr.push(0);
        for &idx in nodes {
            let (i, j) = (idx / g.nx, idx % g.nx);
            for (p, t) in comp.tangents.iter().enumerate() {
                if t.b.contains(i, j) {
                    let v = jg[p][(i - t.b.i0) * (t.b.j1 - t.b.j0) + (j - t.b.j0)];
                    if v != 0.0 {
                        ent.push((p, -v));
                    }
                }
            }
            ptr.push(ent.len());
        }
        FloorRows { ptr, ent }
    }

    fn row(&self, q: usize) -> &[(usize, f64)] {
        &self.ent[self.ptr[q]..self.ptr[q + 1]]
    }
}

/// Cost terms of a composition.
struct Eval {
    cost: f64,
    feasible: bool,
    min_slack: f64,
}

#[inline]
fn rho(e: f64, d: f64) -> f64 {
    let q2 = (e / d) * (e / d);
    // delta (sqrt(1 + q^2) - 1) without cancellation at small q.
    d * q2 / ((1.0 + q2).sqrt() + 1.0)
}

impl<'a, M: SurfaceDepth> Ctx<'a, M> {
    fn params(&self) -> Params {
        // Vertical shots: each shot's tangents through its own cut only (exact without a
        // slope term; with one, what a later shot's cut adds through the surface normal is left
        // out of the Jacobian: every step is still checked on the exact composition).
        if self.tilt {
            Params::PositionTilt
        } else {
            Params::PositionOwn
        }
    }

    fn weight(&self, e: f64) -> f64 {
        if e > 0.0 {
            1.0
        } else {
            self.s.overcut_weight
        }
    }

    /// t and L at a (possibly moved) point of node idx.
    fn fields_at(&self, idx: usize, p: &[f64; 3], moved: bool) -> (f64, f64, f64, f64, f64, f64) {
        if !moved {
            return (self.t[idx], 0.0, 0.0, self.low[idx], 0.0, 0.0);
        }
        let (t, tx, ty) = self.g.bilinear(&self.t, p[0], p[1]);
        let (l, lx, ly) = if self.has_floor {
            self.g.bilinear(&self.lowf, p[0], p[1])
        } else {
            (f64::NEG_INFINITY, 0.0, 0.0)
        };
        (t, tx, ty, l, lx, ly)
    }

    fn evaluate(&mut self, c: &Composition) -> Eval {
        let t0 = Instant::now();
        let ev = self.evaluate_inner(c);
        self.times.evaluate += t0.elapsed().as_secs_f64();
        ev
    }

    fn evaluate_inner(&self, c: &Composition) -> Eval {
        let a = self.g.dx * self.g.dy;
        let moved = c.moved_sideways;
        let lowf = if moved && self.has_floor {
            Some(&self.lowf)
        } else {
            None
        };
        let mut cost = 0.0;
        let mut min_slack = f64::INFINITY;
        let columns = !moved && c.points.len() == self.t.len();
        if columns {
            // Points on their columns: the loop below without the moved branches, over zipped
            // slices (the same terms added in the same order, so the same bits).
            let d = self.s.delta;
            for ((p, &t), ((&l, &z), &bt)) in c.points.iter().zip(&self.t).zip(
                self.low
                    .iter()
                    .zip(self.z.iter())
                    .zip(self.base_terms.iter()),
            ) {
                let pz = p[2];
                if !pz.is_finite() || !t.is_finite() {
                    continue;
                }
                cost += if pz.to_bits() == z.to_bits() {
                    bt
                } else {
                    let e = pz - t;
                    self.weight(e) * rho(e, d)
                };
                if l.is_finite() && l > -1e8 {
                    min_slack = min_slack.min(pz - l);
                }
            }
        }
        for (idx, p) in c.points.iter().enumerate() {
            if columns {
                break; // done above
            }
            if !p[2].is_finite() || !self.t[idx].is_finite() {
                continue;
            }
            let (t, l) = if moved {
                let t = self.g.bilinear(&self.t, p[0], p[1]).0;
                let l = match &lowf {
                    Some(lf) => self.g.bilinear(lf, p[0], p[1]).0,
                    None => f64::NEG_INFINITY,
                };
                (t, l)
            } else {
                (self.t[idx], self.low[idx])
            };
            let e = p[2] - t;
            cost += if !moved && p[2].to_bits() == self.z[idx].to_bits() {
                self.base_terms[idx] // the same e, so the same term
            } else {
                self.weight(e) * rho(e, self.s.delta)
            };
            if l.is_finite() && l > -1e8 {
                min_slack = min_slack.min(p[2] - l);
            }
        }
        if moved && self.has_floor {
            // After tilted shots the predicted map is the upper envelope of the moved surface:
            // the constraint must hold on it at the grid nodes too (a triangle between moved
            // points can dip below the floor of a node its vertices do not see).
            let hm = height_map(&self.g, c);
            for (idx, h) in hm.iter().enumerate() {
                let l = self.low[idx];
                if h.is_finite() && l.is_finite() {
                    min_slack = min_slack.min(h - l);
                }
            }
        }
        if self.guard {
            min_slack = min_slack.min(self.guard_slack);
        }
        Eval {
            cost: cost * a,
            feasible: min_slack >= -1e-12,
            min_slack,
        }
    }

    fn compose(&mut self, shots: &[Shot], params: Params, hits: bool) -> Result<Composition> {
        self.nfev += 1;
        let t0 = Instant::now();
        let c = compose_cached(
            &self.g,
            self.z,
            shots,
            &self.models,
            &self.reach,
            params,
            hits,
            Some(&mut self.passes),
        );
        if self.guard && c.is_ok() {
            self.guard_flat(shots);
        }
        self.times.compose += t0.elapsed().as_secs_f64();
        c
    }

    /// True when the floor guard alone refuses `shots` (its flat lower bound crosses the floor
    /// plus margin): such a plan is infeasible whatever its composition says (a composition's
    /// slack is at most the guard's), so callers that need only its feasibility skip composing
    /// it. Leaves the guard's state as [`Self::compose`] would. False without a guard.
    fn guard_refuses(&mut self, shots: &[Shot]) -> bool {
        if !self.guard {
            return false;
        }
        let t0 = Instant::now();
        self.guard_flat(shots);
        self.times.compose += t0.elapsed().as_secs_f64();
        self.guard_slack < -1e-12 // (never NaN: a min from +inf)
    }

    /// Whether the composition of the vertical `shots` takes one of the floor `rows` below L
    /// (`floor_gaps`' test), computed at the rows the floor guard sees crossed only (a
    /// composition is at or above the guard's lower bound, bit for bit: the same f, the same
    /// subtraction order, and the slope term only lowers a cut) on the nodes they depend on
    /// ([`PassCache::vertical_heights_at`]). None when that cannot be done (compose instead).
    /// Call right after [`Self::guard_refuses`] on the same shots.
    fn rows_crossed(&mut self, shots: &[Shot], rows: &[usize]) -> Option<bool> {
        let t0 = Instant::now();
        let cand: Vec<usize> = rows
            .iter()
            .copied()
            .filter(|&idx| self.guard_z[idx] - self.low[idx] < -1e-12)
            .collect();
        let hz = self.passes.vertical_heights_at(
            &self.g,
            self.z,
            shots,
            &self.models,
            &self.reach,
            &cand,
        );
        self.times.compose += t0.elapsed().as_secs_f64();
        hz.map(|hz| {
            hz.iter()
                .zip(&cand)
                .any(|(h, &idx)| h - self.low[idx] < -1e-12)
        })
    }

    /// A composition no longer needed: its buffers go back to the pass cache (pure speed).
    fn recycle(&mut self, c: Composition) {
        self.passes.recycle(c);
    }

    /// The floor guard's flat composition (vertical shots, slope term left out) at the floor
    /// nodes only: for vertical shots s is the distance of a node's column from the axis, so
    /// z - sum_k f_k(s_k) there is what `compose` with the flat depths gives at those nodes
    /// (bit for bit: the same s, the same batched f, the same subtraction order). Elsewhere L
    /// is -inf and the guard checks nothing, so `guard_z` keeps the surface there.
    fn guard_flat(&mut self, shots: &[Shot]) {
        let g = self.g;
        if self.guard_z.len() == self.z.len()
            && self.guard_shots.len() == shots.len()
            && self
                .guard_shots
                .iter()
                .zip(shots)
                .all(|((a, _, _), b)| same_shot(a, b))
        {
            return; // already these shots' (`guard_refuses` and then `compose`)
        }
        if self.guard_z.len() != self.z.len() {
            self.guard_z = self.z.to_vec();
        }
        for &idx in &self.floor_nodes {
            self.guard_z[idx] = self.z[idx];
        }
        let [fi0, fi1, fj0, fj1] = self.floor_box;
        let keep = self
            .guard_shots
            .iter()
            .zip(shots)
            .take_while(|((a, _, _), b)| same_shot(a, b))
            .count();
        self.guard_shots.truncate(keep);
        for (_, idxs, d) in &self.guard_shots {
            for (q, &idx) in idxs.iter().enumerate() {
                self.guard_z[idx] -= d[q]; // p + d v_z with v_z = -1
            }
        }
        let (mut ss, mut fp) = (Vec::new(), Vec::new());
        for shot in &shots[keep..] {
            let (mut idxs, mut d) = (Vec::new(), Vec::new());
            let r = self.reach[shot.model];
            if r <= 0.0 || fi0 >= fi1 {
                self.guard_shots.push((*shot, idxs, d));
                continue;
            }
            let (cx, cy) = (shot.axis_point[0], shot.axis_point[1]);
            let lo = |c: f64, o: f64, h: f64, n0: usize| -> usize {
                (((c - r - o) / h).floor() - 1.0).max(n0 as f64) as usize
            };
            let hi = |c: f64, o: f64, h: f64, n1: usize| -> usize {
                (((c + r - o) / h).ceil() + 2.0).clamp(0.0, n1 as f64) as usize
            };
            let (i0, i1) = (lo(cy, g.y0, g.dy, fi0), hi(cy, g.y0, g.dy, fi1));
            let (j0, j1) = (lo(cx, g.x0, g.dx, fj0), hi(cx, g.x0, g.dx, fj1));
            let r2 = r * r * (1.0 + 1e-12);
            idxs.clear();
            ss.clear();
            for i in i0..i1 {
                for j in j0..j1 {
                    let idx = i * g.nx + j;
                    if !self.low[idx].is_finite() {
                        continue;
                    }
                    let (ex, ey) = (g.x(j) - cx, g.y(i) - cy);
                    let s2 = ex * ex + ey * ey;
                    if s2 >= r2 {
                        continue;
                    }
                    let s = s2.sqrt();
                    if s >= r {
                        continue;
                    }
                    idxs.push(idx);
                    ss.push(s);
                }
            }
            d.resize(ss.len(), 0.0);
            fp.resize(ss.len(), 0.0);
            self.models[shot.model].flat_batch(&ss, &mut d, &mut fp);
            for (q, &idx) in idxs.iter().enumerate() {
                self.guard_z[idx] -= d[q]; // p + d v_z with v_z = -1
            }
            self.guard_shots.push((*shot, idxs, d));
        }
        let mut m = f64::INFINITY;
        for &idx in &self.floor_nodes {
            m = m.min(self.guard_z[idx] - self.low[idx]);
        }
        self.guard_slack = m;
    }

    /// Best vertical shot to append: (gain, shot) or None.
    fn best_insertion(&mut self, cur: &[f64]) -> Option<(f64, Shot)> {
        let mut best: Option<(f64, Shot)> = None;
        for (gain, shot) in self.best_insertions(cur).into_iter().flatten() {
            if best.map(|(bg, _)| gain > bg).unwrap_or(true) {
                best = Some((gain, shot));
            }
        }
        best
    }

    /// The best insertion candidate of every model (None: no admissible candidate).
    fn best_insertions(&mut self, cur: &[f64]) -> Vec<Option<(f64, Shot)>> {
        let t0 = Instant::now();
        if self.profiles.len() != self.models.len() {
            let g = self.g;
            self.profiles = self
                .models
                .iter()
                .zip(&self.reach)
                .map(|(model, &r)| {
                    let mut prof: Vec<(isize, isize, f64)> = Vec::new();
                    if r <= 0.0 {
                        return prof;
                    }
                    let ri = (r / g.dy).ceil() as isize;
                    let rj = (r / g.dx).ceil() as isize;
                    for di in -ri..=ri {
                        for dj in -rj..=rj {
                            let s =
                                ((di as f64 * g.dy).powi(2) + (dj as f64 * g.dx).powi(2)).sqrt();
                            if s < r {
                                let dd = model.flat_depth(s);
                                if dd != 0.0 {
                                    prof.push((di, dj, dd));
                                }
                            }
                        }
                    }
                    prof
                })
                .collect();
        }
        let best = self.best_insertion_inner(cur);
        self.times.insertion += t0.elapsed().as_secs_f64();
        best
    }

    fn best_insertion_inner(&self, cur: &[f64]) -> Vec<Option<(f64, Shot)>> {
        let g = &self.g;
        let a = g.dx * g.dy;
        let d = self.s.delta;
        let mut per_model: Vec<Option<(f64, Shot)>> = Vec::with_capacity(self.models.len());
        // The floor check of a candidate: on the current surface, or under the floor guard on
        // its flat lower bound (of the same shots: the last composition).
        let floor_ref: &[f64] = if self.guard && self.guard_z.len() == cur.len() {
            &self.guard_z
        } else {
            cur
        };
        // Residual and cost term of every node on the current surface (NaN: not counted),
        // computed once for all candidates.
        // (An unmoved node's term is the table's: the same e, so the same bits.)
        let base: Vec<(f64, f64)> = cur
            .iter()
            .zip(&self.t)
            .zip(self.z.iter().zip(&self.base_terms))
            .map(|((&zc, &t), (&z0, &bt))| {
                if zc.is_finite() && t.is_finite() {
                    let e0 = zc - t;
                    if zc.to_bits() == z0.to_bits() {
                        (e0, bt)
                    } else {
                        (e0, self.weight(e0) * rho(e0, d))
                    }
                } else {
                    (f64::NAN, 0.0)
                }
            })
            .collect();
        for m in 0..self.models.len() {
            let mut best: Option<(f64, Shot)> = None;
            let r = self.reach[m];
            if r <= 0.0 {
                per_model.push(None);
                continue;
            }
            // Flat-surface depth profile on the node offsets within the reach (made once per
            // plan: a function of the model and the grid).
            let ri = (r / g.dy).ceil() as isize;
            let rj = (r / g.dx).ceil() as isize;
            let prof: &[(isize, isize, f64)] = &self.profiles[m];
            let stride_i = ((INSERT_STRIDE * r / g.dy).floor() as usize).max(1);
            let stride_j = ((INSERT_STRIDE * r / g.dx).floor() as usize).max(1);
            let mut cands = Vec::new();
            for i in (0..g.ny).step_by(stride_i) {
                for j in (0..g.nx).step_by(stride_j) {
                    let idx = i * g.nx + j;
                    if cur[idx].is_finite()
                        && self.t[idx].is_finite()
                        && cur[idx] - self.t[idx] > 2.0 * d
                    {
                        cands.push((i, j));
                    }
                }
            }
            // Gain of the shot at node (i, j) over the profile `pr` (each node standing for
            // `wt` nodes); None when it would take a node below L.
            // (Without a floor L is -inf everywhere and the floor test never refuses; a
            // candidate whose profile lies inside the grid needs no bounds test: the same
            // results.)
            let has_floor = self.has_floor;
            let score = |i: usize, j: usize, pr: &[(isize, isize, f64)], wt: f64| -> Option<f64> {
                let mut gain = 0.0;
                let inside = i as isize >= ri
                    && j as isize >= rj
                    && (i as isize + ri) < g.ny as isize
                    && (j as isize + rj) < g.nx as isize;
                for &(di, dj, dd) in pr {
                    let (ii, jj) = (i as isize + di, j as isize + dj);
                    if !inside && (ii < 0 || jj < 0 || ii >= g.ny as isize || jj >= g.nx as isize) {
                        continue;
                    }
                    let idx = ii as usize * g.nx + jj as usize;
                    let (e0, r0) = base[idx];
                    if e0.is_nan() {
                        continue;
                    }
                    if has_floor && dd > 0.0 && floor_ref[idx] - dd < self.low[idx] - 1e-12 {
                        return None;
                    }
                    let e1 = e0 - dd;
                    gain += r0 - self.weight(e1) * rho(e1, d);
                }
                Some(gain * a * wt)
            };
            // Two levels: every candidate is ranked on the profile subsampled every `cs`
            // nodes (weighted cs^2), the best INSERT_EXACT of them are scored exactly, and the
            // exact gain decides. A subsampled profile of R / (8 dx) steps keeps about 200
            // nodes of the reach disc; the exact scores of the few best then cost little.
            let cs = ((r / (INSERT_COARSE * g.dx.max(g.dy))).floor() as isize).max(1);
            let coarse: Vec<(isize, isize, f64)> = prof
                .iter()
                .copied()
                .filter(|&(di, dj, _)| di.rem_euclid(cs) == 0 && dj.rem_euclid(cs) == 0)
                .collect();
            let (pr, wt) = if cs > 1 {
                (&coarse[..], (cs * cs) as f64)
            } else {
                (prof, 1.0)
            };
            let mut ranked: Vec<(f64, usize)> = cands
                .par_iter()
                .enumerate()
                .filter_map(|(k, &(i, j))| score(i, j, pr, wt).map(|gn| (gn, k)))
                .collect();
            if cs > 1 {
                ranked.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
                ranked.truncate(INSERT_EXACT);
                let mut exact: Vec<(f64, usize)> = ranked
                    .par_iter()
                    .filter_map(|&(_, k)| {
                        score(cands[k].0, cands[k].1, prof, 1.0).map(|gn| (gn, k))
                    })
                    .collect();
                exact.sort_by_key(|x| x.1);
                ranked = exact;
            }
            for (gain, k) in ranked {
                let (i, j) = cands[k];
                if best.map(|(bg, _)| gain > bg).unwrap_or(true) {
                    best = Some((
                        gain,
                        Shot {
                            axis_point: [g.x(j), g.y(i), self.zref],
                            direction: [0.0, 0.0, -1.0],
                            model: m,
                        },
                    ));
                }
            }
            per_model.push(best);
        }
        per_model
    }

    fn theta(&self, shots: &[Shot]) -> Vec<f64> {
        let mut th = Vec::new();
        for s in shots {
            th.push(s.axis_point[0]);
            th.push(s.axis_point[1]);
            if self.tilt {
                let (tx, ty) = direction_tilt(&s.direction);
                th.push(tx);
                th.push(ty);
            }
        }
        th
    }

    fn shots_at(&self, base: &[Shot], th: &[f64]) -> Vec<Shot> {
        let per = self.params().per_shot();
        base.iter()
            .enumerate()
            .map(|(k, s)| {
                let mut o = *s;
                o.axis_point = [th[k * per], th[k * per + 1], self.zref];
                if self.tilt {
                    o.direction = tilt_direction(th[k * per + 2], th[k * per + 3]).0;
                }
                o
            })
            .collect()
    }

    /// Joint projected Gauss-Newton over all shots; returns (shots, cost, converged).
    fn refine(
        &mut self,
        shots: Vec<Shot>,
        iters: usize,
        cost: f64,
    ) -> Result<(Vec<Shot>, f64, bool)> {
        // A refinement is a function of its shots and cost (every iteration starts from the
        // settings' trust radius and composes what it needs): one that stopped as converged in
        // its first iteration without a step gives that again for the same shots and cost
        // (the polish after an insertion whose refinement found no step repeated it trial for
        // trial). Not redone: no iteration, no composition counted.
        let same = |m: &(Vec<Shot>, u64)| {
            m.1 == cost.to_bits()
                && m.0.len() == shots.len()
                && m.0.iter().zip(&shots).all(|(a, b)| same_shot(a, b))
        };
        if iters >= 1 && self.nit < self.s.max_iter && self.no_step.as_ref().is_some_and(same) {
            return Ok((shots, cost, true));
        }
        let nit0 = self.nit;
        let key = (shots.clone(), cost.to_bits());
        let out = self.refine_run(shots, iters, cost, None)?;
        if out.2
            && self.nit == nit0 + 1
            && out.1.to_bits() == key.1
            && out.0.len() == key.0.len()
            && out.0.iter().zip(&key.0).all(|(a, b)| same_shot(a, b))
        {
            self.no_step = Some(key);
        }
        Ok(out)
    }

    /// A trial's refinement (look-ahead, re-seating): it pays only below `goal`. It stops as
    /// not converged once the cost cannot reach the goal in the iterations left at the last
    /// iteration's decrease each (Gauss-Newton's decreases shrink as it converges; the caller
    /// rejects it then). On the 24 study and held-out cases the plans are the same as with
    /// every trial run to its end, in 13 % less time (docs/resection.md, "Session 10").
    fn refine_trial(
        &mut self,
        shots: Vec<Shot>,
        iters: usize,
        cost: f64,
        goal: f64,
    ) -> Result<(Vec<Shot>, f64, bool)> {
        self.refine_run(shots, iters, cost, Some(goal))
    }

    fn refine_run(
        &mut self,
        mut shots: Vec<Shot>,
        iters: usize,
        mut cost: f64,
        goal: Option<f64>,
    ) -> Result<(Vec<Shot>, f64, bool)> {
        if shots.is_empty() {
            return Ok((shots, cost, true));
        }
        let per = self.params().per_shot();
        let n = per * shots.len();
        let mut tr = self.s.trust_radius;
        let a = self.g.dx * self.g.dy;
        let mut done = 0;
        // The accepted trial's composition, tangents included: the next iteration's linearisation.
        let mut next: Option<Composition> = None;
        while done < iters {
            if self.nit >= self.s.max_iter {
                return Ok((shots, cost, false));
            }
            self.nit += 1;
            done += 1;
            let comp = match next.take() {
                Some(c) => c,
                None => self.compose(&shots, self.params(), false)?,
            };
            let t_ne = Instant::now();
            let moved = comp.moved_sideways;
            // Per patch: residual and floor Jacobian values on its box.
            let nxg = self.g.nx;
            let mut jr: Vec<Vec<f64>> = Vec::with_capacity(n);
            let mut jg: Vec<Vec<f64>> = Vec::with_capacity(n);
            let mut fields: Vec<(f64, f64, f64, f64, f64, f64)> = Vec::new();
            if moved {
                fields = comp
                    .points
                    .iter()
                    .enumerate()
                    .map(|(i, p)| self.fields_at(i, p, true))
                    .collect();
            }
            for t in &comp.tangents {
                let b = t.b;
                if !moved && t.v.len() == b.count() {
                    // The patch's values are in the box's row-major order: their z as they are.
                    jr.push(t.v.iter().map(|tv| tv[2]).collect());
                    jg.push(Vec::new());
                    continue;
                }
                let mut vr = Vec::with_capacity(b.count());
                let mut vg = Vec::with_capacity(if moved { b.count() } else { 0 });
                for i in b.i0..b.i1 {
                    for j in b.j0..b.j1 {
                        let tv = t.get(i, j);
                        if moved {
                            let f = fields[i * nxg + j];
                            vr.push(tv[2] - f.1 * tv[0] - f.2 * tv[1]);
                            vg.push(tv[2] - f.4 * tv[0] - f.5 * tv[1]);
                        } else {
                            vr.push(tv[2]);
                        }
                    }
                }
                jr.push(vr);
                jg.push(vg);
            }
            // Points on their columns: the floor rows' Jacobian is the residuals' (one copy).
            let jg: &[Vec<f64>] = if moved { &jg } else { &jr };
            // Residuals and IRLS weights per node (in the last iteration's buffers), at the
            // nodes of the tangents' boxes: the only ones the normal equations and the floor
            // rows read (elsewhere the fill values stay).
            let (mut e, mut w, mut slack, mut mark, mut written) =
                std::mem::take(&mut self.scratch);
            let ng = self.g.len();
            if e.len() == ng && w.len() == ng && slack.len() == ng && mark.len() == ng {
                // The last iteration's buffers differ from the fill values on its boxes only.
                for b in &written {
                    for i in b.i0..b.i1 {
                        let r = i * nxg + b.j0..i * nxg + b.j1;
                        e[r.clone()].fill(f64::NAN);
                        w[r.clone()].fill(0.0);
                        slack[r.clone()].fill(f64::INFINITY);
                        mark[r].fill(false);
                    }
                }
            } else {
                let fill = |v: &mut Vec<f64>, x: f64| {
                    v.clear();
                    v.resize(ng, x);
                };
                fill(&mut e, f64::NAN);
                fill(&mut w, 0.0);
                fill(&mut slack, f64::INFINITY);
                mark.clear();
                mark.resize(ng, false);
            }
            written.clear();
            written.extend(comp.tangents.iter().map(|t| t.b));
            for t in &comp.tangents {
                let b = t.b;
                for i in b.i0..b.i1 {
                    mark[i * nxg + b.j0..i * nxg + b.j1].fill(true);
                }
            }
            for (idx, p) in comp.points.iter().enumerate() {
                if !mark[idx] || !p[2].is_finite() || !self.t[idx].is_finite() {
                    continue;
                }
                let (t, l) = if moved {
                    (fields[idx].0, fields[idx].3)
                } else {
                    (self.t[idx], self.low[idx])
                };
                let ei = p[2] - t;
                e[idx] = ei;
                let q = ei / self.s.delta;
                w[idx] = a * self.weight(ei) / (self.s.delta * (1.0 + q * q).sqrt());
                if l.is_finite() && l > -1e8 {
                    slack[idx] = p[2] - l;
                }
            }
            // Normal equations by patch pairs over their box intersections: runs of tangents
            // with one box (a shot's parameters) visit each intersection once, every sum still
            // taken over the same nodes in the same order (the same bits as pair by pair).
            let mut h = DMatrix::<f64>::zeros(n, n);
            let mut gv = DVector::<f64>::zeros(n);
            let mut runs: Vec<(usize, usize)> = Vec::new();
            for p in 0..n {
                match runs.last_mut() {
                    Some(r) if comp.tangents[r.0].b == comp.tangents[p].b => r.1 = p + 1,
                    _ => runs.push((p, p + 1)),
                }
            }
            let mut sums: Vec<f64> = Vec::new();
            for (ra, &(a0, a1)) in runs.iter().enumerate() {
                let ba = comp.tangents[a0].b;
                let wa = ba.j1 - ba.j0;
                for i in ba.i0..ba.i1 {
                    for j in ba.j0..ba.j1 {
                        let idx = i * nxg + j;
                        if w[idx] > 0.0 {
                            let we = w[idx] * e[idx];
                            let q = (i - ba.i0) * wa + (j - ba.j0);
                            for pa in a0..a1 {
                                gv[pa] += we * jr[pa][q];
                            }
                        }
                    }
                }
                for &(b0, b1) in &runs[ra..] {
                    let bb = comp.tangents[b0].b;
                    let bi = ba.intersect(&bb);
                    if bi.is_empty() {
                        continue;
                    }
                    let wb = bb.j1 - bb.j0;
                    let lb = b1 - b0;
                    sums.clear();
                    sums.resize((a1 - a0) * lb, 0.0);
                    for i in bi.i0..bi.i1 {
                        for j in bi.j0..bi.j1 {
                            let wi = w[i * nxg + j];
                            if wi > 0.0 {
                                let (qa, qb) = (
                                    (i - ba.i0) * wa + (j - ba.j0),
                                    (i - bb.i0) * wb + (j - bb.j0),
                                );
                                for pa in a0..a1 {
                                    let x = wi * jr[pa][qa];
                                    for pb in pa.max(b0)..b1 {
                                        sums[(pa - a0) * lb + pb - b0] += x * jr[pb][qb];
                                    }
                                }
                            }
                        }
                    }
                    for pa in a0..a1 {
                        for pb in pa.max(b0)..b1 {
                            let sum = sums[(pa - a0) * lb + pb - b0];
                            h[(pa, pb)] = sum;
                            h[(pb, pa)] = sum;
                        }
                    }
                }
            }
            self.times.normal_equations += t_ne.elapsed().as_secs_f64();
            let tr_scale = (0..n).map(|k| h[(k, k)]).fold(0.0, f64::max).max(1e-300);
            for k in 0..n {
                h[(k, k)] += 1e-9 * tr_scale;
            }
            let grad_small = gv.amax() <= 1e-12 * (1.0 + cost);
            if grad_small {
                return Ok((shots, cost, true));
            }
            let th = self.theta(&shots);
            // Floor rows: nodes within the shots' reach whose slack is small.
            let mut floor_nodes: Vec<usize> = Vec::new();
            if self.has_floor {
                for (idx, m) in mark.iter().enumerate() {
                    if *m && slack[idx].is_finite() {
                        floor_nodes.push(idx);
                    }
                }
            }
            // Their rows' Jacobian entries, once for every step of this iteration.
            let frows = FloorRows::new(&self.g, &comp, jg, &floor_nodes);
            // Accept or shrink the trust region. A trial that crosses the floor where the
            // linearised rows said it would not (the cut deepens faster than linearly as a shot
            // moves closer) tightens those nodes' rows by the gap it showed and is re-solved in
            // the same region (a second-order correction), up to FLOOR_CORRECTIONS times before
            // the region shrinks.
            let mut tight: Vec<f64> = Vec::new();
            let mut corrections = 0;
            let mut accepted = false;
            let mut inner = 0;
            while !accepted {
                inner += 1;
                if tr < self.s.xtol || inner > 30 {
                    return Ok((shots, cost, true));
                }
                let t_qp = Instant::now();
                let step = self.step_qp(&h, &gv, &th, tr, &frows, &floor_nodes, &slack, &tight);
                self.times.qp += t_qp.elapsed().as_secs_f64();
                let step = step?;
                let Some(dth) = step else {
                    tr *= 0.25;
                    continue;
                };
                let pred = -(gv.dot(&dth) + 0.5 * dth.dot(&(&h * &dth)));
                // Converged when the model itself promises less than a tenth of the ftol test
                // (the trust region would otherwise shrink step by step to xtol).
                if pred.is_nan() || pred <= 0.0 || pred < 0.1 * self.s.ftol * cost {
                    return Ok((shots, cost, true));
                }
                let thn: Vec<f64> = th.iter().zip(dth.iter()).map(|(a, b)| a + b).collect();
                let cand = self.shots_at(&shots, &thn);
                // Trials carry tangents unless this is the last iteration: an accepted trial is
                // linearised next without composing it again.
                let last = done >= iters || self.nit >= self.s.max_iter;
                // A trial the floor guard refuses is infeasible: its composition matters only
                // to the floor-row correction below, which needs a floor row the trial crosses
                // (its own composition, not the guard's lower bound). When no row can be
                // crossed the trial is refused as below, without composing it (pure speed:
                // the same steps, the same plan).
                if self.guard_refuses(&cand) {
                    let crossed = if !moved && corrections < FLOOR_CORRECTIONS {
                        self.rows_crossed(&cand, &floor_nodes)
                    } else {
                        Some(false)
                    };
                    if crossed == Some(false) {
                        tr *= 0.25;
                        continue;
                    }
                }
                let cc = self.compose(
                    &cand,
                    if last { Params::None } else { self.params() },
                    false,
                )?;
                let ev = self.evaluate(&cc);
                let ratio = (cost - ev.cost) / pred;
                if ev.feasible && ev.cost < cost && ratio > 1e-4 {
                    let rel = (cost - ev.cost) / cost.max(1e-300);
                    let decrease = cost - ev.cost;
                    shots = cand;
                    cost = ev.cost;
                    accepted = true;
                    if let Some(g) = goal {
                        let left = iters.saturating_sub(done) as f64;
                        if cost - decrease * left >= g {
                            self.recycle(cc);
                            self.recycle(comp);
                            self.scratch = (e, w, slack, mark, written);
                            return Ok((shots, cost, false));
                        }
                    }
                    let stepn = dth.amax();
                    if ratio > 0.75 && stepn > 0.5 * tr {
                        tr *= 2.0;
                    } else if ratio < 0.25 {
                        tr *= 0.5;
                    }
                    if rel < self.s.ftol || stepn < self.s.xtol {
                        return Ok((shots, cost, true));
                    }
                    if !last {
                        next = Some(cc);
                    } else {
                        self.recycle(cc);
                    }
                } else if !ev.feasible
                    && !moved
                    && !cc.moved_sideways
                    && corrections < FLOOR_CORRECTIONS
                    && self.floor_gaps(&comp, jg, &cc, &floor_nodes, &slack, &dth, &mut tight)
                {
                    corrections += 1;
                    self.recycle(cc);
                } else {
                    tr *= 0.25;
                    self.recycle(cc);
                }
            }
            self.recycle(comp);
            self.scratch = (e, w, slack, mark, written);
        }
        Ok((shots, cost, false))
    }

    /// After a trial step `d` that crossed the floor (vertical shots: the points stay on their
    /// columns): at every floor node the trial took below L, the gap between the linearised
    /// slack and the composed one is added to `tight` (the node's row then asks for that much
    /// more slack). False when no node showed a gap, or a crossed node has no row (nothing to
    /// correct: the caller shrinks the region).
    #[allow(clippy::too_many_arguments)]
    fn floor_gaps(
        &self,
        comp: &Composition,
        jg: &[Vec<f64>],
        trial: &Composition,
        floor_nodes: &[usize],
        slack: &[f64],
        d: &DVector<f64>,
        tight: &mut Vec<f64>,
    ) -> bool {
        let g = self.g;
        let mut any = false;
        for &idx in floor_nodes {
            let actual = trial.points[idx][2] - self.low[idx];
            if actual.is_nan() || actual >= -1e-12 {
                continue;
            }
            let (i, j) = (idx / g.nx, idx % g.nx);
            let mut lin = slack[idx];
            let mut support = false;
            for (p, t) in comp.tangents.iter().enumerate() {
                if t.b.contains(i, j) {
                    let v = jg[p][(i - t.b.i0) * (t.b.j1 - t.b.j0) + (j - t.b.j0)];
                    support |= v != 0.0;
                    lin += v * d[p];
                }
            }
            if !support {
                // A node the linearisation does not see (a shot's reach moved onto it): no row
                // can hold it; only a smaller region can.
                return false;
            }
            let gap = lin - actual;
            if gap > 0.0 {
                if tight.is_empty() {
                    tight.resize(g.len(), 0.0);
                }
                tight[idx] += gap;
                any = true;
            }
        }
        any
    }

    /// The step: min 1/2 d^T H d + g^T d within the trust box, the field, the tilt polygon and
    /// the linearised floor rows. None when the QP fails (the caller shrinks the region).
    #[allow(clippy::too_many_arguments)]
    fn step_qp(
        &mut self,
        h: &DMatrix<f64>,
        gv: &DVector<f64>,
        th: &[f64],
        tr: f64,
        frows: &FloorRows,
        floor_nodes: &[usize],
        slack: &[f64],
        tight: &[f64],
    ) -> Result<Option<DVector<f64>>> {
        let n = th.len();
        let per = self.params().per_shot();
        // Rows a d <= b as sparse (col, val) lists.
        let mut rows: Vec<(Vec<(usize, f64)>, f64)> = Vec::new();
        for k in 0..n {
            let q = k % per;
            let (lo, hi, rad) = match q {
                0 => (self.bounds[0] - th[k], self.bounds[1] - th[k], tr),
                1 => (self.bounds[2] - th[k], self.bounds[3] - th[k], tr),
                _ => (f64::NEG_INFINITY, f64::INFINITY, 2.0 * tr),
            };
            rows.push((vec![(k, 1.0)], hi.min(rad).max(0.0)));
            rows.push((vec![(k, -1.0)], (-lo).min(rad).max(0.0)));
        }
        if self.tilt {
            let nshots = n / per;
            let off = self.tan_max * (std::f64::consts::PI / 16.0).cos();
            for s in 0..nshots {
                let (tx, ty) = (th[s * per + 2], th[s * per + 3]);
                for k in 0..16 {
                    let phi = 2.0 * std::f64::consts::PI * k as f64 / 16.0;
                    let (c, sn) = (phi.cos(), phi.sin());
                    let b = off - (c * tx + sn * ty);
                    rows.push((vec![(s * per + 2, c), (s * per + 3, sn)], b.max(0.0)));
                }
            }
        }
        let nbase = rows.len();
        // Floor row of the floor node at position q of `floor_nodes`: -J_g d <= slack.
        let floor_b = |idx: usize| -> f64 {
            // A tightened row may ask the linear slack to rise (b < 0): the region then has no
            // step that the correction trusts, the QP fails and the caller shrinks the region.
            match tight.get(idx).copied() {
                Some(t) if t > 0.0 => slack[idx].max(0.0) - t,
                _ => slack[idx].max(0.0),
            }
        };
        let band = 0.02;
        let mut active: Vec<usize> = (0..floor_nodes.len())
            .filter(|&q| {
                let i = floor_nodes[q];
                slack[i] < band || tight.get(i).is_some_and(|t| *t > 0.0)
            })
            .collect();
        let mut in_set = vec![false; floor_nodes.len()];
        for &q in &active {
            in_set[q] = true;
        }
        for _round in 0..4 {
            let mut all = rows[..nbase].to_vec();
            for &q in &active {
                let r = frows.row(q);
                if !r.is_empty() {
                    all.push((r.to_vec(), floor_b(floor_nodes[q])));
                }
            }
            let d = self.solve_qp(h, gv, &all)?;
            let Some(d) = d else { return Ok(None) };
            // Check every floor node's linearisation; add the violated ones.
            let mut added = false;
            for (q, &i) in floor_nodes.iter().enumerate() {
                if in_set[q] {
                    continue;
                }
                let (r, b) = (frows.row(q), floor_b(i));
                let lhs: f64 = r.iter().map(|(p, v)| v * d[*p]).sum();
                if lhs > b {
                    in_set[q] = true;
                    active.push(q);
                    added = true;
                }
            }
            if !added {
                return Ok(Some(d));
            }
        }
        Ok(None)
    }

    fn solve_qp(
        &mut self,
        h: &DMatrix<f64>,
        gv: &DVector<f64>,
        rows: &[(Vec<(usize, f64)>, f64)],
    ) -> Result<Option<DVector<f64>>> {
        let n = h.nrows();
        // Unconstrained minimiser first.
        if let Some(ch) = h.clone().cholesky() {
            let d = ch.solve(&(-gv));
            let ok = rows
                .iter()
                .all(|(r, b)| r.iter().map(|(p, v)| v * d[*p]).sum::<f64>() <= *b);
            if ok {
                return Ok(Some(d));
            }
        }
        self.qp += 1;
        // Clarabel: P upper triangle, A rows with slack in the nonnegative cone.
        let mut colptr = vec![0usize];
        let mut rowval = Vec::new();
        let mut nzval = Vec::new();
        for j in 0..n {
            for i in 0..=j {
                if h[(i, j)] != 0.0 {
                    rowval.push(i);
                    nzval.push(h[(i, j)]);
                }
            }
            colptr.push(rowval.len());
        }
        let p = CscMatrix::new(n, n, colptr, rowval, nzval);
        let m = rows.len();
        let mut cols: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
        for (ri, (r, _)) in rows.iter().enumerate() {
            for (c, v) in r {
                cols[*c].push((ri, *v));
            }
        }
        let mut colptr = vec![0usize];
        let mut rowval = Vec::new();
        let mut nzval = Vec::new();
        for c in cols.iter_mut() {
            c.sort_by_key(|x| x.0);
            for (ri, v) in c.iter() {
                rowval.push(*ri);
                nzval.push(*v);
            }
            colptr.push(rowval.len());
        }
        let a = CscMatrix::new(m, n, colptr, rowval, nzval);
        let b: Vec<f64> = rows.iter().map(|r| r.1).collect();
        let q: Vec<f64> = gv.iter().copied().collect();
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .max_iter(200)
            .build()
            .map_err(|e| CoreError::Numerical(format!("Clarabel settings: {e:?}")))?;
        let cones = [NonnegativeConeT(m)];
        let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings)
            .map_err(|e| CoreError::Numerical(format!("Clarabel setup: {e:?}")))?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {}
            _ => return Ok(None),
        }
        let mut d = DVector::from_vec(solver.solution.x.clone());
        // Clarabel's interior point may sit a hair outside a row: scale the step back into all.
        let mut t: f64 = 1.0;
        for (r, bb) in rows {
            let lhs: f64 = r.iter().map(|(p, v)| v * d[*p]).sum();
            if *bb < 0.0 && lhs > *bb + 1e-9 * bb.abs() {
                // A tightened floor row (b < 0) that scaling cannot restore.
                return Ok(None);
            }
            if lhs > *bb && lhs > 0.0 {
                t = t.min((*bb / lhs).max(0.0));
            }
        }
        d *= t;
        Ok(Some(d))
    }

    /// Increase of C when a vertical shot without slope term is taken out of a composition whose
    /// final heights are `zf` (its flat depth added back on its reach).
    fn removal_increase(&self, zf: &[f64], shot: &Shot) -> f64 {
        let g = &self.g;
        let r = self.reach[shot.model];
        let m = self.models[shot.model];
        let (cx, cy) = (shot.axis_point[0], shot.axis_point[1]);
        let j0 = (((cx - r - g.x0) / g.dx).floor().max(0.0)) as usize;
        let j1 = ((((cx + r - g.x0) / g.dx).ceil() + 1.0).max(0.0) as usize).min(g.nx);
        let i0 = (((cy - r - g.y0) / g.dy).floor().max(0.0)) as usize;
        let i1 = ((((cy + r - g.y0) / g.dy).ceil() + 1.0).max(0.0) as usize).min(g.ny);
        let mut inc = 0.0;
        for i in i0..i1 {
            for j in j0..j1 {
                let idx = i * g.nx + j;
                let s = ((g.x(j) - cx).powi(2) + (g.y(i) - cy).powi(2)).sqrt();
                if s >= r || !zf[idx].is_finite() || !self.t[idx].is_finite() {
                    continue;
                }
                let e0 = zf[idx] - self.t[idx];
                let e1 = e0 + m.flat_depth(s);
                inc += self.weight(e1) * rho(e1, self.s.delta)
                    - self.weight(e0) * rho(e0, self.s.delta);
            }
        }
        inc * g.dx * g.dy
    }

    /// Drops shots that do not pay; returns (shots, cost, removed).
    fn prune(
        &mut self,
        mut shots: Vec<Shot>,
        mut cost: f64,
        min_gain: f64,
    ) -> Result<(Vec<Shot>, f64, usize)> {
        let mut removed = 0;
        let mut k = 0;
        // Screen: with vertical shots and no slope term, taking shot k out raises the final
        // surface by exactly its flat depth on its reach, so the cost change is local; a shot
        // that clearly pays by that estimate is kept without recomposing (others get the exact
        // test, as does every shot of a tilted or sloped composition).
        let mut fin: Option<Vec<f64>> = None;
        while k < shots.len() {
            let exact_local =
                shots.iter().all(|s| s.is_vertical()) && self.models.iter().all(|m| !m.has_slope());
            if exact_local {
                if fin.is_none() {
                    let c = self.compose(&shots, Params::None, false)?;
                    fin = Some(c.points.iter().map(|p| p[2]).collect());
                    self.recycle(c);
                }
                if let Some(zf) = &fin {
                    if self.removal_increase(zf, &shots[k]) > 2.0 * min_gain {
                        k += 1;
                        continue;
                    }
                }
            }
            let mut trial = shots.clone();
            trial.remove(k);
            if self.guard_refuses(&trial) {
                // Infeasible without its composition: the shot stays.
                k += 1;
                continue;
            }
            let c = self.compose(&trial, Params::None, false)?;
            let ev = self.evaluate(&c);
            if ev.feasible && ev.cost <= cost + min_gain {
                shots = trial;
                cost = ev.cost;
                removed += 1;
                fin = Some(c.points.iter().map(|p| p[2]).collect());
            } else {
                k += 1;
            }
            self.recycle(c);
        }
        Ok((shots, cost, removed))
    }
}

/// One re-seating trial: shot `k` taken out, the best insertion on what is left put in its place
/// (last), refined; its shots and cost when that lowers `cost` by more than `min_gain`.
fn reseat_trial<M: SurfaceDepth>(
    cx: &mut Ctx<'_, M>,
    shots: &[Shot],
    k: usize,
    cost: f64,
    min_gain: f64,
    iters: usize,
) -> Result<Option<(Vec<Shot>, f64)>> {
    let mut trial = shots.to_vec();
    trial.remove(k);
    let comp = cx.compose(&trial, Params::None, false)?;
    let hm = height_map(&cx.g, &comp);
    let Some((_, shot)) = cx.best_insertion(&hm) else {
        return Ok(None);
    };
    trial.push(shot);
    let comp = cx.compose(&trial, Params::None, false)?;
    let ev = cx.evaluate(&comp);
    if !ev.feasible {
        return Ok(None);
    }
    let (s2, c2, _) = cx.refine_trial(trial, iters, ev.cost, cost - min_gain)?;
    Ok((c2 < cost - min_gain).then_some((s2, c2)))
}

/// Plans a resection. See the module docs for the problem and the method.
pub fn plan<M: SurfaceDepth>(problem: &Problem<'_, M>, settings: &Settings) -> Result<PlanOutcome> {
    let t0 = Instant::now();
    settings.validate()?;
    let g = problem.grid;
    let nn = g.len();
    for (name, v) in [
        ("surface", Some(problem.surface)),
        ("target", Some(problem.target)),
        ("floor", problem.floor),
    ] {
        if let Some(v) = v {
            if v.len() != nn {
                return Err(CoreError::arg(
                    name,
                    format!(
                        "expected {nn} values ({} x {}), got {}",
                        g.ny,
                        g.nx,
                        v.len()
                    ),
                ));
            }
        }
    }
    if problem.models.is_empty() {
        return Err(CoreError::arg("models", "needs at least one depth model"));
    }
    let z = problem.surface;
    if !z.iter().any(|v| v.is_finite()) {
        return Err(CoreError::arg("surface", "has no known height (all NaN)"));
    }
    let margin = settings.floor_margin;
    let a = g.dx * g.dy;
    let mut t = vec![f64::NAN; nn];
    let mut low = vec![f64::NEG_INFINITY; nn];
    let mut unreachable = 0.0;
    let mut has_floor = false;
    for i in 0..nn {
        if !z[i].is_finite() {
            continue;
        }
        let zt = problem.target[i];
        let want = if zt.is_finite() { zt.min(z[i]) } else { z[i] };
        let fl = problem.floor.map(|f| f[i]).unwrap_or(f64::NAN);
        if fl.is_finite() {
            has_floor = true;
            let l = (fl + margin).min(z[i]);
            low[i] = l;
            if want < l {
                unreachable += (l - want) * a;
            }
            t[i] = want.max(l);
        } else {
            t[i] = want;
        }
    }
    let reach: Vec<f64> = problem.models.iter().map(|m| m.reach()).collect();
    let zref = z
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    // Crop to the nodes with more than 2 delta to remove (a scan's noise over a target equal to
    // the surface does not count; their bounding box holds the axis points),
    // widened by what a shot there can reach: nothing outside the crop ever moves.
    let (mut ri0, mut ri1, mut rj0, mut rj1) = (usize::MAX, 0usize, usize::MAX, 0usize);
    for i in 0..g.ny {
        for j in 0..g.nx {
            let k = i * g.nx + j;
            if z[k].is_finite() && z[k] - t[k] > 2.0 * settings.delta {
                ri0 = ri0.min(i);
                ri1 = ri1.max(i + 1);
                rj0 = rj0.min(j);
                rj1 = rj1.max(j + 1);
            }
        }
    }
    if ri0 == usize::MAX {
        (ri0, ri1, rj0, rj1) = (0, g.ny, 0, g.nx);
    }
    let bounds = [g.x(rj0), g.x(rj1 - 1), g.y(ri0), g.y(ri1 - 1)];
    let zmin = z
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(f64::INFINITY, f64::min);
    let rmax = reach.iter().copied().fold(0.0, f64::max);
    let tan_max = settings.max_tilt_deg.to_radians().tan();
    let dmax: f64 = problem
        .models
        .iter()
        .map(|m| m.flat_depth(0.0).max(0.0))
        .fold(0.0, f64::max);
    let mut depth_max: f64 = 0.0;
    for k in 0..nn {
        if z[k].is_finite() && t[k] < z[k] {
            depth_max = depth_max.max(z[k] - t[k]);
        }
    }
    // R / cos(tilt), plus how far a tilted axis and its cut wander sideways over the depths.
    let extra =
        rmax * (1.0 + tan_max * tan_max).sqrt() + (zref - zmin + 2.0 * depth_max + dmax) * tan_max;
    let pad_i = (extra / g.dy).ceil() as usize + 2;
    let pad_j = (extra / g.dx).ceil() as usize + 2;
    let crop = super::predict::IBox {
        i0: ri0.saturating_sub(pad_i),
        i1: (ri1 + pad_i).min(g.ny),
        j0: rj0.saturating_sub(pad_j),
        j1: (rj1 + pad_j).min(g.nx),
    };
    let gc = Grid::new(
        g.x(crop.j0),
        g.y(crop.i0),
        g.dx,
        g.dy,
        (crop.j1 - crop.j0).max(2),
        (crop.i1 - crop.i0).max(2),
    )?;
    let sub = |f: &[f64]| -> Vec<f64> {
        let mut o = Vec::with_capacity(gc.len());
        for i in crop.i0..crop.i0 + gc.ny {
            for j in crop.j0..crop.j0 + gc.nx {
                o.push(f[i * g.nx + j]);
            }
        }
        o
    };
    let zc = sub(z);
    let t = sub(&t);
    let low = sub(&low);
    let (g_full, g) = (g, gc);
    let z: &[f64] = &zc;
    let mut cx = Ctx {
        g,
        z,
        t,
        lowf: low
            .iter()
            .map(|v| if v.is_finite() { *v } else { -1e9 })
            .collect(),
        low,
        has_floor,
        models: problem.models.clone(),
        reach,
        s: settings.clone(),
        bounds,
        zref,
        tilt: settings.max_tilt_deg > 0.0,
        tan_max: settings.max_tilt_deg.to_radians().tan(),
        nfev: 0,
        nit: 0,
        qp: 0,
        times: PhaseTimes::default(),
        guard: has_floor
            && settings.max_tilt_deg == 0.0
            && problem.models.iter().any(|m| m.has_slope()),
        guard_slack: f64::INFINITY,
        guard_z: Vec::new(),
        floor_nodes: Vec::new(),
        floor_box: [0; 4],
        guard_shots: Vec::new(),
        scratch: Default::default(),
        base_terms: Vec::new(),
        passes: PassCache::new(),
        no_step: None,
        profiles: Vec::new(),
    };
    cx.base_terms = (0..cx.g.len())
        .map(|idx| {
            let e = cx.z[idx] - cx.t[idx];
            if e.is_finite() {
                cx.weight(e) * rho(e, cx.s.delta)
            } else {
                0.0
            }
        })
        .collect();
    {
        let (mut b, mut nodes) = ([usize::MAX, 0, usize::MAX, 0], Vec::new());
        for i in 0..cx.g.ny {
            for j in 0..cx.g.nx {
                let idx = i * cx.g.nx + j;
                if cx.low[idx].is_finite() {
                    nodes.push(idx);
                    b = [b[0].min(i), b[1].max(i + 1), b[2].min(j), b[3].max(j + 1)];
                }
            }
        }
        if nodes.is_empty() {
            b = [0; 4];
        }
        cx.floor_nodes = nodes;
        cx.floor_box = b;
    }
    let empty = cx.compose(&[], Params::None, false)?;
    let cost_empty = cx.evaluate(&empty).cost;
    let min_gain = settings.min_gain.unwrap_or(1e-3 * cost_empty).max(1e-15);
    let mut shots: Vec<Shot> = Vec::new();
    let mut cost = cost_empty;
    let mut insertions = 0;
    let mut removals = 0;
    let mut cur: Vec<f64> = z.to_vec();
    let mut status;
    let mut last_converged = true;
    let mut reseats = 0;
    let mut lookaheads = 0;
    // A look-ahead shot that the next removal pass drops again ends the look-ahead (no cycle).
    let (mut looked, mut look_blocked) = (false, false);
    // The cost after the last removal pass that took shots out. When the next such pass ends
    // less than min_gain below it, the insertions in between did not pay once refined (each is
    // accepted on any decrease, a removal takes out what gains less than min_gain): the greedy
    // insertion would insert and remove the same shots again and again (seen on a closed-loop
    // replan: 221 insertions, 219 removals, to the iteration limit), so it stops there.
    let mut pruned_at: Option<f64> = None;
    let mut cycling = false;
    let no_progress = |pruned_at: &mut Option<f64>, cost: f64| -> bool {
        let stalled = pruned_at.is_some_and(|c| cost > c - min_gain);
        *pruned_at = Some(cost);
        stalled
    };
    loop {
        let best = if cycling {
            None
        } else {
            cx.best_insertion(&cur)
        };
        let pays = best.map(|(gain, _)| gain > min_gain).unwrap_or(false);
        if !pays {
            // Polish: a full refinement, then drop what does not pay.
            let (s2, c2, conv) = cx.refine(shots, settings.max_iter, cost)?;
            let (s3, c3, rem) = cx.prune(s2, c2, min_gain)?;
            removals += rem;
            shots = s3;
            cost = c3;
            last_converged = conv;
            if rem > 0 && looked {
                look_blocked = true;
            }
            looked = false;
            if rem > 0 && no_progress(&mut pruned_at, cost) {
                cycling = true;
            }
            if rem > 0 && !cycling && cx.nit < settings.max_iter {
                let comp = cx.compose(&shots, Params::None, false)?;
                cur = height_map(&g, &comp);
                cx.recycle(comp);
                continue;
            }
            // Look-ahead: a shot that does not pay on the current surface may pay once the
            // plan is refined around it.
            if settings.lookahead > 0
                && !look_blocked
                && !cycling
                && cx.nit < settings.max_iter
                && shots.len() < settings.max_shots
            {
                let comp = cx.compose(&shots, Params::None, false)?;
                cur = height_map(&g, &comp);
                let mut cands: Vec<(f64, Shot)> =
                    cx.best_insertions(&cur).into_iter().flatten().collect();
                cands.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.model.cmp(&y.1.model)));
                let mut kept = false;
                for (_, shot) in cands.into_iter().take(settings.lookahead) {
                    if cx.nit >= settings.max_iter {
                        break;
                    }
                    let mut trial = shots.clone();
                    trial.push(shot);
                    let comp = cx.compose(&trial, Params::None, false)?;
                    let ev = cx.evaluate(&comp);
                    if !ev.feasible {
                        continue;
                    }
                    let (s2, c2, _) =
                        cx.refine_trial(trial, settings.refine_iter * 2, ev.cost, cost - min_gain)?;
                    if c2 < cost - min_gain {
                        shots = s2;
                        cost = c2;
                        kept = true;
                        break;
                    }
                }
                if kept {
                    lookaheads += 1;
                    looked = true;
                    let comp = cx.compose(&shots, Params::None, false)?;
                    cur = height_map(&g, &comp);
                    cx.recycle(comp);
                    continue;
                }
            }
            status = if cx.nit >= settings.max_iter && !conv {
                Status::MaxIterations
            } else if shots.is_empty() {
                Status::NothingToRemove
            } else {
                Status::Converged
            };
            break;
        }
        if shots.len() >= settings.max_shots {
            let (s2, _, _) = cx.refine(shots, settings.refine_iter, cost)?;
            shots = s2;
            status = Status::MaxShots;
            break;
        }
        if cx.nit >= settings.max_iter {
            status = Status::MaxIterations;
            break;
        }
        let (_, shot) = best.ok_or_else(|| CoreError::Numerical("no candidate".into()))?;
        let mut trial = shots.clone();
        trial.push(shot);
        // (A trial the floor guard refuses is infeasible: no composition needed.)
        let ev = if cx.guard_refuses(&trial) {
            Eval {
                cost: f64::INFINITY,
                feasible: false,
                min_slack: cx.guard_slack,
            }
        } else {
            let comp = cx.compose(&trial, Params::None, false)?;
            let ev = cx.evaluate(&comp);
            cx.recycle(comp);
            ev
        };
        if !ev.feasible || ev.cost >= cost {
            // The flat-surface score was optimistic (slope, overlap with a tilted cut): stop
            // inserting and polish.
            let (s2, _, conv) = cx.refine(shots, settings.max_iter, cost)?;
            shots = s2;
            last_converged = conv;
            status = if shots.is_empty() {
                Status::NothingToRemove
            } else if conv {
                Status::Converged
            } else {
                Status::MaxIterations
            };
            break;
        }
        insertions += 1;
        looked = false;
        let (s2, c2, _) = cx.refine(trial, settings.refine_iter, ev.cost)?;
        // Removal is a pass over all shots: every few insertions (and at the end).
        let (s3, c3, rem) = if insertions % PRUNE_EVERY == 0 {
            cx.prune(s2, c2, min_gain)?
        } else {
            (s2, c2, 0)
        };
        removals += rem;
        shots = s3;
        cost = c3;
        if rem > 0 && no_progress(&mut pruned_at, cost) {
            cycling = true;
        }
        let comp = cx.compose(&shots, Params::None, false)?;
        cur = height_map(&g, &comp);
        cx.recycle(comp);
        if rem > 0 && insertions > 4 * settings.max_shots {
            status = Status::MaxIterations;
            break;
        }
    }
    // Re-seating: take each shot out, put the best insertion in its place, refine; keep what
    // lowers the cost by more than min_gain (escapes the greedy order's local minima).
    if status == Status::Converged {
        let mut pass = 0;
        let mut improved = true;
        while improved && pass < settings.reseat_passes && cx.nit < settings.max_iter {
            improved = false;
            pass += 1;
            let mut k = 0;
            while k < shots.len() && cx.nit < settings.max_iter {
                let trial =
                    reseat_trial(&mut cx, &shots, k, cost, min_gain, settings.refine_iter * 2)?;
                if let Some((s2, c2)) = trial {
                    shots = s2;
                    cost = c2;
                    improved = true;
                    reseats += 1;
                    continue;
                }
                k += 1;
            }
        }
        if reseats > 0 {
            let (s2, c2, conv) = cx.refine(shots, settings.max_iter, cost)?;
            let (s3, _, rem) = cx.prune(s2, c2, min_gain)?;
            removals += rem;
            shots = s3;
            last_converged = conv;
            if !conv && cx.nit >= settings.max_iter {
                status = Status::MaxIterations;
            }
        }
    }
    let _ = last_converged;
    // Report: hits, predicted map, slack.
    let comp = cx.compose(&shots, Params::None, true)?;
    let ev = cx.evaluate(&comp);
    if !ev.feasible {
        return Err(CoreError::Numerical(format!(
            "internal error: the plan crosses the floor plus margin by {:.3e} mm",
            -ev.min_slack
        )));
    }
    let pc = height_map(&g, &comp);
    let mut predicted = problem.surface.to_vec();
    for i in 0..g.ny {
        for j in 0..g.nx {
            predicted[(crop.i0 + i) * g_full.nx + crop.j0 + j] = pc[i * g.nx + j];
        }
    }
    let planned: Vec<PlannedShot> = shots
        .iter()
        .zip(&comp.hits)
        .map(|(s, h)| PlannedShot {
            shot: *s,
            center: h.unwrap_or(s.axis_point),
        })
        .collect();
    let message = match status {
        Status::Converged => format!(
            "converged: {} shot(s); no further shot lowers the cost by more than {min_gain:.3e} mm^3{}",
            planned.len(),
            if cycling {
                " (the shots inserted since a removal pass were taken out again: insertion stopped)"
            } else {
                ""
            }
        ),
        Status::NothingToRemove => {
            "nothing can be removed within the constraints: the empty plan".to_string()
        }
        Status::MaxShots => format!(
            "stopped at max_shots = {}: another shot would still pay",
            settings.max_shots
        ),
        Status::MaxIterations => format!(
            "stopped at max_iter = {} Gauss-Newton iterations",
            settings.max_iter
        ),
    };
    Ok(PlanOutcome {
        shots: planned,
        predicted,
        success: status.success(),
        status,
        message,
        nit: cx.nit,
        nfev: cx.nfev,
        insertions,
        removals,
        reseats,
        lookaheads,
        qp_solves: cx.qp,
        cost: ev.cost,
        cost_empty,
        min_constraint_slack: ev.min_slack,
        unreachable_mm3: unreachable,
        min_gain,
        time_s: t0.elapsed().as_secs_f64(),
        phase_s: cx.times,
    })
}
