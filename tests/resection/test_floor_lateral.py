"""The lateral part of the resection planner's floor margin (``dilate_floor``, ``lateral_margin``,
``plan_resection(floor_margin_lateral_mm=)``): closed-form dilations, and a crater that comes out
wider than predicted keeps the floor only with it."""

import numpy as np
import pytest

import cavityplan
from cavityplan import DepthModel, HeightMap
from cavityplan.resection import dilate_floor, lateral_margin, reach_radius

P = dict(w1=[-2.5], b1=[0.3], w2=[1.1], b2=0.05, s_range=[0.0, 1.0], d_range=[0.0, 0.4])


def test_one_node_dilates_into_the_disk_of_grid_offsets_within_the_radius():
    b = np.full((41, 61), np.nan)
    b[20, 30] = -0.3
    dx, dy, r = 0.02, 0.03, 0.105  # no offset on the circle itself
    out = dilate_floor(b, dx, dy, r)
    want = sum(1 for di in range(-5, 6) for dj in range(-6, 7) if (di * dy) ** 2 + (dj * dx) ** 2 <= r * r)
    assert np.count_nonzero(np.isfinite(out)) == want == 61
    assert np.all(out[np.isfinite(out)] == -0.3)
    assert np.isfinite(out[20, 35]) and np.isnan(out[20, 36])  # 5 x 0.02 = r along x, 6 x 0.02 > r
    assert np.isfinite(out[23, 30]) and np.isnan(out[24, 30])  # 3 x 0.03 <= r < 4 x 0.03 along y


def test_a_sloped_floor_rises_by_slope_times_radius_inside():
    x = np.arange(0, 2.0001, 0.02)
    X, _ = np.meshgrid(x, x)
    a, r = -0.4, 0.1  # falling to +x: the highest neighbour is 0.1 mm towards -x
    out = dilate_floor(a * X, 0.02, 0.02, r)
    inner = (slice(5, -5), slice(5, -5))
    np.testing.assert_allclose(out[inner], (a * (X - r))[inner], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(dilate_floor(a * X, 0.02, 0.02, 0.0), a * X)


def test_bad_radius_is_named():
    with pytest.raises(ValueError, match="radius_mm"):
        dilate_floor(np.zeros((3, 3)), 0.1, 0.1, float("nan"))
    with pytest.raises(ValueError, match="radius_mm"):
        dilate_floor(np.zeros((3, 3)), 0.1, 0.1, -1.0)


def _vessel_problem():
    x = np.arange(-2.0, 2.0001, 0.02)
    X, Y = np.meshgrid(x, x)
    surface = HeightMap(x, x, np.zeros_like(X))
    target = HeightMap(x, x, np.where(X**2 + Y**2 < 1.0, -0.35, 0.0))
    floor = HeightMap(x, x, np.where(X > 0.2, -0.25, np.nan))  # a vessel under part of the pocket
    return surface, target, floor


@pytest.mark.parametrize("eps", [0.05, 0.1])
def test_a_wider_crater_keeps_the_floor_only_with_the_lateral_margin(eps):
    surface, target, floor = _vessel_problem()
    model = DepthModel(**P)
    wide = DepthModel(**{**P, "s_range": [0.0, 1.0 + eps]})  # the same depths, eps wider
    assert reach_radius(wide) == pytest.approx((1 + eps) * reach_radius(model), rel=1e-6)
    viol = {}
    for lat in (0.0, eps * reach_radius(model)):
        r = cavityplan.plan_resection(
            surface, target, [model], floor=floor, floor_margin_mm=0.0, floor_margin_rel=0.0, floor_margin_lateral_mm=lat
        )
        assert r.success and r.shots
        assert r.metrics.floor_violation_mm3 == 0.0  # in prediction, always
        got = cavityplan.predict_shots(surface, r.shots, [wide])
        viol[lat] = cavityplan.resection_metrics(surface, got, target, floor).max_violation_depth_mm
    lat0, lat1 = sorted(viol)
    assert viol[lat0] > 0.01  # without it the wider crater's wall goes into the vessel
    assert viol[lat1] == 0.0


def test_the_default_is_the_relative_margin_times_the_largest_reach():
    surface, target, floor = _vessel_problem()
    small = DepthModel(**{**P, "s_range": [0.0, 0.6]})
    models = [DepthModel(**P), small]
    r = cavityplan.plan_resection(surface, target, models, floor=floor, floor_margin_mm=0.0, floor_margin_rel=0.08)
    assert r.floor_margin_lateral_mm == pytest.approx(0.08 * reach_radius(models[0]))
    assert r.floor_margin_lateral_mm == pytest.approx(lateral_margin(models, 0.08))
    assert r.to_dict()["planner"]["floor_margin_lateral_mm"] == r.floor_margin_lateral_mm
    assert "sideways" in r.margin_source
    off = cavityplan.plan_resection(surface, target, models, floor=floor, floor_margin_mm=0.0, floor_margin_rel=0.08, floor_margin_lateral_mm=0)
    assert off.floor_margin_lateral_mm == 0.0 and "sideways" not in off.margin_source
    for bad in (-0.1, float("nan"), True, "0.1"):
        with pytest.raises(ValueError, match="floor_margin_lateral_mm"):
            cavityplan.plan_resection(surface, target, models, floor=floor, floor_margin_lateral_mm=bad)


def test_dilation_equals_the_brute_force_max_over_the_disk():
    # Random sparse floors (and an empty one) on an anisotropic grid: the bounding-box shortcut
    # and the shifted maxima give exactly the max over every node within the radius.
    rng = np.random.default_rng(0)
    dx, dy = 0.02, 0.025
    for k in range(4):
        b = np.where(rng.random((30, 37)) > 0.97, rng.normal(size=(30, 37)), np.nan)
        if k == 3:
            b[:] = np.nan
        for r in (0.03, 0.1):
            src = np.where(np.isfinite(b), b, -np.inf)
            want = np.full(b.shape, -np.inf)
            for i in range(b.shape[0]):
                for j in range(b.shape[1]):
                    for di in range(-6, 7):
                        for dj in range(-6, 7):
                            ii, jj = i + di, j + dj
                            if (di * dy) ** 2 + (dj * dx) ** 2 <= r * r and 0 <= ii < b.shape[0] and 0 <= jj < b.shape[1]:
                                want[i, j] = max(want[i, j], src[ii, jj])
            want[np.isneginf(want)] = np.nan
            np.testing.assert_array_equal(dilate_floor(b, dx, dy, r), want)
