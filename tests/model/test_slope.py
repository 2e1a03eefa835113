"""Slope-aware depth (issue 15): DepthModel.depth_on_surface, the model file's version 2."""

import json

import numpy as np
import pytest
from conftest import central_differences

import cavityplan
from cavityplan import DepthModel

BASE = dict(w1=[1.3, -0.7, 2.1], b1=[0.2, 0.5, -1.0], w2=[-0.9, 0.4, 0.3], b2=0.1, s_range=[0.0, 1.2], d_range=[0.0, 0.8])


def g_ref(c, knee=0.1):
    """Independent numpy reference of the clamped log (src/depth.rs module docs)."""
    c = np.asarray(c, float)
    return np.where(c >= knee, np.log(np.maximum(c, 1e-300)), np.log(knee) + (np.maximum(c, 0.0) - knee) / knee)


def depth_ref(model, s, c, ell):
    f = model(s)
    inside = np.maximum(f + ell * g_ref(c), 0.0)
    return np.where((f <= 0) | (c >= 1), f, inside)


def test_flat_is_f_bit_for_bit_and_old_models_ignore_slope():
    s = np.linspace(-0.3, 1.6, 301)
    plain = DepthModel(**BASE)
    sloped = DepthModel(**BASE, absorption_length_mm=0.15)
    for m in (plain, sloped):
        d, dds, ddc = m.depth_on_surface(s, np.ones_like(s))
        np.testing.assert_array_equal(d, plain(s))
        np.testing.assert_array_equal(dds, plain.derivative(s))
        np.testing.assert_array_equal(ddc, 0.0)
    d, dds, ddc = plain.depth_on_surface(s, np.full_like(s, 0.5))
    np.testing.assert_array_equal(d, plain(s))
    np.testing.assert_array_equal(ddc, 0.0)


def test_matches_reference_and_gates_outside_the_crater():
    rng = np.random.default_rng(3)
    ell = 0.12
    m = DepthModel(**BASE, absorption_length_mm=ell)
    s = rng.uniform(-0.5, 1.8, 4000)
    c = rng.uniform(-0.2, 1.0, 4000)
    d, _, _ = m.depth_on_surface(s, c)
    np.testing.assert_allclose(d, depth_ref(m, s, c, ell), rtol=0, atol=1e-14)
    f = m(s)
    assert np.all(d[f <= 0] == f[f <= 0])  # rim and surface untouched
    assert np.all((d[f > 0] <= f[f > 0]) & (d[f > 0] >= 0))


def test_derivatives_central_differences():
    rng = np.random.default_rng(4)
    m = DepthModel(**BASE, absorption_length_mm=0.2)
    s = rng.uniform(-0.3, 1.5, 3000)
    c = rng.uniform(0.0, 1.0, 3000)
    h = 1e-6
    d, dds, ddc = m.depth_on_surface(s, c)
    fds = (m.depth_on_surface(s + h, c)[0] - m.depth_on_surface(s - h, c)[0]) / (2 * h)
    fdc = (m.depth_on_surface(s, c + h)[0] - m.depth_on_surface(s, c - h)[0]) / (2 * h)
    f = m(s)
    ok = (np.abs(f) > 1e-4) & (np.abs(d) > 1e-4) & (c > 1e-4) & (c < 1 - 1e-4)
    assert ok.sum() > 1000
    np.testing.assert_allclose(fds[ok], dds[ok], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(fdc[ok], ddc[ok], rtol=1e-6, atol=1e-6)


def test_version_1_file_loads_with_no_slope_term(tmp_path):
    v1 = {"format": "cavityplan-depth-model", "version": 1, "hidden": 3, **BASE}
    p = tmp_path / "old.json"
    p.write_text(json.dumps(v1))
    m = DepthModel.load(p)
    assert m.absorption_length_mm == 0.0
    s = np.linspace(0, 1, 11)
    np.testing.assert_array_equal(m.depth_on_surface(s, np.full(11, 0.3))[0], DepthModel(**BASE)(s))


def test_version_3_round_trip_and_bad_values(tmp_path):
    m = DepthModel(**BASE, absorption_length_mm=0.0731)
    p = m.save(tmp_path / "m.json")
    d = json.loads(p.read_text())
    assert d["version"] == 3 and d["absorption_length_mm"] == 0.0731 and d["normal_scale_mm"] == 0.0
    assert DepthModel.load(p).absorption_length_mm == 0.0731
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="absorption_length_mm"):
            DepthModel(**BASE, absorption_length_mm=bad)
    d["absorption_length_mm"] = -1.0
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"m\.json.*absorption_length_mm"):
        DepthModel.load(p)
    with pytest.raises(ValueError, match="cos_theta"):
        m.depth_on_surface(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="cos_theta"):
        m.depth_on_surface(np.zeros(3), [np.nan, 1, 1])


def test_fk_with_normals_reduces_to_flat_and_matches_reference():
    from cavityplan import cavity_jacobian, normal_equations, predict_cavity

    rng = np.random.default_rng(8)
    pts = np.column_stack([rng.uniform(-1.2, 1.2, (300, 2)), rng.uniform(-0.05, 0.05, 300)])
    c = np.array([0.1, -0.05, 0.0])
    v = np.array([0.3, -0.2, -1.0])
    n = np.column_stack([rng.uniform(-0.6, 0.6, (300, 2)), np.ones(300)])
    flat = DepthModel(**BASE)
    a = predict_cavity(pts, c, v, flat, jacobian=True)
    b = predict_cavity(pts, c, v, flat, jacobian=True, normals=n)
    np.testing.assert_allclose(b.depth, a.depth, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(b.jacobian, a.jacobian, rtol=1e-12, atol=1e-13)
    m = DepthModel(**BASE, absorption_length_mm=0.15)
    got = predict_cavity(pts, c, v, m, normals=n)
    # reference: s and cos theta in numpy, then the model's own depth_on_surface
    vh = v / np.linalg.norm(v)
    w = pts - c
    s = np.linalg.norm(w - np.outer(w @ vh, vh), axis=1)
    cos = -(n / np.linalg.norm(n, axis=1, keepdims=True)) @ vh
    d = m.depth_on_surface(s, cos)[0]
    np.testing.assert_allclose(got.depth, d, rtol=0, atol=1e-13)
    np.testing.assert_allclose(got.points, pts + d[:, None] * v, rtol=0, atol=1e-13)
    # a plane's one normal broadcasts
    one = predict_cavity(pts, c, v, m, normals=[0.2, 0.1, 1.0]).depth
    np.testing.assert_array_equal(one, predict_cavity(pts, c, v, m, normals=np.tile([0.2, 0.1, 1.0], (300, 1))).depth)
    # Jacobian against central differences (away from the gate's kinks)
    jac = cavity_jacobian(pts, c, v, m, normals=n)
    for k, fd, qp, qm in central_differences(pts, c, v, m, normals=n):
        ok = (np.abs(qp.depth) > 1e-5) & (np.abs(qm.depth) > 1e-5)
        np.testing.assert_allclose(fd[ok], jac[ok, :, k], rtol=1e-6, atol=1e-6)
    # normal equations from the same Jacobian
    tg = pts + rng.normal(0, 0.01, pts.shape)
    jtj, jtr, cost = normal_equations(pts, tg, c, v, m, normals=n)
    r = (got.points - tg).reshape(-1)
    jj = jac.reshape(-1, 6)
    np.testing.assert_allclose(jtj, jj.T @ jj, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(jtr, jj.T @ r, rtol=1e-10, atol=1e-12)
    assert abs(cost - r @ r) < 1e-12
    with pytest.raises(ValueError, match="normals"):
        predict_cavity(pts, c, v, m, normals=n[:5])


@pytest.mark.skipif(not hasattr(cavityplan, "predict_shots"), reason="needs cavityplan.predict_shots (interface 5)")
def test_predict_shots_uses_the_slope_term_on_a_tilted_plane():
    from cavityplan import HeightMap, predict_shots

    g = np.linspace(-1.5, 1.5, 151)
    X, _ = np.meshgrid(g, g)
    hm = HeightMap(g, g, 0.4 * X)
    cos = 1.0 / np.sqrt(1.0 + 0.4**2)
    shot = [((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), 0)]
    flat, sloped = DepthModel(**BASE), DepthModel(**BASE, absorption_length_mm=0.2)
    d0 = (hm.z - predict_shots(hm, shot, [flat]).z)[75, 75]
    d1 = (hm.z - predict_shots(hm, shot, [sloped]).z)[75, 75]
    assert abs(d0 - flat(0.0)) < 1e-12
    assert abs(d1 - sloped.depth_on_surface(0.0, cos)[0]) < 1e-9
    assert d1 < d0 - 0.01


def test_normal_scale_round_trips_and_version_2_files_load_without_it(tmp_path):
    m = DepthModel(**BASE, absorption_length_mm=0.1, normal_scale_mm=0.17)
    back = DepthModel.load(m.save(tmp_path / "m.json"))
    assert back.normal_scale_mm == 0.17 and back.absorption_length_mm == 0.1
    d = json.loads((tmp_path / "m.json").read_text())
    d["version"] = 2  # a version-2 file has no normal scale: a stray field is not read
    (tmp_path / "v2.json").write_text(json.dumps(d))
    assert DepthModel.load(tmp_path / "v2.json").normal_scale_mm == 0.0
    del d["normal_scale_mm"]
    d["version"] = 3
    (tmp_path / "v3.json").write_text(json.dumps(d))
    assert DepthModel.load(tmp_path / "v3.json").normal_scale_mm == 0.0
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="normal_scale_mm"):
            DepthModel(**BASE, normal_scale_mm=bad)
    d["normal_scale_mm"] = "wide"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"bad\.json.*normal_scale_mm"):
        DepthModel.load(tmp_path / "bad.json")


def test_predict_shots_normal_scale_keeps_a_plane_and_changes_a_rough_floor():
    from cavityplan import HeightMap, predict_shots

    g = np.arange(-1.0, 1.0 + 1e-9, 0.02)
    X, _ = np.meshgrid(g, g)
    plane = HeightMap(g, g, 0.3 * X)
    shot = [([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], 0)]
    node = DepthModel(**BASE, absorption_length_mm=0.15)
    wide = DepthModel(**BASE, absorption_length_mm=0.15, normal_scale_mm=0.1)
    a, b = predict_shots(plane, shot, [node]).z, predict_shots(plane, shot, [wide]).z
    # On a plane the averaged slope is the plane's (away from the grid edge, where the window is cut).
    inner = np.abs(X) < 0.8
    np.testing.assert_allclose(a[inner], b[inner], atol=1e-12)
    # On a rough floor the node-scale normals see steep little walls; the averaged ones do not.
    rng = np.random.default_rng(3)
    rough = HeightMap(g, g, 0.01 * rng.standard_normal(X.shape))
    a, b = predict_shots(rough, shot, [node]).z, predict_shots(rough, shot, [wide]).z
    core = (np.hypot(*np.meshgrid(g, g)) < 0.3) & inner
    cut_node, cut_wide = float(np.mean((rough.z - a)[core])), float(np.mean((rough.z - b)[core]))
    # node-scale: mean ln cos of slopes ~0.35 rms is ~-0.06, i.e. ~0.009 mm less cut with l = 0.15
    assert cut_wide > cut_node + 0.004, (cut_node, cut_wide)
