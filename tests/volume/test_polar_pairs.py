"""The polar methods for two radial fields with offset centres (issue 13, the Python boundary).

Random offset pairs against the general 2-D path (``method="cartesian"`` at tol 1e-12, an
independent quadrature: iterated over w and u with its own breakpoints) and, where it applies,
the high-precision numpy reference ``tests/reference.py::offset_radial_pair_integrals``: the
error must stay within the requested tolerance (relative to max(V_pred, V_truth)), `converged`
must be honest, and the work limit must hold. Both polar paths are checked: the lean rule
(``"lean_polar"``, chosen where both profiles are non-increasing where positive) and the
adaptive one (``method="polar"``, and ``"auto"`` where the lean rule does not apply).
"""

import warnings

import numpy as np
import pytest
from conftest import random_model

from cavityplan import DepthModel, RadialDepth, volume_metrics

KEYS = ("v_pred", "v_truth", "v_overlap", "v_under", "v_over")


def _vals(m):
    return np.array([getattr(m, k) for k in KEYS])


def _reference(p, t, roi):
    """The numpy reference (polar about its *truth's* centre: the centre inside the ROI)."""
    from reference import offset_radial_pair_integrals

    if np.hypot(*t.offset) < roi:
        return offset_radial_pair_integrals(p, t, roi, 32, 20, 4)
    return offset_radial_pair_integrals(t, p, roi, 32, 20, 4)[[1, 0, 2, 4, 3]]


def _check(p, t, roi=1.0, tol=1e-8, lean=None, baseline="cartesian"):
    """Auto and the adaptive polar path against the Cartesian one at 1e-12 (or the numpy
    reference); `lean`: whether auto must take the lean rule (None: either)."""
    if baseline == "cartesian":
        cv = _vals(volume_metrics(p, t, roi, tol=1e-12, method="cartesian"))
    else:
        cv = _reference(p, t, roi)
    out = []
    for method in ("auto", "polar"):
        m = volume_metrics(p, t, roi, tol=tol, method=method)
        assert m.method in ("polar", "lean_polar") and m.converged, m
        if method == "polar":
            assert m.method == "polar"
        elif lean is not None:
            assert m.method == ("lean_polar" if lean else "polar"), m
        err = np.max(np.abs(_vals(m) - cv)) / max(cv[:2])
        assert err <= max(tol, 1e-10 if baseline == "reference" else 0.0), (err, m)
        out.append((m, err))
    return out[0]


def _offset(rng, lo, hi):
    r, a = rng.uniform(lo, hi), rng.uniform(0, 2 * np.pi)
    return (r * np.cos(a), r * np.sin(a))


def monotone_model(rng, hidden=1):
    """A random depth network whose profile decreases with s (every w1_h w2_h < 0)."""
    w1 = -rng.uniform(0.5, 3.0, hidden)
    return DepthModel(
        w1,
        rng.uniform(-1.0, 1.0, hidden),
        rng.uniform(0.3, 1.2, hidden),
        float(rng.uniform(-0.2, 0.2)),
        [0.0, float(rng.uniform(0.8, 1.6))],
        [0.0, float(rng.uniform(0.3, 1.0))],
    )


def test_random_network_pairs_with_both_centres_inside(rng):
    for _ in range(3):
        mp, mt = random_model(rng, 2), random_model(rng, 2)
        p = RadialDepth(mp, _offset(rng, 0.0, 0.6), scale=rng.uniform(0.5, 1.5))
        t = RadialDepth(mt, _offset(rng, 0.05, 0.7), scale=rng.uniform(0.5, 1.5))
        _check(p, t)


def test_random_monotone_network_pairs_take_the_lean_rule(rng):
    # Centres both inside, one outside, near and far apart; zero circles inside and outside
    # the ROI (d_range starts at -0.3 for some: the profile crosses 0 inside the reach).
    for i in range(8):
        mp, mt = monotone_model(rng, 1 + i % 2), monotone_model(rng, 1 + (i + 1) % 2)
        if i % 3 == 2:
            mt = DepthModel(mt.w1, mt.b1, mt.w2, mt.b2, mt.s_range, [-0.3, float(mt.d_range[1])])
        op = _offset(rng, 0.0, 0.5)
        ot = _offset(rng, 1.05, 1.4) if i % 4 == 3 else _offset(rng, 0.05, 0.8)
        p = RadialDepth(mp, op, scale=rng.uniform(0.5, 1.5))
        t = RadialDepth(mt, ot, scale=rng.uniform(0.5, 1.5))
        for tol in (1e-6, 1e-10):
            # With o outside the ROI the Cartesian path at 1e-12 is off by 1.6e-8 on one of
            # these pairs (both polar paths and the numpy reference agree to 1e-15): the
            # reference is the baseline there.
            _check(p, t, tol=tol, lean=True, baseline="reference" if i % 4 == 3 else "cartesian")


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
        _check(RadialDepth.cone(hp, ap, op), RadialDepth.paraboloid(ht, at, ot), lean=True)
        _check(RadialDepth.paraboloid(hp, ap, op), RadialDepth.cone(ht, at, ot), lean=True)


def test_the_roi_cutting_both_fields(rng):
    p = RadialDepth(random_model(rng, 2), (0.1, -0.05))
    t = RadialDepth(random_model(rng, 2), (-0.15, 0.1), scale=0.8)
    _check(p, t, roi=0.4)
    _check(RadialDepth.cone(0.4, 0.9, (0.2, 0.0)), RadialDepth.paraboloid(0.3, 1.0, (-0.1, 0.2)), roi=0.5, lean=True)
    p = RadialDepth(monotone_model(rng, 2), (0.1, -0.05))
    t = RadialDepth(monotone_model(rng, 1), (-0.15, 0.1), scale=0.8)
    _check(p, t, roi=0.4, lean=True)


def test_one_field_zero():
    t = RadialDepth.cone(0.4, 0.5, (0.2, 0.1))
    _check(RadialDepth.cone(0.4, 0.5, (-0.2, 0.0)), t, lean=True)
    z = RadialDepth.cone(0.0, 0.5, (-0.2, 0.0))
    for method in ("auto", "polar"):
        m = volume_metrics(z, t, tol=1e-8, method=method)
        assert m.method == ("lean_polar" if method == "auto" else "polar") and m.converged
        assert m.v_pred == 0.0 and m.v_overlap == 0.0 and m.undercut == pytest.approx(1.0, abs=1e-12)
        assert m.v_truth == pytest.approx(np.pi * 0.25 * 0.4 / 3, rel=1e-9)


def test_fields_equal_at_the_other_centre_take_the_adaptive_path():
    # The crossing curve passes through o (the other field's tip): the lean rule does not
    # apply there, the adaptive path does (and agrees with the Cartesian one).
    a = RadialDepth.cone(0.5, 0.8, (0.0, 0.0))
    o = (0.3, 0.1)
    b = RadialDepth.cone(0.5 * (1 - np.hypot(*o) / 0.8), 0.6, o)
    _check(a, b, lean=False)


def _bench_pair():
    model = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    return RadialDepth(model), RadialDepth(model, (0.31, -0.17), scale=0.8)


@pytest.mark.parametrize("tol", [1e-6, 1e-8, 1e-10])
def test_tolerance_and_high_precision_reference(tol):
    from reference import offset_radial_pair_integrals

    p, t = _bench_pair()
    ref = offset_radial_pair_integrals(p, t, 1.0, 32, 20, 4)  # good to ~5e-11 here
    for method, name in (("auto", "lean_polar"), ("polar", "polar")):
        m = volume_metrics(p, t, tol=tol, method=method)
        assert m.method == name and m.converged
        err = np.max(np.abs(_vals(m) - ref)) / max(ref[:2])
        assert err <= max(tol, 1e-10), err
        # The estimate is honest: it bounds the actual error (against the Cartesian path).
        c = volume_metrics(p, t, tol=1e-12, method="cartesian")
        assert np.max(np.abs(_vals(m) - _vals(c))) <= m.error_estimate + 1e-14
    # The lean rule's node count at 1e-8 (23 690 for the adaptive path, 52 107 before it).
    if tol == 1e-8:
        assert volume_metrics(p, t, tol=tol).nodes < 6000


def test_work_limit_holds_and_converged_is_honest():
    p, t = _bench_pair()
    for method in ("auto", "polar"):
        full = volume_metrics(p, t, tol=1e-10, method=method)
        assert full.converged
        for limit in sorted({max(1000, int(f * full.nodes)) for f in (0.05, 0.3, 0.6, 0.9, 0.99)}):
            with warnings.catch_warnings(record=True) as w:
                warnings.simplefilter("always")
                try:
                    m = volume_metrics(p, t, tol=1e-10, max_nodes=limit, method=method)
                except ValueError as e:  # too small for one pass over the structure
                    assert "max_nodes" in str(e)
                    continue
            # Less than the run needs: the limit holds and says so.
            assert m.nodes <= limit and not m.converged, (limit, m)
            assert any("not met" in str(x.message) for x in w)


# A known defect of the adaptive polar path (session 7's sweep of random monotone pairs,
# docs/python-boundary.md "Fifth pass"): on this pair it agrees with the lean rule (and the
# numpy reference, to 7e-11) at tol 1e-8 ... 1e-11, but at tol 5e-12 and below its overlap is
# 2.1e-9 off while it still says converged with an estimate of ~1e-13. Strict, so that a fix
# shows up as an unexpected pass.
_SLIVER_PAIR = (
    ([-1.5895869486565477, -0.9482459333166664, -0.592470865938184],
     [0.5371694434206162, -0.8329641412661464, 0.28780630536596163],
     [0.8071892101536415, 0.9656114883617359, 1.149502136701807], -0.10539140384633337,
     [0.0, 1.18608327415676], [0.0, 0.8260934481106219], 0.699555637293808,
     (-0.006177188848721125, -0.007261983410962318)),
    ([-1.0058954214794544], [-0.8159767530143516], [0.4242206879461845], 0.17267519431124634,
     [0.0, 1.4315401624121606], [-0.3, 0.44028759552418895], 0.9722253635804096,
     (0.04187443053502795, 0.30037328509117767)),
)


def _sliver_fields():
    out = []
    for w1, b1, w2, b2, sr, dr, scale, off in _SLIVER_PAIR:
        out.append(RadialDepth(DepthModel(w1, b1, w2, b2, sr, dr), off, scale=scale))
    return out


def test_sliver_pair_lean_rule_agrees_with_the_reference():
    p, t = _sliver_fields()
    ref = _reference(p, t, 1.0)
    for tol in (1e-8, 1e-12):
        m = volume_metrics(p, t, tol=tol)
        assert m.method == "lean_polar" and m.converged
        # V_truth, overlap, undercut: to 2e-10 of the reference. (The reference's V_pred, and so
        # its overcut, is 1.8e-9 off here: scipy.quad of the 1-D volume agrees with ours to 1e-15.)
        assert np.max(np.abs(_vals(m) - ref)[1:4]) / max(ref[:2]) < 2e-10


@pytest.mark.xfail(strict=True, reason="adaptive polar path: 2.1e-9 off at tol <= 5e-12 on this pair, converged claimed (known defect)")
def test_sliver_pair_adaptive_polar_path_at_tight_tolerance():
    p, t = _sliver_fields()
    lean = _vals(volume_metrics(p, t, tol=1e-12))
    m = volume_metrics(p, t, tol=1e-12, method="polar")
    assert m.converged
    assert np.max(np.abs(_vals(m) - lean)) <= m.error_estimate + 1e-12
