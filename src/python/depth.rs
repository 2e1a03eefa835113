//! Binding of [`crate::depth::DepthNet`].

use super::convert::{guard, to_py, vec1, vector};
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
    fn new(
        w1: PyReadonlyArrayDyn<'_, f64>,
        b1: PyReadonlyArrayDyn<'_, f64>,
        w2: PyReadonlyArrayDyn<'_, f64>,
        b2: f64,
        s_range: PyReadonlyArrayDyn<'_, f64>,
        d_range: PyReadonlyArrayDyn<'_, f64>,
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
            .map_err(to_py)?;
            Ok(PyDepthNet { inner: net })
        })
    }

    #[getter]
    fn hidden(&self) -> usize {
        self.inner.hidden()
    }

    /// f(s) elementwise, any shape.
    fn value<'py>(
        &self,
        py: Python<'py>,
        s: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        guard(|| {
            let a = s.as_array();
            let out: ArrayD<f64> = a.mapv(|x| self.inner.value(x));
            Ok(out.into_pyarray(py))
        })
    }

    /// df/ds elementwise, any shape.
    fn derivative<'py>(
        &self,
        py: Python<'py>,
        s: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        guard(|| {
            let a = s.as_array();
            let out: ArrayD<f64> = a.mapv(|x| self.inner.derivative(x));
            Ok(out.into_pyarray(py))
        })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyDepthNet>()
}
