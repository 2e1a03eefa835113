//! Bindings of [`crate::volume`]: the laser plane, depth fields and the volumetric metrics.

use super::convert::{
    array2, detached, finite_rows, finite_scalar, guard, index_rows, matrix, points, rows_array,
    to_py, vector,
};
use super::depth::PyDepthNet;
use crate::volume::{
    self, DepthField, GridField, LaserPlane, Profile, RadialField, VolumeSettings,
};
use numpy::ndarray::Array1;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArrayDyn};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

type Arr1<'py> = Bound<'py, PyArray1<f64>>;
type Arr2<'py> = Bound<'py, PyArray2<f64>>;

/// The laser incident plane through `center` normal to `direction` (see `cavityplan.laser_plane`).
#[pyclass(name = "LaserPlane", module = "cavityplan._core", frozen)]
pub struct PyLaserPlane {
    inner: LaserPlane,
}

#[pymethods]
impl PyLaserPlane {
    #[new]
    fn new(
        center: PyReadonlyArrayDyn<'_, f64>,
        direction: PyReadonlyArrayDyn<'_, f64>,
    ) -> PyResult<Self> {
        guard(|| {
            let c = vector::<3>("center", &center)?;
            let v = vector::<3>("direction", &direction)?;
            Ok(PyLaserPlane {
                inner: LaserPlane::new(c, v).map_err(to_py)?,
            })
        })
    }
    #[getter]
    fn center<'py>(&self, py: Python<'py>) -> Arr1<'py> {
        Array1::from(self.inner.center.to_vec()).into_pyarray(py)
    }
    #[getter]
    fn direction<'py>(&self, py: Python<'py>) -> Arr1<'py> {
        Array1::from(self.inner.direction.to_vec()).into_pyarray(py)
    }
    #[getter]
    fn u<'py>(&self, py: Python<'py>) -> Arr1<'py> {
        Array1::from(self.inner.u.to_vec()).into_pyarray(py)
    }
    #[getter]
    fn w<'py>(&self, py: Python<'py>) -> Arr1<'py> {
        Array1::from(self.inner.w.to_vec()).into_pyarray(py)
    }
    /// to_plane(points (N,3)) -> (N,2)
    fn to_plane<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<Arr2<'py>> {
        let p = super::convert::points("points", &points)?;
        let inner = self.inner;
        let out = detached(py, || {
            let r = inner.to_plane(&p);
            volume::check_rows("points", &r).map(|_| r)
        })?;
        rows_array(py, "to_plane", out)
    }
    /// to_world(uw (N,2), along) -> (N,3)
    #[pyo3(signature = (uw, along = 0.0))]
    fn to_world<'py>(
        &self,
        py: Python<'py>,
        uw: PyReadonlyArrayDyn<'py, f64>,
        along: f64,
    ) -> PyResult<Arr2<'py>> {
        let q = finite_rows::<2>("uw", &uw)?;
        finite_scalar("along", along)?;
        let inner = self.inner;
        let out = detached(py, || {
            let r = inner.to_world(&q, along);
            volume::check_rows("uw", &r).map(|_| r)
        })?;
        rows_array(py, "to_world", out)
    }
}

/// A depth field on the laser plane, evaluated by the core.
#[pyclass(name = "DepthField", module = "cavityplan._core", frozen)]
pub struct PyDepthField {
    inner: DepthField,
}

fn radial(
    profile: Profile,
    offset: &PyReadonlyArrayDyn<'_, f64>,
    scale: f64,
) -> PyResult<PyDepthField> {
    let o = vector::<2>("offset", offset)?;
    Ok(PyDepthField {
        inner: DepthField::Radial(RadialField::new(profile, o, scale).map_err(to_py)?),
    })
}

#[pymethods]
impl PyDepthField {
    /// D = scale * net(|(u, w) - offset|)
    #[staticmethod]
    fn radial_net(
        net: &PyDepthNet,
        offset: PyReadonlyArrayDyn<'_, f64>,
        scale: f64,
    ) -> PyResult<Self> {
        guard(|| radial(Profile::Net(net.inner.clone()), &offset, scale))
    }
    /// D = scale * depth * (1 - r / radius)+
    #[staticmethod]
    fn cone(
        depth: f64,
        radius: f64,
        offset: PyReadonlyArrayDyn<'_, f64>,
        scale: f64,
    ) -> PyResult<Self> {
        guard(|| radial(Profile::cone(depth, radius).map_err(to_py)?, &offset, scale))
    }
    /// D = scale * depth * (1 - (r / radius)^2)+
    #[staticmethod]
    fn paraboloid(
        depth: f64,
        radius: f64,
        offset: PyReadonlyArrayDyn<'_, f64>,
        scale: f64,
    ) -> PyResult<Self> {
        guard(|| {
            radial(
                Profile::paraboloid(depth, radius).map_err(to_py)?,
                &offset,
                scale,
            )
        })
    }
    /// Bilinear grid: values (rows, cols) at (origin[0] + j step, origin[1] + i step).
    #[staticmethod]
    fn grid(
        values: PyReadonlyArrayDyn<'_, f64>,
        origin: PyReadonlyArrayDyn<'_, f64>,
        step: f64,
    ) -> PyResult<Self> {
        guard(|| {
            let (flat, rows, cols) = matrix("values", &values)?;
            let o = vector::<2>("origin", &origin)?;
            let g = GridField::new(flat, rows, cols, o, step).map_err(to_py)?;
            Ok(PyDepthField {
                inner: DepthField::Grid(g),
            })
        })
    }
    /// "radial" or "grid"
    #[getter]
    fn kind(&self) -> &'static str {
        match self.inner {
            DepthField::Radial(_) => "radial",
            DepthField::Grid(_) => "grid",
        }
    }
    /// Raw (unclamped) depth at plane points uw (N, 2) -> (N,)
    fn evaluate<'py>(
        &self,
        py: Python<'py>,
        uw: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<Arr1<'py>> {
        let q = finite_rows::<2>("uw", &uw)?;
        let f = &self.inner;
        let out = detached(py, || Ok(volume::evaluate(f, &q)))?;
        Ok(Array1::from(out).into_pyarray(py))
    }
}

/// volume_metrics(pred, truth, roi_radius, tol, max_nodes) -> dict
#[pyfunction]
#[pyo3(signature = (pred, truth, roi_radius = 1.0, tol = 1e-10, max_nodes = 20_000_000, method = "auto"))]
fn volume_metrics<'py>(
    py: Python<'py>,
    pred: &PyDepthField,
    truth: &PyDepthField,
    roi_radius: f64,
    tol: f64,
    max_nodes: usize,
    method: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let method = match method {
        "auto" => None,
        "cartesian" => Some(volume::Method::Cartesian),
        "polar" => Some(volume::Method::Polar),
        _ => {
            return Err(PyValueError::new_err(format!(
                "method: expected \"auto\", \"cartesian\" or \"polar\", got {method:?}"
            )))
        }
    };
    let s = VolumeSettings {
        tol,
        max_nodes,
        method,
    };
    let (p, t) = (&pred.inner, &truth.inner);
    let t0 = std::time::Instant::now();
    let m = detached(py, || volume::volume_metrics(p, t, roi_radius, &s))?;
    let time_s = t0.elapsed().as_secs_f64();
    let d = PyDict::new(py);
    d.set_item("v_pred", m.v_pred)?;
    d.set_item("v_truth", m.v_truth)?;
    d.set_item("v_overlap", m.v_overlap)?;
    d.set_item("v_under", m.v_under)?;
    d.set_item("v_over", m.v_over)?;
    d.set_item("undercut", m.undercut)?;
    d.set_item("overcut", m.overcut)?;
    d.set_item("dice", m.dice)?;
    d.set_item("jaccard", m.jaccard)?;
    d.set_item("roi_radius", m.roi_radius)?;
    d.set_item("error_estimate", m.error_estimate)?;
    d.set_item("nodes", m.nodes)?;
    d.set_item("pieces", m.pieces)?;
    d.set_item("lines", m.lines)?;
    d.set_item("tol", m.tol)?;
    d.set_item("converged", m.converged)?;
    d.set_item("method", m.method.name())?;
    d.set_item("time_s", time_s)?;
    Ok(d)
}

/// depth_of_cut(post_points (N,3), plane_point (3,), plane_normal (3,), direction (3,)) -> (N,)
#[pyfunction]
fn depth_of_cut<'py>(
    py: Python<'py>,
    post_points: PyReadonlyArrayDyn<'py, f64>,
    plane_point: PyReadonlyArrayDyn<'py, f64>,
    plane_normal: PyReadonlyArrayDyn<'py, f64>,
    direction: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Arr1<'py>> {
    let p = points("post_points", &post_points)?;
    let pn = vector::<3>("plane_point", &plane_point)?;
    let nn = vector::<3>("plane_normal", &plane_normal)?;
    let v = vector::<3>("direction", &direction)?;
    let d = detached(py, || volume::depth_of_cut(&p, pn, nn, v))?;
    Ok(Array1::from(d).into_pyarray(py))
}

/// rasterize(points (N,2), depth (N,), triangles (T,3) int64, origin (2,), step, rows, cols, fill) -> (rows, cols)
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn rasterize<'py>(
    py: Python<'py>,
    points: PyReadonlyArrayDyn<'py, f64>,
    depth: PyReadonlyArrayDyn<'py, f64>,
    triangles: PyReadonlyArrayDyn<'py, i64>,
    origin: PyReadonlyArrayDyn<'py, f64>,
    step: f64,
    rows: usize,
    cols: usize,
    fill: f64,
) -> PyResult<Arr2<'py>> {
    let p = finite_rows::<2>("points", &points)?;
    let d = super::convert::vec1("depth", &depth)?;
    let o = vector::<2>("origin", &origin)?;
    let tris = index_rows::<3>("triangles", &triangles)?;
    if rows.checked_mul(cols).is_none_or(|n| n > 100_000_000) {
        return Err(PyValueError::new_err(format!(
            "rows, cols: grid of {rows} x {cols} nodes is too large"
        )));
    }
    let v = detached(py, || {
        volume::rasterize(&p, &d, &tris, o, step, rows, cols, fill)
    })?;
    array2(py, "rasterize", (rows, cols), v)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyLaserPlane>()?;
    m.add_class::<PyDepthField>()?;
    m.add_function(wrap_pyfunction!(volume_metrics, m)?)?;
    m.add_function(wrap_pyfunction!(depth_of_cut, m)?)?;
    m.add_function(wrap_pyfunction!(rasterize, m)?)?;
    Ok(())
}
