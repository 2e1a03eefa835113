"""roi_radius="auto": the tuple radius follows the measured crater (cavityplan.dataset)."""

import numpy as np
import pytest

from cavityplan.dataset import ROI_RADIUS_FLOOR, crater_radius, field_radius, process_cavity


def _flat_scene(rng, radius, depth=0.5, half=2.0, step=0.02, noise=0.002):
    """A parabolic crater d = depth (1 - (s/radius)^2) in a z = 0 plane, square field, beam -z."""
    g = np.arange(-half, half + 1e-9, step)
    X, Y = np.meshgrid(g, g)
    r = np.hypot(X, Y)
    d = np.where(r < radius, depth * (1 - (r / radius) ** 2), 0.0)
    Z = -d + noise * rng.standard_normal(X.shape)
    pts = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    cav = (d > 0.01).ravel()
    return pts[cav], pts[~cav]


def test_crater_radius_closed_form(rng):
    """On a parabolic crater of radius R the profile falls into the noise at R (one 0.05 mm bin)."""
    for R in (0.6, 1.3, 1.8):
        cav, sur = _flat_scene(rng, R)
        p = np.concatenate([cav, sur])
        s = np.hypot(p[:, 0], p[:, 1])
        r_c = crater_radius(s, -p[:, 2], 0.002)
        # threshold 2 % of the depth: the parabola crosses it at R sqrt(0.98) = 0.99 R
        assert 0.99 * R - 0.05 <= r_c <= R + 0.05, (R, r_c)
    assert crater_radius(np.array([]), np.array([]), 0.002) is None
    flat = rng.standard_normal(2000) * 0.002
    assert crater_radius(rng.uniform(0, 2, 2000), flat, 0.002) is None  # no crater: cannot say


def test_field_radius_is_the_inscribed_disk(rng):
    cav, sur = _flat_scene(rng, 0.5, half=1.5)
    p = np.concatenate([cav, sur])
    for c in ([0.0, 0.0, 0.0], [0.4, -0.2, 0.0]):
        c = np.array(c)
        s = np.hypot(p[:, 0] - c[0], p[:, 1] - c[1])
        expect = 1.5 - np.abs(c[:2]).max()
        assert abs(field_radius(s, p, c, [0, 0, -1]) - expect) < 0.03


def test_auto_radius_rule_and_fallbacks(rng):
    v = [0.0, 0.0, -1.0]
    # wide crater: 1.5 x 1.3 mm = 1.95 mm, inside the 2 mm field (minus the centre's offset)
    cav, sur = _flat_scene(rng, 1.3, half=2.5)
    pc = process_cavity(cav, sur, v, roi_radius="auto", seed=0)
    assert 1.5 * 1.25 <= pc.roi_radius <= 1.5 * 1.35 and pc.s.max() <= pc.roi_radius
    # the scanned field caps it
    cav, sur = _flat_scene(rng, 1.3, half=1.6)
    pc = process_cavity(cav, sur, v, roi_radius="auto", seed=0)
    assert 1.45 <= pc.roi_radius <= 1.6 + 0.02  # the field edge, within a grid step
    # narrow crater: the 1 mm floor gives exactly the fixed-1 mm tuples
    cav, sur = _flat_scene(rng, 0.5)
    a = process_cavity(cav, sur, v, roi_radius="auto", seed=0)
    b = process_cavity(cav, sur, v, roi_radius=1.0, seed=0)
    assert a.roi_radius == ROI_RADIUS_FLOOR == b.roi_radius
    np.testing.assert_array_equal(a.s_sample, b.s_sample)
    np.testing.assert_array_equal(a.d_sample, b.d_sample)
    with pytest.raises(ValueError, match="roi_radius: expected a value > 0 mm or 'auto'"):
        process_cavity(cav, sur, v, roi_radius="wide")
    with pytest.raises(ValueError, match="roi_radius"):
        process_cavity(cav, sur, v, roi_radius=-1.0)
    assert process_cavity(cav, sur, v, seed=0, n_samples=50).roi_radius is None


def test_auto_radius_covers_a_deep_crater(tmp_path):
    """On a simulated ``deep`` cavity (OCT reconstruction, as the pipeline) the fixed 1 mm stops
    inside the true crater (the answer key's 2 % extent), the automatic radius reaches past it."""
    from cavityplan.experiments.families import true_crater_extent
    from cavityplan.oct import read_scan, reconstruct
    from cavityplan.simulate import QUICK_SETTINGS, simulate_cavity, write_cavity
    from cavityplan.simulate.families import family_settings

    sim = simulate_cavity("agar-0.5-high", 2, settings=family_settings("deep", QUICK_SETTINGS), family="deep")
    write_cavity(tmp_path / "c", sim)
    scan = read_scan(tmp_path / "c")
    r = reconstruct(scan, "robust", pre_surface="auto")
    v = scan.meta.incident_vector
    extent = true_crater_extent(sim.truth)
    fixed = process_cavity(r.cavity_points, r.surround_points, v, roi_radius=1.0, surface="auto")
    auto = process_cavity(r.cavity_points, r.surround_points, v, roi_radius="auto", surface="auto")
    assert extent > 1.2  # measured 1.33 mm
    assert fixed.s.max() <= 1.0 < extent
    assert auto.roi_radius >= extent and auto.s.max() >= extent
