//! The damped Gauss-Newton QP on the step, and the projection onto the feasible set.
//!
//! In reduced coordinates w (the equality constraints are eliminated by a null-space basis)
//! the step solves
//!
//! ```text
//! min_w 1/2 w^T H w + g^T w    s.t.  A w <= b        (H = R^T J^T J R + lambda I, g = R^T J^T r)
//! ```
//!
//! with b >= 0 (the current iterate is feasible). When the unconstrained minimiser satisfies
//! every row no QP is solved. Otherwise Clarabel solves it; the active set it identifies is then
//! polished by a dense KKT solve, accepted only when it is primal feasible with non-negative
//! multipliers (then it is the exact QP solution, as the QP is strictly convex). Clarabel is built
//! once per run and updated in place (`update_P`, `update_q`, `update_A`, `update_b`).

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus,
    SupportedConeT::{NonnegativeConeT, ZeroConeT},
};
use nalgebra::{DMatrix, DVector};

/// Relative slack below which a row counts as active for the polish.
const ACTIVE_TOL: f64 = 1e-7;

fn settings() -> Option<DefaultSettings<f64>> {
    DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        .input_sparse_dropzeros(false)
        .max_iter(200)
        .build()
        .ok()
}

/// Upper triangle of a dense symmetric n x n matrix in CSC form (every entry kept, so that
/// `update_P` can overwrite the values).
fn csc_upper(h: &DMatrix<f64>) -> CscMatrix<f64> {
    let n = h.nrows();
    let mut colptr = Vec::with_capacity(n + 1);
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    colptr.push(0);
    for j in 0..n {
        for i in 0..=j {
            rowval.push(i);
            nzval.push(h[(i, j)]);
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(n, n, colptr, rowval, nzval)
}

fn upper_values(h: &DMatrix<f64>) -> Vec<f64> {
    let n = h.nrows();
    let mut v = Vec::with_capacity(n * (n + 1) / 2);
    for j in 0..n {
        for i in 0..=j {
            v.push(h[(i, j)]);
        }
    }
    v
}

/// A dense m x n matrix in CSC form, every entry kept.
fn csc_dense(a: &DMatrix<f64>) -> CscMatrix<f64> {
    let (m, n) = a.shape();
    let mut colptr = Vec::with_capacity(n + 1);
    let mut rowval = Vec::with_capacity(m * n);
    let mut nzval = Vec::with_capacity(m * n);
    colptr.push(0);
    for j in 0..n {
        for i in 0..m {
            rowval.push(i);
            nzval.push(a[(i, j)]);
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(m, n, colptr, rowval, nzval)
}

fn dense_values(a: &DMatrix<f64>) -> Vec<f64> {
    let (m, n) = a.shape();
    let mut v = Vec::with_capacity(m * n);
    for j in 0..n {
        for i in 0..m {
            v.push(a[(i, j)]);
        }
    }
    v
}

/// How the step was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepKind {
    /// The unconstrained minimiser was feasible: no QP.
    Unconstrained,
    /// Clarabel's active set, polished by a dense KKT solve (exact).
    Polished,
    /// Clarabel's interior-point solution as returned (polish rejected).
    Clarabel,
}

/// A solved step QP.
#[derive(Debug, Clone)]
pub struct QpSolution {
    pub w: DVector<f64>,
    /// Rows of A active at the solution (empty for an unconstrained step).
    pub active: Vec<usize>,
    pub kind: StepKind,
}

/// Solves min 1/2 w^T H w + g^T w s.t. A_W w = b_W densely (KKT system, LU with pivoting).
/// Returns (w, multipliers of the rows of W) or None when the system is singular.
pub fn dense_kkt(
    h: &DMatrix<f64>,
    g: &DVector<f64>,
    a: &DMatrix<f64>,
    b: &DVector<f64>,
    rows: &[usize],
) -> Option<(DVector<f64>, DVector<f64>)> {
    let n = h.nrows();
    let k = rows.len();
    let mut kkt = DMatrix::zeros(n + k, n + k);
    kkt.view_mut((0, 0), (n, n)).copy_from(h);
    let mut rhs = DVector::zeros(n + k);
    for i in 0..n {
        rhs[i] = -g[i];
    }
    for (r, &i) in rows.iter().enumerate() {
        for j in 0..n {
            kkt[(n + r, j)] = a[(i, j)];
            kkt[(j, n + r)] = a[(i, j)];
        }
        rhs[n + r] = b[i];
    }
    let sol = kkt.lu().solve(&rhs)?;
    if sol.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some((sol.rows(0, n).into_owned(), sol.rows(n, k).into_owned()))
}

/// The step QP of one run: Clarabel built on first use, then updated in place.
pub struct StepQp {
    solver: Option<DefaultSolver<f64>>,
    dims: (usize, usize),
    /// QPs handed to Clarabel in this run.
    pub clarabel_calls: usize,
}

impl Default for StepQp {
    fn default() -> Self {
        Self::new()
    }
}

impl StepQp {
    pub fn new() -> Self {
        StepQp {
            solver: None,
            dims: (0, 0),
            clarabel_calls: 0,
        }
    }

    /// Solves the step QP. `Err` carries a message when Clarabel fails and no fallback exists.
    pub fn solve(
        &mut self,
        h: &DMatrix<f64>,
        g: &DVector<f64>,
        a: &DMatrix<f64>,
        b: &DVector<f64>,
    ) -> Result<QpSolution, String> {
        let n = h.nrows();
        let m = a.nrows();
        // Unconstrained minimiser first: an unconstrained step that stays feasible needs no QP.
        let chol = h
            .clone()
            .cholesky()
            .ok_or("damped Gauss-Newton matrix is not positive definite")?;
        let w0 = chol.solve(&(-g));
        if m == 0 || (a * &w0 - b).iter().all(|v| *v <= 0.0) {
            return Ok(QpSolution {
                w: w0,
                active: vec![],
                kind: StepKind::Unconstrained,
            });
        }
        let (wc, zc, sc) = self.clarabel(h, g, a, b)?;
        // Active set: rows whose slack is below their multiplier (strict complementarity) or tiny.
        let active: Vec<usize> = (0..m)
            .filter(|&i| sc[i] <= zc[i] || sc[i] <= ACTIVE_TOL * (1.0 + b[i].abs()))
            .collect();
        if active.len() <= n {
            if let Some((w, y)) = dense_kkt(h, g, a, b, &active) {
                let scale = 1.0 + g.amax();
                let feasible = (a * &w - b)
                    .iter()
                    .enumerate()
                    .all(|(i, v)| *v <= 1e-12 * (1.0 + b[i].abs()));
                let dual_ok = y.iter().all(|v| *v >= -1e-10 * scale);
                if feasible && dual_ok {
                    return Ok(QpSolution {
                        w,
                        active,
                        kind: StepKind::Polished,
                    });
                }
            }
        }
        Ok(QpSolution {
            w: wc,
            active,
            kind: StepKind::Clarabel,
        })
    }

    #[allow(clippy::type_complexity)]
    fn clarabel(
        &mut self,
        h: &DMatrix<f64>,
        g: &DVector<f64>,
        a: &DMatrix<f64>,
        b: &DVector<f64>,
    ) -> Result<(DVector<f64>, Vec<f64>, Vec<f64>), String> {
        self.clarabel_calls += 1;
        let dims = (h.nrows(), a.nrows());
        let q: Vec<f64> = g.iter().copied().collect();
        let bv: Vec<f64> = b.iter().copied().collect();
        let mut fresh = true;
        if let (Some(s), true) = (self.solver.as_mut(), self.dims == dims) {
            let ok = s.update_P(&upper_values(h)).is_ok()
                && s.update_q(&q).is_ok()
                && s.update_A(&dense_values(a)).is_ok()
                && s.update_b(&bv).is_ok();
            fresh = !ok;
        }
        if fresh {
            let st = settings().ok_or("invalid Clarabel settings")?;
            let solver = DefaultSolver::new(
                &csc_upper(h),
                &q,
                &csc_dense(a),
                &bv,
                &[NonnegativeConeT(dims.1)],
                st,
            )
            .map_err(|e| format!("Clarabel setup failed: {e}"))?;
            self.solver = Some(solver);
            self.dims = dims;
        }
        let s = self.solver.as_mut().ok_or("Clarabel solver missing")?;
        s.solve();
        let sol = &s.solution;
        match sol.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {}
            // The remaining statuses cannot hold for a strictly convex QP with the feasible point
            // w = 0; reaching them is a numerical failure the caller handles by more damping.
            SolverStatus::PrimalInfeasible
            | SolverStatus::AlmostPrimalInfeasible
            | SolverStatus::DualInfeasible
            | SolverStatus::AlmostDualInfeasible
            | SolverStatus::MaxIterations
            | SolverStatus::MaxTime
            | SolverStatus::NumericalError
            | SolverStatus::InsufficientProgress
            | SolverStatus::CallbackTerminated
            | SolverStatus::Unsolved => {
                return Err(format!(
                    "Clarabel step QP ended with status {:?}",
                    sol.status
                ));
            }
        }
        if sol.x.iter().any(|v| !v.is_finite()) {
            return Err("Clarabel step QP returned a non-finite step".into());
        }
        Ok((
            DVector::from_vec(sol.x.clone()),
            sol.z.clone(),
            sol.s.clone(),
        ))
    }
}

/// Outcome of the projection of a start onto the feasible set.
pub enum Projection {
    Feasible([f64; 6]),
    Infeasible(String),
}

/// Euclidean projection of `x0` onto {E X = e, G X <= h}: Clarabel on the 6-variable QP
/// min |X - x0|^2 (equalities as a zero cone), then the same active-set polish as the step.
pub fn project(
    x0: &[f64; 6],
    eq_a: &[[f64; 6]],
    eq_e: &[f64],
    g_rows: &[[f64; 6]],
    h: &[f64],
) -> Projection {
    let dot = |a: &[f64; 6], x: &[f64]| (0..6).map(|j| a[j] * x[j]).sum::<f64>();
    let feasible = |x: &[f64]| {
        eq_a.iter()
            .zip(eq_e)
            .all(|(a, e)| (dot(a, x) - e).abs() <= 1e-12 * (1.0 + e.abs()))
            && g_rows
                .iter()
                .zip(h)
                .all(|(g, hh)| dot(g, x) - hh <= 1e-13 * (1.0 + hh.abs()))
    };
    if feasible(x0) {
        return Projection::Feasible(*x0);
    }
    let k = eq_a.len();
    let m = g_rows.len();
    let mut a = DMatrix::zeros(k + m, 6);
    let mut b = DVector::zeros(k + m);
    for (r, (row, e)) in eq_a.iter().zip(eq_e).enumerate() {
        for j in 0..6 {
            a[(r, j)] = row[j];
        }
        b[r] = *e;
    }
    for (r, (row, hh)) in g_rows.iter().zip(h).enumerate() {
        for j in 0..6 {
            a[(k + r, j)] = row[j];
        }
        b[k + r] = *hh;
    }
    let p = DMatrix::<f64>::identity(6, 6);
    let q: Vec<f64> = x0.iter().map(|v| -v).collect();
    let mut cones = vec![];
    if k > 0 {
        cones.push(ZeroConeT(k));
    }
    if m > 0 {
        cones.push(NonnegativeConeT(m));
    }
    let Some(st) = settings() else {
        return Projection::Infeasible("invalid Clarabel settings".into());
    };
    let bv: Vec<f64> = b.iter().copied().collect();
    let mut solver = match DefaultSolver::new(&csc_upper(&p), &q, &csc_dense(&a), &bv, &cones, st) {
        Ok(s) => s,
        Err(e) => return Projection::Infeasible(format!("Clarabel setup failed: {e}")),
    };
    solver.solve();
    let sol = &solver.solution;
    match sol.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {}
        SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
            return Projection::Infeasible(
                "infeasible constraints: no X satisfies the equality and inequality constraints together (Clarabel certificate)".into(),
            )
        }
        other => {
            return Projection::Infeasible(format!(
                "could not find a feasible start: Clarabel projection ended with status {other:?}"
            ))
        }
    }
    // Polish: equalities plus the inequalities Clarabel found active.
    let mut rows: Vec<usize> = (0..k).collect();
    rows.extend(
        (k..k + m).filter(|&i| sol.s[i] <= sol.z[i] || sol.s[i] <= ACTIVE_TOL * (1.0 + b[i].abs())),
    );
    let g = DVector::from_vec(q);
    if let Some((x, _)) = dense_kkt(&p, &g, &a, &b, &rows) {
        let xs: Vec<f64> = x.iter().copied().collect();
        if xs.len() == 6 && feasible(&xs) {
            return Projection::Feasible([xs[0], xs[1], xs[2], xs[3], xs[4], xs[5]]);
        }
        // Tiny positive violations of the polished point: pull it towards Clarabel's interior point.
        let xc = &sol.x;
        for t in [1e-9, 1e-6, 1e-3, 1.0] {
            let mix: Vec<f64> = (0..6).map(|j| (1.0 - t) * xs[j] + t * xc[j]).collect();
            if feasible(&mix) {
                return Projection::Feasible([mix[0], mix[1], mix[2], mix[3], mix[4], mix[5]]);
            }
        }
    }
    let xc = &sol.x;
    if xc.len() == 6 && feasible(xc) {
        return Projection::Feasible([xc[0], xc[1], xc[2], xc[3], xc[4], xc[5]]);
    }
    Projection::Infeasible(
        "could not find a start satisfying the constraints to 1e-12 (numerically infeasible)"
            .into(),
    )
}
