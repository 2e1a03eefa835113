//! Binding of [`crate::surface::min_cost_paths`].

use super::convert::{
    array2, array3, c_order, detached, non_negative, per_image_len, same_shape, stack_shape,
};
use crate::surface::{min_cost_paths, surface_cost, CostImage, CostSettings, Prior};
use numpy::{PyArray2, PyArray3, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

fn contiguous<'a>(arg: &str, a: &'a PyReadonlyArrayDyn<'_, f32>) -> PyResult<&'a [f32]> {
    c_order(arg, a, "float32")
}

/// Minimum-cost surface rows (n, cols) int64 through a (n, rows, cols) float32 cost stack.
#[pyfunction]
#[pyo3(signature = (cost, jump_costs, prior=None, prior_weight=0.0, prior_rows=1.0, parallel=true))]
fn surface_paths<'py>(
    py: Python<'py>,
    cost: PyReadonlyArrayDyn<'py, f32>,
    jump_costs: PyReadonlyArrayDyn<'py, f32>,
    prior: Option<PyReadonlyArrayDyn<'py, f32>>,
    prior_weight: f32,
    prior_rows: f32,
    parallel: bool,
) -> PyResult<Bound<'py, PyArray2<i64>>> {
    let sh = stack_shape("cost", cost.shape())?;
    let c = contiguous("cost", &cost)?;
    let j = contiguous("jump_costs", &jump_costs)?;
    let p = match &prior {
        Some(a) => {
            same_shape("prior", a.shape(), &[sh[0], sh[2]], "")?;
            Some(contiguous("prior", a)?)
        }
        None => None,
    };
    let shape = sh;
    let rows = detached(py, move || {
        let pr = p.map(|rows| Prior {
            rows,
            weight: prior_weight,
            saturation_rows: prior_rows,
        });
        min_cost_paths(c, shape, j, pr, parallel)
    })?;
    array2(py, "surface_paths", (shape[0], shape[2]), rows)
}

/// The robust detector's cost stack (n, rows, cols) float32 from smoothed B-scans.
#[pyfunction]
#[pyo3(signature = (images, pad, bright_threshold, floor, step_weight, step_window, above_weight, above_pixels, above_margin, parallel=true))]
#[allow(clippy::too_many_arguments)]
fn surface_cost_stack<'py>(
    py: Python<'py>,
    images: PyReadonlyArrayDyn<'py, f32>,
    pad: PyReadonlyArrayDyn<'py, i64>,
    bright_threshold: PyReadonlyArrayDyn<'py, f32>,
    floor: PyReadonlyArrayDyn<'py, f32>,
    step_weight: f32,
    step_window: usize,
    above_weight: f32,
    above_pixels: f32,
    above_margin: usize,
    parallel: bool,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let [n, rows, cols] = stack_shape("images", images.shape())?;
    let img = contiguous("images", &images)?;
    let thr = contiguous("bright_threshold", &bright_threshold)?;
    let fl = contiguous("floor", &floor)?;
    let pd = c_order("pad", &pad, "int64")?;
    for (name, len) in [
        ("pad", pd.len()),
        ("bright_threshold", thr.len()),
        ("floor", fl.len()),
    ] {
        per_image_len(name, len, n)?;
    }
    non_negative("pad", pd)?;
    let settings = CostSettings {
        step_weight,
        step_window,
        above_weight,
        above_pixels,
        above_margin,
    };
    let out = detached(py, move || {
        let ims: Vec<CostImage<'_>> = (0..n)
            .map(|b| CostImage {
                img: &img[b * rows * cols..(b + 1) * rows * cols],
                pad: pd[b] as usize,
                bright_threshold: thr[b],
                floor: fl[b],
            })
            .collect();
        surface_cost(&ims, rows, cols, &settings, parallel)
    })?;
    array3(py, "surface_cost_stack", (n, rows, cols), out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(surface_paths, m)?)?;
    m.add_function(wrap_pyfunction!(surface_cost_stack, m)?)
}
