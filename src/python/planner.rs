//! Bindings of [`crate::planner`].
//!
//! * `PlanSettings` wraps [`Settings`] and `PlanConstraints` the constraint arguments; both are
//!   validated when built (errors name the field) and shared by `plan` and `plan_many`. Each
//!   field is named once, here; `cavityplan.planning` builds these objects from its keywords.
//! * `PlanResult` is the result, with attribute and item access like scipy's `OptimizeResult`
//!   (`r.x`, `r["x"]`, `keys()`, `dict(r)`); built here, so no Python dict is made per call.
//!
//! Constraint rows use the paper's form A X + b = 0 / A X + b <= 0; bounds are 3-vectors on p_c
//! and v_c with +-inf for "no bound" (absent bounds: the default box around each problem's
//! surface, [`default_box`]).

use super::convert::{
    any_array, batch_size, bound_vector, detached, finite_scalar, linear_rows, one_or_batch, pair,
    point_sets, rows, to_py, vector,
};
use super::depth::PyDepthNet;
use crate::kinematics::check_correspondences;
use crate::planner::problem::{default_box, fix_z_row};
use crate::planner::{self, Constraints, Job, Mode, PlanResult, Problem, Settings};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArrayDyn};
use pyo3::exceptions::{PyKeyError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::intern;
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyBool, PyDict, PyList, PyString, PyTuple, PyType};

// ----------------------------------------------------------------------------------------
// Value parsing (every error names the field).

fn repr(v: &Bound<'_, PyAny>) -> String {
    v.repr()
        .map(|r| r.to_string())
        .unwrap_or_else(|_| "?".into())
}

/// The largest count accepted (counts are int64 on every platform's side of the boundary).
const COUNT_MAX: u64 = i64::MAX as u64;

/// An integer (Python int or numpy integer, not bool or float) in [min, 2**63 - 1].
fn count(field: &str, v: &Bound<'_, PyAny>, min: u64) -> PyResult<usize> {
    let err = || {
        PyValueError::new_err(format!(
            "{field}: expected an integer in [{min}, 2**63 - 1], got {}",
            repr(v)
        ))
    };
    if v.is_instance_of::<PyBool>() || v.is_instance_of::<pyo3::types::PyFloat>() {
        return Err(err());
    }
    let n: u64 = v.extract().map_err(|_| err())?;
    if n < min || n > COUNT_MAX {
        return Err(err());
    }
    usize::try_from(n).map_err(|_| err())
}

/// A real number (float, int or numpy scalar); the settings check its range.
fn real(field: &str, v: &Bound<'_, PyAny>) -> PyResult<f64> {
    if v.is_instance_of::<PyString>() {
        return Err(PyValueError::new_err(format!(
            "{field}: expected a number, got {}",
            repr(v)
        )));
    }
    v.extract::<f64>()
        .map_err(|_| PyValueError::new_err(format!("{field}: expected a number, got {}", repr(v))))
}

fn flag(field: &str, v: &Bound<'_, PyAny>) -> PyResult<bool> {
    v.extract::<bool>().map_err(|_| {
        PyValueError::new_err(format!("{field}: expected True or False, got {}", repr(v)))
    })
}

fn mode(v: &Bound<'_, PyAny>) -> PyResult<Mode> {
    let bad = || {
        PyValueError::new_err(format!(
            "mode: expected \"free\" or \"unit\", got {}",
            repr(v)
        ))
    };
    let s = v.cast::<PyString>().map_err(|_| bad())?;
    Mode::parse(s.to_str()?).map_err(|_| bad())
}

/// Keyword arguments as (name, value) pairs, in the order given.
fn kwarg_items<'py>(
    kwargs: Option<&Bound<'py, PyDict>>,
) -> PyResult<Vec<(String, Bound<'py, PyAny>)>> {
    let mut out = Vec::new();
    if let Some(kw) = kwargs {
        for (k, v) in kw.iter() {
            out.push((k.extract::<String>()?, v));
        }
    }
    Ok(out)
}

/// What `PlanSettings` and `PlanConstraints` share: fields read by name, and from them
/// `__getattr__`, `__dir__`, `to_dict` and `__repr__` (pyo3 methods cannot be generic, so
/// each class's are one-line calls of these).
trait Fields {
    const CLASS: &'static str;
    const FIELDS: &'static [&'static str];
    fn field<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Option<Bound<'py, PyAny>>>;

    fn getattr<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyAny>> {
        self.field(py, name)?
            .ok_or_else(|| pyo3::exceptions::PyAttributeError::new_err(name.to_string()))
    }

    fn dir() -> Vec<&'static str> {
        let mut v = Self::FIELDS.to_vec();
        v.extend(["replace", "to_dict", "_fields"]);
        v
    }

    fn dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for f in Self::FIELDS {
            d.set_item(f, self.field(py, f)?)?;
        }
        Ok(d)
    }

    /// `Class(field=value, ...)`, leaving out the fields that are None.
    fn show(&self, py: Python<'_>) -> PyResult<String> {
        let mut parts = Vec::new();
        for f in Self::FIELDS {
            if let Some(v) = self.field(py, f)? {
                if !v.is_none() {
                    parts.push(format!("{f}={}", repr(&v)));
                }
            }
        }
        Ok(format!("{}({})", Self::CLASS, parts.join(", ")))
    }
}

/// The Python methods of a [`Fields`] class: the constructor and `replace` (keyword fields,
/// checked by the class's `with`), `_fields`, `__getattr__`, `__dir__`, `to_dict`, `__repr__`.
macro_rules! field_class_methods {
    ($ty:ident, $fields:ident, $default:expr, |$me:ident| $base:expr) => {
        #[pymethods]
        impl $ty {
            #[new]
            #[pyo3(signature = (**kwargs))]
            fn new(kwargs: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
                Self::with(&$default, kwargs)
            }

            /// A copy with the fields given changed (checked like the constructor).
            #[pyo3(signature = (**kwargs))]
            fn replace(&self, kwargs: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
                let $me = self;
                Self::with($base, kwargs)
            }

            /// The field names.
            #[classattr]
            fn _fields(py: Python<'_>) -> PyResult<Bound<'_, PyTuple>> {
                PyTuple::new(py, $fields)
            }

            fn __getattr__<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyAny>> {
                self.getattr(py, name)
            }

            fn __dir__(&self) -> Vec<&'static str> {
                Self::dir()
            }

            /// The fields as a dict.
            fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
                self.dict(py)
            }

            fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
                self.show(py)
            }
        }
    };
}

// ----------------------------------------------------------------------------------------
// PlanSettings

/// The settings fields, in the order of `repr` and `_fields`.
const SETTINGS_FIELDS: [&str; 12] = [
    "mode",
    "tol",
    "gtol",
    "max_iter",
    "max_iter_run",
    "recover",
    "max_restarts",
    "suspicious_ratio",
    "plateau_ratio",
    "collapse_ratio",
    "mu0",
    "coarse",
];

/// PlanSettings(**fields): settings of `plan` and `plan_many`, validated when built (a bad
/// value raises ValueError naming the field; an unknown field TypeError).
///
/// Fields (defaults in brackets):
///
/// * mode ["free"]: "free" (v_c a free 3-vector, the paper) or "unit" (v_c on the unit sphere).
/// * tol [1e-10]: step tolerance: converged when an accepted step |dX| <= tol (1 + |X|) with a
///   projected gradient below 1e3 gtol (scaled as below).
/// * gtol [1e-10]: converged when the projected gradient norm <= gtol (1 + its start value).
/// * max_iter [1000]: iteration limit of the whole plan: all local runs together (coarse and
///   fine stage of the first start and of every restart). In [1, 2**63 - 1].
/// * max_iter_run [100]: iteration limit of one local run. In [1, 2**63 - 1].
/// * recover [True]: restart from data-driven starts after a plateau, a stall or a suspicious cost.
/// * max_restarts [6]: restarts the recovery may use (>= 0).
/// * suspicious_ratio [1e-2]: a final cost above this times F_flat triggers the recovery.
/// * plateau_ratio [0.5], collapse_ratio [0.05]: the no-crater plateau test (F >= plateau_ratio
///   F_flat, or |v_c| below collapse_ratio times its start norm). Each in (0, 1).
/// * mu0 [1e-3]: initial Levenberg-Marquardt factor (damping = mu |grad F|), > 0.
/// * coarse [True]: converge on a subsample first when M >= 256, then finish on all points.
///
/// Each iteration is one pass over the points; every run also ends after 100 iterations
/// without progress (status NO_PROGRESS), so a huge limit still ends.
#[pyclass(name = "PlanSettings", module = "cavityplan", frozen, eq)]
#[derive(Clone, PartialEq)]
pub struct PySettings {
    pub inner: Settings,
}

impl PySettings {
    fn set(s: &mut Settings, name: &str, v: &Bound<'_, PyAny>) -> PyResult<()> {
        match name {
            "mode" => s.mode = mode(v)?,
            "tol" => s.tol = real(name, v)?,
            "gtol" => s.gtol = real(name, v)?,
            "max_iter" => s.max_iter = count(name, v, 1)?,
            "max_iter_run" => s.max_iter_run = count(name, v, 1)?,
            "recover" => s.recover = flag(name, v)?,
            "max_restarts" => s.max_restarts = count(name, v, 0)?,
            "suspicious_ratio" => s.suspicious_ratio = real(name, v)?,
            "plateau_ratio" => s.plateau_ratio = real(name, v)?,
            "collapse_ratio" => s.collapse_ratio = real(name, v)?,
            "mu0" => s.mu0 = real(name, v)?,
            "coarse" => s.coarse = flag(name, v)?,
            _ => {
                return Err(PyTypeError::new_err(format!(
                    "PlanSettings: unknown setting {name:?} (the settings are {})",
                    SETTINGS_FIELDS.join(", ")
                )))
            }
        }
        Ok(())
    }
}

impl Fields for PySettings {
    const CLASS: &'static str = "PlanSettings";
    const FIELDS: &'static [&'static str] = &SETTINGS_FIELDS;

    fn field<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Option<Bound<'py, PyAny>>> {
        let s = &self.inner;
        Ok(Some(match name {
            "mode" => s.mode.name().into_pyobject(py)?.into_any(),
            "tol" => s.tol.into_pyobject(py)?.into_any(),
            "gtol" => s.gtol.into_pyobject(py)?.into_any(),
            "max_iter" => s.max_iter.into_pyobject(py)?.into_any(),
            "max_iter_run" => s.max_iter_run.into_pyobject(py)?.into_any(),
            "recover" => PyBool::new(py, s.recover).to_owned().into_any(),
            "max_restarts" => s.max_restarts.into_pyobject(py)?.into_any(),
            "suspicious_ratio" => s.suspicious_ratio.into_pyobject(py)?.into_any(),
            "plateau_ratio" => s.plateau_ratio.into_pyobject(py)?.into_any(),
            "collapse_ratio" => s.collapse_ratio.into_pyobject(py)?.into_any(),
            "mu0" => s.mu0.into_pyobject(py)?.into_any(),
            "coarse" => PyBool::new(py, s.coarse).to_owned().into_any(),
            _ => return Ok(None),
        }))
    }
}

impl PySettings {
    fn with(base: &Settings, kwargs: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let mut s = base.clone();
        for (k, v) in kwarg_items(kwargs)? {
            Self::set(&mut s, &k, &v)?;
        }
        s.validate().map_err(to_py)?;
        Ok(PySettings { inner: s })
    }
}

field_class_methods!(PySettings, SETTINGS_FIELDS, Settings::default(), |me| &me
    .inner);

// ----------------------------------------------------------------------------------------
// PlanConstraints

const CONSTRAINT_FIELDS: [&str; 5] = [
    "center_z",
    "center_bounds",
    "direction_bounds",
    "equality",
    "inequalities",
];

/// How p_c,z is held.
#[derive(Debug, Clone, Copy, PartialEq)]
enum CenterZ {
    /// At each problem's x0[2] (the paper's A1, b1), unless equality rows are given.
    AtStart,
    /// At this value (in addition to any equality rows).
    Fixed(f64),
    /// Not held.
    Free,
}

type Bounds3 = Option<([f64; 3], [f64; 3])>;
/// Constraint rows (A_i, b_i) of A X + b = 0 or <= 0.
type Rows = Vec<([f64; 6], f64)>;

/// PlanConstraints(*, center_z=None, center_bounds=None, direction_bounds=None, equality=None,
/// inequalities=None): the linear constraints of `plan` and `plan_many`, checked when built
/// (errors name the field and the row).
///
/// * center_z: None (default): p_c,z is fixed at each problem's x0[2] (the paper's
///   A1 = [0 0 -1 0 0 0], b1 = alpha) unless `equality` is given, which then replaces it.
///   A number fixes p_c,z there (in addition to `equality`). "free": no constraint on p_c,z.
/// * center_bounds, direction_bounds: (lower, upper) pairs of 3-vectors bounding p_c (mm) and
///   v_c, +-inf for none. Defaults: p_c,x and p_c,y within +-2 mm of each problem's surface
///   centre (mean x, y of its points), p_c,z unbounded; v_c in [-1, 1]^3.
/// * equality: (A1 (k, 6), b1 (k,)): rows A1 X + b1 = 0 (one row may be given as (6,) and a
///   scalar). In mode "unit" they may involve p_c only.
/// * inequalities: (A (k, 6), b (k,)): rows A X + b <= 0.
///
/// Rows are normalised to unit norm (so their scale does not matter); a row of zeros, a
/// non-finite entry or a row whose b / |A| is not a finite float64 raises ValueError.
#[pyclass(name = "PlanConstraints", module = "cavityplan", frozen)]
#[derive(Clone)]
pub struct PyConstraints {
    center_z: CenterZ,
    center: Bounds3,
    direction: Bounds3,
    /// Equality rows as given (A1, b1); None when `equality` was not given.
    eq: Option<Rows>,
    ineq: Option<Rows>,
}

impl Default for PyConstraints {
    fn default() -> Self {
        PyConstraints {
            center_z: CenterZ::AtStart,
            center: None,
            direction: None,
            eq: None,
            ineq: None,
        }
    }
}

fn bounds_pair(arg: &str, obj: &Bound<'_, PyAny>) -> PyResult<Bounds3> {
    if obj.is_none() {
        return Ok(None);
    }
    let (lo, hi) = pair(arg, "a (lower, upper) pair of 3-vectors", obj)?;
    let (lo_arg, hi_arg) = (format!("{arg} lower"), format!("{arg} upper"));
    Ok(Some((
        bound_vector::<3>(&lo_arg, &any_array(&lo_arg, &lo)?)?,
        bound_vector::<3>(&hi_arg, &any_array(&hi_arg, &hi)?)?,
    )))
}

/// (A (k, 6), b (k,)) rows, one row allowed as (6,) with a scalar b; finite, naming `arg`.
fn rows_pair(arg: &str, obj: &Bound<'_, PyAny>) -> PyResult<Option<Rows>> {
    if obj.is_none() {
        return Ok(None);
    }
    let (a, b) = pair(arg, "an (A, b) pair with A (k, 6) and b (k,)", obj)?;
    let (a_arg, b_arg) = (format!("{arg} A"), format!("{arg} b"));
    let a = any_array(&a_arg, &a)?;
    let b = any_array(&b_arg, &b)?;
    linear_rows(&a_arg, &a, &b_arg, &b, true).map(Some)
}

fn center_z(obj: &Bound<'_, PyAny>) -> PyResult<CenterZ> {
    if obj.is_none() {
        return Ok(CenterZ::AtStart);
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return if s.to_str()? == "free" {
            Ok(CenterZ::Free)
        } else {
            Err(PyValueError::new_err(format!(
                "center_z: expected None, a number or \"free\", got {}",
                repr(obj)
            )))
        };
    }
    Ok(CenterZ::Fixed(finite_scalar(
        "center_z",
        real("center_z", obj)?,
    )?))
}

impl PyConstraints {
    fn set(&mut self, name: &str, v: &Bound<'_, PyAny>) -> PyResult<()> {
        match name {
            "center_z" => self.center_z = center_z(v)?,
            "center_bounds" => self.center = bounds_pair(name, v)?,
            "direction_bounds" => self.direction = bounds_pair(name, v)?,
            "equality" => self.eq = rows_pair(name, v)?,
            "inequalities" => self.ineq = rows_pair(name, v)?,
            _ => {
                return Err(PyTypeError::new_err(format!(
                    "PlanConstraints: unknown field {name:?} (the fields are {})",
                    CONSTRAINT_FIELDS.join(", ")
                )))
            }
        }
        Ok(())
    }

    fn with(base: &PyConstraints, kwargs: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let mut c = base.clone();
        for (k, v) in kwarg_items(kwargs)? {
            c.set(&k, &v)?;
        }
        // Rows and bounds are checked now (zero rows, bad scaling, +inf lower bounds), with the
        // default box's half standing in for a half not given.
        c.build(&[[0.0; 3]], &[0.0; 6]).map_err(to_py)?;
        Ok(c)
    }

    /// The constraints of one problem (its surface and start fill the defaults).
    fn build(&self, points: &[[f64; 3]], x0: &[f64; 6]) -> crate::Result<Constraints> {
        let (mut lo, mut hi) = if self.center.is_some() && self.direction.is_some() {
            ([0.0; 6], [0.0; 6])
        } else {
            default_box(points)
        };
        if let Some((l, h)) = self.center {
            lo[..3].copy_from_slice(&l);
            hi[..3].copy_from_slice(&h);
        }
        if let Some((l, h)) = self.direction {
            lo[3..].copy_from_slice(&l);
            hi[3..].copy_from_slice(&h);
        }
        let mut eq: Vec<([f64; 6], f64)> = self.eq.clone().unwrap_or_default();
        match self.center_z {
            CenterZ::AtStart if self.eq.is_none() => eq.push(fix_z_row(x0[2])),
            CenterZ::Fixed(z) => eq.push(fix_z_row(z)),
            _ => {}
        }
        let ineq: &[([f64; 6], f64)] = self.ineq.as_deref().unwrap_or(&[]);
        Constraints::new(lo, hi, &eq, ineq)
    }
}

impl Fields for PyConstraints {
    const CLASS: &'static str = "PlanConstraints";
    const FIELDS: &'static [&'static str] = &CONSTRAINT_FIELDS;

    fn field<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Option<Bound<'py, PyAny>>> {
        let none = || py.None().into_bound(py);
        let bounds = |b: &Bounds3| -> PyResult<Bound<'py, PyAny>> {
            Ok(match b {
                None => none(),
                Some((l, h)) => (PyArray1::from_slice(py, l), PyArray1::from_slice(py, h))
                    .into_pyobject(py)?
                    .into_any(),
            })
        };
        let rows = |r: &Option<Vec<([f64; 6], f64)>>| -> PyResult<Bound<'py, PyAny>> {
            Ok(match r {
                None => none(),
                Some(r) => {
                    let a: Vec<f64> = r.iter().flat_map(|(a, _)| *a).collect();
                    let a = Array2::from_shape_vec((r.len(), 6), a)
                        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
                    let b: Vec<f64> = r.iter().map(|(_, b)| *b).collect();
                    (a.into_pyarray(py), PyArray1::from_vec(py, b))
                        .into_pyobject(py)?
                        .into_any()
                }
            })
        };
        Ok(Some(match name {
            "center_z" => match self.center_z {
                CenterZ::AtStart => none(),
                CenterZ::Fixed(z) => z.into_pyobject(py)?.into_any(),
                CenterZ::Free => PyString::new(py, "free").into_any(),
            },
            "center_bounds" => bounds(&self.center)?,
            "direction_bounds" => bounds(&self.direction)?,
            "equality" => rows(&self.eq)?,
            "inequalities" => rows(&self.ineq)?,
            _ => return Ok(None),
        }))
    }
}

field_class_methods!(
    PyConstraints,
    CONSTRAINT_FIELDS,
    PyConstraints::default(),
    |me| me
);

// ----------------------------------------------------------------------------------------
// PlanResult

const RESULT_KEYS: [&str; 14] = [
    "x",
    "status",
    "status_code",
    "success",
    "message",
    "nit",
    "nfev",
    "cost",
    "grad_norm",
    "constraint_violation",
    "flat_cost",
    "restarts",
    "qp_solves",
    "time_s",
];

/// `cavityplan.planning.PlanStatus` members by code (imported on first use).
fn status_member<'py>(py: Python<'py>, code: i32) -> PyResult<Bound<'py, PyAny>> {
    static MEMBERS: PyOnceLock<Vec<Py<PyAny>>> = PyOnceLock::new();
    let members = MEMBERS.get_or_try_init(py, || -> PyResult<Vec<Py<PyAny>>> {
        static CLS: PyOnceLock<Py<PyType>> = PyOnceLock::new();
        let cls = CLS.import(py, "cavityplan.planning", "PlanStatus")?;
        (0..7)
            .map(|c| cls.call1((c,)).map(|m| m.unbind()))
            .collect()
    })?;
    usize::try_from(code)
        .ok()
        .and_then(|c| members.get(c))
        .map(|m| m.bind(py).clone())
        .ok_or_else(|| PyRuntimeError::new_err(format!("unknown planner status code {code}")))
}

/// Result of `plan` / `plan_many`, in the style of scipy's `OptimizeResult`: every field is an
/// attribute and an item (`r.x`, `r["x"]`, `keys()`, `items()`, `dict(r)`).
///
/// Fields:
///
/// * x (6,): X = (p_c, v_c). Satisfies every constraint to 1e-10; NaN when the constraints are
///   infeasible. `center`, `direction`: views of x[:3] (mm) and x[3:].
/// * success: True only when the convergence test holds at a point off the no-crater plateau.
/// * status: a `cavityplan.PlanStatus` (IntEnum, 0 = CONVERGED; see its members); `status_code`
///   is int(status). `message` says in words what ended the plan (which limit, when a limit).
/// * nit: iterations over all runs (first run and restarts), <= max_iter.
/// * nfev: evaluations of F with J^T J and J^T r, in full-cloud passes.
/// * cost: F(x) (mm^2). grad_norm: norm of the projected gradient of F at x.
/// * constraint_violation: max(|A1 x + b1|, max(A x + b, 0)).
/// * flat_cost: sum |p_k - q*_k|^2, the cost of predicting no crater (the plateau level).
/// * restarts: restarts the recovery used. qp_solves: step QPs solved by Clarabel.
/// * time_s: wall time of the solve in the core (s).
/// * iterates (n, 6), only with trace=True: every accepted point of every run.
#[pyclass(name = "PlanResult", module = "cavityplan", frozen)]
pub struct PyPlanResult {
    r: PlanResult,
    x: Py<PyArray1<f64>>,
    iterates: Option<Py<PyArray2<f64>>>,
    // The scalar fields, copied from `r` so that pyo3 makes their getters.
    #[pyo3(get)]
    success: bool,
    #[pyo3(get)]
    message: String,
    #[pyo3(get)]
    nit: usize,
    #[pyo3(get)]
    nfev: f64,
    #[pyo3(get)]
    cost: f64,
    #[pyo3(get)]
    grad_norm: f64,
    #[pyo3(get)]
    constraint_violation: f64,
    #[pyo3(get)]
    flat_cost: f64,
    #[pyo3(get)]
    restarts: usize,
    #[pyo3(get)]
    qp_solves: usize,
    #[pyo3(get)]
    time_s: f64,
}

impl PyPlanResult {
    fn new(py: Python<'_>, r: PlanResult, iterates: Option<Vec<[f64; 6]>>) -> PyResult<Self> {
        let x = PyArray1::from_slice(py, &r.x).unbind();
        let iterates = match iterates {
            None => None,
            Some(its) => {
                let k = its.len();
                let a = Array2::from_shape_vec((k, 6), its.into_iter().flatten().collect())
                    .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
                Some(a.into_pyarray(py).unbind())
            }
        };
        Ok(PyPlanResult {
            success: r.success,
            message: r.message.clone(),
            nit: r.nit,
            nfev: r.nfev,
            cost: r.cost,
            grad_norm: r.grad_norm,
            constraint_violation: r.constraint_violation,
            flat_cost: r.flat_cost,
            restarts: r.restarts,
            qp_solves: r.qp_solves,
            time_s: r.time_s,
            r,
            x,
            iterates,
        })
    }

    fn key_list(&self) -> Vec<&'static str> {
        let mut k = RESULT_KEYS.to_vec();
        if self.iterates.is_some() {
            k.push("iterates");
        }
        k
    }

    fn item<'py>(&self, py: Python<'py>, key: &str) -> PyResult<Option<Bound<'py, PyAny>>> {
        let r = &self.r;
        Ok(Some(match key {
            "x" => self.x.bind(py).clone().into_any(),
            "status" => status_member(py, r.status.code())?,
            "status_code" => r.status.code().into_pyobject(py)?.into_any(),
            "success" => PyBool::new(py, r.success).to_owned().into_any(),
            "message" => PyString::new(py, &r.message).into_any(),
            "nit" => r.nit.into_pyobject(py)?.into_any(),
            "nfev" => r.nfev.into_pyobject(py)?.into_any(),
            "cost" => r.cost.into_pyobject(py)?.into_any(),
            "grad_norm" => r.grad_norm.into_pyobject(py)?.into_any(),
            "constraint_violation" => r.constraint_violation.into_pyobject(py)?.into_any(),
            "flat_cost" => r.flat_cost.into_pyobject(py)?.into_any(),
            "restarts" => r.restarts.into_pyobject(py)?.into_any(),
            "qp_solves" => r.qp_solves.into_pyobject(py)?.into_any(),
            "time_s" => r.time_s.into_pyobject(py)?.into_any(),
            "iterates" => match &self.iterates {
                Some(a) => a.bind(py).clone().into_any(),
                None => return Ok(None),
            },
            _ => return Ok(None),
        }))
    }

    fn x_slice<'py>(&self, py: Python<'py>, lo: isize, hi: isize) -> PyResult<Bound<'py, PyAny>> {
        self.x
            .bind(py)
            .get_item(pyo3::types::PySlice::new(py, lo, hi, 1))
    }
}

#[pymethods]
impl PyPlanResult {
    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.x.bind(py).clone()
    }
    /// x[:3], the spot centre p_c (mm), a view of x.
    #[getter]
    fn center<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.x_slice(py, 0, 3)
    }
    /// x[3:], the incident vector v_c, a view of x.
    #[getter]
    fn direction<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.x_slice(py, 3, 6)
    }
    #[getter]
    fn status<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        status_member(py, self.r.status.code())
    }
    #[getter]
    fn status_code(&self) -> i32 {
        self.r.status.code()
    }
    /// Every accepted point of every run (n, 6); only with trace=True (else AttributeError).
    #[getter]
    fn iterates<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        match &self.iterates {
            Some(a) => Ok(a.bind(py).clone()),
            None => Err(pyo3::exceptions::PyAttributeError::new_err(
                "iterates (pass trace=True to plan)",
            )),
        }
    }

    fn __getitem__<'py>(
        &self,
        py: Python<'py>,
        key: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let found = match key.cast::<PyString>() {
            Ok(s) => self.item(py, s.to_str()?)?,
            Err(_) => None,
        };
        found.ok_or_else(|| PyKeyError::new_err(key.clone().unbind()))
    }

    fn __contains__(&self, key: &Bound<'_, PyAny>) -> PyResult<bool> {
        Ok(match key.cast::<PyString>() {
            Ok(s) => self.key_list().contains(&s.to_str()?),
            Err(_) => false,
        })
    }

    fn __len__(&self) -> usize {
        self.key_list().len()
    }

    fn __iter__<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        Ok(PyList::new(py, self.key_list())?.try_iter()?.into_any())
    }

    fn keys(&self) -> Vec<&'static str> {
        self.key_list()
    }

    fn values<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyAny>>> {
        let mut out = Vec::new();
        for k in self.key_list() {
            out.extend(self.item(py, k)?);
        }
        Ok(out)
    }

    fn items<'py>(&self, py: Python<'py>) -> PyResult<Vec<(&'static str, Bound<'py, PyAny>)>> {
        let mut out = Vec::new();
        for k in self.key_list() {
            if let Some(v) = self.item(py, k)? {
                out.push((k, v));
            }
        }
        Ok(out)
    }

    #[pyo3(signature = (key, default = None))]
    fn get<'py>(
        &self,
        py: Python<'py>,
        key: &Bound<'py, PyAny>,
        default: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let found = match key.cast::<PyString>() {
            Ok(s) => self.item(py, s.to_str()?)?,
            Err(_) => None,
        };
        Ok(found
            .or(default)
            .unwrap_or_else(|| py.None().into_bound(py)))
    }

    /// The fields as a plain dict (x and iterates are the same arrays).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (k, v) in self.items(py)? {
            d.set_item(k, v)?;
        }
        Ok(d)
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let keys = self.key_list();
        let w = keys.iter().map(|k| k.len()).max().unwrap_or(0) + 1;
        let mut lines = Vec::new();
        for k in keys {
            if let Some(v) = self.item(py, k)? {
                lines.push(format!("{k:>w$}: {}", repr(&v)));
            }
        }
        Ok(lines.join("\n"))
    }
}

// ----------------------------------------------------------------------------------------
// plan, plan_many

/// plan(pre_points (M, 3), targets (M, 3), net, x0 (6,), constraints=None, settings=None,
/// trace=False) -> PlanResult
#[pyfunction]
#[pyo3(signature = (pre_points, targets, net, x0, constraints = None, settings = None, trace = false))]
#[allow(clippy::too_many_arguments)]
fn plan<'py>(
    py: Python<'py>,
    pre_points: &Bound<'py, PyAny>,
    targets: &Bound<'py, PyAny>,
    net: &PyDepthNet,
    x0: &Bound<'py, PyAny>,
    constraints: Option<Bound<'py, PyConstraints>>,
    settings: Option<Bound<'py, PySettings>>,
    trace: bool,
) -> PyResult<PyPlanResult> {
    let pa = any_array("pre_points", pre_points)?;
    let ta = any_array("targets", targets)?;
    let xa = any_array("x0", x0)?;
    // Shapes here; finiteness of the points in Problem::new (one pass each), naming them.
    let pts = rows("pre_points", &pa)?;
    let tgs = rows("targets", &ta)?;
    let x = vector::<6>("x0", &xa)?;
    let default_st;
    let st = match &settings {
        Some(s) => &s.get().inner,
        None => {
            default_st = Settings::default();
            &default_st
        }
    };
    let default_cons;
    let c = match &constraints {
        Some(c) => c.get(),
        None => {
            default_cons = PyConstraints::default();
            &default_cons
        }
    };
    let n = &net.inner;
    let (res, iterates) = detached(py, || {
        // The points first (their mean places the default box), then the constraints.
        check_correspondences(&pts, &tgs)?;
        let cons = c.build(&pts, &x)?;
        let problem = Problem {
            points: &pts,
            targets: &tgs,
            net: n,
            constraints: &cons,
        };
        if trace {
            let mut its: Vec<[f64; 6]> = Vec::new();
            let mut obs = |x: &[f64; 6]| its.push(*x);
            let res = planner::plan_observed(&problem, &x, st, Some(&mut obs))?;
            Ok((res, Some(its)))
        } else {
            Ok((planner::plan(&problem, &x, st)?, None))
        }
    })?;
    PyPlanResult::new(py, res, iterates)
}

fn pick(len: usize, i: usize) -> usize {
    if len == 1 {
        0
    } else {
        i
    }
}

/// plan_many(pre_points (M,3)|(N,M,3), targets (M,3)|(N,M,3), net, x0 (6,)|(N,6),
/// constraints=None, settings=None) -> [PlanResult]. The constraints are shared; their
/// defaults (the box, p_c,z at x0[2]) follow each problem.
#[pyfunction]
#[pyo3(signature = (pre_points, targets, net, x0, constraints = None, settings = None))]
fn plan_many<'py>(
    py: Python<'py>,
    pre_points: &Bound<'py, PyAny>,
    targets: &Bound<'py, PyAny>,
    net: &PyDepthNet,
    x0: &Bound<'py, PyAny>,
    constraints: Option<Bound<'py, PyConstraints>>,
    settings: Option<Bound<'py, PySettings>>,
) -> PyResult<Vec<PyPlanResult>> {
    let ps = point_sets("pre_points", &any_array("pre_points", pre_points)?)?;
    let ts = point_sets("targets", &any_array("targets", targets)?)?;
    let xs = one_or_batch::<6>("x0", &any_array("x0", x0)?)?;
    let n = batch_size(&[
        ("pre_points", ps.len()),
        ("targets", ts.len()),
        ("x0", xs.len()),
    ])?;
    let st = settings
        .as_ref()
        .map(|s| s.get().inner.clone())
        .unwrap_or_default();
    let c = constraints
        .as_ref()
        .map(|c| c.get().clone())
        .unwrap_or_default();
    let net_ref = &net.inner;
    let results = detached(py, || {
        for i in 0..n {
            check_correspondences(&ps[pick(ps.len(), i)], &ts[pick(ts.len(), i)])?;
        }
        let mut cons = Vec::with_capacity(n);
        for i in 0..n {
            cons.push(c.build(&ps[pick(ps.len(), i)], &xs[pick(xs.len(), i)])?);
        }
        let mut jobs = Vec::with_capacity(n);
        for (i, ci) in cons.iter().enumerate() {
            let problem = Problem {
                points: &ps[pick(ps.len(), i)],
                targets: &ts[pick(ts.len(), i)],
                net: net_ref,
                constraints: ci,
            };
            jobs.push(Job {
                problem,
                x0: xs[pick(xs.len(), i)],
            });
        }
        planner::plan_many(&jobs, &st)
            .into_iter()
            .collect::<crate::Result<Vec<_>>>()
    })?;
    results
        .into_iter()
        .map(|r| PyPlanResult::new(py, r, None))
        .collect()
}

// ----------------------------------------------------------------------------------------
// damped_step (tests of the QP step)

/// damped_step(pre_points, targets, net, x, lower, upper, eq_a, eq_b, ineq_a, ineq_b, lam) -> dict
/// The free-mode QP step of one iteration for an explicit damping (exposed for tests).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn damped_step<'py>(
    py: Python<'py>,
    pre_points: PyReadonlyArrayDyn<'py, f64>,
    targets: PyReadonlyArrayDyn<'py, f64>,
    net: &PyDepthNet,
    x: PyReadonlyArrayDyn<'py, f64>,
    lower: PyReadonlyArrayDyn<'py, f64>,
    upper: PyReadonlyArrayDyn<'py, f64>,
    eq_a: PyReadonlyArrayDyn<'py, f64>,
    eq_b: PyReadonlyArrayDyn<'py, f64>,
    ineq_a: PyReadonlyArrayDyn<'py, f64>,
    ineq_b: PyReadonlyArrayDyn<'py, f64>,
    lam: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let pts = rows("pre_points", &pre_points)?;
    let tgs = rows("targets", &targets)?;
    let xv = vector::<6>("x", &x)?;
    let eq = linear_rows("eq_a", &eq_a, "eq_b", &eq_b, false)?;
    let ineq = linear_rows("ineq_a", &ineq_a, "ineq_b", &ineq_b, false)?;
    let cons = Constraints::new(
        bound_vector::<6>("lower", &lower)?,
        bound_vector::<6>("upper", &upper)?,
        &eq,
        &ineq,
    )
    .map_err(to_py)?;
    let n = &net.inner;
    let step = detached(py, || {
        let problem = Problem::new(&pts, &tgs, n, &cons)?;
        planner::damped_step(&problem, &xv, lam)
    })?;
    let d = PyDict::new(py);
    d.set_item(intern!(py, "du"), step.du.to_vec().into_pyarray(py))?;
    d.set_item(intern!(py, "active"), step.active)?;
    d.set_item(
        intern!(py, "kind"),
        format!("{:?}", step.kind).to_lowercase(),
    )?;
    d.set_item(intern!(py, "grad_norm"), step.grad_norm)?;
    Ok(d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySettings>()?;
    m.add_class::<PyConstraints>()?;
    m.add_class::<PyPlanResult>()?;
    m.add_function(wrap_pyfunction!(plan, m)?)?;
    m.add_function(wrap_pyfunction!(plan_many, m)?)?;
    m.add_function(wrap_pyfunction!(damped_step, m)?)?;
    Ok(())
}
