//! Bindings of [`crate::resection`]: composed prediction (and, later, the resection planner).
//! Height maps arrive as C-contiguous (ny, nx) float64 arrays (row i = y[i], column j = x[j],
//! as in the spec's files) with the grid as (x0, y0, dx, dy); `cavityplan.resection` checks
//! and converts them.

use super::convert::{array2, detached, equal_lengths, map2, rows, same_shape};
use super::depth::PyDepthNet;
use crate::depth::DepthNet;
use crate::resection::plan::{plan, Problem, Settings};
use crate::resection::{compose, height_map, Grid, Params, Shot};
use numpy::{PyArray2, PyReadonlyArrayDyn};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

pub fn shots_from(
    centers: &PyReadonlyArrayDyn<'_, f64>,
    directions: &PyReadonlyArrayDyn<'_, f64>,
    models: &[i64],
) -> PyResult<Vec<Shot>> {
    if models.is_empty() {
        return Ok(vec![]);
    }
    let c = rows("centers", centers)?;
    let d = rows("directions", directions)?;
    equal_lengths(
        "shots",
        &[
            ("centers", c.len()),
            ("directions", d.len()),
            ("models", models.len()),
        ],
    )?;
    let mut out = Vec::with_capacity(models.len());
    for k in 0..models.len() {
        if models[k] < 0 {
            return Err(PyValueError::new_err(format!(
                "shots[{k}].model: must be >= 0, got {}",
                models[k]
            )));
        }
        out.push(Shot {
            axis_point: c[k],
            direction: d[k],
            model: models[k] as usize,
        });
    }
    Ok(out)
}

pub fn nets_from(models: &[PyRef<'_, PyDepthNet>]) -> Vec<DepthNet> {
    models.iter().map(|m| m.inner.clone()).collect()
}

type Predicted<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>, f64);

/// The surface after a shot sequence: (height map (ny, nx), where each beam axis met the surface
/// it acted on (N, 3; NaN when it missed), largest sideways displacement of a point (mm)).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn predict_shots<'py>(
    py: Python<'py>,
    grid: (f64, f64, f64, f64),
    z: PyReadonlyArrayDyn<'py, f64>,
    centers: PyReadonlyArrayDyn<'py, f64>,
    directions: PyReadonlyArrayDyn<'py, f64>,
    models: Vec<i64>,
    nets: Vec<PyRef<'py, PyDepthNet>>,
) -> PyResult<Predicted<'py>> {
    let (zs, ny, nx) = map2("z", &z)?;
    let shots = shots_from(&centers, &directions, &models)?;
    let nets = nets_from(&nets);
    let (out, hits, side) = detached(py, move || {
        let g = Grid::new(grid.0, grid.1, grid.2, grid.3, nx, ny)?;
        let refs: Vec<&DepthNet> = nets.iter().collect();
        let reach: Vec<f64> = nets.iter().map(crate::resection::reach_radius).collect();
        let c = compose(&g, zs, &shots, &refs, &reach, Params::None, true)?;
        let hm = height_map(&g, &c);
        let hits: Vec<f64> = c
            .hits
            .iter()
            .flat_map(|h| h.unwrap_or([f64::NAN; 3]))
            .collect();
        Ok((hm, hits, c.max_sideways))
    })?;
    let n = models.len();
    let a = array2(py, "predict_shots", (ny, nx), out)?;
    let h = array2(py, "predict_shots", (n, 3), hits)?;
    Ok((a, h, side))
}

/// Reach radius (mm) of a depth model: beyond it a shot leaves the surface alone.
#[pyfunction]
fn reach_radius(net: PyRef<'_, PyDepthNet>) -> f64 {
    crate::resection::reach_radius(&net.inner)
}

/// The resection planner (see `crate::resection::plan`). Target and floor are on the surface's
/// grid (NaN: absent). Returns a dict that `cavityplan.resection` wraps in `ResectionPlan`.
#[pyfunction]
#[pyo3(signature = (grid, z, target, floor, nets, *, max_shots, max_tilt_deg, floor_margin, overcut_weight, delta, min_gain, max_iter, refine_iter, reseat_passes, ftol=None, lookahead=0))]
#[allow(clippy::too_many_arguments)]
fn plan_resection<'py>(
    py: Python<'py>,
    grid: (f64, f64, f64, f64),
    z: PyReadonlyArrayDyn<'py, f64>,
    target: PyReadonlyArrayDyn<'py, f64>,
    floor: Option<PyReadonlyArrayDyn<'py, f64>>,
    nets: Vec<PyRef<'py, PyDepthNet>>,
    max_shots: usize,
    max_tilt_deg: f64,
    floor_margin: f64,
    overcut_weight: f64,
    delta: f64,
    min_gain: Option<f64>,
    max_iter: usize,
    refine_iter: usize,
    reseat_passes: usize,
    ftol: Option<f64>,
    lookahead: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let (zs, ny, nx) = map2("z", &z)?;
    let (ts, tny, tnx) = map2("target", &target)?;
    same_shape("target", &[tny, tnx], &[ny, nx], " (the shape of z)")?;
    let fs = match &floor {
        Some(f) => {
            let (fs, fny, fnx) = map2("floor", f)?;
            same_shape("floor", &[fny, fnx], &[ny, nx], " (the shape of z)")?;
            Some(fs)
        }
        None => None,
    };
    let nets = nets_from(&nets);
    let settings = Settings {
        max_shots,
        max_tilt_deg,
        floor_margin,
        overcut_weight,
        delta,
        min_gain,
        max_iter,
        refine_iter,
        reseat_passes,
        lookahead,
        ftol: ftol.unwrap_or(Settings::default().ftol),
        ..Settings::default()
    };
    let r = detached(py, move || {
        let g = Grid::new(grid.0, grid.1, grid.2, grid.3, nx, ny)?;
        let models: Vec<&DepthNet> = nets.iter().collect();
        let p = Problem {
            grid: g,
            surface: zs,
            target: ts,
            floor: fs,
            models,
        };
        plan(&p, &settings)
    })?;
    let d = PyDict::new(py);
    let n = r.shots.len();
    let mut axis = Vec::with_capacity(3 * n);
    let mut dirs = Vec::with_capacity(3 * n);
    let mut centers = Vec::with_capacity(3 * n);
    let mut models = Vec::with_capacity(n);
    for s in &r.shots {
        axis.extend_from_slice(&s.shot.axis_point);
        dirs.extend_from_slice(&s.shot.direction);
        centers.extend_from_slice(&s.center);
        models.push(s.shot.model);
    }
    let arr = |v: Vec<f64>, r: usize, c: usize| array2(py, "plan_resection", (r, c), v);
    d.set_item("axis_points", arr(axis, n, 3)?)?;
    d.set_item("directions", arr(dirs, n, 3)?)?;
    d.set_item("centers", arr(centers, n, 3)?)?;
    d.set_item("models", models)?;
    d.set_item("predicted", arr(r.predicted, ny, nx)?)?;
    d.set_item("status", r.status.name())?;
    d.set_item("success", r.success)?;
    d.set_item("message", r.message)?;
    d.set_item("nit", r.nit)?;
    d.set_item("nfev", r.nfev)?;
    d.set_item("insertions", r.insertions)?;
    d.set_item("removals", r.removals)?;
    d.set_item("reseats", r.reseats)?;
    d.set_item("lookaheads", r.lookaheads)?;
    d.set_item("qp_solves", r.qp_solves)?;
    d.set_item("cost", r.cost)?;
    d.set_item("cost_empty", r.cost_empty)?;
    d.set_item("min_constraint_slack", r.min_constraint_slack)?;
    d.set_item("unreachable_mm3", r.unreachable_mm3)?;
    d.set_item("min_gain", r.min_gain)?;
    d.set_item("time_s", r.time_s)?;
    let ph = PyDict::new(py);
    ph.set_item("insertion", r.phase_s.insertion)?;
    ph.set_item("compose", r.phase_s.compose)?;
    ph.set_item("evaluate", r.phase_s.evaluate)?;
    ph.set_item("normal_equations", r.phase_s.normal_equations)?;
    ph.set_item("qp", r.phase_s.qp)?;
    d.set_item("phase_s", ph)?;
    Ok(d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(plan_resection, m)?)?;
    m.add_function(wrap_pyfunction!(predict_shots, m)?)?;
    m.add_function(wrap_pyfunction!(reach_radius, m)?)?;
    Ok(())
}
