//! Bindings of the forward kinematics, its Jacobian and the Gauss-Newton products.
//!
//! The outputs are numpy arrays allocated empty (numpy's allocator, which asks the kernel
//! for huge pages on large buffers) and written once by the core; below
//! [`DETACH_MIN`] points the GIL is kept, as releasing it costs more than the work.

use super::convert::{any_array, input, rows, rows_of, run_core, vector, vector_of, DETACH_MIN};
use super::depth::PyDepthNet;
use crate::kinematics::{self, Config, Outputs};
use numpy::ndarray::{Array1, Array2, Dimension};
use numpy::{
    IntoPyArray, PyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArrayDyn,
};
use numpy::{PyUntypedArrayMethods, ToPyArray};
use pyo3::prelude::*;
use std::mem::MaybeUninit;

type Arr1<'py> = Bound<'py, PyArray1<f64>>;
type Arr2<'py> = Bound<'py, PyArray2<f64>>;
type Arr3<'py> = Bound<'py, PyArray3<f64>>;

fn config(
    center: &PyReadonlyArrayDyn<'_, f64>,
    direction: &PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<Config> {
    let c = vector::<3>("center", center)?;
    let v = vector::<3>("direction", direction)?;
    Config::new(c, v).map_err(super::convert::to_py)
}

/// The buffer of a fresh array from [`PyArray::new`], as the core's output type.
///
/// # Safety
/// `a` must be C-contiguous and nothing else may reference its data while the slice lives.
#[allow(clippy::mut_from_ref)] // the handle is shared, the data is ours to fill (see Safety)
unsafe fn buffer<'a, D: Dimension>(
    a: &'a Bound<'_, PyArray<f64, D>>,
) -> &'a mut [MaybeUninit<f64>] {
    let n = a.len();
    if n == 0 {
        return &mut [];
    }
    // SAFETY: the data of a C-contiguous float64 array of n elements is n aligned f64
    // slots; MaybeUninit<f64> has the layout of f64 and no validity requirement.
    unsafe { std::slice::from_raw_parts_mut(a.data().cast::<MaybeUninit<f64>>(), n) }
}

/// q, d, s and J (when asked for) of all points, in arrays the core writes once.
#[allow(clippy::type_complexity)]
fn evaluate<'py>(
    py: Python<'py>,
    pre_points: &Bound<'py, PyAny>,
    center: &Bound<'py, PyAny>,
    direction: &Bound<'py, PyAny>,
    net: &PyDepthNet,
    parallel: bool,
    (want_q, want_j): (bool, bool),
) -> PyResult<(Option<Arr2<'py>>, Arr1<'py>, Arr1<'py>, Option<Arr3<'py>>)> {
    let pa = input("pre_points", pre_points)?;
    let pts = rows_of("pre_points", &pa)?;
    let c = vector_of::<3>("center", &input("center", center)?)?;
    let v = vector_of::<3>("direction", &input("direction", direction)?)?;
    let cfg = Config::new(c, v).map_err(super::convert::to_py)?;
    let m = pts.len();
    // SAFETY: fresh C-ordered arrays, uninitialised; evaluate_into writes every element
    // before Ok, and on an error they are dropped without being read.
    let (q, d, s, j) = unsafe {
        (
            want_q.then(|| PyArray2::<f64>::new(py, [m, 3], false)),
            PyArray1::<f64>::new(py, [m], false),
            PyArray1::<f64>::new(py, [m], false),
            want_j.then(|| PyArray3::<f64>::new(py, [m, 3, 6], false)),
        )
    };
    {
        // SAFETY: the four arrays are fresh and distinct, and no other reference to their
        // data exists while these slices live (this block).
        let out = unsafe {
            Outputs {
                depth: buffer(&d),
                s: buffer(&s),
                points: q.as_ref().map_or(&mut [][..], |a| buffer(a)),
                jacobian: j.as_ref().map_or(&mut [][..], |a| buffer(a)),
            }
        };
        let n = &net.inner;
        let pts = &*pts;
        run_core(py, m >= DETACH_MIN, move || {
            kinematics::evaluate_into(pts, &cfg, n, parallel, out)
        })?;
    }
    Ok((q, d, s, j))
}

fn internal(what: &str) -> PyErr {
    pyo3::exceptions::PyRuntimeError::new_err(format!("internal error: {what} not computed"))
}

/// forward(pre_points (M,3), center (3,), direction (3,), net, parallel) -> (q (M,3), d (M,), s (M,))
#[pyfunction]
#[pyo3(signature = (pre_points, center, direction, net, parallel = true))]
fn forward<'py>(
    py: Python<'py>,
    pre_points: &Bound<'py, PyAny>,
    center: &Bound<'py, PyAny>,
    direction: &Bound<'py, PyAny>,
    net: &PyDepthNet,
    parallel: bool,
) -> PyResult<(Arr2<'py>, Arr1<'py>, Arr1<'py>)> {
    let (q, d, s, _) = evaluate(
        py,
        pre_points,
        center,
        direction,
        net,
        parallel,
        (true, false),
    )?;
    Ok((q.ok_or_else(|| internal("q"))?, d, s))
}

/// jacobian(pre_points, center, direction, net, parallel) -> (M, 3, 6), columns (p_c x,y,z, v_c x,y,z)
#[pyfunction]
#[pyo3(signature = (pre_points, center, direction, net, parallel = true))]
fn jacobian<'py>(
    py: Python<'py>,
    pre_points: &Bound<'py, PyAny>,
    center: &Bound<'py, PyAny>,
    direction: &Bound<'py, PyAny>,
    net: &PyDepthNet,
    parallel: bool,
) -> PyResult<Arr3<'py>> {
    let (_, _, _, j) = evaluate(
        py,
        pre_points,
        center,
        direction,
        net,
        parallel,
        (false, true),
    )?;
    j.ok_or_else(|| internal("J"))
}

/// forward_jacobian(pre_points, center, direction, net, parallel) -> (q, d, s, J (M, 3, 6)) in one pass
#[pyfunction]
#[pyo3(signature = (pre_points, center, direction, net, parallel = true))]
#[allow(clippy::type_complexity)]
fn forward_jacobian<'py>(
    py: Python<'py>,
    pre_points: &Bound<'py, PyAny>,
    center: &Bound<'py, PyAny>,
    direction: &Bound<'py, PyAny>,
    net: &PyDepthNet,
    parallel: bool,
) -> PyResult<(Arr2<'py>, Arr1<'py>, Arr1<'py>, Arr3<'py>)> {
    let (q, d, s, j) = evaluate(
        py,
        pre_points,
        center,
        direction,
        net,
        parallel,
        (true, true),
    )?;
    Ok((
        q.ok_or_else(|| internal("q"))?,
        d,
        s,
        j.ok_or_else(|| internal("J"))?,
    ))
}

/// normal_equations(pre_points, targets, center, direction, net, parallel) -> (J^T J (6,6), J^T r (6,), F)
#[pyfunction]
#[pyo3(signature = (pre_points, targets, center, direction, net, parallel = true))]
fn normal_equations<'py>(
    py: Python<'py>,
    pre_points: &Bound<'py, PyAny>,
    targets: &Bound<'py, PyAny>,
    center: &Bound<'py, PyAny>,
    direction: &Bound<'py, PyAny>,
    net: &PyDepthNet,
    parallel: bool,
) -> PyResult<(Arr2<'py>, Arr1<'py>, f64)> {
    let pre_points = any_array("pre_points", pre_points)?;
    let targets = any_array("targets", targets)?;
    let center = any_array("center", center)?;
    let direction = any_array("direction", direction)?;
    let pts = rows("pre_points", &pre_points)?;
    let tg = rows("targets", &targets)?;
    let cfg = config(&center, &direction)?;
    let n = &net.inner;
    let (pts, tg) = (&*pts, &*tg);
    let ne = run_core(py, pts.len() >= DETACH_MIN, move || {
        kinematics::normal_equations(pts, tg, &cfg, n, parallel)
    })?;
    // nalgebra is column-major; J^T J is symmetric, so either order reads the same.
    let jtj = Array2::from_shape_fn((6, 6), |(i, j)| ne.jtj[(i, j)]);
    let jtr = Array1::from_iter(ne.jtr.iter().copied());
    Ok((jtj.to_pyarray(py), jtr.into_pyarray(py), ne.cost))
}

/// forward_on_surface(pre_points (M,3), normals (M,3), center, direction, net, jacobian)
/// -> (q (M,3), d (M,), s (M,), J (M,3,6) or None): the FK with the slope term.
#[pyfunction]
#[pyo3(signature = (pre_points, normals, center, direction, net, jacobian = false))]
#[allow(clippy::type_complexity)]
fn forward_on_surface<'py>(
    py: Python<'py>,
    pre_points: PyReadonlyArrayDyn<'py, f64>,
    normals: PyReadonlyArrayDyn<'py, f64>,
    center: PyReadonlyArrayDyn<'py, f64>,
    direction: PyReadonlyArrayDyn<'py, f64>,
    net: &PyDepthNet,
    jacobian: bool,
) -> PyResult<(Arr2<'py>, Arr1<'py>, Arr1<'py>, Option<Arr3<'py>>)> {
    let pts = rows("pre_points", &pre_points)?;
    let nrm = rows("normals", &normals)?;
    let cfg = config(&center, &direction)?;
    let n = &net.inner;
    let (pts, nrm) = (&*pts, &*nrm);
    let (cav, jac) = run_core(py, pts.len() >= DETACH_MIN, move || {
        kinematics::evaluate_on_surface(pts, nrm, &cfg, n, jacobian)
    })?;
    let m = cav.depth.len();
    let q = Array2::from_shape_fn((m, 3), |(k, i)| cav.points[k][i]);
    let j = jacobian.then(|| {
        numpy::ndarray::Array3::from_shape_fn((m, 3, 6), |(k, i, c)| jac[k][6 * i + c])
            .into_pyarray(py)
    });
    Ok((
        q.into_pyarray(py),
        Array1::from(cav.depth).into_pyarray(py),
        Array1::from(cav.s).into_pyarray(py),
        j,
    ))
}

/// normal_equations_on_surface(pre_points, normals, targets, center, direction, net) -> (J^T J, J^T r, F)
#[pyfunction]
fn normal_equations_on_surface<'py>(
    py: Python<'py>,
    pre_points: PyReadonlyArrayDyn<'py, f64>,
    normals: PyReadonlyArrayDyn<'py, f64>,
    targets: PyReadonlyArrayDyn<'py, f64>,
    center: PyReadonlyArrayDyn<'py, f64>,
    direction: PyReadonlyArrayDyn<'py, f64>,
    net: &PyDepthNet,
) -> PyResult<(Arr2<'py>, Arr1<'py>, f64)> {
    let pts = rows("pre_points", &pre_points)?;
    let nrm = rows("normals", &normals)?;
    let tg = rows("targets", &targets)?;
    let cfg = config(&center, &direction)?;
    let n = &net.inner;
    let (pts, nrm, tg) = (&*pts, &*nrm, &*tg);
    let ne = run_core(py, pts.len() >= DETACH_MIN, move || {
        kinematics::normal_equations_on_surface(pts, nrm, tg, &cfg, n)
    })?;
    let jtj = Array2::from_shape_fn((6, 6), |(i, j)| ne.jtj[(i, j)]);
    let jtr = Array1::from_iter(ne.jtr.iter().copied());
    Ok((jtj.to_pyarray(py), jtr.into_pyarray(py), ne.cost))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(forward_on_surface, m)?)?;
    m.add_function(wrap_pyfunction!(normal_equations_on_surface, m)?)?;
    m.add_function(wrap_pyfunction!(forward, m)?)?;
    m.add_function(wrap_pyfunction!(jacobian, m)?)?;
    m.add_function(wrap_pyfunction!(forward_jacobian, m)?)?;
    m.add_function(wrap_pyfunction!(normal_equations, m)?)?;
    Ok(())
}
