"""Height-map cleaning, PLY, robust pre-surface fit and cavity segmentation on closed-form cases."""

import numpy as np
import pytest

from cavityplan.oct import (
    clean_height_map,
    fit_pre_surface,
    grid_points,
    read_ply,
    roi_mask,
    segment_cavity,
    write_ply,
)


def _grid(n=60, m=80, dx=0.01, dy=0.02):
    x = np.arange(m) * dx
    y = np.arange(n) * dy
    return x, y, *np.meshgrid(x, y)


def test_outliers_removed_and_plane_kept(rng):
    x, y, xx, yy = _grid()
    z = 0.5 + 0.1 * xx - 0.05 * yy + rng.normal(0, 1e-4, xx.shape)
    bad = rng.choice(z.size, 40, replace=False)
    z.ravel()[bad] += rng.choice([-1, 1], 40) * 0.05
    out, outl = clean_height_map(z, smooth_sigma=0)
    assert set(np.flatnonzero(outl)) == set(bad)
    assert np.isnan(out.ravel()[bad]).all()


def test_smoothing_fills_small_holes_only(rng):
    x, y, xx, yy = _grid()
    truth = 0.5 + 0.1 * xx - 0.05 * yy
    z = truth.copy()
    z[30, 40] = np.nan  # a one-cell hole
    z[5:25, 5:25] = np.nan  # a big one
    out, _ = clean_height_map(z, smooth_sigma=1.0)
    # a linear surface survives normalised convolution exactly away from borders and holes
    np.testing.assert_allclose(out[30, 40], truth[30, 40], atol=1e-9)
    np.testing.assert_allclose(out[35:55, 35:75], truth[35:55, 35:75], atol=1e-9)
    assert np.isnan(out[10:20, 10:20]).all()
    assert np.isfinite(out[30, 38:43]).all()


def test_clean_height_map_bad_input():
    with pytest.raises(ValueError, match="z: expected"):
        clean_height_map(np.zeros(5))
    with pytest.raises(ValueError, match="outlier_k"):
        clean_height_map(np.zeros((4, 4)), outlier_k=0)


def test_ply_round_trip_and_no_overwrite(tmp_path, rng):
    pts = rng.normal(size=(50, 3))
    p = write_ply(tmp_path / "a.ply", pts)
    np.testing.assert_array_equal(read_ply(p), pts)
    with pytest.raises(FileExistsError):
        write_ply(p, pts)
    write_ply(p, pts[:3], overwrite=True)
    assert read_ply(p).shape == (3, 3)
    with pytest.raises(ValueError, match="points"):
        write_ply(tmp_path / "b.ply", pts[:, :2])
    with pytest.raises(ValueError, match="non-finite"):
        write_ply(tmp_path / "b.ply", np.full((2, 3), np.nan))
    np.testing.assert_array_equal(read_ply(write_ply(tmp_path / "e.ply", np.zeros((0, 3)))), np.zeros((0, 3)))


def test_grid_points_order():
    x = np.array([0.0, 1.0, 2.0])
    y = np.array([10.0, 20.0])
    z = np.array([[1.0, np.nan, 3.0], [4.0, 5.0, 6.0]])
    np.testing.assert_array_equal(grid_points(x, y, z), [[0, 10, 1], [2, 10, 3], [0, 20, 4], [1, 20, 5], [2, 20, 6]])


def _cavity_surface(rng, kind="plane", frac_radius=0.3, depth=0.2, noise=1e-3):
    x, y, xx, yy = _grid(80, 80, 0.01, 0.01)
    if kind == "plane":
        pre = 0.7 + 0.08 * (xx - 0.4) - 0.03 * (yy - 0.4)
    else:
        pre = 0.7 + 0.05 * (xx - 0.4) + 0.6 * (xx - 0.4) ** 2 + 0.4 * (yy - 0.4) ** 2
    r2 = (xx - 0.42) ** 2 + (yy - 0.38) ** 2
    rad = frac_radius * 0.8
    cav = r2 < rad**2
    z = pre - np.where(cav, depth * (1 - r2 / rad**2), 0.0) + rng.normal(0, noise, xx.shape)
    return x, y, xx, yy, pre, cav, z


@pytest.mark.parametrize("frac_radius", [0.2, 0.35, 0.45])
def test_plane_fit_ignores_the_cavity(rng, frac_radius):
    x, y, xx, yy, pre, cav, z = _cavity_surface(rng, frac_radius=frac_radius)
    s = fit_pre_surface(np.column_stack([xx.ravel(), yy.ravel(), z.ravel()]))
    np.testing.assert_allclose(s.z(xx, yy), pre, atol=1e-3)
    want = np.array([-0.08, 0.03, 1.0]) / np.linalg.norm([-0.08, 0.03, 1.0])
    np.testing.assert_allclose(s.normal, want, atol=2e-3)
    assert s.normal[2] > 0
    np.testing.assert_allclose(s.point[2], s.z(s.point[0], s.point[1]))
    assert 5e-4 < s.sigma < 2e-3


def test_quadratic_fit_on_curved_sample(rng):
    x, y, xx, yy, pre, cav, z = _cavity_surface(rng, kind="quadratic")
    s = fit_pre_surface(np.column_stack([xx.ravel(), yy.ravel(), z.ravel()]), "quadratic")
    np.testing.assert_allclose(s.z(xx, yy), pre, atol=2e-3)
    n = s.normal_at(0.4, 0.4)
    np.testing.assert_allclose(n, np.array([-0.05, 0, 1]) / np.linalg.norm([-0.05, 0, 1]), atol=3e-3)
    # depth below the surface of a point straight under it by 0.1 mm, along the local normal
    d = s.depth_below(np.array([[0.4, 0.4, s.z(0.4, 0.4) - 0.1]]))
    np.testing.assert_allclose(d, 0.1 * n[2], rtol=1e-9)


def test_fit_bad_input():
    with pytest.raises(ValueError, match="points: expected"):
        fit_pre_surface(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="at least 6"):
        fit_pre_surface(np.zeros((5, 3)), "quadratic")
    with pytest.raises(ValueError, match="kind"):
        fit_pre_surface(np.zeros((5, 3)), "cubic")
    with pytest.raises(ValueError, match="non-finite"):
        fit_pre_surface(np.full((5, 3), np.nan))


def test_segment_cavity_matches_truth(rng):
    x, y, xx, yy, pre, cav, z = _cavity_surface(rng)
    surf, mask, surround = segment_cavity(x, y, z)
    # the thresholded region misses only the shallow rim: depth(r) > thr  <=>  r < R sqrt(1 - thr/D)
    thr = 6 * surf.sigma
    r2 = (xx - 0.42) ** 2 + (yy - 0.38) ** 2
    core = r2 < (0.24**2) * (1 - 2 * thr / 0.2)
    assert mask[core].all()
    assert not mask[~cav].any()
    assert not (surround & cav).any()
    np.testing.assert_allclose(surf.z(xx, yy), pre, atol=1e-3)


def test_segment_picks_component_at_known_center(rng):
    x, y, xx, yy, pre, cav, z = _cavity_surface(rng)
    z2 = z.copy()
    small = (xx - 0.1) ** 2 + (yy - 0.7) ** 2 < 0.05**2  # a second, smaller dent
    z2[small] -= 0.1
    _, m_big, _ = segment_cavity(x, y, z2)
    assert m_big[cav].mean() > 0.8 and not m_big[small].any()
    _, m_small, _ = segment_cavity(x, y, z2, center_mm=(0.1, 0.7))
    assert m_small[small].all() and not m_small[cav].any()


def test_roi_masks():
    x = np.linspace(0, 1, 11)
    y = np.linspace(0, 1, 11)
    xx, yy = np.meshgrid(x, y)
    m = roi_mask(x, y, {"circle": [0.5, 0.5, 0.3]})
    np.testing.assert_array_equal(m, (xx - 0.5) ** 2 + (yy - 0.5) ** 2 <= 0.09)
    sq = roi_mask(x, y, {"polygon": [[0.2, 0.2], [0.61, 0.2], [0.61, 0.81], [0.2, 0.81]]})
    np.testing.assert_array_equal(sq, (xx >= 0.2 - 1e-9) & (xx <= 0.61) & (yy >= 0.2 - 1e-9) & (yy <= 0.81))
    with pytest.raises(ValueError, match="circle"):
        roi_mask(x, y, {"circle": [0, 0, -1]})
    with pytest.raises(ValueError, match="polygon"):
        roi_mask(x, y, {"polygon": [[0, 0], [1, 1]]})
    with pytest.raises(ValueError, match="roi"):
        roi_mask(x, y, {"square": 1})


def test_segment_with_manual_roi(rng):
    x, y, xx, yy, pre, cav, z = _cavity_surface(rng)
    surf, mask, surround = segment_cavity(x, y, z, roi={"circle": [0.42, 0.38, 0.25]})
    np.testing.assert_array_equal(mask, (xx - 0.42) ** 2 + (yy - 0.38) ** 2 <= 0.25**2)
    assert not (surround & mask).any()
    np.testing.assert_allclose(surf.z(xx, yy), pre, atol=1e-3)
