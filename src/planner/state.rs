//! The iterate of a run and the chart its steps live in.
//!
//! Steps are taken in reduced coordinates w: X + R w with R = T Z, where T maps the tangent
//! space of the parameterisation into X-space (the identity in free mode; I3 beside an
//! orthonormal basis of v_c's orthogonal complement in unit mode) and Z is an orthonormal
//! basis of the null space of the equality rows. R has orthonormal columns, so |w| = |dX|.

use super::settings::Mode;
use crate::kinematics::{Config, NormalEquations};
use nalgebra::{DMatrix, Matrix6, Vector3};

/// Orthonormal basis (3 x 2) of the plane orthogonal to v.
pub fn tangent_basis(v: &Vector3<f64>) -> DMatrix<f64> {
    let n = v.normalize();
    let a = if n.x.abs() <= n.y.abs() && n.x.abs() <= n.z.abs() {
        Vector3::x()
    } else if n.y.abs() <= n.z.abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let b1 = n.cross(&a).normalize();
    let b2 = n.cross(&b1);
    DMatrix::from_column_slice(3, 2, &[b1.x, b1.y, b1.z, b2.x, b2.y, b2.z])
}

/// Orthonormal basis of the null space of `a` (rows x n), as n x k.
pub fn null_space(a: &DMatrix<f64>, n: usize) -> DMatrix<f64> {
    if a.nrows() == 0 {
        return DMatrix::identity(n, n);
    }
    // I - A^+ A is the projector onto null(A); its eigenvectors with eigenvalue 1 span it.
    let svd = a.clone().svd(false, true);
    let mut proj = DMatrix::<f64>::identity(n, n);
    if let Some(vt) = svd.v_t.as_ref() {
        let smax = svd.singular_values.amax();
        for (r, sv) in svd.singular_values.iter().enumerate() {
            if *sv > 1e-12 * smax.max(1e-300) {
                let row = vt.row(r).transpose();
                proj -= &row * row.transpose();
            }
        }
    }
    let eig = proj.symmetric_eigen();
    let cols: Vec<usize> = (0..n).filter(|&i| eig.eigenvalues[i] > 0.5).collect();
    let mut z = DMatrix::zeros(n, cols.len());
    for (c, &i) in cols.iter().enumerate() {
        z.set_column(c, &eig.eigenvectors.column(i));
    }
    z
}

/// When every equality row fixes one coordinate, the null space is spanned by the other unit
/// vectors (no decomposition needed).
fn coordinate_null_space(eq_a: &[[f64; 6]], n: usize) -> Option<DMatrix<f64>> {
    let mut fixed = [false; 6];
    for a in eq_a {
        let nz: Vec<usize> = (0..n).filter(|&j| a[j] != 0.0).collect();
        if nz.len() != 1 {
            return None;
        }
        fixed[nz[0]] = true;
    }
    let free: Vec<usize> = (0..n).filter(|&j| !fixed[j]).collect();
    let mut z = DMatrix::zeros(n, free.len());
    for (c, &j) in free.iter().enumerate() {
        z[(j, c)] = 1.0;
    }
    Some(z)
}

/// The chart of a run: mode and equality null-space basis (constant over the run).
pub struct Chart {
    pub mode: Mode,
    /// Null-space basis of the equality rows in tangent coordinates (n x nz).
    pub z: DMatrix<f64>,
}

impl Chart {
    pub fn new(mode: Mode, eq_a: &[[f64; 6]]) -> Self {
        match mode {
            Mode::Free => {
                let a = DMatrix::from_fn(eq_a.len(), 6, |i, j| eq_a[i][j]);
                Chart {
                    mode,
                    z: coordinate_null_space(eq_a, 6).unwrap_or_else(|| null_space(&a, 6)),
                }
            }
            Mode::Unit => {
                // Equalities touch p_c only in unit mode (checked by the caller).
                let a = DMatrix::from_fn(eq_a.len(), 3, |i, j| eq_a[i][j]);
                let zp = null_space(&a, 3);
                let k = zp.ncols();
                let mut z = DMatrix::zeros(5, k + 2);
                z.view_mut((0, 0), (3, k)).copy_from(&zp);
                z[(3, k)] = 1.0;
                z[(4, k + 1)] = 1.0;
                Chart { mode, z }
            }
        }
    }

    /// R = T(x) Z as a 6 x 6 matrix whose columns beyond nz are zero, and nz.
    pub fn reduced_basis6(&self, x: &[f64; 6]) -> (Matrix6<f64>, usize) {
        let r = self.reduced_basis(x);
        let nz = r.ncols().min(6);
        let mut m = Matrix6::zeros();
        for j in 0..nz {
            for i in 0..6 {
                m[(i, j)] = r[(i, j)];
            }
        }
        (m, nz)
    }

    /// R = T(x) Z (6 x nz).
    pub fn reduced_basis(&self, x: &[f64; 6]) -> DMatrix<f64> {
        match self.mode {
            Mode::Free => self.z.clone(),
            Mode::Unit => {
                let mut t = DMatrix::zeros(6, 5);
                for i in 0..3 {
                    t[(i, i)] = 1.0;
                }
                let b = tangent_basis(&Vector3::new(x[3], x[4], x[5]));
                t.view_mut((3, 3), (3, 2)).copy_from(&b);
                t * &self.z
            }
        }
    }

    /// X-space point after a step du (6): free mode adds, unit mode retracts v to the sphere.
    pub fn retract(&self, x: &[f64; 6], du: &[f64; 6], t: f64) -> [f64; 6] {
        let mut y = [0.0; 6];
        for i in 0..6 {
            y[i] = x[i] + t * du[i];
        }
        if self.mode == Mode::Unit {
            let n = (y[3] * y[3] + y[4] * y[4] + y[5] * y[5]).sqrt();
            if n > 0.0 {
                for v in &mut y[3..] {
                    *v /= n;
                }
            }
        }
        y
    }
}

/// The iterate of one run.
#[derive(Debug, Clone)]
pub struct State {
    pub x: [f64; 6],
    pub ne: NormalEquations,
    /// Levenberg-Marquardt factor (lambda = mu |grad F|) and its growth factor on rejection.
    pub mu: f64,
    pub nu: f64,
    pub nit: usize,
    /// Passes over the points, in fractions of the full cloud.
    pub nfev: f64,
    /// Norm of the last accepted step (X-space).
    pub last_step: f64,
}

/// A configuration without re-validation (the planner keeps |v_c| away from 0 itself).
#[inline]
pub fn config(x: &[f64; 6]) -> Config {
    Config {
        center: Vector3::new(x[0], x[1], x[2]),
        direction: Vector3::new(x[3], x[4], x[5]),
    }
}
