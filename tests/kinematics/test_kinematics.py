import json

import numpy as np
import pytest
from conftest import random_model
from reference import depth_ref, fk_ref

import cavityplan
from cavityplan import DepthModel, cavity_jacobian, normal_equations, predict_cavity


def random_config(rng, max_tilt_deg=60.0):
    tilt = np.radians(rng.uniform(0, max_tilt_deg))
    az = rng.uniform(0, 2 * np.pi)
    v = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
    v *= rng.uniform(0.6, 1.4)  # free-mode vectors need not be unit
    c = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.1, 0.1)])
    return c, v


def random_surface(rng, m=200, spread=2.0):
    p = rng.uniform(-spread, spread, (m, 3))
    p[:, 2] = 0.05 * np.sin(p[:, 0]) + 0.02 * p[:, 1]
    return p


@pytest.mark.parametrize("hidden", [1, 3, 6])
def test_fk_matches_numpy_reference(rng, hidden):
    for _ in range(5):
        model = random_model(rng, hidden)
        pre = random_surface(rng)
        c, v = random_config(rng)
        cav = predict_cavity(pre, c, v, model)
        q, d, s = fk_ref(model.params(), pre, c, v)
        np.testing.assert_allclose(cav.s, s, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(cav.depth, d, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(cav.points, q, rtol=1e-12, atol=1e-14)


def test_s_is_distance_to_beam_axis(rng):
    model = random_model(rng)
    pre = random_surface(rng, 500)
    c, v = random_config(rng)
    cav = predict_cavity(pre, c, v, model)
    P = np.eye(3) - np.outer(v, v) / (v @ v)
    np.testing.assert_allclose(cav.s, np.linalg.norm((pre - c) @ P.T, axis=1), rtol=1e-12, atol=1e-14)
    # s does not depend on |v|, q does.
    cav2 = predict_cavity(pre, c, 2.5 * v, model)
    np.testing.assert_allclose(cav2.s, cav.s, rtol=1e-12, atol=1e-14)
    assert not np.allclose(cav2.points, cav.points)


def _fd_jacobian(pre, c, v, model, h=1e-6):
    x = np.concatenate([c, v])
    cols = []
    for j in range(6):
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        qp = predict_cavity(pre, xp[:3], xp[3:], model).points
        qm = predict_cavity(pre, xm[:3], xm[3:], model).points
        cols.append((qp - qm) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("hidden", [1, 3, 6])
def test_jacobian_matches_central_differences(rng, hidden):
    for trial in range(6):
        model = random_model(rng, hidden)
        c, v = random_config(rng, max_tilt_deg=60.0)
        # points near the axis (but not on it) and far from it
        u = np.cross(v, [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        near = c + np.outer(rng.uniform(1e-3, 2e-2, 20), u)
        far = random_surface(rng, 80, spread=3.0)
        pre = np.vstack([near, far])
        J = cavity_jacobian(pre, c, v, model)
        assert J.shape == (pre.shape[0], 3, 6)
        Jfd = _fd_jacobian(pre, c, v, model)
        scale = np.maximum(1.0, np.abs(J))
        rel = np.abs(J - Jfd) / scale
        assert rel.max() <= 1e-6, (trial, rel.max())


def test_fused_forward_jacobian_equals_separate_calls(rng):
    model = random_model(rng, 3)
    pre = random_surface(rng, 500)
    c, v = random_config(rng)
    fused = predict_cavity(pre, c, v, model, jacobian=True)
    plain = predict_cavity(pre, c, v, model)
    np.testing.assert_array_equal(fused.points, plain.points)
    np.testing.assert_array_equal(fused.jacobian, cavity_jacobian(pre, c, v, model))
    assert plain.jacobian is None


def test_jacobian_on_axis_uses_zero_subgradient(rng):
    model = random_model(rng)
    c, v = np.zeros(3), np.array([0.0, 0.0, -1.0])
    J = cavity_jacobian(np.array([[0.0, 0.0, 0.0]]), c, v, model)
    d = float(model(0.0))
    expected = np.zeros((3, 6))
    expected[:, 3:] = d * np.eye(3)
    np.testing.assert_allclose(J[0], expected, atol=1e-15)


def test_derivative_matches_finite_differences(rng):
    for hidden in (1, 3, 6):
        model = random_model(rng, hidden)
        s = np.linspace(-0.2, 2.0, 101)
        h = 1e-6
        fd = (model(s + h) - model(s - h)) / (2 * h)
        np.testing.assert_allclose(model.derivative(s), fd, rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(model(s), depth_ref(model.params(), s), rtol=1e-13, atol=1e-15)


def test_normal_equations_equal_dense_products(rng):
    model = random_model(rng, 3)
    pre = random_surface(rng, 300)
    c, v = random_config(rng)
    targets = pre + rng.normal(0, 0.1, pre.shape)
    J = cavity_jacobian(pre, c, v, model)
    r = predict_cavity(pre, c, v, model).points - targets
    Jf = J.reshape(-1, 6)
    jtj, jtr, cost = normal_equations(pre, targets, c, v, model)
    np.testing.assert_allclose(jtj, Jf.T @ Jf, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(jtr, Jf.T @ r.ravel(), rtol=1e-10, atol=1e-12)
    assert cost == pytest.approx(float(r.ravel() @ r.ravel()), rel=1e-12)


def test_non_contiguous_and_integer_inputs(rng):
    model = random_model(rng)
    big = random_surface(rng, 400)
    pre_view = np.asfortranarray(big)[::2]
    assert not pre_view.flags.c_contiguous
    c, v = random_config(rng)
    a = predict_cavity(pre_view, c, v, model)
    b = predict_cavity(np.ascontiguousarray(pre_view), c, v, model)
    np.testing.assert_array_equal(a.points, b.points)
    ints = predict_cavity(np.array([[1, 0, 0]]), [0, 0, 0], [0, 0, -1], model)
    assert ints.points.dtype == np.float64


def test_parallel_path_matches_serial(rng):
    model = random_model(rng)
    pre = random_surface(rng, 40_000)
    c, v = random_config(rng)
    a = predict_cavity(pre, c, v, model, parallel=False)
    b = predict_cavity(pre, c, v, model, parallel=True)
    np.testing.assert_array_equal(a.points, b.points)
    ja = cavity_jacobian(pre, c, v, model, parallel=False)
    jb = cavity_jacobian(pre, c, v, model, parallel=True)
    np.testing.assert_array_equal(ja, jb)


@pytest.mark.parametrize("m", [50, 6_000])
def test_outputs_are_fresh_arrays_of_their_own(rng, m):
    # The core writes into empty numpy arrays (and reads C-contiguous input in place):
    # each output must own its memory, alias nothing, and leave the input untouched.
    model = random_model(rng)
    pre = random_surface(rng, m)
    keep = pre.copy()
    c, v = random_config(rng)
    q, d, s, jac = predict_cavity(pre, c, v, model, jacobian=True)
    ref = predict_cavity(pre.copy(order="F"), c, v, model, jacobian=True)
    for a, b in zip((q, d, s, jac), ref):
        assert a.flags.c_contiguous and a.flags.writeable
        assert a.dtype == np.float64 and np.isfinite(a).all()
        np.testing.assert_array_equal(a, b)
    arrays = (pre, q, d, s, jac)
    for i, a in enumerate(arrays):
        for b in arrays[i + 1 :]:
            assert not np.shares_memory(a, b)
    q[:] = 0.0
    np.testing.assert_array_equal(pre, keep)


@pytest.mark.parametrize("m", [50, 6_000])
def test_non_finite_row_is_named_on_both_paths(m):
    # below and above the size from which the GIL is released
    pre = np.zeros((m, 3))
    pre[m - 7, 1] = np.nan
    for fn in (predict_cavity, cavity_jacobian):
        with pytest.raises(ValueError, match=f"pre_points: row {m - 7} holds a non-finite value"):
            fn(pre, np.zeros(3), [0, 0, -1.0], DepthModel(**GOOD))


def test_overflowing_depth_raises_instead_of_returning_nan():
    flat = DepthModel([0.0], [0.0], [1.0], 0.0, [0.0, 1.0], [0.0, 1.0])  # 0 * inf inside the net
    with pytest.raises(RuntimeError, match="not finite"):
        predict_cavity([[1e300, 1e300, 0.0]], np.zeros(3), [0, 0, -1.0], flat)


def test_large_calls_release_the_gil(rng):
    # A Python thread counting while the core works: it only gets to count during the
    # call if the call lets go of the GIL. The switch interval is set well above the
    # call's length, so that a call holding the GIL is never interrupted by a forced switch.
    import sys
    import threading

    model = random_model(rng)
    pre = random_surface(rng, 1_000_000)
    c, v = random_config(rng)
    counts = {"n": 0}
    stop = threading.Event()
    started = threading.Event()

    def count():
        started.set()
        while not stop.is_set():
            counts["n"] += 1

    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.5)
    th = threading.Thread(target=count)
    try:
        th.start()
        started.wait()
        before = counts["n"]
        cavityplan._core.forward_jacobian(pre, c, v, model._net, False)
        during = counts["n"] - before
    finally:
        stop.set()
        th.join()
        sys.setswitchinterval(interval)
    assert during > 1000, during


@pytest.mark.parametrize("hidden", [1, 3, 6])
def test_json_round_trip_is_exact(tmp_path, rng, hidden):
    model = random_model(rng, hidden)
    path = model.save(tmp_path / "m.json")
    back = DepthModel.load(path)
    for key in ("w1", "b1", "w2", "s_range", "d_range"):
        np.testing.assert_array_equal(getattr(back, key), getattr(model, key))
    assert back.b2 == model.b2 and back.hidden == hidden
    s = np.linspace(0, 2, 50)
    np.testing.assert_array_equal(back(s), model(s))
    with pytest.raises(FileExistsError, match="overwrite"):
        model.save(path)
    model.save(path, overwrite=True)
    assert json.loads(path.read_text())["version"] == 3  # 2: the slope term, 3: its normal scale (issue 15)


def test_load_errors_name_file_and_field(tmp_path, rng):
    model = random_model(rng)
    d = model.to_dict()
    del d["w2"]
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"bad\.json.*w2"):
        DepthModel.load(p)
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        DepthModel.load(p)
    d = model.to_dict()
    d["version"] = 99
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="version"):
        DepthModel.load(p)


GOOD = dict(w1=[1.0], b1=[0.0], w2=[1.0], b2=0.0, s_range=[0.0, 1.0], d_range=[0.0, 1.0])


@pytest.mark.parametrize(
    "change, arg",
    [
        (dict(b1=[0.0, 1.0]), "b1"),
        (dict(w2=[1.0, 2.0]), "w2"),
        (dict(w1=[np.nan]), "w1"),
        (dict(b2=np.inf), "b2"),
        (dict(s_range=[1.0, 1.0]), "s_range"),
        (dict(d_range=[2.0, 1.0]), "d_range"),
        (dict(s_range=[0.0, 1.0, 2.0]), "s_range"),
    ],
)
def test_model_bad_input(change, arg):
    with pytest.raises(ValueError, match=arg):
        DepthModel(**{**GOOD, **change})


@pytest.mark.parametrize(
    "pre, center, direction, arg",
    [
        (np.zeros((5, 2)), np.zeros(3), [0, 0, -1.0], "pre_points"),
        (np.zeros((0, 3)), np.zeros(3), [0, 0, -1.0], "pre_points"),
        (np.zeros(3), np.zeros(3), [0, 0, -1.0], "pre_points"),
        (np.full((5, 3), np.nan), np.zeros(3), [0, 0, -1.0], "pre_points"),
        (np.zeros((5, 3)), np.zeros(2), [0, 0, -1.0], "center"),
        (np.zeros((5, 3)), [0, np.inf, 0], [0, 0, -1.0], "center"),
        (np.zeros((5, 3)), np.zeros(3), [0, 0, 0.0], "direction"),
        (np.zeros((5, 3)), np.zeros(3), [0, 0, 1e-13], "direction"),
        (np.zeros((5, 3)), np.zeros(3), [0, np.nan, -1.0], "direction"),
    ],
)
def test_fk_bad_input_names_argument(pre, center, direction, arg):
    model = DepthModel(**GOOD)
    for fn in (predict_cavity, cavity_jacobian):
        with pytest.raises(ValueError, match=arg):
            fn(pre, center, direction, model)


def test_core_rejects_bad_input_without_panicking():
    net = DepthModel(**GOOD)._net
    # the raw extension, bypassing the Python checks, still raises ValueError naming the argument
    with pytest.raises(ValueError, match="pre_points"):
        cavityplan._core.forward(np.zeros((3, 4)), np.zeros(3), np.array([0, 0, -1.0]), net)
    with pytest.raises(ValueError, match="direction"):
        cavityplan._core.jacobian(np.zeros((3, 3)), np.zeros(3), np.zeros(3), net)
    with pytest.raises(ValueError, match="targets"):
        cavityplan._core.normal_equations(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(3), np.array([0, 0, -1.0]), net)
    with pytest.raises(ValueError, match="targets"):
        normal_equations(np.zeros((3, 3)), np.full((3, 3), np.nan), np.zeros(3), [0, 0, -1.0], DepthModel(**GOOD))
    with pytest.raises(ValueError, match="pre_points"):
        predict_cavity([[0, 0, None]], np.zeros(3), [0, 0, -1.0], DepthModel(**GOOD))
    with pytest.raises(TypeError, match="model"):
        predict_cavity(np.zeros((3, 3)), np.zeros(3), [0, 0, -1.0], "not a model")


def test_stub_matches_built_module():
    import ast
    from pathlib import Path

    stub = Path(cavityplan.__file__).with_name("_core.pyi")
    tree = ast.parse(stub.read_text())
    names = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    names |= {t.target.id for t in tree.body if isinstance(t, ast.AnnAssign) and not t.target.id.startswith("_")}
    public = {n for n in dir(cavityplan._core) if not n.startswith("_")} | {"__version__"}
    assert names - {"__version__"} == public - {"__version__"}


def test_fk_alone_gives_the_bits_of_the_fused_pass():
    # The FK-only kernel skips e_hat and f'; its q, d, s must be the fused pass's, bit for bit,
    # for blocks of every fill (M not a multiple of the block) and lists as well as arrays.
    rng = np.random.default_rng(5)
    model = DepthModel(**GOOD)
    for m in (1, 63, 64, 65, 660, 1000):
        pre = rng.uniform(-1.5, 1.5, (m, 3))
        c, v = rng.uniform(-0.3, 0.3, 3), np.array([0.2, -0.1, -0.97])
        a = predict_cavity(pre, c, v, model)
        b = predict_cavity(pre, c, v, model, jacobian=True)
        for x, y in zip(a[:3], b[:3]):
            np.testing.assert_array_equal(x, y)
        assert a.jacobian is None and isinstance(a, cavityplan.PredictedCavity)
        np.testing.assert_array_equal(predict_cavity(pre.tolist(), list(c), list(v), model).points, a.points)
