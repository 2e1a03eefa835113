"""Property tests (hypothesis) of plan, plan_many and volume_metrics (issue 13).

Deterministic (``derandomize=True``) with a fixed number of cases each (stated in the
``settings`` of every test: 30 for plan, 10 batches for plan_many, 60 for volume_metrics, 40
for each hostile-input test), so the default suite's time stays bounded (~10 s in all here).
"""

import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from cavityplan import (  # noqa: E402
    DepthModel,
    PlanStatus,
    RadialDepth,
    plan,
    plan_many,
    predict_cavity,
    volume_metrics,
)

MODEL = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
G = np.linspace(-1.5, 1.5, 12)
XX, YY = np.meshgrid(G, G)
PRE = np.column_stack([XX.ravel(), YY.ravel(), np.zeros(XX.size)])
STATUSES = set(PlanStatus)

def fixed(n):
    """n cases, derandomised (the same n cases on every run), no deadline, no database."""
    return settings(
        max_examples=n,
        derandomize=True,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow],
        database=None,
    )

coord = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def problems(draw):
    """A target cut by a shot within 1 mm of the centre, tilted up to ~35 degrees, a start
    anywhere in the paper's box, and a random box on p_c that may or may not hold the shot."""
    c = np.array([draw(coord), draw(coord), 0.0])
    tilt = draw(st.floats(0.0, 0.6))
    az = draw(st.floats(0.0, 2 * math.pi))
    v = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)])
    v *= draw(st.floats(0.5, 1.2))
    tg = predict_cavity(PRE, c, v, MODEL).points
    noise = draw(st.sampled_from([0.0, 1e-3, 0.05]))
    if noise:
        tg = tg + noise * np.random.default_rng(draw(st.integers(0, 2**31))).standard_normal(tg.shape)
    x0 = np.array([draw(coord), draw(coord), 0.0, draw(coord) * 0.5, draw(coord) * 0.5, -1.0])
    half = draw(st.floats(0.05, 2.0))
    lo_c = np.array([-half, -half, -np.inf])
    kw = {}
    form = draw(st.sampled_from(["defaults", "bounds", "inequality", "center_z", "unit"]))
    if form == "bounds":
        kw["center_bounds"] = (lo_c, -lo_c)
    elif form == "inequality":
        kw["inequalities"] = (np.array([[0, 0, 0, 0, 0, 1.0]]), np.array([draw(st.floats(0.3, 0.9))]))
    elif form == "center_z":
        kw["center_z"] = draw(st.floats(-0.5, 0.5))
    elif form == "unit":
        kw["mode"] = "unit"
    return tg, x0, kw


def check_result(r, kw, max_iter, max_restarts):
    assert r.status in STATUSES
    assert r.success == (r.status == PlanStatus.CONVERGED)
    assert r.nit <= 2 * (1 + max_restarts) * max_iter
    if r.status == PlanStatus.INFEASIBLE:
        assert np.isnan(r.x).all()
        return
    assert np.isfinite(r.x).all() and np.isfinite(r.cost) and r.cost >= 0
    assert r.constraint_violation <= 1e-9, r.constraint_violation
    if "center_z" in kw:
        assert abs(r.x[2] - kw["center_z"]) <= 1e-9
    if "inequalities" in kw:
        a, b = kw["inequalities"]
        assert (a @ r.x + b <= 1e-9).all()
    if "center_bounds" in kw:
        lo, hi = kw["center_bounds"]
        assert (r.x[:2] >= lo[:2] - 1e-9).all() and (r.x[:2] <= hi[:2] + 1e-9).all()
    if kw.get("mode") == "unit":
        assert abs(np.linalg.norm(r.x[3:]) - 1.0) <= 1e-9
    else:
        assert (np.abs(r.x[3:]) <= 1 + 1e-9).all()  # the default direction box


@fixed(30)
@given(problems(), st.sampled_from([5, 30, 100]))
def test_plan_results_keep_their_promises(prob, max_iter):
    tg, x0, kw = prob
    r = plan(PRE, tg, MODEL, x0, max_iter=max_iter, max_restarts=2, **kw)
    check_result(r, kw, max_iter, 2)


@fixed(10)
@given(st.lists(problems(), min_size=1, max_size=3))
def test_plan_many_matches_plan_one_by_one(probs):
    tgs = np.stack([p[0] for p in probs])
    x0s = np.stack([p[1] for p in probs])
    rs = plan_many(PRE, tgs, MODEL, x0s, max_restarts=1)
    assert len(rs) == len(probs)
    for r, tg, x0 in zip(rs, tgs, x0s):
        one = plan(PRE, tg, MODEL, x0, max_restarts=1)
        check_result(r, {}, 100, 1)
        assert r.status == one.status and np.array_equal(r.x, one.x, equal_nan=True)


bad_value = st.sampled_from([np.nan, np.inf, -np.inf])


@fixed(40)
@given(st.sampled_from(["pre_points", "targets", "x0"]), bad_value, st.integers(0, 10**6))
def test_plan_hostile_values_raise_naming_the_argument(arg, bad, where):
    args = {"pre_points": PRE.copy(), "targets": PRE.copy(), "x0": np.array([0, 0, 0, 0, 0, -1.0])}
    a = args[arg]
    a.flat[where % a.size] = bad
    with pytest.raises(ValueError, match=arg):
        plan(args["pre_points"], args["targets"], MODEL, args["x0"])
    with pytest.raises(ValueError, match=arg):
        plan_many(args["pre_points"], args["targets"], MODEL, args["x0"])


@fixed(40)
@given(
    st.sampled_from(["pre_points", "targets", "x0"]),
    st.lists(st.integers(0, 7), min_size=0, max_size=3),
)
def test_plan_hostile_shapes_raise_naming_the_argument(arg, shape):
    args = {"pre_points": PRE, "targets": PRE, "x0": np.array([0, 0, 0, 0, 0, -1.0])}
    good = args[arg].shape
    if tuple(shape) == good or (arg != "x0" and len(shape) == 2 and shape[1] == 3 and shape[0] == PRE.shape[0]):
        return
    args = dict(args, **{arg: np.zeros(shape)})
    with pytest.raises(ValueError, match=arg):
        plan(args["pre_points"], args["targets"], MODEL, args["x0"])


@st.composite
def radial_fields(draw):
    kind = draw(st.sampled_from(["cone", "paraboloid", "model"]))
    off = (draw(st.floats(-0.6, 0.6)), draw(st.floats(-0.6, 0.6)))
    if draw(st.booleans()):
        off = (0.0, 0.0)
    if kind == "model":
        return RadialDepth(MODEL, off, scale=draw(st.floats(0.2, 2.0)))
    make = RadialDepth.cone if kind == "cone" else RadialDepth.paraboloid
    return make(draw(st.floats(0.05, 1.0)), draw(st.floats(0.1, 1.5)), off)


@fixed(60)
@given(radial_fields(), radial_fields(), st.floats(0.3, 1.5), st.sampled_from([1e-6, 1e-8]))
def test_volume_metrics_ranges_symmetry_and_limits(p, t, roi, tol):
    try:
        m = volume_metrics(p, t, roi, tol=tol, max_nodes=2_000_000)
        r = volume_metrics(t, p, roi, tol=tol, max_nodes=2_000_000)
    except ValueError as exc:  # V = 0 in the ROI: named, never NaN
        assert "truth" in str(exc) or "max_nodes" in str(exc)
        return
    for x in (m, r):
        assert x.nodes <= 2_000_000
        assert 0 <= x.dice <= 1 + 1e-12 and 0 <= x.jaccard <= 1 + 1e-12 and x.jaccard <= x.dice + 1e-12
        assert 0 <= x.undercut <= 1 + 1e-9 and x.overcut >= 0
        assert x.v_overlap <= min(x.v_pred, x.v_truth) * (1 + 1e-9) + 1e-15
        assert abs(x.v_pred - x.v_overlap - x.v_over) <= 1e-6 * max(x.v_pred, x.v_truth)
    scale = tol * max(m.v_pred, m.v_truth) * 50 + 1e-14
    if m.converged and r.converged:
        assert abs(m.v_pred - r.v_truth) <= scale and abs(m.v_truth - r.v_pred) <= scale
        assert abs(m.v_overlap - r.v_overlap) <= scale
        assert abs(m.dice - r.dice) <= 100 * tol


@fixed(30)
@given(st.floats(0.05, 1.0), st.floats(0.1, 0.9), st.floats(0.05, 1.0), st.floats(0.1, 0.9))
def test_concentric_cones_closed_form(h1, a1, h2, a2):
    m = volume_metrics(RadialDepth.cone(h1, a1), RadialDepth.cone(h2, a2), 1.0)
    v1, v2 = math.pi * a1 * a1 * h1 / 3, math.pi * a2 * a2 * h2 / 3
    assert m.converged and m.method == "radial"
    assert abs(m.v_pred - v1) <= 1e-9 * v1 and abs(m.v_truth - v2) <= 1e-9 * v2


@fixed(40)
@given(
    st.sampled_from(["roi_radius", "tol", "max_nodes"]),
    st.sampled_from([np.nan, np.inf, -1.0, 0.0, 1e-300, 2**70, "x"]),
)
def test_volume_metrics_hostile_settings_raise_naming_the_argument(arg, bad):
    f = RadialDepth.cone(0.4, 0.6)
    kw = {arg: bad}
    if arg == "tol" and bad == 1e-300 or arg == "roi_radius" and bad in (1e-300, 2**70):
        return  # valid (a tiny or huge ROI), or handled by the V_truth = 0 check below
    with pytest.raises((ValueError, TypeError), match=arg):
        volume_metrics(f, f, **kw)
