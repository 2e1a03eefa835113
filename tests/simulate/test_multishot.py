"""Multi-shot simulator: one shot is the single-shot simulator, composition physics, bad input."""

import math

import numpy as np
import pytest

from cavityplan import HeightMap
from cavityplan.simulate import (
    MODELS,
    TISSUES,
    Phantom,
    PlaneSurface,
    SimShot,
    Truth,
    fire_plan,
    fire_shots,
)
from cavityplan.simulate import multishot as ms
from cavityplan.simulate import physics as ph
from cavityplan.simulate.surfaces import tilted_plane

STEP = 0.02


def _grid(half=2.5, step=STEP):
    n = int(round(2 * half / step)) + 1
    g = -half + step * np.arange(n)
    return g, g.copy()


def _plane_map(plane, half=2.5):
    x, y = _grid(half)
    X, Y = np.meshgrid(x, y)
    return HeightMap(x, y, plane.z(X, Y))


def _flat(half=2.5):
    x, y = _grid(half)
    return HeightMap(x, y, np.zeros((y.size, x.size)))


def _tilted(deg, azimuth_deg=0.0):
    t, a = math.radians(deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), -math.cos(t)])


def _removed(pre, post):
    return np.maximum(pre.z - post.z, 0.0)


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0])
def test_one_shot_on_a_fresh_plane_is_the_single_shot_simulator(tilt_deg):
    """fire_shots (windowed, on a height map) == ablation_depth + Truth.post_surface_z on the whole grid."""
    plane = tilted_plane(np.random.default_rng(3), 2.5)
    pre = _plane_map(plane)
    setting = "agar-1.5-mid"
    tissue = MODELS[setting].tissue
    v = _tilted(tilt_deg, 40.0)
    c = np.array([0.3, -0.2, float(plane.z(0.3, -0.2))])
    seed = 11
    res = fire_shots(pre, [SimShot(c, v, setting)], seed=seed)
    # The single-shot simulator on the whole grid, with this phantom's threshold field and the
    # shot's random stream.
    rng = np.random.default_rng(np.random.SeedSequence([seed, ms.SHOT_STREAM, 0]))
    shot = ph.realise_shot(rng, tissue, MODELS[setting].energy_J)
    d, _ = ph.ablation_depth(rng, tissue, shot, plane, c, v, pre.x, pre.y, threshold_field=res.phantom.field)
    ref = Truth(center=c, incident_vector=v, pre_surface=plane, depth_map=d, x0=float(pre.x[0]), y0=float(pre.y[0]), step=STEP)
    X, Y = pre.grid()
    zref = ref.post_surface_z(X, Y)
    assert res.shots[0]["cut"] and not res.shots[0]["clipped"]
    i0, i1, j0, j1 = res.shots[0]["window"]
    assert (i1 - i0) * (j1 - j0) < 0.6 * pre.z.size  # only a window was touched
    assert np.max(np.abs(res.post.z - zref)) < 1e-6
    assert abs(res.shots[0]["max_depth_mm"] - float(d.max())) < 1e-9
    assert float(d.max()) > 0.3


def test_one_shot_matches_the_dataset_crater_sizes():
    """Depth and footprint of single shots fired here lie in the single-shot dataset's documented ranges."""
    pre = _flat()
    for k, setting in enumerate(("agar-0.5-low", "agar-2.5-high")):
        res = fire_shots(pre, [SimShot([0, 0, 0], [0, 0, -1], setting)], seed=k)
        R = _removed(pre, res.post)
        diameter = 2 * math.sqrt(np.count_nonzero(R > 1e-9) * pre.cell_area / math.pi)
        assert 0.30 <= res.shots[0]["max_depth_mm"] <= 1.10
        assert 1.0 <= diameter <= 2.2


def test_deterministic_per_seed():
    pre = _flat(2.0)
    shots = [SimShot([0, 0, 0], [0, 0, -1], "agar-1.5-high"), SimShot([0.4, 0.1, 0], _tilted(15), "agar-1.5-low")]
    a = fire_shots(pre, shots, seed=5)
    b = fire_shots(pre, shots, seed=5)
    c = fire_shots(pre, shots, seed=6)
    assert np.array_equal(a.post.z, b.post.z)
    assert not np.array_equal(a.post.z, c.post.z)
    assert np.array_equal(a.phantom.field, b.phantom.field)


def test_second_shot_at_one_place_cuts_deeper_but_less_than_twice_on_the_walls():
    pre = _flat()
    s = SimShot([0, 0, 0], [0, 0, -1], "agar-1.5-high")
    one = fire_shots(pre, [s], seed=2)
    two = fire_shots(pre, [s, s], seed=2)
    r1, r2 = _removed(pre, one.post), _removed(pre, two.post)
    assert r2.max() > r1.max() + 0.5
    # Walls of the first crater: steep (> 35 deg) and cut by more than 0.1 mm. The second shot
    # meets them obliquely (less energy per area, less Fresnel transmission): it cuts less there.
    # (Measured, seed 2: median ratio 1.80, 95th percentile 1.94, 1.73 beyond 50 deg, floor 2.02;
    # below 1 where the second shot's rim lands on the first one's wall.)
    gy, gx = np.gradient(one.post.z, STEP)
    slope = np.hypot(gx, gy)
    wall = (slope > math.tan(math.radians(35))) & (r1 > 0.1)
    assert wall.sum() > 1000
    ratio = r2[wall] / r1[wall]
    assert np.median(ratio) < 1.85 and np.percentile(ratio, 95) < 2.0
    steeper = (slope > math.tan(math.radians(50))) & (r1 > 0.1)
    assert np.median(r2[steeper] / r1[steeper]) < np.median(ratio)
    # On the flat floor the second shot cuts about as deep as the first (ratio ~2).
    floor = (slope < math.tan(math.radians(8))) & (r1 > 0.5 * r1.max())
    assert floor.sum() > 5
    assert np.median(r2[floor] / r1[floor]) > 1.9


def test_a_shot_on_a_sloped_wall_ablates_less_than_on_a_flat_surface():
    flat = _flat()
    slope = _plane_map(PlaneSurface.through([0, 0, 0], [math.sin(math.radians(40)), 0, math.cos(math.radians(40))]))
    s = SimShot([0, 0, 0], [0, 0, -1], "agar-1.5-mid")
    on_flat = fire_shots(flat, [s], seed=4)
    on_slope = fire_shots(slope, [s], seed=4)
    assert on_slope.shots[0]["max_depth_mm"] < 0.95 * on_flat.shots[0]["max_depth_mm"]
    assert on_slope.shots[0]["removed_mm3"] < 0.9 * on_flat.shots[0]["removed_mm3"]


def test_tilted_beams_move_material_along_v():
    pre = _flat()
    X, Y = pre.grid()

    def centroid(v):
        r = _removed(pre, fire_shots(pre, [SimShot([0, 0, 0], v, "agar-1.5-high")], seed=8).post)
        return np.array([(r * X).sum(), (r * Y).sum()]) / r.sum(), r

    c0, r0 = centroid([0, 0, -1])
    cp, rp = centroid(_tilted(30, 0))
    cm, _ = centroid(_tilted(30, 180))
    cy, _ = centroid(_tilted(30, 90))
    # Removal along v: the cut volume shifts by about mean depth x tan(tilt) / 2 towards v_xy.
    assert cp[0] - c0[0] > 0.05 and c0[0] - cm[0] > 0.05
    assert cy[1] - c0[1] > 0.05 and abs(cy[0] - c0[0]) < 0.03
    assert abs(cp[1] - c0[1]) < 0.03
    # The deepest column is downstream of the axis point along +x.
    i, j = np.unravel_index(np.argmax(rp), rp.shape)
    assert X[i, j] > 0.1


def test_tissue_in_front_shadows_a_tilted_beam():
    """Beside a 1 mm cliff, a beam tilted 30 degrees over the cliff cannot reach its foot."""
    x, y = _grid(2.5)
    X, _ = np.meshgrid(x, y)
    z = np.clip(-X / 0.05, -1.0, 0.0)  # plateau z = 0 for x < 0, a 87-degree cliff, floor z = -1
    pre = HeightMap(x, y, z)
    foot = (X > 0.1) & (X < 0.4) & (np.abs(pre.grid()[1]) < 0.3)  # within 1 mm x tan(30) of the cliff
    c = [0.3, 0.0, -1.0]
    over = fire_shots(pre, [SimShot(c, _tilted(30, 0), "agar-1.5-mid")], seed=1)  # comes over the cliff
    away = fire_shots(pre, [SimShot(c, _tilted(30, 180), "agar-1.5-mid")], seed=1)  # from the open side
    r_over, r_away = _removed(pre, over.post), _removed(pre, away.post)
    assert over.shots[0]["shadowed_nodes"] > 500 and away.shots[0]["shadowed_nodes"] == 0
    assert r_away[foot].mean() > 0.2
    assert r_over[foot].max() < 1e-6
    assert r_over[X < 0].sum() > 0.5 * r_away.sum()  # the beam spends itself on the cliff top


def test_a_phantom_is_shared_between_rounds():
    pre = _flat(2.0)
    ph_ = Phantom("agar-1.5%", seed=1, extent=(-3, 3, -3, 3))
    s = [SimShot([0, 0, 0], [0, 0, -1], "agar-1.5-mid")]
    r1 = fire_shots(pre, s, seed=10, phantom=ph_)
    r2 = fire_shots(r1.post, s, seed=11, phantom=ph_)
    assert r2.phantom is ph_
    assert _removed(pre, r2.post).max() > _removed(pre, r1.post).max() + 0.1
    # A different phantom (its own threshold field) gives another crater for the same shot stream.
    other = fire_shots(pre, s, seed=10, phantom=Phantom("agar-1.5%", seed=2, extent=(-3, 3, -3, 3)))
    assert not np.array_equal(other.post.z, r1.post.z)


def test_firing_in_rounds_on_one_phantom_is_firing_at_once():
    pre = _flat(2.0)
    ph_ = Phantom("agar-2.5%", seed=3, extent=pre.extent, step=pre.dx)
    shots = [SimShot([x, 0.1 * x, 0], _tilted(10 * x, 30), "agar-2.5-low") for x in (-0.6, 0.0, 0.6)]
    once = fire_shots(pre, shots, seed=7, phantom=ph_)
    r1 = fire_shots(pre, shots[:1], seed=7, phantom=ph_)
    r2 = fire_shots(r1.post, shots[1:], seed=7, phantom=ph_, first_index=1)
    assert np.array_equal(once.post.z, r2.post.z)
    assert [r["index"] for r in r2.shots] == [1, 2]


def test_fire_plan_maps_models_to_settings():
    pre = _flat(2.0)
    plan = {
        "format": "cavityplan-resection-plan",
        "version": 1,
        "models": [{"name": "fitted", "file": "models/agar-1.5-high-H1.json"}, {"name": "agar-0.5-low", "file": "x.json"}],
        "shots": [
            {"center_mm": [0.0, 0.0, 0.0], "incident_vector": [0.0, 0.0, -1.0], "model": 0},
            {"center_mm": [0.5, 0.0, 0.0], "incident_vector": [0.0, 0.0, -1.0], "model": 1},
        ],
    }
    res = fire_plan(plan, pre, seed=0, tissue="agar-1.5")
    assert [r["setting"] for r in res.shots] == ["agar-1.5-high", "agar-0.5-low"]
    res2 = fire_plan(plan, pre, seed=0, tissue="agar-1.5", setting_map={1: "agar-1.5-low"})
    assert [r["setting"] for r in res2.shots] == ["agar-1.5-high", "agar-1.5-low"]
    assert res2.phantom.tissue is TISSUES["agar-1.5%"]


# ----------------------------------------------------------------------------- bad input


def _plan(**kw):
    p = {
        "format": "cavityplan-resection-plan",
        "version": 1,
        "models": [{"name": "agar-1.5-high", "file": "m.json"}],
        "shots": [{"center_mm": [0.0, 0.0, 0.0], "incident_vector": [0.0, 0.0, -1.0], "model": 0}],
    }
    p.update(kw)
    return p


def test_bad_surfaces():
    x, y = _grid(1.0)
    z = np.zeros((y.size, x.size))
    z[3, 4] = np.nan
    s = [SimShot([0, 0, 0], [0, 0, -1], "agar-1.5-high")]
    with pytest.raises(ValueError, match=r"surface.*1 of .* NaN"):
        fire_shots(HeightMap(x, y, z), s, seed=0)
    with pytest.raises(ValueError, match="square cells"):
        fire_shots(HeightMap(x, y[::2], np.zeros((y[::2].size, x.size))), s, seed=0)
    with pytest.raises(ValueError, match="phantom: its extent"):
        fire_shots(HeightMap(x, y, np.zeros_like(z)), s, seed=0, phantom=Phantom("agar-1.5", 0, (-0.5, 0.5, -0.5, 0.5)))
    with pytest.raises(ValueError, match="differs from the phantom"):
        fire_shots(HeightMap(x, y, np.zeros_like(z)), s, seed=0, tissue="agar-0.5", phantom=Phantom("agar-1.5", 0, (-2, 2, -2, 2)))
    with pytest.raises(ValueError, match="seed"):
        fire_shots(HeightMap(x, y, np.zeros_like(z)), s, seed=-1)


def test_bad_shots():
    pre = _flat(1.0)
    with pytest.raises(ValueError, match="shots: empty"):
        fire_shots(pre, [], seed=0)
    with pytest.raises(ValueError, match="setting: unknown laser setting 'agar-9'"):
        SimShot([0, 0, 0], [0, 0, -1], "agar-9")
    with pytest.raises(ValueError, match="incident_vector: zero-length"):
        SimShot([0, 0, 0], [0, 0, 0], "agar-1.5-high")
    with pytest.raises(ValueError, match="incident_vector: expected a unit vector"):
        SimShot([0, 0, 0], [0, 0, -2], "agar-1.5-high")
    with pytest.raises(ValueError, match="into the tissue"):
        SimShot([0, 0, 0], [0, 0, 1], "agar-1.5-high")
    with pytest.raises(ValueError, match="center_mm: must be finite"):
        SimShot([0, np.nan, 0], [0, 0, -1], "agar-1.5-high")
    with pytest.raises(ValueError, match=r"shots\[0\]: center_mm: expected 3 numbers"):
        fire_shots(pre, [([0, 0], [0, 0, -1], "agar-1.5-high")], seed=0)
    with pytest.raises(ValueError, match="several tissues"):
        fire_shots(pre, [SimShot([0, 0, 0], [0, 0, -1], "agar-1.5-high"), SimShot([0, 0, 0], [0, 0, -1], "agar-0.5-high")], seed=0)


def test_bad_plans(tmp_path):
    pre = _flat(1.0)
    with pytest.raises(ValueError, match="plan: shots: the plan is empty"):
        fire_plan(_plan(shots=[]), pre, seed=0)
    with pytest.raises(ValueError, match=r"models\[0\] \(name 'mystery', file 'm.json'\) names no simulator setting"):
        fire_plan(_plan(models=[{"name": "mystery", "file": "m.json"}]), pre, seed=0)
    with pytest.raises(ValueError, match=r"shots\[0\]: model: expected an index 0..0, got 3"):
        fire_plan(_plan(shots=[{"center_mm": [0, 0, 0], "incident_vector": [0, 0, -1], "model": 3}]), pre, seed=0)
    with pytest.raises(ValueError, match=r"shots\[0\]: incident_vector: missing"):
        fire_plan(_plan(shots=[{"center_mm": [0, 0, 0], "model": 0}]), pre, seed=0)
    with pytest.raises(ValueError, match=r"shots\[0\]: incident_vector: zero-length"):
        fire_plan(_plan(shots=[{"center_mm": [0, 0, 0], "incident_vector": [0, 0, 0], "model": 0}]), pre, seed=0)
    with pytest.raises(ValueError, match="setting_map: 0: unknown laser setting 'nope'"):
        fire_plan(_plan(), pre, seed=0, setting_map={0: "nope"})
    with pytest.raises(ValueError, match="format"):
        fire_plan(_plan(format="something-else"), pre, seed=0)
    bad = tmp_path / "plan.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="plan.json: cannot read the plan"):
        fire_plan(bad, pre, seed=0)
    with pytest.raises(FileNotFoundError, match="no such plan file"):
        fire_plan(tmp_path / "missing.json", pre, seed=0)
