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
    input(arg, obj)?
        .try_readonly()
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

// ----------------------------------------------------------------------------------------
// Checks of the topic modules' arguments: one function per kind of argument, each naming
// the argument, what it expects and what it got, so that the bindings only convert and call.

/// A finite scalar, naming `arg`.
pub fn finite_scalar(arg: &str, x: f64) -> PyResult<f64> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(PyValueError::new_err(format!(
            "{arg}: must be finite, got {x}"
        )))
    }
}

/// The shape `sh` equals `want`, naming `arg`, the expected shape (with `note`, e.g. " on the
/// surface grid") and the one it has.
pub fn same_shape(arg: &str, sh: &[usize], want: &[usize], note: &str) -> PyResult<()> {
    if sh != want {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected {}{note}, got {}",
            shape_str(want),
            shape_str(sh)
        )));
    }
    Ok(())
}

/// Every length in `lens` equal, naming each argument and its length under `what`.
pub fn equal_lengths(what: &str, lens: &[(&str, usize)]) -> PyResult<usize> {
    let n = lens.first().map_or(0, |l| l.1);
    if lens.iter().any(|l| l.1 != n) {
        let parts: Vec<String> = lens.iter().map(|(a, l)| format!("{a} {l}")).collect();
        return Err(PyValueError::new_err(format!(
            "{what}: the lengths differ ({})",
            parts.join(", ")
        )));
    }
    Ok(n)
}

/// The common batch size of arguments of batch size 1 or n, naming the one that differs.
pub fn batch_size(lens: &[(&str, usize)]) -> PyResult<usize> {
    let Some(&(big, n)) = lens.iter().max_by_key(|l| l.1) else {
        return Ok(1);
    };
    for (arg, len) in lens {
        if *len != 1 && *len != n {
            return Err(PyValueError::new_err(format!(
                "{arg}: batch size {len} does not match the batch size {n} of {big}"
            )));
        }
    }
    Ok(n)
}

/// The two items of a pair argument (a tuple or list of two, not a string), or a ValueError
/// naming `arg` and saying what was expected.
pub fn pair<'py>(
    arg: &str,
    what: &str,
    obj: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let bad = || PyValueError::new_err(format!("{arg}: expected {what}"));
    if obj.is_instance_of::<pyo3::types::PyString>() || obj.len().map_err(|_| bad())? != 2 {
        return Err(bad());
    }
    Ok((
        obj.get_item(0).map_err(|_| bad())?,
        obj.get_item(1).map_err(|_| bad())?,
    ))
}

/// A (N,) bound vector: NaN rejected, +-inf allowed (no bound), naming `arg`.
pub fn bound_vector<const N: usize>(
    arg: &str,
    a: &PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<[f64; N]> {
    let v = a.as_array();
    vector_shape::<N>(arg, v.shape())?;
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(v.iter()) {
        if x.is_nan() {
            return Err(PyValueError::new_err(format!(
                "{arg}: contains NaN (use +-inf for no bound)"
            )));
        }
        *o = *x;
    }
    Ok(out)
}

/// Rows of K from row-major values, each finite, naming `arg` and the first bad row.
fn finite_rows_of<const K: usize>(
    arg: &str,
    values: impl Iterator<Item = f64>,
    n: usize,
) -> PyResult<Vec<[f64; K]>> {
    let mut out = Vec::with_capacity(n);
    let mut row = [0.0; K];
    for (i, x) in values.enumerate() {
        row[i % K] = x;
        if i % K == K - 1 {
            if let Some(bad) = row.iter().find(|x| !x.is_finite()) {
                return Err(PyValueError::new_err(format!(
                    "{arg}: row {} holds a non-finite value ({bad})",
                    i / K
                )));
            }
            out.push(row);
        }
    }
    Ok(out)
}

/// An (N, K) float64 array as N finite rows (N may be 0; any layout, copied), naming `arg`.
pub fn finite_rows<const K: usize>(
    arg: &str,
    a: &PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<Vec<[f64; K]>> {
    let v = a.as_array();
    match v.shape() {
        [n, k] if *k == K => finite_rows_of::<K>(arg, v.iter().copied(), *n),
        sh => Err(PyValueError::new_err(format!(
            "{arg}: expected (N, {K}), got {}",
            shape_str(sh)
        ))),
    }
}

/// One (K,) vector or a batch (N, K) of them, finite, naming `arg`.
pub fn one_or_batch<const K: usize>(
    arg: &str,
    a: &PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<Vec<[f64; K]>> {
    let v = a.as_array();
    match v.shape() {
        [k] if *k == K => finite_rows_of::<K>(arg, v.iter().copied(), 1),
        [_, k] if *k == K => finite_rows::<K>(arg, a),
        sh => Err(PyValueError::new_err(format!(
            "{arg}: expected ({K},) or (N, {K}), got {}",
            shape_str(sh)
        ))),
    }
}

/// Linear constraint rows (A_i, b_i): A (k, 6) and b (k,), each row finite, naming `a_arg`,
/// `b_arg` and the row; with `single`, one row may also be given as A (6,) and a scalar b.
pub fn linear_rows(
    a_arg: &str,
    a: &PyReadonlyArrayDyn<'_, f64>,
    b_arg: &str,
    b: &PyReadonlyArrayDyn<'_, f64>,
    single: bool,
) -> PyResult<Vec<([f64; 6], f64)>> {
    let (av, bv) = (a.as_array(), b.as_array());
    let k = match av.shape() {
        [6] if single => 1,
        [k, 6] => *k,
        sh => {
            return Err(PyValueError::new_err(format!(
                "{a_arg}: expected (k, 6), got {}",
                shape_str(sh)
            )))
        }
    };
    let b_ok = match bv.shape() {
        [] => single && k == 1,
        [n] => *n == k,
        _ => false,
    };
    if !b_ok {
        return Err(PyValueError::new_err(format!(
            "{b_arg}: expected ({k},) to match {a_arg}, got {}",
            shape_str(bv.shape())
        )));
    }
    let rows = finite_rows_of::<6>(a_arg, av.iter().copied(), k)?;
    let mut out = Vec::with_capacity(k);
    for (i, (r, &bi)) in rows.into_iter().zip(bv.iter()).enumerate() {
        if !bi.is_finite() {
            return Err(PyValueError::new_err(format!(
                "{b_arg}: row {i} holds a non-finite value ({bi})"
            )));
        }
        out.push((r, bi));
    }
    Ok(out)
}

/// (N, M, 3) or (M, 3) as N point sets of M >= 1 rows (shapes checked here, finiteness by
/// the core), naming `arg`.
pub fn point_sets(arg: &str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Vec<Vec<[f64; 3]>>> {
    let v = a.as_array();
    match v.shape() {
        [_, _] => Ok(vec![rows(arg, a)?.into_owned()]),
        [_, m, 3] if *m > 0 => Ok(v
            .outer_iter()
            .map(|set| set.outer_iter().map(|r| [r[0], r[1], r[2]]).collect())
            .collect()),
        sh => Err(PyValueError::new_err(format!(
            "{arg}: expected (M, 3) or (N, M, 3) with M >= 1, got {}",
            shape_str(sh)
        ))),
    }
}

/// A C-contiguous 2-D float64 array (a height map (ny, nx)) as its flat row-major data and
/// its two sizes, naming `arg`.
pub fn map2<'a>(
    arg: &str,
    a: &'a PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<(&'a [f64], usize, usize)> {
    let sh = a.shape();
    let [ny, nx] = sh else {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected a (ny, nx) array, got {} dimensions",
            sh.len()
        )));
    };
    let (ny, nx) = (*ny, *nx);
    Ok((c_order(arg, a, "float64")?, ny, nx))
}

/// A 2-D float64 array of any layout as a row-major copy and its (rows, cols), naming `arg`.
pub fn matrix(arg: &str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<(Vec<f64>, usize, usize)> {
    let v = a.as_array();
    let [rows, cols] = *v.shape() else {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected a 2-D (rows, cols) array, got shape {}",
            shape_str(v.shape())
        )));
    };
    // Row-major copy: values[i, j] -> flat i * cols + j, whatever the strides.
    Ok((v.iter().copied().collect(), rows, cols))
}

/// An (N, K) integer array of non-negative indices as rows, naming `arg` and the bad row.
pub fn index_rows<const K: usize>(
    arg: &str,
    a: &PyReadonlyArrayDyn<'_, i64>,
) -> PyResult<Vec<[usize; K]>> {
    let t = a.as_array();
    let n = match t.shape() {
        [n, k] if *k == K => *n,
        sh => {
            return Err(PyValueError::new_err(format!(
                "{arg}: expected (T, {K}), got {}",
                shape_str(sh)
            )))
        }
    };
    let mut out = Vec::with_capacity(n);
    for (k, row) in t.outer_iter().enumerate() {
        let mut idx = [0usize; K];
        for (x, &i) in idx.iter_mut().zip(row.iter()) {
            *x = usize::try_from(i).map_err(|_| {
                PyValueError::new_err(format!("{arg}: row {k} has a negative index {i}"))
            })?;
        }
        out.push(idx);
    }
    Ok(out)
}

/// A fresh (rows, cols) numpy array from the core's row-major output (a size mismatch is a
/// bug of the core, raised as RuntimeError naming `what`).
pub fn array2<'py, T: numpy::Element>(
    py: Python<'py>,
    what: &str,
    shape: (usize, usize),
    v: Vec<T>,
) -> PyResult<Bound<'py, numpy::PyArray2<T>>> {
    use numpy::IntoPyArray;
    numpy::ndarray::Array2::from_shape_vec(shape, v)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| PyRuntimeError::new_err(format!("{what}: {e}")))
}

/// A fresh (N, K) numpy array from the core's rows, naming `what` on a (buggy) size mismatch.
pub fn rows_array<'py, const K: usize>(
    py: Python<'py>,
    what: &str,
    v: Vec<[f64; K]>,
) -> PyResult<Bound<'py, numpy::PyArray2<f64>>> {
    let n = v.len();
    array2(py, what, (n, K), v.into_iter().flatten().collect())
}

/// A fresh (n, rows, cols) numpy array from the core's row-major output, naming `what` on a
/// (buggy) size mismatch.
pub fn array3<'py, T: numpy::Element>(
    py: Python<'py>,
    what: &str,
    shape: (usize, usize, usize),
    v: Vec<T>,
) -> PyResult<Bound<'py, numpy::PyArray3<T>>> {
    use numpy::IntoPyArray;
    numpy::ndarray::Array3::from_shape_vec(shape, v)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| PyRuntimeError::new_err(format!("{what}: {e}")))
}

/// Integer entries that are all >= 0, naming `arg` and the first negative one.
pub fn non_negative(arg: &str, v: &[i64]) -> PyResult<()> {
    match v.iter().position(|&p| p < 0) {
        Some(i) => Err(PyValueError::new_err(format!(
            "{arg}: entry {i} is negative ({})",
            v[i]
        ))),
        None => Ok(()),
    }
}
