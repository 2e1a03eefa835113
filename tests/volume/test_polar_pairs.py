"""The polar method for two radial fields with offset centres (issue 13, the Python boundary).

Random offset pairs against the general 2-D path (``method="cartesian"`` at tol 1e-12, an
independent quadrature: iterated over w and u with its own breakpoints) and, where it applies,
the high-precision numpy reference ``tests/reference.py::offset_radial_pair_integrals``: the
error must stay within the requested tolerance (relative to max(V_pred, V_truth)), `converged`
must be honest, and the work limit must hold.
"""

import numpy as np
import pytest
from conftest import random_model

from cavityplan import RadialDepth, volume_metrics

KEYS = ("v_pred", "v_truth", "v_overlap", "v_under", "v_over")


def _vals(m):
    return np.array([getattr(m, k) for k in KEYS])


def _check(p, t, roi=1.0, tol=1e-8):
    m = volume_metrics(p, t, roi, tol=tol)
    c = volume_metrics(p, t, roi, tol=1e-12, method="cartesian")
    assert m.method == "polar" and m.converged, m
    err = np.max(np.abs(_vals(m) - _vals(c))) / max(c.v_pred, c.v_truth)
    assert err <= tol, (err, m)
    return m, err


def _offset(rng, lo, hi):
    r, a = rng.uniform(lo, hi), rng.uniform(0, 2 * np.pi)
    return (r * np.cos(a), r * np.sin(a))


def test_random_network_pairs_with_both_centres_inside(rng):
    for _ in range(3):
        mp, mt = random_model(rng, 2), random_model(rng, 2)
        p = RadialDepth(mp, _offset(rng, 0.0, 0.6), scale=rng.uniform(0.5, 1.5))
        t = RadialDepth(mt, _offset(rng, 0.05, 0.7), scale=rng.uniform(0.5, 1.5))
        _check(p, t)


def test_one_centre_outside_the_roi(rng):
    for _ in range(2):
        p = RadialDepth(random_model(rng, 1), _offset(rng, 0.0, 0.5))
        t = RadialDepth(random_model(rng, 1), _offset(rng, 1.1, 1.5), scale=rng.uniform(0.5, 1.0))
        _check(p, t)


def test_cones_inside_and_outside_each_others_reach_and_touching(rng):
    # Apart, overlapping, one inside the other's rim, and rims touching (|o_p - o_t| = a_p + a_t).
    cases = [
        ((0.4, 0.5, (-0.3, 0.1)), (0.3, 0.35, (0.35, -0.2))),
        ((0.4, 0.6, (0.1, 0.0)), (0.5, 0.3, (0.3, 0.1))),
        ((0.3, 0.8, (0.0, 0.0)), (0.6, 0.2, (0.25, 0.2))),
        ((0.35, 0.4, (-0.4, 0.0)), (0.25, 0.4, (0.4, 0.0))),
    ]
    for (hp, ap, op), (ht, at, ot) in cases:
        _check(RadialDepth.cone(hp, ap, op), RadialDepth.paraboloid(ht, at, ot))
        _check(RadialDepth.paraboloid(hp, ap, op), RadialDepth.cone(ht, at, ot))


def test_the_roi_cutting_both_fields(rng):
    p = RadialDepth(random_model(rng, 2), (0.1, -0.05))
    t = RadialDepth(random_model(rng, 2), (-0.15, 0.1), scale=0.8)
    _check(p, t, roi=0.4)
    _check(RadialDepth.cone(0.4, 0.9, (0.2, 0.0)), RadialDepth.paraboloid(0.3, 1.0, (-0.1, 0.2)), roi=0.5)


def test_one_field_zero():
    t = RadialDepth.cone(0.4, 0.5, (0.2, 0.1))
    m, _ = _check(RadialDepth.cone(0.4, 0.5, (-0.2, 0.0)).__class__.cone(0.4, 0.5, (-0.2, 0.0)), t)
    z = RadialDepth.cone(0.0, 0.5, (-0.2, 0.0))
    m = volume_metrics(z, t, tol=1e-8)
    assert m.method == "polar" and m.converged
    assert m.v_pred == 0.0 and m.v_overlap == 0.0 and m.undercut == pytest.approx(1.0, abs=1e-12)
    assert m.v_truth == pytest.approx(np.pi * 0.25 * 0.4 / 3, rel=1e-9)


@pytest.mark.parametrize("tol", [1e-6, 1e-8, 1e-10])
def test_tolerance_and_high_precision_reference(tol):
    from reference import offset_radial_pair_integrals

    from cavityplan import DepthModel

    model = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    p, t = RadialDepth(model), RadialDepth(model, (0.31, -0.17), scale=0.8)
    ref = offset_radial_pair_integrals(p, t, 1.0, 32, 20, 4)  # good to ~5e-11 here
    m = volume_metrics(p, t, tol=tol)
    assert m.method == "polar" and m.converged
    err = np.max(np.abs(_vals(m) - ref)) / max(ref[:2])
    assert err <= max(tol, 1e-10), err
    # The budget: the order of 10^4 nodes at 1e-8 (it was 52 107 before).
    if tol == 1e-8:
        assert m.nodes < 30_000, m.nodes


@pytest.mark.parametrize("max_nodes", [1000, 8000, 15000, 30000])
def test_work_limit_holds_and_converged_is_honest(max_nodes):
    import warnings

    from cavityplan import DepthModel

    model = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    p, t = RadialDepth(model), RadialDepth(model, (0.31, -0.17), scale=0.8)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        try:
            m = volume_metrics(p, t, tol=1e-10, max_nodes=max_nodes)
        except ValueError as e:  # too small for one pass over the structure
            assert "max_nodes" in str(e)
            return
    # Not enough for 1e-10 (which takes ~44 000 nodes): the limit holds and says so.
    assert m.nodes <= max_nodes and not m.converged
    assert any("not met" in str(x.message) for x in w)
