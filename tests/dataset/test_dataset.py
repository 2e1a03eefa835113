"""Spec section 6: local surface, depth of cut, top-15 % laser centre, s, sampling, the tuple dataset."""

import math

import numpy as np
import pytest

from cavityplan import DepthModel, depth_of_cut, predict_cavity
from cavityplan.dataset import (
    CavityDataset,
    fit_local_surface,
    process_cavity,
    top_fraction_center,
)

# d = f(s): 0.49 mm on the axis, ~0 at s = 1 mm.
MODEL = DepthModel([3.0], [1.0], [-1.0], 0.0, [0.0, 1.0], [0.0, 0.5])


def _beam(theta_deg, phi_deg=90.0):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), -np.cos(t)])


def _synthetic(surface_z, center_xy, v, half=2.0, step=0.02, roi=1.0):
    """Pre-surface grid z = surface_z(x, y); cavity = FK of the points within s < roi."""
    n = int(round(half / step))
    g = step * np.arange(-n, n + 1)  # exactly symmetric about 0
    xx, yy = np.meshgrid(g, g)
    pre = np.column_stack([xx.ravel(), yy.ravel(), surface_z(xx.ravel(), yy.ravel())])
    pc = np.array([center_xy[0], center_xy[1], surface_z(np.array([center_xy[0]]), np.array([center_xy[1]]))[0]])
    cav = predict_cavity(pre, pc, v, MODEL)
    inside = cav.s < roi
    return pre, pc, cav, inside


# ------------------------------------------------------------------ hand-computed formulas


def test_depth_of_cut_hand_computed_cases():
    # cavityplan.depth_of_cut (the one depth of cut; signed, so points below the plane give the spec's |.|).
    # Horizontal surface z = 1, vertical beam: depth is the z gap.
    d = depth_of_cut([[0.3, 0.2, 0.6]], [0, 0, 1], [0, 0, 2], [0, 0, -1])
    assert d[0] == pytest.approx(0.4, abs=1e-15)
    # Surface tilted 30 degrees about x (normal (0, 1/2, sqrt3/2)) through the origin, vertical beam:
    # from (0, 1, -1) straight up the plane is met at z = -1/sqrt3, so d = 1 - 1/sqrt3.
    n = [0.0, 0.5, math.sqrt(3) / 2]
    d = depth_of_cut([[0.0, 1.0, -1.0]], [0, 0, 0], n, [0, 0, -1])
    assert d[0] == pytest.approx(1 - 1 / math.sqrt(3), abs=1e-14)
    # Horizontal surface z = 0, beam 20 degrees off vertical: d = 0.5 / cos 20.
    d = depth_of_cut([[0.0, 0.0, -0.5]], [0, 0, 0], [0, 0, 1], _beam(20))
    assert d[0] == pytest.approx(0.5 / math.cos(math.radians(20)), abs=1e-14)
    # Direction length does not matter (the spec's formula is a length along the unit beam).
    assert depth_of_cut([[0.0, 0.0, -0.5]], [0, 0, 0], [0, 0, 1], 3 * _beam(20))[0] == pytest.approx(d[0], abs=1e-14)


def test_depth_of_cut_rejects_a_beam_parallel_to_the_plane():
    with pytest.raises(ValueError, match="parallel"):
        depth_of_cut([[0, 0, -1]], [0, 0, 0], [0, 0, 1], [1, 0, 0])


def test_top_fraction_center_hand_computed_vertical_beam():
    # 20 points -> ceil(0.15 * 20) = 3 deepest: (1, 2), (3, 0), (2, 1) -> mean (2, 1).
    pts = np.zeros((20, 3))
    pts[:, 0] = np.arange(20) * 10.0
    depths = np.full(20, 0.1)
    pts[[4, 9, 15], :2] = [[1, 2], [3, 0], [2, 1]]
    pts[[4, 9, 15], 2] = [-0.7, -0.8, -0.9]
    depths[[4, 9, 15]] = [0.7, 0.8, 0.9]
    depths[0] = 0.65  # fourth deepest: excluded
    c = top_fraction_center(pts, depths, [0, 0, -1], [0, 0, 0])
    np.testing.assert_allclose(c, [2.0, 1.0, 0.0], atol=1e-14)


def test_top_fraction_center_hand_computed_oblique_beam():
    # 7 points -> ceil(1.05) = 2 deepest: (0, 0, -1) and (2, 0, -1). Beam 30 degrees about x:
    # v = (0, 1/2, -sqrt3/2); projecting onto the plane through 0 perpendicular to v:
    # p - (p.v) v with p.v = sqrt3/2 gives (x, -sqrt3/4, -1/4).
    v = np.array([0.0, 0.5, -math.sqrt(3) / 2])
    pts = np.array([[0, 0, -1], [2, 0, -1], [5, 5, 0], [6, 5, 0], [7, 5, 0], [8, 5, 0], [9, 5, 0]], float)
    depths = np.array([1.0, 0.9, 0.1, 0.2, 0.3, 0.2, 0.1])
    c = top_fraction_center(pts, depths, v, [0, 0, 0])
    np.testing.assert_allclose(c, [1.0, -math.sqrt(3) / 4, -0.25], atol=1e-14)
    assert c @ v == pytest.approx(0.0, abs=1e-14)


def test_top_fraction_center_bad_input():
    with pytest.raises(ValueError, match="points: empty cavity ROI"):
        top_fraction_center(np.zeros((0, 3)), np.zeros(0), [0, 0, -1], [0, 0, 0])
    with pytest.raises(ValueError, match=r"depths: expected \(3,\)"):
        top_fraction_center(np.zeros((3, 3)), np.zeros(2), [0, 0, -1], [0, 0, 0])
    with pytest.raises(ValueError, match="fraction"):
        top_fraction_center(np.zeros((3, 3)), np.zeros(3), [0, 0, -1], [0, 0, 0], fraction=0.0)


# ------------------------------------------------------------------ whole cavities


@pytest.mark.parametrize("surface", ["plane", "quadric"])
def test_tilted_pre_surface_gives_the_true_depths_s_and_centre(surface, rng):
    tilt = lambda x, y: 0.3 + 0.25 * x - 0.15 * y  # noqa: E731  (about 16 degrees)
    v = _beam(25, 60)
    pre, pc, cav, inside = _synthetic(tilt, (0.1, -0.2), v)
    surround = pre[cav.s > 1.2]
    out = process_cavity(cav.points[inside], surround, v, seed=0, surface=surface)
    n_true = np.array([-0.25, 0.15, 1.0]) / np.linalg.norm([-0.25, 0.15, 1.0])
    np.testing.assert_allclose(out.surface.normal, n_true, atol=1e-10)
    np.testing.assert_allclose(out.depth, cav.depth[inside], atol=1e-10)
    # The centre: on the surface, within a fraction of the grid step of the true one.
    assert np.linalg.norm(out.center - pc) < 0.01
    assert out.center[2] == pytest.approx(tilt(out.center[0], out.center[1]), abs=1e-10)
    np.testing.assert_allclose(out.s, cav.s[inside], atol=0.01)
    # With the true centre given, s is exact.
    exact = process_cavity(cav.points[inside], surround, v, center=pc, surface=surface)
    np.testing.assert_allclose(exact.s, cav.s[inside], atol=1e-10)
    np.testing.assert_allclose(exact.center, pc, atol=1e-12)
    assert out.sample.size == 660 and np.unique(out.sample).size == 660
    np.testing.assert_array_equal(out.d_sample, out.depth[out.sample])


def test_curved_pre_surface_gives_the_true_depths_with_the_quadric():
    dome = lambda x, y: 0.5 - 0.08 * (x * x + y * y)  # noqa: E731
    v = _beam(20, 30)
    pre, pc, cav, inside = _synthetic(dome, (0.0, 0.0), v)
    r = np.hypot(pre[:, 0], pre[:, 1])
    surround = pre[r > 1.2]
    out = process_cavity(cav.points[inside], surround, v, surface="quadric")
    np.testing.assert_allclose(out.depth, cav.depth[inside], atol=1e-10)
    assert np.linalg.norm(out.center - pc) < 0.01
    assert out.center[2] == pytest.approx(dome(out.center[0], out.center[1]), abs=1e-10)
    np.testing.assert_allclose(out.s, cav.s[inside], atol=0.01)
    # The spec's plane is visibly wrong on a dome: it is why the quadric exists.
    flat = process_cavity(cav.points[inside], surround, v, surface="plane")
    assert np.max(np.abs(flat.depth - cav.depth[inside])) > 0.05


def test_robust_plane_ignores_outliers(rng):
    xy = rng.uniform(-1, 1, (400, 2))
    pts = np.column_stack([xy, 0.1 * xy[:, 0] + rng.normal(0, 0.002, 400)])
    pts[:30, 2] += rng.uniform(0.2, 0.5, 30)  # debris above the surface
    surf = fit_local_surface(pts)
    n_true = np.array([-0.1, 0.0, 1.0]) / np.linalg.norm([-0.1, 0.0, 1.0])
    assert np.degrees(np.arccos(min(1.0, surf.normal @ n_true))) < 0.5
    assert surf.n_inliers <= 370
    assert surf.rms < 0.005


def test_sampling_is_seeded_uniform_without_replacement():
    v = _beam(0)
    pre, pc, cav, inside = _synthetic(lambda x, y: 0 * x, (0, 0), v)
    surround = pre[cav.s > 1.2]
    a = process_cavity(cav.points[inside], surround, v, seed=(0, 1))
    b = process_cavity(cav.points[inside], surround, v, seed=(0, 1))
    c = process_cavity(cav.points[inside], surround, v, seed=(0, 2))
    np.testing.assert_array_equal(a.sample, b.sample)
    assert not np.array_equal(a.sample, c.sample)
    assert np.all(np.diff(a.sample) > 0)
    # Uniform over the points: the sampled mean of s is close to the population mean.
    assert abs(a.s_sample.mean() - a.s.mean()) < 4 * a.s.std() / np.sqrt(660)


def test_process_cavity_bad_input():
    v = _beam(10)
    pre, pc, cav, inside = _synthetic(lambda x, y: 0 * x, (0, 0), v)
    pts, surround = cav.points[inside], pre[cav.s > 1.2]
    with pytest.raises(ValueError, match="cavity_points: empty cavity ROI"):
        process_cavity(np.zeros((0, 3)), surround, v)
    with pytest.raises(ValueError, match=r"cavity_points: too few points to sample 660: got 100"):
        process_cavity(pts[:100], surround, v)
    bad = pts.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match=r"cavity_points: contains a non-finite value \(nan\) at index \(5, 1\)"):
        process_cavity(bad, surround, v)
    with pytest.raises(ValueError, match="incident_vector: must point into the tissue"):
        process_cavity(pts, surround, -v)
    with pytest.raises(ValueError, match="incident_vector: \\(near-\\)zero vector"):
        process_cavity(pts, surround, [0, 0, 0])
    with pytest.raises(ValueError, match="surround_points: need at least 3 points"):
        process_cavity(pts, surround[:2], v)
    line = np.column_stack([np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)])
    with pytest.raises(ValueError, match="surround_points: points are \\(nearly\\) collinear"):
        process_cavity(pts, line, v)
    with pytest.raises(ValueError, match="surface: expected 'plane', 'quadric' or 'auto'"):
        process_cavity(pts, surround, v, surface="sphere")


# ------------------------------------------------------------------ the dataset


def _dataset(indices=(1, 2, 3, 4, 5, 6), models=("agar-0.5-low", "agar-1.5-mid")):
    v = _beam(15)
    pre, pc, cav, inside = _synthetic(lambda x, y: 0 * x, (0, 0), v)
    surround = pre[cav.s > 1.2]
    ds = CavityDataset.empty()
    for m in models:
        for i in indices:
            ds.add(m, i, process_cavity(cav.points[inside], surround, v, seed=(0, i)))
    return ds


def test_dataset_select_split_and_csv_round_trip(tmp_path):
    ds = _dataset()
    assert len(ds) == 2 * 6 * 660
    assert ds.models == ["agar-0.5-low", "agar-1.5-mid"]
    (s_tr, d_tr, i_tr), (s_te, d_te, i_te) = ds.split("agar-1.5-mid")
    assert s_tr.size == 1980 and s_te.size == 1980
    assert set(i_tr.tolist()) == {1, 3, 5} and set(i_te.tolist()) == {2, 4, 6}
    assert ds.cavities[("agar-0.5-low", 2)]["incident_vector"] == pytest.approx(_beam(15).tolist())
    path = ds.save_csv(tmp_path / "tuples.csv")
    back = CavityDataset.load_csv(path)
    np.testing.assert_array_equal(back.s, ds.s)
    np.testing.assert_array_equal(back.d, ds.d)
    np.testing.assert_array_equal(back.index, ds.index)
    np.testing.assert_array_equal(back.model, ds.model)
    with pytest.raises(FileExistsError, match="tuples.csv: exists; pass overwrite=True"):
        ds.save_csv(path)
    ds.save_csv(path, overwrite=True)


def test_dataset_errors(tmp_path):
    ds = _dataset(indices=(1, 2, 3, 4, 6), models=("agar-0.5-low",))
    with pytest.raises(ValueError, match=r"model 'agar-0.5-low': missing cavities \[5\] \(has \[1, 2, 3, 4, 6\]\)"):
        ds.split("agar-0.5-low")
    with pytest.raises(ValueError, match="train: a model needs at least two training cavities, got \\[1\\]"):
        ds.split("agar-0.5-low", train=(1,), test=(2, 4, 6))
    with pytest.raises(ValueError, match="model: 'agar-9' not in the dataset"):
        ds.select("agar-9", [1])
    with pytest.raises(ValueError, match="train/test: cavities \\[2\\] are in both"):
        ds.split("agar-0.5-low", train=(1, 2), test=(2, 4))
    with pytest.raises(ValueError, match="already in the dataset"):
        ds.add("agar-0.5-low", 1, process_cavity(*_one_cavity()))
    bad = tmp_path / "bad.csv"
    bad.write_text("model,index,s_mm,d_mm\nagar,1,0.1,nan\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: non-finite s_mm or d_mm"):
        CavityDataset.load_csv(bad)
    bad.write_text("model,idx,s,d\n")
    with pytest.raises(ValueError, match=r"bad.csv: header must be model,index,s_mm,d_mm"):
        CavityDataset.load_csv(bad)
    bad.write_text("model,index,s_mm,d_mm\nagar,x,0.1,0.2\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: invalid literal"):
        CavityDataset.load_csv(bad)
    with pytest.raises(FileNotFoundError, match="no such dataset file"):
        CavityDataset.load_csv(tmp_path / "nope.csv")


def _one_cavity():
    v = _beam(15)
    pre, pc, cav, inside = _synthetic(lambda x, y: 0 * x, (0, 0), v)
    return cav.points[inside], pre[cav.s > 1.2], v


def test_fit_on_a_processed_dataset_recovers_the_depth_model():
    ds = _dataset(models=("agar-0.5-low",))
    (s, d, idx), (s_te, d_te, _) = ds.split("agar-0.5-low")
    m = DepthModel.fit(s, d, 1, groups=idx, seed=0)
    # The only error left is that of the estimated centre (a fraction of the 0.02 mm grid step).
    assert np.sqrt(np.mean((m(s_te) - d_te) ** 2)) < 1e-3
    grid = np.linspace(0.05, 0.95, 50)
    np.testing.assert_allclose(m(grid), MODEL(grid), atol=2e-3)
    with pytest.raises(ValueError, match="at least two cavities"):
        DepthModel.fit(s[idx == 1], d[idx == 1], 1, groups=idx[idx == 1])


def test_with_an_roi_a_small_segmented_cavity_still_gives_660_tuples():
    v = _beam(10)
    pre, pc, cav, inside = _synthetic(lambda x, y: 0 * x, (0, 0), v, step=0.04)
    core = cav.s < 0.3  # the segmentation kept only the deepest part
    out = process_cavity(cav.points[core], pre[~core], v, roi_radius=1.0)
    assert core.sum() < 660 <= out.points.shape[0] and out.sample.size == 660
    assert np.all(out.s <= 1.0)
    with pytest.raises(ValueError, match="roi_radius: only"):
        process_cavity(cav.points[core], pre[~core][::50], v, roi_radius=0.35)
