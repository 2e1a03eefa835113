"""Surface detection: closed-form step images, the paper's argmax against plain cv2, the DP kernel
against a plain-numpy peer, and the robust detector's behaviour on the real-data caveats."""

import cv2
import numpy as np
import pytest

from cavityplan import _core
from cavityplan.oct import RobustOptions, detect_surface, detect_surfaces
from cavityplan.oct.surface import _jump_table
from cavityplan.simulate.synthetic import synthetic_stack


def step_image(rows, cols, surface, rng=None, air=10.0, tissue=150.0, noise=0.0, layer=None):
    """Partial-volume step: pixel r is covered by tissue over clip(r - s + 0.5, 0, 1) of its height."""
    r = np.arange(rows)[:, None]
    s = np.asarray(surface, dtype=float)[None, :]
    frac = np.clip(r - s + 0.5, 0.0, 1.0)
    img = air + frac * tissue * np.exp(-np.maximum(r - s, 0) / 60.0)
    if layer is not None:
        img = img + 2.0 * tissue * np.exp(-0.5 * ((r - s - layer) / 2.5) ** 2)
    if noise:
        img = img + rng.normal(0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.float32)


def test_subpixel_step_position_noise_free():
    cols = 80
    s = 40.0 + 0.137 * np.arange(cols)  # a slope that walks through every sub-pixel phase
    r = detect_surface(step_image(120, cols, s))
    assert np.all(np.isfinite(r))
    np.testing.assert_allclose(r[6:-6], s[6:-6], atol=0.1)
    # at the image's side edges the replicated border biases a sloped edge a little
    np.testing.assert_allclose(r, s, atol=0.25)


def test_subpixel_step_position_noisy(rng):
    cols = 200
    s = 60.0 + 10.0 * np.sin(np.arange(cols) / 25.0)
    r = detect_surface(step_image(160, cols, s, rng, noise=6.0))
    e = np.abs(r - s)
    assert np.isnan(r).mean() == 0
    assert np.median(e) < 0.3 and np.percentile(e, 95) < 1.0, (np.median(e), np.percentile(e, 95))


def test_first_transition_not_brightest_layer(rng):
    """A band twice as bright 40 rows below the surface (retina's RPE): argmax takes it, robust does not."""
    s = np.full(150, 50.0)
    img = step_image(160, 150, s, rng, noise=5.0, layer=40.0)
    robust = detect_surface(img)
    arg = detect_surface(img, "argmax")
    assert np.nanmedian(np.abs(robust - s)) < 0.5
    assert np.median(np.abs(arg - s)) > 35


def test_columns_without_tissue_are_nan(rng):
    s = np.full(100, 50.0)
    img = step_image(120, 100, s, rng, noise=4.0)
    img[:, 60:] = 10.0 + rng.normal(0, 4.0, (120, 40))  # air only: no credible surface
    r = detect_surface(np.clip(img, 0, 255))
    assert np.all(np.isfinite(r[:55]))
    np.testing.assert_allclose(r[:55], 50.0, atol=1.0)
    assert np.isnan(r[65:]).mean() > 0.9


def test_zero_padding_band_is_not_tissue(rng):
    """Rows of exact zeros at the top (device padding) over dim speckle: the band's edge is ignored."""
    s = np.full(120, 80.0)
    img = step_image(150, 120, s, rng, air=30.0, noise=8.0)
    img[:25] = 0.0
    r = detect_surface(img)
    assert np.nanmedian(np.abs(r - s)) < 0.5
    assert np.all(r[np.isfinite(r)] > 60)


def test_steep_slope_is_followed(rng):
    cols = 120
    c = np.arange(cols)
    s = np.where(c < 60, 30.0 + 2.5 * c, 30.0 + 2.5 * 60 - 2.5 * (c - 60))  # a V of 2.5 px per column
    r = detect_surface(step_image(220, cols, s, rng, noise=4.0))
    assert np.nanpercentile(np.abs(r - s), 95) < 0.8


def test_argmax_matches_plain_cv2(rng):
    img = rng.integers(0, 256, (60, 40)).astype(np.float32)
    want = np.argmax(cv2.bilateralFilter(img.astype(np.uint8), 9, 300.0, 150.0), axis=0)
    np.testing.assert_array_equal(detect_surface(img, "argmax"), want)
    imgf = img + 0.25  # not 8-bit data: the float kernel
    np.testing.assert_array_equal(detect_surface(imgf, "argmax"), np.argmax(cv2.bilateralFilter(imgf, 9, 300.0, 150.0), axis=0))
    # already denoised: no second filter
    np.testing.assert_array_equal(detect_surface(img, "argmax", denoised=True), np.argmax(img, axis=0))
    # 16-bit data: sigma_color scales with the full-scale value
    img16 = img * 257.0
    want16 = np.argmax(cv2.bilateralFilter(img16, 9, 300.0 * 257.0, 150.0), axis=0)
    np.testing.assert_array_equal(detect_surface(img16, "argmax", full_scale=65535.0), want16)


def test_argmax_constant_column_is_nan():
    img = np.zeros((30, 5), np.float32)
    img[12, :3] = 200
    r = detect_surface(img, "argmax", denoised=True)
    np.testing.assert_array_equal(r[:3], [12, 12, 12])
    assert np.isnan(r[3:]).all()


def test_scale_invariance(rng):
    """Multiplying intensities (8-bit -> 16-bit range) leaves the robust detector's answer unchanged."""
    s = 50 + 5 * np.sin(np.arange(90) / 9)
    img = step_image(120, 90, s, rng, noise=5.0)
    np.testing.assert_allclose(detect_surface(img * 257.0), detect_surface(img), atol=1e-3)


def numpy_dp(cost, table):
    """Plain dynamic programming (independent peer of the core kernel): min total cost path."""
    r, c = cost.shape
    jmax = len(table) - 1
    acc = cost[:, 0].astype(np.float64).copy()
    for j in range(1, c):
        new = np.full(r, np.inf)
        for d in range(-jmax, jmax + 1):
            src = np.arange(r) + d
            ok = (src >= 0) & (src < r)
            cand = np.full(r, np.inf)
            cand[ok] = acc[src[ok]] + (table[abs(d)] if d else 0.0)
            new = np.minimum(new, cand)
        acc = new + cost[:, j]
    return acc.min()


def path_cost(cost, table, path):
    d = np.abs(np.diff(path))
    assert d.max() < len(table)
    return cost[path, np.arange(cost.shape[1])].sum() + np.where(d > 0, table[np.minimum(d, len(table) - 1)], 0).sum()


def test_dp_kernel_matches_numpy_peer(rng):
    table = _jump_table(((1, 0.05), (3, 0.2), (6, 0.6)))
    cost = rng.random((4, 30, 25)).astype(np.float32)
    paths = _core.surface_paths(cost, table)
    assert paths.shape == (4, 25) and paths.dtype == np.int64
    for b in range(4):
        np.testing.assert_allclose(path_cost(cost[b], table, paths[b]), numpy_dp(cost[b], table), rtol=1e-5)
    np.testing.assert_array_equal(_core.surface_paths(cost, table, parallel=False), paths)


def test_dp_kernel_rejects_bad_input():
    table = np.array([0, 0.1], np.float32)
    with pytest.raises(ValueError, match="cost"):
        _core.surface_paths(np.zeros((3, 4), np.float32), table)
    bad = np.zeros((1, 3, 4), np.float32)
    bad[0, 1, 1] = np.nan
    with pytest.raises(ValueError, match="cost: NaN"):
        _core.surface_paths(bad, table)
    with pytest.raises(ValueError, match="jump_costs"):
        _core.surface_paths(np.zeros((1, 3, 4), np.float32), np.array([0.0], np.float32))
    with pytest.raises(ValueError, match="prior"):
        _core.surface_paths(np.zeros((1, 3, 4), np.float32), table, np.zeros((1, 5), np.float32), 1.0, 1.0)
    with pytest.raises(ValueError, match="contiguous"):
        _core.surface_paths(np.zeros((1, 4, 6), np.float32)[:, :, ::2], table)
    # Fortran order is contiguous too, but its flat order is not the kernel's: refused
    with pytest.raises(ValueError, match="cost: expected a C-contiguous"):
        _core.surface_paths(np.asfortranarray(np.zeros((2, 4, 6), np.float32)), table)


def test_stack_continuity_across_bscans_helps_in_heavy_noise():
    d = synthetic_stack(n_bscans=16, rows=120, cols=90, seed=3, air_noise=25.0, tissue_level=60.0, air_level=20.0)
    alone = detect_surfaces(d["images"], prior_weight=0.0)
    joint = detect_surfaces(d["images"])
    e_alone = np.abs(alone - d["true_rows"])
    e_joint = np.abs(joint - d["true_rows"])
    # the pull towards neighbouring B-scans removes gross errors
    assert np.nanmean(e_joint > 5) <= np.nanmean(e_alone > 5)
    assert np.nanmedian(e_joint) < 1.0


def test_stack_equals_per_image_without_prior(rng):
    d = synthetic_stack(n_bscans=3, rows=100, cols=60, seed=1)
    st = detect_surfaces(d["images"], prior_weight=0.0)
    for j in range(3):
        np.testing.assert_allclose(st[j], detect_surface(d["images"][j]), equal_nan=True)


def test_bad_inputs():
    img = np.zeros((20, 10), np.float32)
    with pytest.raises(ValueError, match="image: expected a 2-D"):
        detect_surface(np.zeros((2, 20, 10)))
    with pytest.raises(ValueError, match="method"):
        detect_surface(img, "sobel")
    with pytest.raises(TypeError, match="unknown option 'sigma'"):
        detect_surface(img, sigma=2)
    with pytest.raises(TypeError, match="unknown option 'sigma_rows' for method 'argmax'"):
        detect_surface(img, "argmax", sigma_rows=2)
    with pytest.raises(ValueError, match="sigma_rows"):
        detect_surface(img, sigma_rows=0)
    with pytest.raises(ValueError, match="jump_costs"):
        RobustOptions(jump_costs=((3, 0.1), (1, 0.2)))
    bad = img.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        detect_surface(bad)
    with pytest.raises(ValueError, match="at least 3 rows"):
        detect_surface(np.zeros((2, 10)))


def numpy_cost(sm, pad, thr, floor, step_weight, w, above_weight, above_pixels, m):
    """Plain-numpy reference of the core's cost image (cavityplan/src/surface.rs, surface_cost)."""
    b, r, c = sm.shape
    sm = sm.astype(np.float64)
    grad = np.zeros_like(sm)
    grad[:, 1:-1] = 0.5 * (sm[:, 2:] - sm[:, :-2])
    gp = np.maximum(grad, 0.0)
    fl = floor[:, None, None]
    g = gp / np.maximum(gp.max(axis=1, keepdims=True), fl)
    step = np.zeros_like(sm)
    for row in range(r):
        below = sm[:, row + 1 : row + 1 + w].sum(axis=1) / max(min(row + 1 + w, r) - row - 1, 1)
        above = sm[:, max(row - w, 0) : row].sum(axis=1) / max(row - max(row - w, 0), 1)
        step[:, row] = np.maximum(below - above, 0.0)
    step[:, [0, -1]] = 0.0  # no rows above the top row / below the bottom one
    t = step / np.maximum(step.max(axis=1, keepdims=True), fl)
    cost = -(1 - step_weight) * g - step_weight * t
    rows = np.arange(r)[None, :, None]
    bright = (sm > thr[:, None, None]) & (rows >= pad[:, None, None])
    n_above = np.zeros_like(sm)
    for row in range(m + 1, r):
        n_above[:, row] = bright[:, : row - m].sum(axis=1)
    cost += above_weight * np.minimum(n_above / above_pixels, 1.0)
    cost += ((rows < (pad + m)[:, None, None]) & (pad[:, None, None] > 0)).astype(float)
    return cost


def test_cost_kernel_matches_numpy_reference(rng):
    sm = rng.normal(50, 20, (3, 40, 17)).astype(np.float32)
    sm[1, :6] = 0.0
    pad = np.array([0, 6, 2], np.int64)
    thr = np.array([55.0, 60.0, 40.0], np.float32)
    floor = np.array([0.5, 3.0, 200.0], np.float32)  # the last one dominates every column's max
    for sw, w, aw, ap, m in [(0.5, 8, 1.0, 8.0, 3), (0.0, 1, 0.0, 1.0, 0), (1.0, 50, 2.0, 3.0, 5)]:
        got = _core.surface_cost_stack(sm, pad, thr, floor, sw, w, aw, ap, m)
        want = numpy_cost(sm, pad, thr, floor, sw, w, aw, ap, m)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="floor"):
        _core.surface_cost_stack(sm, pad, thr, np.zeros(3, np.float32), 0.5, 8, 1.0, 8.0, 3)
    with pytest.raises(ValueError, match="pad"):
        _core.surface_cost_stack(sm, pad[:2], thr, floor, 0.5, 8, 1.0, 8.0, 3)
    with pytest.raises(ValueError, match="settings"):
        _core.surface_cost_stack(sm, pad, thr, floor, 1.5, 8, 1.0, 8.0, 3)


def test_fixed_pattern_line_is_not_taken_for_the_surface(rng):
    """A bright horizontal reference-reflection line across every column (in air over a cavity
    and in tissue elsewhere) must not capture the surface."""
    cols = 140
    c = np.arange(cols)
    s = 40.0 + np.where(np.abs(c - 70) < 35, 40.0 * np.cos((c - 70) / 35 * np.pi / 2) ** 2, 0.0)  # a dent
    imgs = np.stack([step_image(140, cols, s, rng, noise=5.0) for _ in range(4)])
    imgs[:, 55:57, :] = 230.0 + rng.normal(0, 3, (4, 2, cols))  # the line, in air over the dent
    r = detect_surfaces(np.clip(imgs, 0, 255))
    assert np.nanmedian(np.abs(r - s)) < 0.5
    assert np.nanpercentile(np.abs(r - s), 95) < 2.0
    # with the suppression off the dent is lost under the line
    off = detect_surfaces(np.clip(imgs, 0, 255), fixed_pattern=False)
    assert np.nanpercentile(np.abs(off - s), 95) > 10


def test_specular_echo_is_located_at_its_peak(rng):
    """A thin echo (PSF-wide peak) on the surface: the interface is the echo's centre, not the
    steepest rise on its leading tail; a plain step keeps the steepest rise."""
    rows, cols = 120, 100
    s = 50.3 + 0.05 * np.arange(cols)
    r_ = np.arange(rows)[:, None]
    echo = 200.0 * np.exp(-0.5 * ((r_ - s[None, :]) / 1.6) ** 2)
    bulk = 90.0 * (r_ > s[None, :])
    img = np.clip(10 + np.maximum(echo, bulk) + rng.normal(0, 2, (rows, cols)), 0, 255).astype(np.float32)
    r = detect_surface(img)
    assert np.nanmedian(np.abs(r - s)) < 0.3
    edge = detect_surface(img, echo_window=0)
    assert np.nanmedian(s - edge) > 1.0  # the steepest rise lies above the centre


def _rendered_stack(seed, dent_rows, reference_row, n=6, rows=200, cols=200):
    """B-scans from the simulator's image formation: a flat surface at row 40 with a cos^2 dent
    (deepest in the middle B-scans), optionally a reference-reflection line at a fixed row."""
    from cavityplan.simulate.render import OctSettings, render_bscan

    rng = np.random.default_rng(seed)
    c = np.arange(cols)
    imgs, truth = [], []
    for b in range(n):
        depth = dent_rows * (1.0 - abs(b - (n - 1) / 2) / n)
        s = 40.0 + np.where(np.abs(c - 100) < 50, depth * np.cos((c - 100) / 50 * np.pi / 2) ** 2, 0.0)
        slope = np.abs(np.gradient(s)) * 0.0035 / 0.01
        img, _ = render_bscan(
            rng, s, slope, np.abs(c - 100) < 50, rows=rows, axial_spacing_mm=0.0035, lateral_spacing_mm=0.01,
            refractive_index=1.35, attenuation_per_mm=4.7, oct=OctSettings(), reference_row=reference_row, full_scale=255,
        )  # fmt: skip
        imgs.append(img.astype(np.float32))
        truth.append(s)
    return np.stack(imgs), np.stack(truth)


@pytest.mark.parametrize("seed", [38, 39])
def test_a_reference_line_spread_over_several_rows_does_not_cap_a_crater(seed, tmp_path):
    """A strong reference line just under the surface, spread over ~5 rows by the log display,
    crossing a 0.5 mm crater's air: its whole band is suppressed, not only its core (with the
    core alone the interpolation between its still-bright flanks left a bright band across the
    crater that the detector took for the surface: 24 % and 76 % of the crater read more than
    0.1 mm high on these two seeds; a closed loop's rescan of held-out case 08-vessel read 89 %
    of a crater 0.5 mm high that way)."""
    import dataclasses

    from cavityplan.heightmap import HeightMap
    from cavityplan.oct import read_scan, reconstruct
    from cavityplan.simulate import render_height_map_scan
    from cavityplan.simulate.heightmap_scan import HeightMapScanSettings

    x = np.arange(-1.0, 1.0001, 0.02)
    X, Y = np.meshgrid(x, x)
    z = -0.5 * np.exp(-(X**2 + Y**2) / (2 * 0.3**2))
    base = HeightMapScanSettings()
    st = dataclasses.replace(base, oct=dataclasses.replace(base.oct, reference_line_rate=1.0))
    render_height_map_scan(HeightMap(x, x, z), tmp_path / "s", tissue="agar-0.5%", seed=seed, settings=st, reference=HeightMap(x, x, np.zeros_like(X)))
    rec = reconstruct(read_scan(tmp_path / "s"), "robust")
    err = HeightMap(rec.x, rec.y, rec.height_map).resample(HeightMap(x, x, z)).z - z
    deep = z < -0.1
    assert np.mean(~np.isfinite(err[deep])) < 0.01
    assert np.nanmean(np.abs(err[deep]) > 0.1) < 0.005, np.nanmean(np.abs(err[deep]) > 0.1)
    assert np.nanmean(err[deep]) < 0.045  # the detector's slope bias on the walls (~0.03), no plateau


def test_reference_line_inside_tissue_crossing_a_cavity_is_suppressed():
    """A reference line that runs inside the tissue except where it crosses the cavity's air (the
    case bulk speckle hides from the per-column ridge test) is found from the whole stack and does
    not capture the cavity floor; a flat surface is not taken for such a line."""
    from cavityplan.oct.surface import _air_crossing_rows

    imgs, s = _rendered_stack(1, 70.0, 71.3)
    lines = _air_crossing_rows(imgs)
    assert lines.size and np.all(np.abs(lines - 71.3) < 4)
    clean, _ = _rendered_stack(1, 70.0, None)
    base = np.nanpercentile(np.abs(detect_surfaces(clean) - s), 95)
    r = detect_surfaces(imgs)
    e = np.abs(r - s)
    assert np.isnan(r).mean() < 0.01
    assert np.nanmedian(e) < 0.5
    assert np.nanpercentile(e, 95) < base + 1.0
    off = np.abs(detect_surfaces(imgs, fixed_pattern=False) - s)
    assert np.nanpercentile(off, 95) > 15  # without suppression the line takes the cavity
    # A flat, untilted surface (a bright row across every column) and a dented one are not lines.
    for dent in (0.0, 70.0):
        plain, _ = _rendered_stack(2, dent, None)
        assert _air_crossing_rows(plain).size == 0
