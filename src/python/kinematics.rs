//! Bindings of the forward kinematics, its Jacobian and the Gauss-Newton products.

use super::convert::{detached, points, vector};
use super::depth::PyDepthNet;
use crate::kinematics::{self, Config};
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArrayDyn};
use pyo3::prelude::*;

type Arr1<'py> = Bound<'py, PyArray1<f64>>;
type Arr2<'py> = Bound<'py, PyArray2<f64>>;

fn config(
    center: &PyReadonlyArrayDyn<'_, f64>,
    direction: &PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<Config> {
    let c = vector::<3>("center", center)?;
    let v = vector::<3>("direction", direction)?;
    Config::new(c, v).map_err(super::convert::to_py)
}

/// forward(pre_points (M,3), center (3,), direction (3,), net, parallel) -> (q (M,3), d (M,), s (M,))
#[pyfunction]
#[pyo3(signature = (pre_points, center, direction, net, parallel = true))]
fn forward<'py>(
    py: Python<'py>,
    pre_points: PyReadonlyArrayDyn<'py, f64>,
    center: PyReadonlyArrayDyn<'py, f64>,
    direction: PyReadonlyArrayDyn<'py, f64>,
    net: &PyDepthNet,
    parallel: bool,
) -> PyResult<(Arr2<'py>, Arr1<'py>, Arr1<'py>)> {
    let pts = points("pre_points", &pre_points)?;
    let cfg = config(&center, &direction)?;
    let n = &net.inner;
    let m = pts.len();
    let mut q = Array2::<f64>::zeros((m, 3));
    let mut d = Array1::<f64>::zeros(m);
    let mut s = Array1::<f64>::zeros(m);
    {
        // Freshly allocated standard-layout arrays: their slices always exist.
        let (qs, ds, ss) = (slice_mut(&mut q)?, slice_mut(&mut d)?, slice_mut(&mut s)?);
        detached(py, || {
            kinematics::forward_into(&pts, &cfg, n, parallel, qs, ds, ss)
        })?;
    }
    Ok((q.into_pyarray(py), d.into_pyarray(py), s.into_pyarray(py)))
}

fn slice_mut<D: numpy::ndarray::Dimension>(
    a: &mut numpy::ndarray::Array<f64, D>,
) -> PyResult<&mut [f64]> {
    a.as_slice_mut().ok_or_else(|| {
        pyo3::exceptions::PyRuntimeError::new_err("internal error: non-contiguous output buffer")
    })
}

/// jacobian(pre_points, center, direction, net, parallel) -> (M, 3, 6), columns (p_c x,y,z, v_c x,y,z)
#[pyfunction]
#[pyo3(signature = (pre_points, center, direction, net, parallel = true))]
fn jacobian<'py>(
    py: Python<'py>,
    pre_points: PyReadonlyArrayDyn<'py, f64>,
    center: PyReadonlyArrayDyn<'py, f64>,
    direction: PyReadonlyArrayDyn<'py, f64>,
    net: &PyDepthNet,
    parallel: bool,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let pts = points("pre_points", &pre_points)?;
    let cfg = config(&center, &direction)?;
    let n = &net.inner;
    let mut jac = Array3::<f64>::zeros((pts.len(), 3, 6));
    {
        let out = slice_mut(&mut jac)?;
        detached(py, || {
            kinematics::jacobian_into(&pts, &cfg, n, parallel, out)
        })?;
    }
    Ok(jac.into_pyarray(py))
}

/// forward_jacobian(pre_points, center, direction, net, parallel) -> (q, d, s, J (M, 3, 6)) in one pass
#[pyfunction]
#[pyo3(signature = (pre_points, center, direction, net, parallel = true))]
#[allow(clippy::type_complexity)]
fn forward_jacobian<'py>(
    py: Python<'py>,
    pre_points: PyReadonlyArrayDyn<'py, f64>,
    center: PyReadonlyArrayDyn<'py, f64>,
    direction: PyReadonlyArrayDyn<'py, f64>,
    net: &PyDepthNet,
    parallel: bool,
) -> PyResult<(Arr2<'py>, Arr1<'py>, Arr1<'py>, Bound<'py, PyArray3<f64>>)> {
    let pts = points("pre_points", &pre_points)?;
    let cfg = config(&center, &direction)?;
    let n = &net.inner;
    let m = pts.len();
    let mut q = Array2::<f64>::zeros((m, 3));
    let mut d = Array1::<f64>::zeros(m);
    let mut s = Array1::<f64>::zeros(m);
    let mut jac = Array3::<f64>::zeros((m, 3, 6));
    {
        let (qs, ds, ss, js) = (
            slice_mut(&mut q)?,
            slice_mut(&mut d)?,
            slice_mut(&mut s)?,
            slice_mut(&mut jac)?,
        );
        detached(py, || {
            kinematics::forward_jacobian_into(&pts, &cfg, n, parallel, qs, ds, ss, js)
        })?;
    }
    Ok((
        q.into_pyarray(py),
        d.into_pyarray(py),
        s.into_pyarray(py),
        jac.into_pyarray(py),
    ))
}

/// normal_equations(pre_points, targets, center, direction, net, parallel) -> (J^T J (6,6), J^T r (6,), F)
#[pyfunction]
#[pyo3(signature = (pre_points, targets, center, direction, net, parallel = true))]
fn normal_equations<'py>(
    py: Python<'py>,
    pre_points: PyReadonlyArrayDyn<'py, f64>,
    targets: PyReadonlyArrayDyn<'py, f64>,
    center: PyReadonlyArrayDyn<'py, f64>,
    direction: PyReadonlyArrayDyn<'py, f64>,
    net: &PyDepthNet,
    parallel: bool,
) -> PyResult<(Arr2<'py>, Arr1<'py>, f64)> {
    let pts = points("pre_points", &pre_points)?;
    let tg = points("targets", &targets)?;
    let cfg = config(&center, &direction)?;
    let n = &net.inner;
    let ne = detached(py, || {
        kinematics::normal_equations(&pts, &tg, &cfg, n, parallel)
    })?;
    // nalgebra is column-major; J^T J is symmetric, so either order reads the same.
    let jtj = Array2::from_shape_fn((6, 6), |(i, j)| ne.jtj[(i, j)]);
    let jtr = Array1::from_iter(ne.jtr.iter().copied());
    Ok((jtj.into_pyarray(py), jtr.into_pyarray(py), ne.cost))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(forward, m)?)?;
    m.add_function(wrap_pyfunction!(jacobian, m)?)?;
    m.add_function(wrap_pyfunction!(forward_jacobian, m)?)?;
    m.add_function(wrap_pyfunction!(normal_equations, m)?)?;
    Ok(())
}
