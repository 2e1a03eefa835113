//! Where numpy meets the core. Arrays arrive as any-strided float64 views
//! (C-contiguous or not); the core takes row-major `[f64; 3]` rows, so a
//! C-contiguous (M, 3) array is read in place and any other is copied once, here.
//! Errors are mapped once: `InvalidArgument` -> `ValueError`,
//! `Numerical` -> `RuntimeError`, and a panic is caught and raised as
//! `RuntimeError` so that no `PanicException` reaches Python.

use crate::error::CoreError;
use numpy::ndarray::Ix2;
use numpy::{PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use std::borrow::Cow;
use std::panic::{catch_unwind, AssertUnwindSafe};

pub fn to_py(e: CoreError) -> PyErr {
    match e {
        CoreError::InvalidArgument { .. } => PyValueError::new_err(e.to_string()),
        CoreError::Numerical(_) => PyRuntimeError::new_err(e.to_string()),
    }
}

/// Runs `f`, turning a panic into a `RuntimeError` (a panic here is a bug).
pub fn guard<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(PyRuntimeError::new_err(format!(
                "internal error in cavityplan core (please report): {msg}"
            )))
        }
    }
}

/// Runs a core computation without the GIL, mapping its error and catching panics.
pub fn detached<T: Send>(
    py: Python<'_>,
    f: impl FnOnce() -> crate::Result<T> + Send,
) -> PyResult<T> {
    guard(|| {
        py.detach(|| catch_unwind(AssertUnwindSafe(f)))
            .unwrap_or_else(|_| {
                Err(CoreError::Numerical(
                    "internal panic in cavityplan core (please report)".into(),
                ))
            })
            .map_err(to_py)
    })
}

/// Point counts from which the kinematics bindings release the GIL: below it, the release
/// and the re-acquisition cost more than the work.
pub const DETACH_MIN: usize = 4_096;

/// Runs a core computation, without the GIL when `detach`, mapping its error and catching panics.
pub fn run_core<T: Send>(
    py: Python<'_>,
    detach: bool,
    f: impl FnOnce() -> crate::Result<T> + Send,
) -> PyResult<T> {
    if detach {
        detached(py, f)
    } else {
        guard(|| f().map_err(to_py))
    }
}

fn shape_str(shape: &[usize]) -> String {
    let parts: Vec<String> = shape.iter().map(|s| s.to_string()).collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

/// The shape of an (M, 3) array of rows, M >= 1, naming `arg`.
pub fn rows_shape(arg: &str, sh: &[usize]) -> PyResult<()> {
    if sh.len() != 2 || sh[1] != 3 {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected (M, 3), got {}",
            shape_str(sh)
        )));
    }
    if sh[0] == 0 {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected (M, 3) with M >= 1, got (0, 3)"
        )));
    }
    Ok(())
}

/// The shape of an (N,) vector, naming `arg` and both sizes.
pub fn vector_shape<const N: usize>(arg: &str, sh: &[usize]) -> PyResult<()> {
    if sh.len() != 1 || sh[0] != N {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected ({N},), got {}",
            shape_str(sh)
        )));
    }
    Ok(())
}

/// N values, every one finite, naming `arg` and the first that is not.
fn finite_array<'a, const N: usize>(
    arg: &str,
    values: impl Iterator<Item = &'a f64>,
) -> PyResult<[f64; N]> {
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(values) {
        if !x.is_finite() {
            return Err(PyValueError::new_err(format!(
                "{arg}: contains a non-finite value ({x})"
            )));
        }
        *o = *x;
    }
    Ok(out)
}

/// A stack of images (n, rows, cols), naming `arg` and the dimensions it has.
pub fn stack_shape(arg: &str, sh: &[usize]) -> PyResult<[usize; 3]> {
    match sh {
        [n, rows, cols] => Ok([*n, *rows, *cols]),
        _ => Err(PyValueError::new_err(format!(
            "{arg}: expected (n, rows, cols), got {} dimensions",
            sh.len()
        ))),
    }
}

/// A per-image array of `len` values where `n` are needed, naming `arg` and both sizes.
pub fn per_image_len(arg: &str, len: usize, n: usize) -> PyResult<()> {
    if len != n {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected ({n},), got {len} values"
        )));
    }
    Ok(())
}

/// The data of a C-contiguous array of `what` (as_slice() alone would also take a
/// Fortran-ordered one), naming `arg`.
pub fn c_order<'a, T: numpy::Element>(
    arg: &str,
    a: &'a PyReadonlyArrayDyn<'_, T>,
    what: &str,
) -> PyResult<&'a [T]> {
    let err = || PyValueError::new_err(format!("{arg}: expected a C-contiguous {what} array"));
    if !a.is_c_contiguous() {
        return Err(err());
    }
    a.as_slice().map_err(|_| err())
}

/// An (M, 3) float64 array as rows (borrowed when C-contiguous); checks shape and
/// finiteness, naming `arg`.
pub fn points<'a>(arg: &str, a: &'a PyReadonlyArrayDyn<'_, f64>) -> PyResult<Cow<'a, [[f64; 3]]>> {
    let out = rows(arg, a)?;
    crate::kinematics::check_points(arg, &out).map_err(to_py)?;
    Ok(out)
}

/// An (M, 3) float64 array as rows, checking the shape only (the core checks finiteness):
/// a C-contiguous array is borrowed as it is, any other layout is copied once.
/// As with numpy's own kernels, which also drop the GIL, a caller that writes to the
/// array from another thread during the call gets whatever values the core happened to read.
pub fn rows<'a>(arg: &str, a: &'a PyReadonlyArrayDyn<'_, f64>) -> PyResult<Cow<'a, [[f64; 3]]>> {
    rows_shape(arg, a.shape())?;
    // as_slice() also takes a Fortran-ordered array, whose flat order is not rows: ask for C.
    if a.is_c_contiguous() {
        if let Ok(flat) = a.as_slice() {
            return Ok(Cow::Borrowed(flat.as_chunks::<3>().0));
        }
    }
    let v = a
        .as_array()
        .into_dimensionality::<Ix2>()
        .map_err(|e| PyValueError::new_err(format!("{arg}: {e}")))?;
    Ok(Cow::Owned(
        v.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect(),
    ))
}

/// A float64 vector of fixed length N, finite, naming `arg`.
pub fn vector<const N: usize>(arg: &str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<[f64; N]> {
    let v = a.as_array();
    vector_shape::<N>(arg, v.shape())?;
    finite_array(arg, v.iter())
}

/// A 1-D float64 array of any length (copied), finite, naming `arg`.
pub fn vec1(arg: &str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Vec<f64>> {
    let v = a.as_array();
    if v.ndim() != 1 {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected a 1-D array, got {}",
            shape_str(v.shape())
        )));
    }
    let out: Vec<f64> = v.iter().copied().collect();
    crate::error::check_finite(arg, &out).map_err(to_py)?;
    Ok(out)
}

/// Any array-like as a float64 array: a float64 ndarray is read as it is (no copy), anything
/// else goes through `numpy.asarray(obj, dtype="float64")` (lists, other dtypes), and what
/// numpy cannot convert is a `TypeError` naming `arg`.
pub fn any_array<'py>(
    arg: &str,
    obj: &Bound<'py, PyAny>,
) -> PyResult<PyReadonlyArrayDyn<'py, f64>> {
    if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
        if let Ok(r) = a.try_readonly() {
            return Ok(r);
        }
    }
    let py = obj.py();
    let type_name = obj
        .get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "?".into());
    let conv = py
        .import("numpy")?
        .call_method1("asarray", (obj, "float64"))
        .map_err(|e| {
            PyTypeError::new_err(format!(
                "{arg}: expected an array of numbers, got {type_name} ({e})"
            ))
        })?;
    let a = conv.cast_into::<PyArrayDyn<f64>>().map_err(|_| {
        PyTypeError::new_err(format!(
            "{arg}: expected an array of numbers, got {type_name}"
        ))
    })?;
    a.try_readonly()
        .map_err(|e| PyValueError::new_err(format!("{arg}: {e}")))
}

/// An input array-like as a float64 ndarray handle: the array itself when it is one, else
/// `numpy.asarray(obj, dtype="float64")` (a `TypeError` naming `arg` when numpy cannot).
/// Read with [`rows_of`] / [`vector_of`], which skip numpy's borrow tracking (~0.5 us of the
/// FK at M = 660).
pub fn input<'py>(arg: &str, obj: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
        return Ok(a.clone());
    }
    let py = obj.py();
    let type_name = obj
        .get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "?".into());
    let conv = py
        .import("numpy")?
        .call_method1("asarray", (obj, "float64"))
        .map_err(|e| {
            PyTypeError::new_err(format!(
                "{arg}: expected an array of numbers, got {type_name} ({e})"
            ))
        })?;
    conv.cast_into::<PyArrayDyn<f64>>().map_err(|_| {
        PyTypeError::new_err(format!(
            "{arg}: expected an array of numbers, got {type_name}"
        ))
    })
}

/// [`rows`] of an [`input`] handle, read without numpy's borrow tracking.
///
/// Sound because the bindings only read their inputs and never hold a mutable borrow of an
/// array while a call reads it (their outputs are fresh arrays); as with numpy's own kernels,
/// a caller that writes to the array from another thread during a call that released the GIL
/// gets whatever values the core happened to read.
pub fn rows_of<'a>(arg: &str, a: &'a Bound<'_, PyArrayDyn<f64>>) -> PyResult<Cow<'a, [[f64; 3]]>> {
    rows_shape(arg, a.shape())?;
    if a.is_c_contiguous() {
        // SAFETY: see the function's docs (read only, no mutable borrow alive).
        if let Ok(flat) = unsafe { a.as_slice() } {
            return Ok(Cow::Borrowed(flat.as_chunks::<3>().0));
        }
    }
    // SAFETY: as above; the view is dropped before this function returns.
    let v = unsafe { a.as_array() };
    Ok(Cow::Owned(
        v.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect(),
    ))
}

/// [`vector`] of an [`input`] handle, read without numpy's borrow tracking (see [`rows_of`]).
pub fn vector_of<const N: usize>(arg: &str, a: &Bound<'_, PyArrayDyn<f64>>) -> PyResult<[f64; N]> {
    vector_shape::<N>(arg, a.shape())?;
    // SAFETY: see rows_of; the view is dropped before this function returns.
    let v = unsafe { a.as_array() };
    finite_array(arg, v.iter())
}
