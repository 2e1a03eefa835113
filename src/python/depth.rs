//! Binding of [`crate::depth::DepthNet`].

use super::convert::{guard, same_shape, to_py, vec1, vector};
use crate::depth::DepthNet;
use numpy::ndarray::ArrayD;
use numpy::{IntoPyArray, PyArrayDyn, PyReadonlyArrayDyn};
use pyo3::prelude::*;

/// The depth network evaluated by the core (wrapped by `cavityplan.DepthModel`).
#[pyclass(name = "DepthNet", module = "cavityplan._core", frozen)]
pub struct PyDepthNet {
    pub inner: DepthNet,
}

#[pymethods]
impl PyDepthNet {
    #[new]
    #[pyo3(signature = (w1, b1, w2, b2, s_range, d_range, absorption_length_mm = 0.0, normal_scale_mm = 0.0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        w1: PyReadonlyArrayDyn<'_, f64>,
        b1: PyReadonlyArrayDyn<'_, f64>,
        w2: PyReadonlyArrayDyn<'_, f64>,
        b2: f64,
        s_range: PyReadonlyArrayDyn<'_, f64>,
        d_range: PyReadonlyArrayDyn<'_, f64>,
        absorption_length_mm: f64,
        normal_scale_mm: f64,
    ) -> PyResult<Self> {
        guard(|| {
            let net = DepthNet::new(
                vec1("w1", &w1)?,
                vec1("b1", &b1)?,
                vec1("w2", &w2)?,
                b2,
                vector::<2>("s_range", &s_range)?,
                vector::<2>("d_range", &d_range)?,
            )
            .and_then(|n| n.with_absorption_length(absorption_length_mm))
            .and_then(|n| n.with_normal_scale(normal_scale_mm))
            .map_err(to_py)?;
            Ok(PyDepthNet { inner: net })
        })
    }

    #[getter]
    fn hidden(&self) -> usize {
        self.inner.hidden()
    }

    /// Absorption length of the slope term, mm (0 = the paper's flat model).
    #[getter]
    fn absorption_length_mm(&self) -> f64 {
        self.inner.absorption_length()
    }

    /// Lateral scale of the slope averaging in a composed prediction, mm (0 = node scale).
    #[getter]
    fn normal_scale_mm(&self) -> f64 {
        self.inner.normal_scale()
    }

    /// (d, dd/ds, dd/dcos_theta) elementwise for s and cos_theta of one shape.
    #[allow(clippy::type_complexity)]
    fn depth_on_surface<'py>(
        &self,
        py: Python<'py>,
        s: PyReadonlyArrayDyn<'py, f64>,
        cos_theta: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<(
        Bound<'py, PyArrayDyn<f64>>,
        Bound<'py, PyArrayDyn<f64>>,
        Bound<'py, PyArrayDyn<f64>>,
    )> {
        guard(|| {
            let (a, c) = (s.as_array(), cos_theta.as_array());
            same_shape("cos_theta", c.shape(), a.shape(), " (the shape of s)")?;
            let mut d = ArrayD::<f64>::zeros(a.raw_dim());
            let mut g = ArrayD::<f64>::zeros(a.raw_dim());
            let mut h = ArrayD::<f64>::zeros(a.raw_dim());
            for (((dv, gv), hv), (&sv, &cv)) in d
                .iter_mut()
                .zip(g.iter_mut())
                .zip(h.iter_mut())
                .zip(a.iter().zip(c.iter()))
            {
                (*dv, *gv, *hv) = self.inner.depth_on_surface(sv, cv);
            }
            Ok((d.into_pyarray(py), g.into_pyarray(py), h.into_pyarray(py)))
        })
    }

    /// f(s) elementwise, any shape.
    fn value<'py>(
        &self,
        py: Python<'py>,
        s: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        elementwise(py, &s, |x| self.inner.value(x))
    }

    /// df/ds elementwise, any shape.
    fn derivative<'py>(
        &self,
        py: Python<'py>,
        s: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        elementwise(py, &s, |x| self.inner.derivative(x))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyDepthNet>()
}

/// `f` of every element of `s`, in an array of the same shape.
fn elementwise<'py>(
    py: Python<'py>,
    s: &PyReadonlyArrayDyn<'py, f64>,
    f: impl Fn(f64) -> f64,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    guard(|| {
        let out: ArrayD<f64> = s.as_array().mapv(f);
        Ok(out.into_pyarray(py))
    })
}
