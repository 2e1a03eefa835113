"""Issue 13, classes 4, 5 and 8: non-finite results, layouts, errors that name what is wrong.

Class 4: parameters a float64 evaluation cannot carry are refused at construction, and no
entry point returns NaN/inf without an error (the Rust side has its own unit tests).
Class 5: any memory layout of a valid B-scan is accepted. Class 8: spec-valid extreme
scan.json values, deep JSON, binary files and mistyped fields give errors naming the file
and the field.
"""

import json

import numpy as np
import pytest

import cavityplan
from cavityplan import DepthModel, GridDepth, laser_plane, normal_equations, predict_cavity
from cavityplan.oct import read_scan, reconstruct
from cavityplan.oct.surface import detect_surface, detect_surfaces
from cavityplan.simulate.synthetic import synthetic_stack

GOOD = dict(w1=[-2.5], b1=[0.3], w2=[1.1], b2=0.05, s_range=[0.0, 1.5], d_range=[0.0, 0.8])


def _model(**changes):
    p = GOOD | changes
    return DepthModel(p["w1"], p["b1"], p["w2"], p["b2"], p["s_range"], p["d_range"])


# ----------------------------------------------------------------------------- class 4


@pytest.mark.parametrize(
    "changes, arg",
    [
        (dict(s_range=[0.0, 5e-324]), "s_range"),
        (dict(s_range=[-1e308, 1e308]), "s_range"),
        (dict(d_range=[-1e308, 1e308]), "d_range"),
        (dict(w2=[1e300], d_range=[0.0, 1e10]), "w2"),
        (dict(b2=1e300, d_range=[0.0, 1e10]), "w2"),
        (dict(w1=[1e300], w2=[1e10], s_range=[0.0, 1e-10]), "w1"),
    ],
)
def test_depth_model_refuses_parameters_it_cannot_evaluate(changes, arg):
    with pytest.raises(ValueError, match=f"^{arg}: .*float64"):
        _model(**changes)


def test_extreme_but_evaluable_models_stay_finite():
    s = np.array([-1e308, -1.0, 0.0, 0.7, 1e300, np.finfo(float).max])
    for m in (_model(w1=[0.0], b1=[0.4]), _model(w1=[1e300]), _model(w1=[0.0, 3.0], b1=[0.1, 0.2], w2=[0.5, 0.5])):
        assert np.all(np.isfinite(m(s))) and np.all(np.isfinite(m.derivative(s)))


def test_far_points_are_an_error_not_inf():
    m = _model()
    v = [0.0, 0.0, -1.0]
    far = np.array([[1e300, 1e300, 0.0]])
    with pytest.raises(RuntimeError, match="not finite"):
        predict_cavity(far, [0.0, 0.0, 0.0], v, m)
    with pytest.raises(RuntimeError, match="not finite"):
        cavityplan.cavity_jacobian(far, [0.0, 0.0, 0.0], v, m)
    with pytest.raises(RuntimeError, match="not finite"):
        normal_equations(far, far, [0.0, 0.0, 0.0], v, m)
    # direction whose squared norm overflows: refused by name, not a wrong s
    with pytest.raises(ValueError, match="direction"):
        predict_cavity(np.zeros((1, 3)), [0.0, 0.0, 0.0], [0.0, 1e200, -1e200], m)
    # a point far from a far centre: every output is finite or it raises
    try:
        c = predict_cavity(np.array([[1e150, 0.0, 0.0]]), [-1e150, 0.0, 0.0], v, m)
        assert np.all(np.isfinite(c.points)) and np.all(np.isfinite(c.s)) and np.all(np.isfinite(c.depth))
    except RuntimeError as exc:
        assert "not finite" in str(exc)


def test_laser_plane_of_huge_and_tiny_vectors():
    ref = laser_plane([0.0, 0.0, 0.0], [0.0, 1.0, -1.0])
    for scale in (1e200, 1e-7, 1e300):
        p = laser_plane([0.0, 0.0, 0.0], [0.0, scale, -scale])
        for a, b in ((p.u, ref.u), (p.w, ref.w)):
            np.testing.assert_allclose(a, b, atol=1e-15)
            assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-15)
    far = laser_plane([-1e308, 0.0, 0.0], [0.0, 0.0, -1.0])
    with pytest.raises(ValueError, match="points: row 0"):
        far.to_plane(np.array([[1e308, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="uw"):
        far.to_world(np.array([[-1e308, 0.0]]))


def test_grid_depth_tiny_step_and_far_grids():
    uw = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    d = np.array([0.1, 0.2, 0.3, 0.4])
    for step in (1e-300, 5e-324, 1e-6):
        with pytest.raises(ValueError, match="^step: .*nodes"):
            GridDepth.from_points(uw, d, step=step)
    g = GridDepth.from_points(uw, d, step=0.25)
    assert g.u[0] <= 0.0 and g.u[-1] >= 1.0 and g.values.max() == pytest.approx(0.4)
    with pytest.raises(ValueError, match="^step"):
        GridDepth(np.zeros((3, 3)), [1.7e308, 0.0], 1e308)


def test_depth_of_cut_far_points():
    with pytest.raises(ValueError, match="post_points: row 0"):
        cavityplan.depth_of_cut(np.array([[1e308, 0.0, 0.0]]), [-1e308, 0.0, 0.0], [1.0, 0.0, 1.0], [0.0, 0.0, -1.0])


# ----------------------------------------------------------------------------- class 5


def test_any_memory_layout_of_a_bscan():
    d = synthetic_stack(n_bscans=3, rows=80, cols=48, seed=3)
    imgs = d["images"]
    for method in ("robust", "argmax"):
        ref = detect_surfaces(imgs, method)
        for view in (np.asfortranarray(imgs), np.ascontiguousarray(imgs[:, :, ::-1])[:, :, ::-1], imgs.astype(">f4")):
            np.testing.assert_array_equal(detect_surfaces(view, method), ref)
        one = detect_surface(np.asfortranarray(imgs[1]), method)
        np.testing.assert_array_equal(one, ref[1])
    with pytest.raises(ValueError, match="^image: "):
        detect_surface(np.zeros((4, 3, 2)))
    with pytest.raises(ValueError, match="^image: "):
        detect_surface(np.asfortranarray(np.full((10, 8), 3.0)))


# ----------------------------------------------------------------------------- class 8


@pytest.mark.parametrize(
    "field, value",
    [
        ("lateral_spacing_mm", 1e308),
        ("bscan_spacing_mm", 1e308),
        ("axial_spacing_mm", 1e308),
        ("lateral_spacing_mm", 5e-324),
        ("origin_mm", [1e308, 0.0, 0.0]),
        ("origin_mm", [0.0, -1e308, 0.0]),
        ("origin_mm", [0.0, 0.0, 1e308]),
    ],
)
def test_spec_valid_extreme_scan_values_are_named(scan, tmp_path, field, value):
    import shutil

    d = tmp_path / "s"
    shutil.copytree(scan, d)
    meta = json.loads((d / "scan.json").read_text())
    meta[field] = value
    (d / "scan.json").write_text(json.dumps(meta))
    s = read_scan(d)  # valid in the format: it reads
    with pytest.raises(ValueError, match=rf"scan.json: {field}(\[\d\])?: "):
        reconstruct(s)


def test_deep_and_binary_json_files(scan, tmp_path):
    import shutil

    from cavityplan.oct import ScanFormatError, read_dataset
    from cavityplan.simulate import read_truth

    deep = "[" * 100_000 + "]" * 100_000
    m = tmp_path / "m.json"
    for content, match in ((deep, "nested too deeply"), (b"\x89PNG\r\n\x1a\n\x00\xff\xfe", "not a text"), ("{", "not valid JSON")):
        m.write_bytes(content.encode() if isinstance(content, str) else content)
        with pytest.raises(ValueError, match=f"m.json: .*{match}"):
            DepthModel.load(m)
        d = tmp_path / f"s{len(list(tmp_path.iterdir()))}"
        shutil.copytree(scan, d)
        (d / "scan.json").write_bytes(m.read_bytes())
        with pytest.raises(ScanFormatError, match="scan.json"):
            read_scan(d)
        (d / "dataset.json").write_bytes(m.read_bytes())
        with pytest.raises(ScanFormatError, match="dataset.json"):
            read_dataset(d)
        (d / "truth.json").write_bytes(m.read_bytes())
        with pytest.raises(ValueError, match="truth.json"):
            read_truth(d)
        from cavityplan.simulate.multishot import read_plan

        with pytest.raises(ValueError, match="m.json: "):
            read_plan(m)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("hidden", "1", "'hidden' must be an integer"),
        ("hidden", True, "'hidden' must be an integer"),
        ("hidden", 2, "'hidden' is 2 but w1 has 1"),
        ("w1", ["a"], "'w1' must be a list of numbers"),
        ("w1", "abc", "'w1' must be a list of numbers"),
        ("b2", "0.1", "'b2' must be a number"),
        ("s_range", [0, 5e-324], "s_range: .*float64"),
    ],
)
def test_model_file_fields_are_named(tmp_path, field, value, match):
    m = _model()
    d = m.to_dict()
    d[field] = value
    p = tmp_path / "m.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=f"m.json: .*{match}"):
        DepthModel.load(p)


def test_grid_depth_of_strings_names_the_argument():
    with pytest.raises(TypeError, match="^values: "):
        GridDepth([["a", "b"], ["c", "d"]], [0.0, 0.0], 0.1)
    with pytest.raises(TypeError, match="^origin: "):
        GridDepth(np.zeros((2, 2)), ["x", 0.0], 0.1)
    with pytest.raises(TypeError, match="^step: "):
        GridDepth(np.zeros((2, 2)), [0.0, 0.0], "big")
