//! Bindings of the forward kinematics, its Jacobian and the Gauss-Newton products.

use super::convert::{detached, points, vector};
use super::depth::PyDepthNet;
use crate::kinematics::{self, Config, Want};
use numpy::ndarray::{Array1, Array2};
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

fn array<D: numpy::ndarray::Dimension, Sh: numpy::ndarray::ShapeBuilder<Dim = D>>(
    shape: Sh,
    v: Vec<f64>,
) -> PyResult<numpy::ndarray::Array<f64, D>> {
    numpy::ndarray::Array::from_shape_vec(shape, v)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(format!("internal error: {e}")))
}

fn run<'py>(
    py: Python<'py>,
    pre_points: &PyReadonlyArrayDyn<'py, f64>,
    center: &PyReadonlyArrayDyn<'py, f64>,
    direction: &PyReadonlyArrayDyn<'py, f64>,
    net: &PyDepthNet,
    parallel: bool,
    want: Want,
) -> PyResult<(usize, kinematics::Evaluation)> {
    let pts = points("pre_points", pre_points)?;
    let cfg = config(center, direction)?;
    let n = &net.inner;
    let e = detached(py, || kinematics::evaluate(&pts, &cfg, n, parallel, want))?;
    Ok((pts.len(), e))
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
    let want = Want {
        points: true,
        jacobian: false,
    };
    let (m, e) = run(py, &pre_points, &center, &direction, net, parallel, want)?;
    Ok((
        array((m, 3), e.points)?.into_pyarray(py),
        array(m, e.depth)?.into_pyarray(py),
        array(m, e.s)?.into_pyarray(py),
    ))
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
    let want = Want {
        points: false,
        jacobian: true,
    };
    let (m, e) = run(py, &pre_points, &center, &direction, net, parallel, want)?;
    Ok(array((m, 3, 6), e.jacobian)?.into_pyarray(py))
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
    let want = Want {
        points: true,
        jacobian: true,
    };
    let (m, e) = run(py, &pre_points, &center, &direction, net, parallel, want)?;
    Ok((
        array((m, 3), e.points)?.into_pyarray(py),
        array(m, e.depth)?.into_pyarray(py),
        array(m, e.s)?.into_pyarray(py),
        array((m, 3, 6), e.jacobian)?.into_pyarray(py),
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
