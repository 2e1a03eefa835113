"""Height maps and resection metrics (shared/spec/resection.md) on closed-form cases."""

import json

import numpy as np
import pytest

from cavityplan.heightmap import HeightMap, load_height_map, resection_metrics


def flat(n=41, half=1.0, z=0.0):
    x = np.linspace(-half, half, n)
    return HeightMap(x, x.copy(), np.full((n, n), z))


def pocket(pre: HeightMap, depth: float, half: float) -> HeightMap:
    X, Y = pre.grid()
    inside = (np.abs(X) <= half + 1e-12) & (np.abs(Y) <= half + 1e-12)
    return pre.with_z(pre.z - depth * inside)


def test_post_equals_target_is_perfect():
    pre = flat()
    tgt = pocket(pre, 0.2, 0.5)
    m = resection_metrics(pre, tgt, tgt)
    assert m.dice == pytest.approx(1.0) and m.jaccard == pytest.approx(1.0)
    assert m.overcut_mm3 == 0 and m.undercut_mm3 == 0
    # 21 x 21 nodes inside |x|, |y| <= 0.5 at 0.05 mm: 441 nodes x 0.0025 mm^2 x 0.2 mm
    assert m.target_mm3 == pytest.approx(441 * 0.0025 * 0.2)
    assert m.removed_mm3 == pytest.approx(m.target_mm3)


def test_post_equals_pre_scores_zero():
    pre = flat()
    tgt = pocket(pre, 0.2, 0.5)
    m = resection_metrics(pre, pre, tgt)
    assert m.dice == 0 and m.jaccard == 0 and m.removed_mm3 == 0
    assert m.undercut_mm3 == pytest.approx(m.target_mm3) and m.overcut_mm3 == 0


def test_half_depth_and_overcut_closed_form():
    pre = flat()
    tgt = pocket(pre, 0.2, 0.5)
    half = pocket(pre, 0.1, 0.5)
    m = resection_metrics(pre, half, tgt)
    # V_R = V_T / 2, overlap = V_R: dice = 2 (V/2) / (3V/2) = 2/3, jaccard = 1/2
    assert m.dice == pytest.approx(2 / 3) and m.jaccard == pytest.approx(0.5)
    assert m.undercut_mm3 == pytest.approx(m.target_mm3 / 2)
    deep = pocket(pre, 0.3, 0.5)
    m = resection_metrics(pre, deep, tgt)
    assert m.overcut_mm3 == pytest.approx(m.target_mm3 / 2) and m.undercut_mm3 == 0
    assert m.dice == pytest.approx(2 / 2.5)


def test_raised_material_is_not_removal():
    pre = flat()
    tgt = pocket(pre, 0.2, 0.5)
    up = pre.with_z(pre.z + 0.05)
    m = resection_metrics(pre, up, tgt)
    assert m.removed_mm3 == 0 and m.dice == 0


def test_nothing_to_do_nothing_done_is_dice_one():
    pre = flat()
    m = resection_metrics(pre, pre, pre.with_z(pre.z + 1.0))
    assert m.target_mm3 == 0 and m.dice == 1.0


def test_floor_crossed_by_a_known_volume():
    pre = flat()
    tgt = pocket(pre, 0.2, 0.5)
    post = pocket(pre, 0.3, 0.5)
    floor = pre.with_z(np.where(pre.grid()[0] > 0.0, -0.25, np.nan))  # floor on x > 0 only
    m = resection_metrics(pre, post, tgt, floor)
    X, Y = pre.grid()
    n = int(((np.abs(X) <= 0.5 + 1e-12) & (np.abs(Y) <= 0.5 + 1e-12) & (X > 0)).sum())
    assert m.floor_violation_mm3 == pytest.approx(n * 0.0025 * 0.05)
    assert m.max_violation_depth_mm == pytest.approx(0.05)
    assert m.min_floor_clearance_mm == pytest.approx(-0.05)
    d = m.to_dict()
    assert list(d) == ["dice", "jaccard", "removed_mm3", "target_mm3", "overcut_mm3", "undercut_mm3",
                       "floor_violation_mm3", "max_violation_depth_mm", "min_floor_clearance_mm"]
    json.dumps(d)
    assert "floor_violation_mm3" not in resection_metrics(pre, post, tgt).to_dict()


def test_other_grids_are_bilinear():
    pre = flat(41)
    # a target on a finer, larger grid, linear in x: bilinear sampling is exact
    xf = np.linspace(-1.5, 1.5, 301)
    Xf, _ = np.meshgrid(xf, xf)
    tgt = HeightMap(xf, xf, -0.1 - 0.05 * Xf)
    X, _ = pre.grid()
    exact = pre.with_z(-0.1 - 0.05 * X)
    m = resection_metrics(pre, exact, tgt)
    assert m.dice == pytest.approx(1.0, abs=1e-12)
    assert m.target_mm3 == pytest.approx(float(np.sum(0.1 + 0.05 * X) * pre.cell_area))
    # a target smaller than the surface: absent outside its extent
    xs = np.linspace(-0.5, 0.5, 11)
    small = HeightMap(xs, xs, np.full((11, 11), -0.2))
    m = resection_metrics(pre, pre, small)
    assert m.target_mm3 == pytest.approx(21 * 21 * 0.0025 * 0.2)


def test_sample_nan_and_outside():
    hm = flat(5)
    z = hm.z.copy()
    z[2, 2] = np.nan
    hm = hm.with_z(z)
    assert np.isnan(hm.sample(0.0, 0.0))
    assert np.isnan(hm.sample(0.1, 0.1))
    assert hm.sample(-1.0, -1.0) == 0.0
    assert np.isnan(hm.sample(1.01, 0.0))


def test_npz_round_trip_and_reconstruction(tmp_path):
    hm = pocket(flat(), 0.2, 0.5)
    p = hm.save(tmp_path / "s.npz")
    back = HeightMap.load(p)
    assert np.array_equal(back.z, hm.z) and np.array_equal(back.x, hm.x)
    with pytest.raises(FileExistsError):
        hm.save(p)
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".")]
    np.savez(tmp_path / "reconstruction.npz", x=hm.x, y=hm.y, height_map=hm.z, rows=np.zeros(3))
    assert np.array_equal(load_height_map(tmp_path / "reconstruction.npz").z, hm.z)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(x=np.array([0.0, 1.0, 3.0])), "evenly spaced"),
        (dict(x=np.array([1.0, 0.5, 0.0])), "increasing"),
        (dict(x=np.array([0.0])), "at least 2"),
        (dict(z=np.zeros((3, 4))), r"z: expected shape"),
        (dict(z=np.full((3, 3), np.inf)), r"\+inf"),
    ],
)
def test_bad_maps_name_the_field(kw, match):
    args = dict(x=np.array([0.0, 0.5, 1.0]), y=np.array([0.0, 0.5, 1.0]), z=np.zeros((3, 3)))
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        HeightMap(**args, source="t.npz")


def test_bad_files(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        HeightMap.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "nox.npz", y=np.arange(3.0), z=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="missing field 'x'"):
        HeightMap.load(tmp_path / "nox.npz")
    with pytest.raises(FileNotFoundError):
        HeightMap.load(tmp_path / "none.npz")
    pre = flat()
    nan = pre.with_z(np.full(pre.shape, np.nan))
    with pytest.raises(ValueError, match="nothing to score"):
        resection_metrics(pre, nan, pre)
