"""Pipeline fixes found on the simulator families: automatic plane/quadric surface, signed rim depths."""

import numpy as np
import pytest

from cavityplan import DepthModel, predict_cavity
from cavityplan.dataset import (
    CURVATURE_SIGNIFICANCE,
    fit_local_surface,
    process_cavity,
    quadric_is_significant,
)
from cavityplan.oct.cavity import fit_pre_surface, segment_cavity


def _grid(half=1.6, step=0.02):
    g = np.arange(-half, half + 1e-9, step)
    return np.meshgrid(g, g)


def _sphere(X, Y, R):
    """Dome of radius R (mm) with its apex at the origin, z = 0 there."""
    return np.sqrt(R * R - X * X - Y * Y) - R


@pytest.mark.parametrize("noise", [0.0005, 0.005])
def test_auto_keeps_the_plane_on_a_plane(rng, noise):
    X, Y = _grid()
    z = 0.03 * X - 0.02 * Y + noise * rng.standard_normal(X.shape)
    pts = np.column_stack([X.ravel(), Y.ravel(), z.ravel()])
    assert fit_local_surface(pts, surface="auto").quadric is None
    assert fit_pre_surface(pts, "auto").kind == "plane"


def test_auto_takes_the_quadric_where_the_sag_exceeds_the_noise(rng):
    """Closed form: a dome of radius R departs from its best plane over a +-1.6 mm square by an
    RMS gap of about sqrt(var(r^2)) / (2 R) (0.41 mm^2 / 2R here); auto keeps the quadric when
    that gap exceeds CURVATURE_SIGNIFICANCE noise sigmas, and not below."""
    X, Y = _grid()
    r2 = (X * X + Y * Y).ravel()
    spread = float(np.std(r2))
    noise = 0.002
    for R, want in [(5.0, True), (40.0, True), (spread / (2 * 0.5 * CURVATURE_SIGNIFICANCE * noise), False)]:
        z = _sphere(X, Y, R) + noise * rng.standard_normal(X.shape)
        pts = np.column_stack([X.ravel(), Y.ravel(), z.ravel()])
        gap = spread / (2 * R)
        assert (gap > CURVATURE_SIGNIFICANCE * noise) == want, (R, gap)
        surf = fit_local_surface(pts, surface="auto")
        assert (surf.quadric is not None) == want, R
        assert quadric_is_significant(pts, fit_local_surface(pts, surface="quadric")) == want
        assert (fit_pre_surface(pts, "auto").kind == "quadric") == want, R


def test_auto_segments_a_cavity_on_a_strongly_curved_surface_that_the_plane_loses(rng):
    """A dome of R = 5 mm with a 0.4 mm deep, 0.5 mm radius cavity: the plane leaves the field's
    edge 'below' the surface and segments it as the cavity (the curved family's failure)."""
    g = np.arange(-1.6, 1.6 + 1e-9, 0.02)
    X, Y = np.meshgrid(g, g)
    r = np.hypot(X - 0.1, Y + 0.05)
    cav = 0.4 * np.clip(1 - (r / 0.5) ** 2, 0, None)
    z = _sphere(X, Y, 5.0) - cav + 0.001 * rng.standard_normal(X.shape)
    true = cav > 0.01
    for kind, good in [("plane", False), ("auto", True)]:
        surf, mask, _ = segment_cavity(g, g, z, kind=kind, min_threshold_mm=0.007)
        iou = np.count_nonzero(mask & true) / np.count_nonzero(mask | true)
        assert (iou > 0.85) == good, (kind, iou)
        if good:
            assert surf.kind == "quadric"


def test_signed_depths_keep_a_raised_rim_negative():
    """Exact FK cavity on a plane with a raised rim just outside it (d < 0 for 0.6 < s < 0.9):
    with roi_radius the rim's tuples keep their sign; the spec's |.| mirrors them into a cut."""
    model = DepthModel([3.0], [1.0], [-1.0], 0.0, [0.0, 1.0], [0.0, 0.5])
    X, Y = _grid(step=0.03)
    pre = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    v = np.array([0.2, 0.0, -np.sqrt(1 - 0.04)])
    cav = predict_cavity(pre, np.zeros(3), v, model)
    s = cav.s
    rim = np.where((s > 0.6) & (s < 0.9), -0.03 * np.sin(np.pi * (s - 0.6) / 0.3), 0.0)
    d = np.where(s < 0.6, cav.depth, rim)
    pts = pre + d[:, None] * v
    inside = s < 0.55
    signed = process_cavity(pts[inside], pts[~inside], v, roi_radius=1.0, seed=0)
    spec = process_cavity(pts[inside], pts[~inside], v, roi_radius=1.0, seed=0, signed=False)
    on_rim = (signed.s > 0.65) & (signed.s < 0.85)
    assert on_rim.sum() > 100
    # The robust plane ignores the rim (it is fitted to the flat surround beyond it).
    assert signed.depth[on_rim].max() < -0.005
    np.testing.assert_allclose(spec.depth, np.abs(signed.depth))
    # Cavity points are the same either way.
    deep = signed.s < 0.5
    np.testing.assert_allclose(signed.depth[deep], spec.depth[deep])
