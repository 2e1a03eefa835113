"""Hypothesis properties of the public Python entry points and CLIs (issue 13).

``plan``, ``plan_many`` and ``volume_metrics`` have their own properties (helper boundary).
Random valid inputs must keep the documented invariants (closed forms, numpy references,
central differences); hostile inputs must raise a named error (ValueError/TypeError whose
message starts with the argument or the file), never another exception, a NaN or a panic.

Deterministic: every property runs ``derandomize=True`` with a fixed ``max_examples``
(stated per test; at most 2 210 generated cases in all), no deadline. Time on the reference machine:
see docs/hardening.md (``python -m pytest -q tests/package/test_properties.py --durations=0``).
"""

import contextlib
import io
import json
import math
import shutil
import string
import tempfile
from pathlib import Path

import numpy as np
import pytest
from conftest import central_differences
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from cavityplan import (
    DepthModel,
    GridDepth,
    HeightMap,
    RadialDepth,
    _files,
    cavity_jacobian,
    depth_of_cut,
    laser_plane,
    normal_equations,
    predict_cavity,
)

PROFILE = dict(derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def prop(n: int):
    """Hypothesis settings of one property: n generated cases, derandomised."""
    return settings(max_examples=n, **PROFILE)


finite = st.floats(allow_nan=False, allow_infinity=False)
moderate = st.floats(-3.0, 3.0, allow_nan=False)
# Every magnitude from subnormal to near-overflow, both signs.
wide = st.one_of(finite, st.builds(lambda m, e: m * 10.0**e, st.floats(-9.9, 9.9), st.integers(-320, 307)))
hostile_scalar = st.sampled_from([float("nan"), float("inf"), -float("inf")])
ARGS = ("w1", "b1", "w2", "b2", "s_range", "d_range")


def _named(exc: BaseException, names) -> bool:
    msg = str(exc)
    return any(msg.startswith(f"{n}:") or f": {n}:" in msg or f"'{n}'" in msg or f" {n}:" in msg for n in names)


@st.composite
def model_params(draw, values=moderate, hidden=None):
    h = draw(st.integers(1, 4) if hidden is None else hidden)
    vec = st.lists(values, min_size=h, max_size=h)
    s0 = draw(st.floats(-1.0, 1.0))
    d0 = draw(st.floats(-0.5, 0.5))
    return dict(
        w1=draw(vec),
        b1=draw(vec),
        w2=draw(vec),
        b2=draw(values),
        s_range=[s0, s0 + draw(st.floats(0.2, 3.0))],
        d_range=[d0, d0 + draw(st.floats(0.1, 2.0))],
    )


def _make(p):
    return DepthModel(p["w1"], p["b1"], p["w2"], p["b2"], p["s_range"], p["d_range"])


# ----------------------------------------------------------------------------- DepthModel


@prop(200)
@given(h=st.integers(1, 3), data=st.data())
def test_depth_model_any_finite_parameters_evaluate_finite_or_are_refused(h, data):
    """200 cases: parameters of any magnitude give a model whose f and f' are finite at every
    finite s (incl. +-1.8e308), or a ValueError naming the parameter."""
    vec = st.lists(wide, min_size=h, max_size=h)
    a, b = sorted(data.draw(st.lists(wide, min_size=2, max_size=2)))
    c, d = sorted(data.draw(st.lists(wide, min_size=2, max_size=2)))
    p = dict(w1=data.draw(vec), b1=data.draw(vec), w2=data.draw(vec), b2=data.draw(wide), s_range=[a, b], d_range=[c, d])
    try:
        m = _make(p)
    except ValueError as exc:
        assert _named(exc, ARGS), exc
        return
    s = np.array(data.draw(st.lists(wide, min_size=1, max_size=8)) + [0.0, -1.7e308, 1.7e308])
    assert np.all(np.isfinite(m(s))) and np.all(np.isfinite(m.derivative(s)))


@prop(100)
@given(p=model_params(), s=st.lists(st.floats(-2.0, 4.0), min_size=1, max_size=20))
def test_depth_model_formula_and_derivative(p, s):
    """100 cases: f against the written formula (numpy reference), f' against central differences."""
    m = _make(p)
    s = np.asarray(s)
    (s0, s1), (d0, d1) = p["s_range"], p["d_range"]
    x = (s - s0) / (s1 - s0) * 2 - 1
    y = np.tanh(np.outer(x, p["w1"]) + p["b1"]) @ np.asarray(p["w2"]) + p["b2"]
    np.testing.assert_allclose(m(s), (y + 1) / 2 * (d1 - d0) + d0, rtol=1e-12, atol=1e-12)
    h = 1e-6
    fd = (m(s + h) - m(s - h)) / (2 * h)
    np.testing.assert_allclose(m.derivative(s), fd, rtol=1e-5, atol=1e-6)


@prop(50)
@given(p=model_params(values=wide.filter(lambda v: abs(v) < 1e100), hidden=st.integers(1, 6)))
def test_depth_model_save_load_round_trip_is_exact(p):
    """50 cases: save then load gives bit-identical parameters and outputs."""
    m = _make(p)
    with tempfile.TemporaryDirectory() as d:
        path = m.save(Path(d) / "m.json")
        back = DepthModel.load(path)
        assert sorted(x.name for x in Path(d).iterdir()) == ["m.json"]
    assert back.params() == m.params()
    s = np.linspace(-1, 3, 7)
    np.testing.assert_array_equal(back(s), m(s))


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=5),
    lambda ch: st.lists(ch, max_size=3) | st.dictionaries(st.text(max_size=4), ch, max_size=3),
    max_leaves=8,
)


def _write_json(path, obj) -> bool:
    """Writes ``obj`` as JSON to ``path``; False when it has no JSON text (the case is then vacuous)."""
    try:
        text = json.dumps(obj)
    except (ValueError, OverflowError):
        return False
    path.write_text(text)
    return True


@prop(150)
@given(field=st.sampled_from(["format", "version", "hidden", *ARGS, "absorption_length_mm", "fit_info"]), value=json_values)
def test_model_file_with_any_field_value_loads_or_names_the_field(field, value):
    """150 cases: any JSON value in any field of a model file: a valid model or a ValueError naming it."""
    m = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    d = m.to_dict()
    d[field] = value
    try:
        text = json.dumps(d, allow_nan=True)
    except (ValueError, OverflowError):
        return
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "m.json"
        p.write_text(text)
        try:
            back = DepthModel.load(p)
        except ValueError as exc:
            assert str(exc).startswith(str(p)), exc
            assert field in str(exc) or (field == "format" and "format" in str(exc)) or "version" in str(exc), exc
            return
    assert np.all(np.isfinite(back(np.linspace(0, 1.5, 5))))


# ----------------------------------------------------------------------------- kinematics


@st.composite
def configuration(draw, m_max=30):
    m = draw(st.integers(1, m_max))
    pts = np.array(draw(st.lists(st.tuples(moderate, moderate, st.floats(-0.5, 0.5)), min_size=m, max_size=m)))
    c = np.array(draw(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-0.3, 0.3))))
    v = np.array(draw(st.tuples(st.floats(-0.8, 0.8), st.floats(-0.8, 0.8), st.floats(-1.5, -0.3))))
    return pts, c, v


@prop(80)
@given(cfg=configuration(), p=model_params())
def test_forward_kinematics_against_numpy(cfg, p):
    """80 cases: q = p + f(s) v with s the distance to the axis (numpy reference)."""
    pts, c, v = cfg
    m = _make(p)
    out = predict_cavity(pts, c, v, m)
    a = pts - c
    e = a - np.outer(a @ v / (v @ v), v)
    s = np.linalg.norm(e, axis=1)
    np.testing.assert_allclose(out.s, s, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out.depth, m(s), rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(out.points, pts + out.depth[:, None] * v, rtol=1e-12, atol=1e-12)


@prop(40)
@given(cfg=configuration(m_max=8), p=model_params())
def test_jacobian_and_normal_equations_against_central_differences(cfg, p):
    """40 cases: dq/dX against central differences; J^T J, J^T r and F against the dense products."""
    pts, c, v = cfg
    m = _make(p)
    a = pts - c
    s = np.linalg.norm(a - np.outer(a @ v / (v @ v), v), axis=1)
    assume(np.all(s > 1e-3))  # f(s) is not differentiable on the axis
    jac = cavity_jacobian(pts, c, v, m)
    for j, fd, _, _ in central_differences(pts, c, v, m):
        np.testing.assert_allclose(jac[:, :, j], fd, rtol=1e-5, atol=1e-6)
    targets = pts + 0.1
    jtj, jtr, cost = normal_equations(pts, targets, c, v, m)
    J = jac.reshape(-1, 6)
    r = (predict_cavity(pts, c, v, m).points - targets).ravel()
    np.testing.assert_allclose(jtj, J.T @ J, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(jtr, J.T @ r, rtol=1e-10, atol=1e-10)
    assert cost == pytest.approx(r @ r, rel=1e-12, abs=1e-14)


hostile_points = st.one_of(
    st.builds(lambda n: np.zeros((n, 2)), st.integers(0, 4)),
    st.builds(lambda n: np.zeros((0, 3)) if n == 0 else np.zeros(n), st.sampled_from([0, 1, 2, 4])),
    st.builds(lambda b, i: np.where(np.arange(9).reshape(3, 3) == i, b, 0.0), hostile_scalar, st.integers(0, 8)),
    st.just([["a", "b", "c"]]),
    st.just(None),
)


@prop(120)
@given(which=st.sampled_from(["pre_points", "center", "direction", "targets"]), bad=hostile_points, big=st.booleans())
def test_kinematics_hostile_inputs_raise_named_errors(which, bad, big):
    """120 cases: wrong shapes, NaN/inf, strings, None, empty arrays or a zero direction: the argument is named."""
    m = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    args = dict(pre_points=np.zeros((3, 3)) + [0.1, 0.2, 0.0], center=np.zeros(3), direction=np.array([0.0, 0.0, -1.0]), targets=np.zeros((3, 3)))
    if which in ("center", "direction") and isinstance(bad, np.ndarray) and bad.shape == (3, 3):
        bad = bad[np.argwhere(~np.isfinite(bad))[0][0]]  # the (3,) row holding the NaN/inf
    args[which] = bad
    with pytest.raises((ValueError, TypeError)) as e:
        if which == "targets":
            normal_equations(args["pre_points"], args["targets"], args["center"], args["direction"], m)
        else:
            predict_cavity(args["pre_points"], args["center"], args["direction"], m, jacobian=big)
    assert _named(e.value, [which]), e.value


@prop(120)
@given(p=st.tuples(wide, wide, wide), c=st.tuples(wide, wide, wide), v=st.tuples(wide, wide, wide))
def test_kinematics_extreme_finite_inputs_are_finite_or_raise(p, c, v):
    """120 cases: coordinates of any magnitude: every output finite, or a named ValueError / RuntimeError."""
    m = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    try:
        out = predict_cavity(np.array([p]), c, v, m, jacobian=True)
    except ValueError as exc:
        assert _named(exc, ["direction", "center", "pre_points"]), exc
        return
    except RuntimeError as exc:
        assert "not finite" in str(exc)
        return
    for a in (out.points, out.depth, out.s, out.jacobian):
        assert np.all(np.isfinite(a))


# ----------------------------------------------------------------------------- laser plane, depth of cut, fields


@prop(120)
@given(v=st.tuples(wide, wide, wide), c=st.tuples(moderate, moderate, moderate), uw=st.lists(st.tuples(moderate, moderate), min_size=1, max_size=5))
def test_laser_plane_is_orthonormal_at_every_scale(v, c, uw):
    """120 cases: any finite direction: (u, w, -v) right-handed orthonormal, to_plane inverts to_world;
    or a ValueError naming 'direction' (norm below 1e-8)."""
    try:
        pl = laser_plane(c, v)
    except ValueError as exc:
        assert str(exc).startswith("direction:"), exc
        return
    u, w, d = pl.u, pl.w, pl.direction
    np.testing.assert_allclose([u @ u, w @ w, d @ d], 1.0, atol=1e-14)
    np.testing.assert_allclose([u @ w, u @ d, w @ d], 0.0, atol=1e-14)
    np.testing.assert_allclose(np.cross(u, w), -d, atol=1e-14)
    uw = np.array(uw)
    np.testing.assert_allclose(pl.to_plane(pl.to_world(uw, along=0.7)), uw, atol=1e-12)


@prop(100)
@given(
    pn=st.tuples(moderate, moderate, moderate),
    n=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(0.5, 1.0)),
    v=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-1.0, -0.5)),
    t=st.lists(st.floats(-1.0, 2.0), min_size=1, max_size=6),
    k=st.floats(1e-3, 1e3),
)
def test_depth_of_cut_closed_form(pn, n, v, t, k):
    """100 cases: a point t along the unit beam from the plane has depth t, whatever the lengths of n and v."""
    pn, n, v = np.array(pn), np.array(n), np.array(v)
    vu = v / np.linalg.norm(v)
    t = np.array(t)
    pts = pn + np.outer(t, vu)
    np.testing.assert_allclose(depth_of_cut(pts, pn, k * n, k * v), t, atol=1e-12)
    np.testing.assert_allclose(depth_of_cut(pts, pn, -n, v), t, atol=1e-12)


@prop(80)
@given(
    rows=st.integers(2, 6),
    cols=st.integers(2, 6),
    data=st.data(),
    origin=st.tuples(moderate, moderate),
    step=st.floats(1e-3, 1.0),
)
def test_grid_depth_interpolates_its_nodes_and_is_zero_outside(rows, cols, data, origin, step):
    """80 cases: GridDepth equals its values at the nodes, is bilinear at cell centres, 0 outside."""
    vals = np.array(data.draw(st.lists(moderate, min_size=rows * cols, max_size=rows * cols))).reshape(rows, cols)
    g = GridDepth(vals, origin, step)
    U, W = np.meshgrid(g.u, g.w)
    np.testing.assert_allclose(g(np.column_stack([U.ravel(), W.ravel()])), vals.ravel(), atol=1e-12)
    cu, cw = g.u[0] + 0.5 * step, g.w[0] + 0.5 * step
    np.testing.assert_allclose(g(np.array([[cu, cw]])), [vals[:2, :2].mean()], atol=1e-12)
    out = np.array([[g.u[0] - step, g.w[0]], [g.u[-1] + step, g.w[-1] + step]])
    np.testing.assert_array_equal(g(out), [0.0, 0.0])


@prop(50)
@given(a=st.floats(-1, 1), b=st.floats(-1, 1), c=st.floats(-1, 1), step=st.floats(0.05, 0.3), n=st.integers(6, 30), seed=st.integers(0, 2**32 - 1))
def test_grid_depth_from_points_reproduces_a_plane(a, b, c, step, n, seed):
    """50 cases: scattered samples of a linear depth are gridded exactly inside their hull, ``fill`` outside."""
    rng = np.random.default_rng(seed)
    uw = np.vstack([[[0, 0], [1, 0], [0, 1], [1, 1]], rng.uniform(0, 1, (n, 2))])
    g = GridDepth.from_points(uw, a * uw[:, 0] + b * uw[:, 1] + c, step=step, fill=-7.0)
    U, W = np.meshgrid(g.u, g.w)
    inside = (U >= 0) & (U <= 1) & (W >= 0) & (W <= 1)
    np.testing.assert_allclose(g.values[inside], (a * U + b * W + c)[inside], atol=1e-9)
    assert np.all(g.values[~inside] == -7.0)


@prop(60)
@given(p=model_params(), off=st.tuples(moderate, moderate), scale=st.floats(0.0, 3.0), uw=st.lists(st.tuples(moderate, moderate), min_size=1, max_size=8))
def test_radial_depth_is_the_model_about_its_offset(p, off, scale, uw):
    """60 cases: RadialDepth(model, offset, scale)(uw) = scale f(|uw - offset|)."""
    m = _make(p)
    uw = np.array(uw)
    np.testing.assert_allclose(RadialDepth(m, off, scale=scale)(uw), scale * m(np.linalg.norm(uw - off, axis=1)), rtol=1e-12, atol=1e-12)


@prop(60)
@given(nx=st.integers(2, 7), ny=st.integers(2, 7), data=st.data(), dx=st.floats(0.01, 1.0), dy=st.floats(0.01, 1.0), x0=moderate, y0=moderate)
def test_height_map_samples_its_nodes_and_round_trips(nx, ny, data, dx, dy, x0, y0):
    """60 cases: HeightMap.sample equals z at the nodes, is bilinear between them, NaN outside; save/load exact."""
    z = np.array(data.draw(st.lists(moderate, min_size=nx * ny, max_size=nx * ny))).reshape(ny, nx)
    x, y = x0 + dx * np.arange(nx), y0 + dy * np.arange(ny)
    hm = HeightMap(x, y, z)
    X, Y = np.meshgrid(x, y)
    np.testing.assert_allclose(hm.sample(X, Y), z, atol=1e-12)
    np.testing.assert_allclose(hm.sample(np.array([x[0] + dx / 2]), np.array([y[0] + dy / 2])), [z[:2, :2].mean()], atol=1e-12)
    assert np.isnan(hm.sample(np.array([x[-1] + dx]), np.array([y[0]]))[0])
    with tempfile.TemporaryDirectory() as d:
        back = HeightMap.load(hm.save(Path(d) / "h.npz"))
    np.testing.assert_array_equal(back.z, z)


# ----------------------------------------------------------------------------- safe names, CLI options


@prop(300)
@given(name=st.one_of(st.text(max_size=12), st.text(alphabet="./\\ .a\x00", max_size=8), st.sampled_from(["..", ".", "../x", "/etc", "a/../b"])))
def test_safe_names_never_leave_the_folder(name):
    """300 cases: a name either is one plain component (its own basename, not . or ..) or is refused;
    a relative path either stays lexically inside the folder or is refused."""
    root = Path("/data/root")
    try:
        assert _files.safe_name(name) == name
        assert Path(name).name == name and name not in (".", "..") and "/" not in name and "\\" not in name
    except _files.UnsafeNameError:
        pass
    try:
        p = _files.safe_relpath(root, name)
        assert root in p.parents and ".." not in p.relative_to(root).parts
    except _files.UnsafeNameError:
        pass


NUMERIC_OPTIONS = [
    (["reconstruct", "S", "-o", "O", "--threshold-mm"], "--threshold-mm", lambda v: math.isfinite(v) and v > 0),
    (["simulate", "O", "--workers"], "--workers", lambda v: float(v).is_integer() and 1 <= v <= 4096),
    (["simulate", "O", "--seed"], "--seed", lambda v: float(v).is_integer() and 0 <= v < 2**63),
    (["reproduce", "--seed"], "--seed", lambda v: float(v).is_integer() and 0 <= v < 2**63),
    (["reproduce", "--roi-radius"], "--roi-radius", lambda v: math.isfinite(v) and v > 0),
]


@prop(200)
@given(
    opt=st.sampled_from(NUMERIC_OPTIONS),
    text=st.one_of(
        st.floats().map(repr),
        st.integers(-(2**64), 2**64).map(str),
        st.text(alphabet=string.digits + "-+.eEinfa", max_size=6),
    ),
)
def test_cli_numeric_options_accept_exactly_their_domain(opt, text):
    """200 cases: a numeric option's text is accepted iff it parses to a value in the documented domain;
    otherwise argparse exits with 2, naming the option."""
    from cavityplan.cli import build_parser

    argv, name, ok = opt
    try:
        v = float(text)
        integral = "int" in name or name in ("--workers", "--seed")
        valid = ok(v) and (not integral or _is_int_text(text))
    except ValueError:
        valid = False
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            build_parser().parse_args(argv + [text])
        accepted = True
    except SystemExit as e:
        assert e.code == 2
        assert name in err.getvalue()
        accepted = False
    assert accepted == valid, (argv, text)


def _is_int_text(text: str) -> bool:
    try:
        int(text)
        return True
    except ValueError:
        return False


# ----------------------------------------------------------------------------- file readers


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory):
    from cavityplan.oct import write_scan
    from cavityplan.simulate.synthetic import synthetic_stack

    d = synthetic_stack(n_bscans=3, rows=40, cols=24, seed=5)
    return write_scan(tmp_path_factory.mktemp("p") / "scan", d["images"], incident_vector=(0.0, 0.259, -0.966), **d["meta"])


SCAN_FIELDS = ["format", "version", "lateral_spacing_mm", "axial_spacing_mm", "bscan_spacing_mm", "origin_mm", "refractive_index", "images", "stack", "laser", "labels", "extra"]


@prop(150)
@given(field=st.sampled_from(SCAN_FIELDS), value=json_values)
def test_scan_json_with_any_field_value_reads_or_names_the_problem(scan_dir, field, value):
    """150 cases: any JSON value in any scan.json field: a scan whose metadata satisfy the spec
    (positive finite spacings, unit incident vector with z < 0, images inside the folder), or a
    ScanFormatError naming scan.json (or the image file) and the field."""
    from cavityplan.oct import ScanFormatError, read_scan

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "s"
        shutil.copytree(scan_dir, d)
        meta = json.loads((d / "scan.json").read_text())
        meta[field] = value
        if not _write_json(d / "scan.json", meta):
            return
        try:
            s = read_scan(d)
        except ScanFormatError as exc:
            assert exc.file.startswith(str(d.resolve())) or exc.file.startswith(str(d)), exc
            return
        m = s.meta
        assert all(math.isfinite(x) and x > 0 for x in m.spacing())
        assert np.all(np.isfinite(m.origin_mm)) and m.refractive_index > 0
        assert m.incident_vector is None or (abs(np.linalg.norm(m.incident_vector) - 1) < 1e-12 and m.incident_vector[2] < 0)
        assert all(d.resolve() in Path(f).resolve().parents for f in m.image_files)


@prop(80)
@given(
    path=st.sampled_from(["laser", "laser.center_mm", "laser.incident_vector", "pre_surface", "pre_surface.kind", "pre_surface.file", "depth_map", "depth_map.file", "depth_map.step_mm", "depth_map.x0_mm"]),
    value=json_values,
)
def test_truth_json_with_any_field_value_reads_or_names_it(path, value):
    """80 cases: any JSON value at any truth.json field: a Truth, or a ValueError naming truth.json."""
    from cavityplan.simulate import read_truth

    truth = {
        "laser": {"center_mm": [0, 0, 0], "incident_vector": [0, 0, -1]},
        "pre_surface": {"kind": "plane", "point_mm": [0, 0, 0], "normal": [0, 0, 1]},
        "depth_map": {"file": "d.npy", "x0_mm": 0, "y0_mm": 0, "step_mm": 0.1},
    }
    obj = truth
    keys = path.split(".")
    for k in keys[:-1]:
        obj = obj[k]
    obj[keys[-1]] = value
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        np.save(d / "d.npy", np.zeros((3, 3)))
        if not _write_json(d / "truth.json", truth):
            return
        try:
            tr = read_truth(d)
        except ValueError as exc:
            assert "truth.json" in str(exc) or str(d) in str(exc), exc
            return
    assert np.all(np.isfinite(tr.center)) and tr.incident_vector[2] < 0


@prop(50)
@given(data=st.data(), layout=st.sampled_from(["C", "F", "reversed"]), method=st.sampled_from(["robust", "argmax"]))
def test_detectors_on_random_bscans(data, layout, method):
    """50 cases: random B-scans in any memory layout: one row per column, inside the image or NaN;
    hostile pixels (NaN, constant, wrong rank) raise a ValueError naming 'image'."""
    from cavityplan.oct.surface import detect_surface

    rows, cols = data.draw(st.integers(4, 24)), data.draw(st.integers(1, 12))
    seed = data.draw(st.integers(0, 2**32 - 1))
    img = np.random.default_rng(seed).uniform(0, 255, (rows, cols))
    view = {"C": img, "F": np.asfortranarray(img), "reversed": np.ascontiguousarray(img[:, ::-1])[:, ::-1]}[layout]
    r = detect_surface(view, method)
    assert r.shape == (cols,)
    ok = np.isfinite(r)
    assert np.all((r[ok] >= 0) & (r[ok] <= rows - 1))
    np.testing.assert_array_equal(r, detect_surface(img, method))
    bad = img.copy()
    bad[data.draw(st.integers(0, rows - 1)), data.draw(st.integers(0, cols - 1))] = data.draw(hostile_scalar)
    for hostile in (bad, np.full((rows, cols), 7.0), img[None, None]):
        with pytest.raises(ValueError, match="^image: "):
            detect_surface(hostile, method)


@prop(40)
@given(field=st.sampled_from(["path", "model", "tissue", "energy_J", "index"]), value=json_values)
def test_dataset_json_with_any_cavity_field_reads_or_names_it(scan_dir, field, value):
    """40 cases: any JSON value in a cavity entry: a dataset whose paths stay inside its folder and whose
    model names are plain file names, or a ScanFormatError naming cavities[0].<field>."""
    from cavityplan.oct import ScanFormatError, read_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        shutil.copytree(scan_dir, root / "m" / "c1")
        c = {"path": "m/c1", "model": "m", "tissue": "agar", "energy_J": 1.0, "index": 1}
        c[field] = value
        if not _write_json(root / "dataset.json", {"format": "cavity-dataset", "version": 1, "cavities": [c]}):
            return
        try:
            ds = read_dataset(root)
        except ScanFormatError as exc:
            assert f"cavities[0].{field}" in str(exc) or "dataset.json" in str(exc) or str(root) in str(exc), exc
            return
        for cav in ds:
            assert root.resolve() in cav.path.parents
            assert _files.safe_name(cav.model) == cav.model


@prop(60)
@given(nx=st.integers(2, 8), ny=st.integers(2, 8), data=st.data(), dx=st.floats(0.01, 0.5), dy=st.floats(0.01, 0.5))
def test_resection_metrics_identities(nx, ny, data, dx, dy):
    """60 cases: removed - target = overcut - undercut; volumes are sums of R and T times the cell
    area; 0 <= dice <= 1 with jaccard = dice / (2 - dice); cutting exactly the target scores 1, 0, 0."""
    from cavityplan import resection_metrics

    n = nx * ny
    cells = st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n)
    z0 = np.array(data.draw(st.lists(moderate, min_size=n, max_size=n))).reshape(ny, nx)
    R = np.array(data.draw(cells)).reshape(ny, nx)
    T = np.array(data.draw(cells)).reshape(ny, nx)
    x, y = dx * np.arange(nx), dy * np.arange(ny)
    pre, post, target = HeightMap(x, y, z0), HeightMap(x, y, z0 - R), HeightMap(x, y, z0 - T)
    m = resection_metrics(pre, post, target)
    A = dx * dy
    assert m.removed_mm3 == pytest.approx(R.sum() * A, rel=1e-9, abs=1e-12)
    assert m.target_mm3 == pytest.approx(T.sum() * A, rel=1e-9, abs=1e-12)
    assert m.removed_mm3 - m.target_mm3 == pytest.approx(m.overcut_mm3 - m.undercut_mm3, rel=1e-9, abs=1e-12)
    assert 0.0 <= m.dice <= 1.0 + 1e-12 and m.nodes == n
    if m.dice < 1:
        assert m.jaccard == pytest.approx(m.dice / (2 - m.dice), rel=1e-9, abs=1e-12)
    exact = resection_metrics(pre, target, target)
    assert exact.dice == pytest.approx(1.0) and exact.overcut_mm3 == pytest.approx(0.0, abs=1e-12) and exact.undercut_mm3 == pytest.approx(0.0, abs=1e-12)
