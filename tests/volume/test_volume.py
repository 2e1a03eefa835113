"""Volumetric metrics: closed forms, independent references, convergence, bad input."""

import warnings

import numpy as np
import pytest
from conftest import random_model
from numpy.polynomial import Polynomial as P
from reference import depth_ref

from cavityplan import (
    DepthModel,
    GridDepth,
    RadialDepth,
    depth_of_cut,
    laser_plane,
    measured_depth_field,
    predict_cavity,
    volume_metrics,
)

# ---------------------------------------------------------------- closed forms


def _profile(kind, h, a):
    """(polynomial in r on [0, a), a) of a cone or paraboloid."""
    if kind == "cone":
        return P([h, -h / a]), a
    return P([h, 0.0, -h / a**2]), a


def closed_form(p, t, R):
    """Exact V_pred, V_truth, V_ovl, V_under, V_over of two concentric piecewise-polynomial profiles.

    Breakpoints: the rims, R, and the real roots of the difference of the two polynomials
    (numpy.roots of a degree <= 2 polynomial); each piece is integrated exactly,
    2 pi int P(r) r dr, with the larger/smaller profile chosen at its midpoint.
    """
    (pp, ap), (pt, at) = p, t
    br = {0.0, R, min(ap, R), min(at, R)}
    for root in (pp - pt).roots():
        if abs(root.imag) < 1e-14 and 0 < root.real < R:
            br.add(float(root.real))
    br = sorted(br)
    zero = P([0.0])
    out = np.zeros(5)
    for lo, hi in zip(br[:-1], br[1:]):
        m = 0.5 * (lo + hi)
        fp = pp if m < ap else zero
        ft = pt if m < at else zero
        lo_poly, hi_poly = (fp, ft) if fp(m) <= ft(m) else (ft, fp)
        parts = [fp, ft, lo_poly, ft - lo_poly, fp - lo_poly]
        for i, q in enumerate(parts):
            iq = (q * P([0.0, 1.0])).integ()
            out[i] += 2 * np.pi * (iq(hi) - iq(lo))
    return out


CASES = [
    # (pred kind, h, a), (truth kind, h, a), R
    (("cone", 0.5, 0.6), ("cone", 0.3, 0.9), 1.0),
    (("cone", 0.4, 0.8), ("cone", 0.4, 0.5), 1.0),
    (("paraboloid", 0.3, 0.7), ("paraboloid", 0.5, 0.6), 1.0),
    (("cone", 0.6, 0.9), ("paraboloid", 0.35, 0.8), 1.0),
    (("paraboloid", 0.2, 1.4), ("cone", 0.5, 1.2), 1.0),  # both rims outside the ROI
    (("paraboloid", 0.45, 0.9), ("cone", 0.3, 1.1), 0.7),  # ROI cuts both
]


def _field(kind, h, a, offset=(0.0, 0.0)):
    return getattr(RadialDepth, kind)(h, a, offset)


@pytest.mark.parametrize("pk,tk,R", CASES)
def test_concentric_closed_forms(pk, tk, R):
    exact = closed_form(_profile(*pk), _profile(*tk), R)
    m = volume_metrics(_field(*pk), _field(*tk), roi_radius=R)
    assert m.method == "radial" and m.converged
    got = np.array([m.v_pred, m.v_truth, m.v_overlap, m.v_under, m.v_over])
    scale = max(exact[0], exact[1])
    np.testing.assert_allclose(got, exact, rtol=1e-9, atol=1e-12 * scale)
    vp, vt, vo, vu, vv = exact
    assert m.undercut == pytest.approx(vu / vt, rel=1e-9, abs=1e-12)
    assert m.overcut == pytest.approx(vv / vt, rel=1e-9, abs=1e-12)
    assert m.dice == pytest.approx(2 * vo / (vp + vt), rel=1e-9)
    assert m.jaccard == pytest.approx(vo / (vp + vt - vo), rel=1e-9)
    # the reported error estimate bounds the actual error (with slack for rounding)
    assert np.max(np.abs(got - exact)) <= 10 * m.error_estimate + 1e-14 * scale


@pytest.mark.parametrize("pk,tk,R", CASES[:4])
def test_offset_closed_forms_in_2d(pk, tk, R):
    # Both fields shifted by the same offset, their supports inside the ROI: the volumes keep
    # their closed forms but the Cartesian 2-D path has to find the crossing circle itself.
    off = (0.05, -0.03)
    R2 = R + 0.5  # keeps every rim inside the ROI after the shift
    exact = closed_form(_profile(*pk), _profile(*tk), 10.0)
    for method, names in (("cartesian", ("cartesian",)), ("auto", ("lean_polar", "polar"))):
        m = volume_metrics(_field(*pk, off), _field(*tk, off), roi_radius=R2, tol=1e-10, method=method)
        assert m.method in names and m.converged
        got = np.array([m.v_pred, m.v_truth, m.v_overlap, m.v_under, m.v_over])
        np.testing.assert_allclose(got, exact, rtol=1e-9, atol=1e-11 * max(exact[:2]))


def test_field_against_itself(rng):
    fields = [
        RadialDepth(random_model(rng, 3)),
        RadialDepth(random_model(rng, 1), (0.2, -0.1)),
        RadialDepth.cone(0.4, 0.7, (0.1, 0.1)),
        GridDepth(rng.uniform(0, 0.3, (30, 40)), (-1.1, -0.8), 0.05),
    ]
    for f in fields:
        m = volume_metrics(f, f)
        assert m.dice == pytest.approx(1.0, abs=1e-15)
        assert m.jaccard == pytest.approx(1.0, abs=1e-15)
        assert m.undercut == 0.0 and m.overcut == 0.0
        assert m.v_pred == m.v_truth == m.v_overlap


def test_disjoint_fields():
    p = RadialDepth.cone(0.5, 0.35, (0.5, 0.2))
    t = RadialDepth.paraboloid(0.3, 0.4, (-0.45, -0.1))
    m = volume_metrics(p, t, tol=1e-10)
    assert m.converged
    assert m.v_overlap == 0.0 and m.dice == 0.0 and m.jaccard == 0.0
    vp, vt = np.pi * 0.35**2 * 0.5 / 3, np.pi * 0.4**2 * 0.3 / 2
    assert m.v_pred == pytest.approx(vp, rel=1e-9)
    assert m.v_truth == pytest.approx(vt, rel=1e-9)
    assert m.undercut == pytest.approx(1.0, rel=1e-9)
    assert m.overcut == pytest.approx(vp / vt, rel=1e-9)


@pytest.mark.parametrize("c", [0.5, 1.7, 3.0])
def test_scaled_field(rng, c):
    model = random_model(rng, 3)
    for off in [(0.0, 0.0), (0.15, -0.1)]:
        truth = RadialDepth(model, off)
        pred = RadialDepth(model, off, scale=c)
        m = volume_metrics(pred, truth, tol=1e-11 if off == (0.0, 0.0) else 1e-9)
        assert m.v_pred == pytest.approx(c * m.v_truth, rel=1e-9)
        lo, hi = min(c, 1.0), max(c, 1.0)
        assert m.v_overlap == pytest.approx(lo * m.v_truth, rel=1e-9)
        assert m.dice == pytest.approx(2 * lo / (1 + c), rel=1e-9)
        assert m.jaccard == pytest.approx(lo / hi, rel=1e-9)
        assert m.undercut == pytest.approx(max(1 - c, 0.0), abs=1e-9)
        assert m.overcut == pytest.approx(max(c - 1, 0.0), abs=1e-9)


# ---------------------------------------------------------------- independent references


def _net_fn(model, off=(0.0, 0.0)):
    prm = model.params()
    return lambda u, w: depth_ref(prm, np.hypot(u - off[0], w - off[1]))


def _quad_reference(mp, mt):
    """scipy.integrate.quad of the five integrands in r, kinks located by sampling + brentq."""
    from scipy.integrate import quad
    from scipy.optimize import brentq

    gp = lambda r: depth_ref(mp.params(), r)  # noqa: E731
    gt = lambda r: depth_ref(mt.params(), r)  # noqa: E731
    rs = np.linspace(0, 1, 4001)
    pts = []
    for g in (gp, gt, lambda r: gp(r) - gt(r)):
        v = g(rs)
        for i in np.nonzero(np.sign(v[:-1]) * np.sign(v[1:]) < 0)[0]:
            pts.append(brentq(g, rs[i], rs[i + 1], xtol=1e-15))

    def fp(r):
        return max(float(gp(r)), 0.0)

    def ft(r):
        return max(float(gt(r)), 0.0)

    def integ(h):
        return 2 * np.pi * quad(lambda r: h(r) * r, 0, 1, points=pts or None, epsabs=1e-15, epsrel=1e-13, limit=200)[0]

    return [integ(fp), integ(ft), integ(lambda r: min(fp(r), ft(r))),
            integ(lambda r: max(ft(r) - fp(r), 0)), integ(lambda r: max(fp(r) - ft(r), 0))]


def test_concentric_networks_against_scipy_quad(rng):
    for hidden in (1, 3, 6):
        mp, mt = random_model(rng, hidden), random_model(rng, hidden)
        ref = _quad_reference(mp, mt)
        m = volume_metrics(RadialDepth(mp), RadialDepth(mt))
        got = [m.v_pred, m.v_truth, m.v_overlap, m.v_under, m.v_over]
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12 * max(ref[:2]))


def brute_force(fp, ft, R, n):
    """Plain-numpy midpoint rule on n rows w = R sin(phi) x n points per chord, row by row."""
    phi = -np.pi / 2 + (np.arange(n) + 0.5) * np.pi / n
    xi = -1 + (np.arange(n) + 0.5) * 2 / n
    out = np.zeros(5)
    for ph in phi:
        w = R * np.sin(ph)
        c = R * np.cos(ph)
        u = c * xi
        a = np.maximum(fp(u, w), 0)
        b = np.maximum(ft(u, w), 0)
        mn = np.minimum(a, b)
        q = np.array([a, b, mn, b - mn, a - mn]).sum(axis=1)
        out += q * (R * np.cos(ph)) * c * (2 / n) * (np.pi / n)
    return out


def test_offset_radial_against_brute_force(rng):
    mp, mt = random_model(rng, 3), random_model(rng, 1)
    op, ot = (0.12, -0.07), (-0.05, 0.1)
    ref1 = brute_force(_net_fn(mp, op), _net_fn(mt, ot), 1.0, 700)
    ref2 = brute_force(_net_fn(mp, op), _net_fn(mt, ot), 1.0, 1400)
    acc = np.abs(ref2 - ref1)  # the reference's own accuracy (midpoint error ~ h^2)
    for method, names in (("cartesian", ("cartesian",)), ("auto", ("lean_polar", "polar")), ("polar", ("polar",))):
        m = volume_metrics(RadialDepth(mp, op), RadialDepth(mt, ot), tol=1e-9, method=method)
        assert m.method in names and m.converged
        got = np.array([m.v_pred, m.v_truth, m.v_overlap, m.v_under, m.v_over])
        assert np.all(np.abs(got - ref2) <= acc + 1e-12), (got, ref2, acc)
    assert np.max(acc) < 1e-4 * max(ref2[:2])  # the check is not vacuous


def test_tolerance_is_met(rng):
    p = RadialDepth(random_model(rng, 3), (0.2, 0.05))
    t = RadialDepth.paraboloid(0.4, 0.8, (-0.1, 0.0))
    tight = volume_metrics(p, t, tol=1e-12)
    ref = np.array([tight.v_pred, tight.v_truth, tight.v_overlap, tight.v_under, tight.v_over])
    nodes = []
    for tol in (1e-4, 1e-6, 1e-8):
        m = volume_metrics(p, t, tol=tol)
        got = np.array([m.v_pred, m.v_truth, m.v_overlap, m.v_under, m.v_over])
        assert m.converged and m.rel_error <= tol
        assert np.max(np.abs(got - ref)) <= tol * max(ref[:2])
        nodes.append(m.nodes)
    assert nodes[0] < nodes[1] < nodes[2]


# ---------------------------------------------------------------- grids


def _sample(kind, h, a, step, half=1.2):
    n = int(round(2 * half / step)) + 1
    g = -half + step * np.arange(n)
    U, W = np.meshgrid(g, g)
    prof, _ = _profile(kind, h, a)
    r = np.hypot(U, W)
    return GridDepth(np.where(r < a, prof(r), 0.0), (-half, -half), step)


@pytest.mark.parametrize("kind", ["paraboloid", "cone"])
def test_grid_of_analytic_cavity_converges(kind):
    h, a = 0.4, 0.8
    exact = np.pi * a**2 * h * (0.5 if kind == "paraboloid" else 1 / 3)
    analytic = _field(kind, h, a)
    errs, dices = [], []
    for step in (0.08, 0.04, 0.02, 0.01):
        m = volume_metrics(_sample(kind, h, a, step), analytic, tol=1e-8)
        assert m.converged
        assert m.v_truth == pytest.approx(exact, rel=1e-8)
        errs.append(abs(m.v_pred - exact))
        dices.append(m.dice)
    errs = np.array(errs)
    # Bilinear interpolation error is O(step^2) inside; where the rim cuts the cells the
    # error depends on how the circle meets the grid, so only the overall order is clean.
    assert np.all(errs[1:] < errs[:-1]), errs
    order = np.polyfit(np.log([0.08, 0.04, 0.02, 0.01]), np.log(errs), 1)[0]
    assert order > 1.8, (order, errs)
    assert errs[-1] < 1e-5 * exact
    assert np.all(np.diff(dices) > 0) and dices[-1] > 1 - 1e-4


def test_grid_bilinear_integral_is_exact():
    # A grid whose values are a bilinear function over a region covering the ROI: the field is
    # exactly that function on the disk, whose integrals have closed forms.
    g = np.linspace(-1.5, 1.5, 7)
    U, W = np.meshgrid(g, g)
    grid = GridDepth(0.3 + 0.05 * U - 0.04 * W + 0.02 * U * W, (-1.5, -1.5), 0.5)
    flat = GridDepth(np.full((7, 7), 0.3), (-1.5, -1.5), 0.5)
    m = volume_metrics(grid, flat, tol=1e-11)
    # odd terms vanish on the disk: V = 0.3 pi R^2 for both
    assert m.v_pred == pytest.approx(0.3 * np.pi, rel=1e-10)
    assert m.v_truth == pytest.approx(0.3 * np.pi, rel=1e-10)
    # grid - flat = 0.05u - 0.04w + 0.02uw, its positive part's integral: compare with brute force
    ref = brute_force(lambda u, w: 0.3 + 0.05 * u - 0.04 * w + 0.02 * u * w, lambda u, w: 0.3 + 0 * u, 1.0, 1200)
    assert m.v_over == pytest.approx(ref[4], rel=1e-5)


def test_from_points_grids_scattered_samples(rng):
    kind, h, a = "paraboloid", 0.4, 0.8
    prof, _ = _profile(kind, h, a)
    exact = np.pi * a**2 * h / 2
    errs = []
    for n in (40, 80, 160):
        g = np.linspace(-1.2, 1.2, n)
        uw = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        uw = uw + rng.uniform(-0.2, 0.2, uw.shape) * (g[1] - g[0])  # jittered, not on grid nodes
        r = np.hypot(*uw.T)
        d = np.where(r < a, prof(r), 0.0)
        grid = GridDepth.from_points(uw, d, step=2.4 / n)
        m = volume_metrics(grid, _field(kind, h, a), tol=1e-7)
        errs.append(abs(m.v_pred - exact) / exact)
        assert np.all(grid.step * np.round(grid.origin / grid.step) == pytest.approx(grid.origin))
    assert errs[-1] < errs[0] / 4 and errs[-1] < 1e-3, errs


def test_from_points_matches_scipy_griddata(rng):
    from scipy.interpolate import griddata

    uw = rng.uniform(-1.0, 1.0, (3000, 2))
    d = np.sin(3 * uw[:, 0]) * np.cos(2 * uw[:, 1])
    g = GridDepth.from_points(uw, d, step=0.03, extent=(-1.2, 1.1, -0.9, 1.3), fill=0.0)
    U, W = np.meshgrid(g.u, g.w)
    ref = griddata(uw, d, (U, W), method="linear", fill_value=0.0)
    np.testing.assert_allclose(g.values, ref, atol=1e-13)
    assert g.u[0] <= -1.2 and g.u[-1] >= 1.1 and g.w[0] <= -0.9 and g.w[-1] >= 1.3


def _tilted_shot(h, a, rim, spacing):
    """Post-ablation points of a paraboloid cut by an oblique beam into a tilted plane."""
    vN = np.array([0.1, -0.05, 1.0])
    pN = np.array([0.0, 0.0, 0.05])
    v = np.array([0.25, 0.1, -0.9]) * 1.3  # not unit on purpose
    lp0 = laser_plane(np.zeros(3), v)
    pc = (-vN @ (np.zeros(3) - pN) / (vN @ lp0.direction)) * lp0.direction  # on the surface
    lp = laser_plane(pc, v)
    g = np.arange(-1.3, 1.3 + 1e-9, spacing)
    uw = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    base = lp.to_world(uw)
    pre = base - ((base - pN) @ vN / (vN @ lp.direction))[:, None] * lp.direction
    r = np.hypot(*uw.T)
    D = np.where(r < a, h * (1 - (r / a) ** 2), np.where(r < a + 0.1, -rim, 0.0))
    post = pre + D[:, None] * lp.direction
    return post, pN, vN, pc, v, lp, uw, D


def test_measured_depth_field_of_a_tilted_shot():
    h, a, step = 0.3, 0.6, 0.02
    exact = np.pi * a**2 * h / 2
    post, pN, vN, pc, v, lp, uw, D = _tilted_shot(h, a, 0.02, step)
    # depth of cut: signed, equals D; |d| is the spec formula with the raw vectors
    d = depth_of_cut(post, pN, vN, v)
    np.testing.assert_allclose(d, D, atol=1e-12)
    spec = np.linalg.norm(((-vN) @ (post - pN).T / ((-vN) @ (-v)))[:, None] * (-v), axis=1)
    np.testing.assert_allclose(np.abs(d), spec, atol=1e-12)
    np.testing.assert_allclose(lp.to_plane(post), uw, atol=1e-12)
    grid = measured_depth_field(post, pN, -2 * vN, pc, v, step=step)
    # the points sit on the grid nodes: the grid holds D there, rim (negative) included
    U, W = np.meshgrid(grid.u, grid.w)
    r = np.hypot(U, W)
    inside = (np.abs(U) <= 1.3 - 1e-9) & (np.abs(W) <= 1.3 - 1e-9)
    inside &= (np.abs(r - a) > 1e-6) & (np.abs(r - a - 0.1) > 1e-6)  # on an edge: rounding decides
    want = np.where(r < a, h * (1 - (r / a) ** 2), np.where(r < a + 0.1, -0.02, 0.0))
    np.testing.assert_allclose(grid.values[inside], want[inside], atol=1e-9)
    m = volume_metrics(grid, RadialDepth.paraboloid(h, a), tol=1e-7)
    # the rim counts as 0; next to the cavity edge the interpolation to the rim's -0.02 costs
    # an O(step) sliver of volume
    assert m.v_pred == pytest.approx(exact, rel=2e-3)
    assert m.dice > 0.998
    # the spec's unsigned |d| would count the rim as cut material
    post2, *_ = _tilted_shot(h, a, 0.0, step)
    clean = volume_metrics(measured_depth_field(post2, pN, vN, pc, v, step=step), RadialDepth.paraboloid(h, a), tol=1e-7)
    assert clean.v_pred == pytest.approx(exact, rel=2e-4)
    absgrid = GridDepth(np.abs(grid.values), grid.origin, grid.step)
    assert volume_metrics(absgrid, RadialDepth.paraboloid(h, a), tol=1e-7).v_pred > exact + 0.006  # rim area 0.41 mm^2 x 0.02 mm


# ---------------------------------------------------------------- laser plane


@pytest.mark.parametrize("v", [(0, 0, -1.0), (0.3, -0.2, -0.9), (1.0, 0, 0), (0, 0, 1.0), (0.2, 0.1, 2.0)])
def test_laser_plane_basis(v):
    c = np.array([0.3, -0.1, 0.2])
    lp = laser_plane(c, v)
    vh = np.asarray(v) / np.linalg.norm(v)
    np.testing.assert_allclose(lp.direction, vh, atol=1e-15)
    B = np.stack([lp.u, lp.w, lp.direction])
    np.testing.assert_allclose(B @ B.T, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(np.cross(lp.u, lp.w), -vh, atol=1e-14)
    # points on the beam axis (laser origin included) map to (0, 0)
    axis = c + np.outer([-1.0, 0.0, 0.7], vh)
    np.testing.assert_allclose(lp.to_plane(axis), 0.0, atol=1e-14)
    p = np.random.default_rng(3).normal(size=(20, 3))
    uw = lp.to_plane(p)
    np.testing.assert_allclose(uw, np.stack([(p - c) @ lp.u, (p - c) @ lp.w], 1), atol=1e-14)
    along = (p - c) @ vh
    np.testing.assert_allclose(lp.to_world(uw) + np.outer(along, vh), p, atol=1e-13)
    np.testing.assert_allclose(lp.to_world(uw, along=0.4), lp.to_world(uw) + 0.4 * vh, atol=1e-14)


def test_laser_plane_vertical_beam_is_xy():
    lp = laser_plane([0.1, 0.2, 0.0], [0, 0, -3.0])
    np.testing.assert_allclose(lp.u, [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(lp.w, [0, 1, 0], atol=1e-15)


def test_plane_radius_is_fk_distance(rng):
    model = random_model(rng, 3)
    c = np.array([0.1, -0.2, 0.0])
    v = np.array([0.3, 0.2, -1.0])
    pre = rng.uniform(-1, 1, (100, 3))
    cav = predict_cavity(pre, c, v, model)
    uw = laser_plane(c, v).to_plane(pre)
    np.testing.assert_allclose(np.hypot(*uw.T), cav.s, atol=1e-13)
    np.testing.assert_allclose(RadialDepth(model)(uw), cav.depth, atol=1e-13)


# ---------------------------------------------------------------- bad input

GOOD = RadialDepth.cone(0.4, 0.6)


@pytest.mark.parametrize("r", [0.0, -1.0, np.nan, np.inf])
def test_bad_roi_radius(r):
    with pytest.raises(ValueError, match="roi_radius"):
        volume_metrics(GOOD, GOOD, roi_radius=r)


def test_bad_grids():
    with pytest.raises(ValueError, match="values"):
        GridDepth([[0.0, np.nan], [0.0, 0.0]], (0, 0), 0.1)
    for shape in [(1, 5), (5, 1), (1, 1), (0, 3)]:
        with pytest.raises(ValueError, match="values.*2 x 2"):
            GridDepth(np.zeros(shape), (0, 0), 0.1)
    with pytest.raises(ValueError, match="values"):
        GridDepth(np.zeros(5), (0, 0), 0.1)
    with pytest.raises(ValueError, match="origin"):
        GridDepth(np.zeros((3, 3)), (0, 0, 0), 0.1)
    for s in (0.0, -0.1, np.nan):
        with pytest.raises(ValueError, match="step"):
            GridDepth(np.zeros((3, 3)), (0, 0), s)


def test_core_rejects_bad_grids_without_panicking():
    from cavityplan import _core

    with pytest.raises(ValueError, match="values"):
        _core.DepthField.grid(np.array([[0.0, np.nan], [0.0, 0.0]]), np.zeros(2), 0.1)
    with pytest.raises(ValueError, match="values"):
        _core.DepthField.grid(np.zeros((1, 4)), np.zeros(2), 0.1)
    with pytest.raises(ValueError, match="roi_radius"):
        _core.volume_metrics(GOOD._field, GOOD._field, -1.0)
    with pytest.raises(ValueError, match="tol"):
        _core.volume_metrics(GOOD._field, GOOD._field, 1.0, 0.0)


def test_mismatched_shapes_and_types(rng):
    with pytest.raises(ValueError, match="depth"):
        GridDepth.from_points(rng.uniform(size=(10, 2)), np.zeros(9))
    with pytest.raises(ValueError, match="uw"):
        GridDepth.from_points(rng.uniform(size=(10, 3)), np.zeros(10))
    with pytest.raises(ValueError, match="uw"):
        GridDepth.from_points(np.column_stack([np.arange(5.0), np.arange(5.0)]), np.zeros(5))  # collinear
    with pytest.raises(ValueError, match="uw"):
        GOOD(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="offset"):
        RadialDepth.cone(0.4, 0.6, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="radius"):
        RadialDepth.cone(0.4, 0.0)
    with pytest.raises(ValueError, match="points"):
        laser_plane(np.zeros(3), [0, 0, -1]).to_plane(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="direction"):
        laser_plane(np.zeros(3), [0, 0, 0])
    with pytest.raises(ValueError, match="direction"):
        depth_of_cut(np.zeros((3, 3)), np.zeros(3), [0, 0, 1.0], [1.0, 0, 0])  # beam in the plane
    with pytest.raises(ValueError, match="post_points"):
        measured_depth_field(np.zeros((3, 2)), np.zeros(3), [0, 0, 1.0], np.zeros(3), [0, 0, -1.0])
    with pytest.raises(TypeError, match="pred"):
        volume_metrics("cone", GOOD)
    with pytest.raises(TypeError, match="model"):
        RadialDepth("not a model")
    for tol in (0.0, -1e-6, 0.5, np.nan):
        with pytest.raises(ValueError, match="tol"):
            volume_metrics(GOOD, GOOD, tol=tol)


def test_zero_truth_is_an_error_not_nan():
    with pytest.raises(ValueError, match="truth"):
        volume_metrics(GOOD, RadialDepth.cone(0.4, 0.3, (3.0, 0.0)))


def test_budget_exhaustion_warns_and_reports(rng):
    p = RadialDepth(random_model(rng, 3), (0.2, 0.05))
    with pytest.warns(RuntimeWarning, match="not met"):
        m = volume_metrics(p, GOOD, tol=1e-12, max_nodes=50_000)
    assert not m.converged and np.isfinite(m.v_pred) and m.rel_error > 1e-12
    assert m.nodes <= 50_000


@pytest.mark.parametrize("max_nodes", [1000, 5000, 2_000_000])
def test_max_nodes_is_a_hard_limit_on_a_grid(rng, max_nodes):
    # Issue 13 class 1: max_nodes=1000 used to evaluate 15.4 M nodes on a grid. The limit
    # holds exactly: either a (non-converged) estimate within it, or an error naming it
    # when not even one pass over the grid's cells fits.
    n = 40
    g = np.linspace(-1.2, 1.2, n)
    uu, ww = np.meshgrid(g, g)
    vals = np.maximum(0.3 - 0.3 * (uu**2 + ww**2), 0) + 1e-3 * rng.standard_normal((n, n))
    grid = GridDepth(vals, (-1.2, -1.2), g[1] - g[0])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            m = volume_metrics(GOOD, grid, max_nodes=max_nodes)
    except ValueError as exc:
        assert "max_nodes" in str(exc) and "first pass" in str(exc)
        assert max_nodes < 2_000_000
    else:
        assert m.nodes <= max_nodes


def test_default_limit_holds_on_a_1000_grid():
    # The default max_nodes (2e7) holds on a 1000 x 1000 grid too (it took 71 M nodes).
    n = 1000
    g = np.linspace(-1.0, 1.0, n)
    uu, ww = np.meshgrid(g, g)
    grid = GridDepth(np.maximum(0.3 - 0.3 * (uu**2 + ww**2), 0), (-1.0, -1.0), g[1] - g[0])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            m = volume_metrics(GOOD, grid)
    except ValueError as exc:
        assert "max_nodes" in str(exc)
    else:
        assert m.nodes <= 20_000_000


def test_nan_depth_is_an_error_not_zero():
    # Issue 13 class 4: a NaN depth used to count as 0 (max(NaN, 0) = 0).
    vals = np.full((5, 5), 0.2)
    grid = GridDepth(vals, (-1.0, -1.0), 0.5)
    try:
        field = RadialDepth(DepthModel([1e300], [0.0], [1e300], 0.0, [0.0, 1.5], [0.0, 0.8]))
    except ValueError:
        pytest.skip("DepthModel rejects such weights at construction (issue 13 class 4)")
    if np.isfinite(field(np.array([[0.5, 0.0]]))).all():
        pytest.skip("this model is finite on this build")
    with pytest.raises(ValueError, match="pred"):
        volume_metrics(field, grid)


def test_model_accepted_as_field_and_to_dict(rng):
    model = random_model(rng, 1)
    m = volume_metrics(model, RadialDepth(model, scale=1.2))
    d = m.to_dict()
    assert set(d) >= {"v_pred", "v_truth", "v_overlap", "undercut", "overcut", "dice", "jaccard", "nodes", "error_estimate"}
    assert d["method"] == "radial"
    assert isinstance(DepthModel, type)


def test_radial_and_cartesian_methods_agree(rng):
    # An offset of 1e-13 mm forces the 2-D path on what is, to rounding, the 1-D problem.
    for hidden in (1, 3):
        mp, mt = random_model(rng, hidden), random_model(rng, hidden)
        a = volume_metrics(RadialDepth(mp), RadialDepth(mt, scale=0.9))
        b = volume_metrics(
            RadialDepth(mp, (1e-13, 0.0)), RadialDepth(mt, scale=0.9), tol=1e-10, method="cartesian"
        )
        assert (a.method, b.method) == ("radial", "cartesian")
        for k in ("v_pred", "v_truth", "v_overlap", "v_under", "v_over"):
            assert getattr(b, k) == pytest.approx(getattr(a, k), rel=1e-9, abs=1e-12), k


def test_default_tolerance_depends_on_field_kind():
    grid = _sample("paraboloid", 0.4, 0.8, 0.05)
    assert volume_metrics(GOOD, GOOD).tol == 1e-10
    assert volume_metrics(grid, GOOD).tol == 1e-6
    assert volume_metrics(grid, GOOD, tol=1e-8).tol == 1e-8


def test_offset_radial_pair_polar_against_high_precision_reference(rng):
    # Issue 13 (Python boundary): offset radial pairs by the polar rule about one centre. The
    # reference is a numpy tensor Gauss-Legendre rule about the *other* field's centre with
    # every crossing split out (tests/reference.py); at (24, 16, 3) it is good to ~2e-10 here.
    from reference import offset_radial_pair_integrals

    model = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    p, t = RadialDepth(model), RadialDepth(model, (0.31, -0.17), scale=0.8)
    ref = offset_radial_pair_integrals(p, t, 1.0, 24, 16, 3)
    for tol, method, name in ((1e-6, "auto", "lean_polar"), (1e-8, "auto", "lean_polar"), (1e-8, "polar", "polar")):
        m = volume_metrics(p, t, tol=tol, method=method)
        assert m.method == name and m.converged
        got = np.array([m.v_pred, m.v_truth, m.v_overlap, m.v_under, m.v_over])
        err = np.max(np.abs(got - ref)) / max(ref[:2])
        assert err <= tol, (tol, err)
    c = volume_metrics(p, t, tol=1e-12, method="cartesian")
    m = volume_metrics(p, t, tol=1e-12)
    for k in ("v_pred", "v_truth", "v_overlap", "v_under", "v_over"):
        assert getattr(m, k) == pytest.approx(getattr(c, k), rel=1e-11, abs=1e-14), k


def test_polar_falls_back_when_no_centre_is_inside_the_roi():
    a = RadialDepth.cone(0.3, 0.8, (1.2, 0.0))
    b = RadialDepth.cone(0.3, 0.8, (0.0, 1.3))
    m = volume_metrics(a, b, 1.0, tol=1e-8)
    assert m.method == "cartesian" and m.converged
    with pytest.raises(ValueError, match="method"):
        volume_metrics(a, b, 1.0, method="polar!")


def test_metrics_dict_of_the_core_holds_exactly_the_fields():
    # volume_metrics turns the core's dict into the instance's __dict__ (no dataclass __init__),
    # which is sound only while the dict's keys are the dataclass's fields, no more, no fewer.
    from cavityplan import _core
    from cavityplan.volume import METRIC_FIELDS, VolumeMetrics, _as_field

    model = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    p, t = RadialDepth(model), RadialDepth(model, offset=(0.3, 0.1), scale=0.8)
    for a, b in ((p, p), (p, t)):
        d = _core.volume_metrics(_as_field("pred", a), _as_field("truth", b), 1.0, 1e-6, 10**7, "auto")
        assert list(d) == list(METRIC_FIELDS)
        m = volume_metrics(a, b, tol=1e-6)
        assert m == VolumeMetrics(**{**m.to_dict(), "time_s": m.time_s}) and m.rel_error >= 0
        with pytest.raises(AttributeError):
            m.v_pred = 0.0
