"""``linear_step_db``: the sub-pixel row on linearised intensities reads sloped walls less high.

A simulated single-shot crater (the dataset's renderer: log display of 55 dB, lateral FWHM
15 um) against its answer key: the default detector reads walls of slope 0.5-2 high by
14-21 um (the log display's compression moves the steepest rise of a footprint-widened edge up
its leading tail); with the option the bias there at least halves, the flat surface and the
coverage stay as they were.
"""

import numpy as np
import pytest

from cavityplan.oct import read_scan, reconstruct
from cavityplan.oct.surface import RobustOptions, detect_surface
from cavityplan.simulate.dataset import ScanSettings, simulate_cavity, write_cavity
from cavityplan.simulate.truth import read_truth


@pytest.fixture(scope="module")
def crater(tmp_path_factory):
    d = tmp_path_factory.mktemp("crater") / "cavity"
    write_cavity(d, simulate_cavity("agar-0.5-mid", 2, seed=0, settings=ScanSettings(bscan_spacing_mm=0.06)))
    return d


def _bias_by_slope(d, opts):
    rec = reconstruct(read_scan(d, progress=False), "robust", progress=False, detect_options=opts)
    t = read_truth(d)
    X, Y = np.meshgrid(rec.x, rec.y)
    zt = t.post_surface_z(X.ravel(), Y.ravel()).reshape(X.shape)
    gy, gx = np.gradient(zt, rec.y[1] - rec.y[0], rec.x[1] - rec.x[0])
    sl = np.hypot(gx, gy)
    e = rec.height_map - zt
    out = {}
    for lo, hi in ((0.0, 0.2), (0.5, 2.0)):
        m = (sl >= lo) & (sl < hi) & np.isfinite(e)
        out[lo] = (float(np.median(e[m])), int(m.sum()))
    return out


def test_linear_step_halves_the_wall_bias_and_keeps_the_flat_surface(crater):
    base = _bias_by_slope(crater, None)
    lin = _bias_by_slope(crater, {"linear_step_db": 55.0})
    assert base[0.5][0] > 0.010  # the default reads these walls > 10 um high
    assert abs(lin[0.5][0]) < 0.5 * base[0.5][0]
    assert abs(lin[0.0][0] - base[0.0][0]) < 0.001  # flat: within 1 um of the default
    assert lin[0.5][1] >= 0.99 * base[0.5][1] and lin[0.0][1] >= 0.99 * base[0.0][1]  # coverage kept


def test_linear_step_keeps_the_credible_columns_and_moves_rows_down_only_a_little(crater):
    """The option changes where a row is placed, not which columns are credible: the same NaN
    columns as the default; rows move down (deeper) on the walls, by at most what the +-2-row window and the sub-pixel step allow."""
    imgs = read_scan(crater, progress=False).images
    img = imgs[len(imgs) // 2]
    a = detect_surface(img, "robust", full_scale=65535.0)  # the renderer writes 16-bit PNGs
    b = detect_surface(img, "robust", full_scale=65535.0, linear_step_db=55.0)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    d = (b - a)[np.isfinite(a)]
    assert np.median(d) >= 0.0 and np.percentile(d, 95) > 0.5  # some wall rows move > 0.5 row deeper
    assert np.max(np.abs(d)) <= 6.0 + 1e-9  # both rows lie within 3 rows of the same path row (+-2 and the sub-pixel step)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), True, "55"])
def test_linear_step_db_bad_values_are_named(bad):
    with pytest.raises(ValueError, match="linear_step_db"):
        RobustOptions(linear_step_db=bad)


def test_linear_step_and_linearize_are_exclusive():
    with pytest.raises(ValueError, match="linearize_db, linear_step_db"):
        RobustOptions(linearize_db=40.0, linear_step_db=40.0)


@pytest.mark.parametrize("opt", ["linear_step_db", "linearize_db"])
def test_linearising_above_full_scale_is_an_error_not_a_silent_fallback(crater, opt):
    """A 16-bit B-scan with the default full_scale = 255 overflowed the linearisation, and every
    column fell back to the log step without a word; now the call names full_scale."""
    img = read_scan(crater, progress=False).images[0]
    assert img.max() > 255
    with pytest.raises(ValueError, match=f"full_scale: .*above full_scale = 255.*{opt}"):
        detect_surface(img, "robust", **{opt: 55.0})
    detect_surface(img, "robust", full_scale=65535.0, **{opt: 55.0})  # the right scale works
