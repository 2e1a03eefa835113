"""Robustness of the surface detector to realistic perturbations of the 18 real B-scans.

Figures: ``cavityplan study oct-robustness`` (docs/studies/oct.md, "Robustness of the surface detector").

Tolerance, from the measured figures: unperturbed, the robust detector scores a pooled MAE of
1.09 px with 3.0 % gross columns (error > 5 px or no row). Perturbations that keep the image's
information but add noise (speckle, additive noise of 15 and 40 grey levels, vessel shadows)
measured MAE 1.13-1.23 px and gross 2.5-5.3 %. A case passes when it is no worse than that band
with a little room: MAE <= 1.5 px and gross <= 6 % (twice the unperturbed share). Empty columns
must mostly stay empty (false rows <= 5 %).
"""


import numpy as np
import pytest
from conftest import REAL_OCT, needs_real

from cavityplan.experiments.oct_real import score_real
from cavityplan.experiments.oct_robustness import (
    PERTURBATIONS,
    SYNTHETIC,
    case_seed,
    perturb,
    score_case,
    synthetic_case,
)

MAE_TOL_PX = 1.5
GROSS_TOL = 0.06
FALSE_TOL = 0.05
# Cases the detector does not yet meet the tolerance on (strict: a fix must remove the entry).
KNOWN_FAILURES = {
    "gain2.5 (saturating)",
    "gamma0.5",
    "gamma2",
    "fall-off 15 dB",
    "rows x2",
}


def _param(name):
    marks = [needs_real]
    if name in KNOWN_FAILURES:
        marks.append(pytest.mark.xfail(strict=True, reason="known failure, see docs/studies/oct.md robustness table"))
    return pytest.param(name, marks=marks, id=name)


@pytest.mark.parametrize("name", [_param(n) for n in PERTURBATIONS])
def test_robust_detector_under_perturbation(real, name):
    cases = [perturb(name, img, b, case_seed(name, i), dz) for i, (_, img, b, dz) in enumerate(real)]
    s = score_case(cases, "robust")
    assert s["mae"] <= MAE_TOL_PX, s
    assert s["gross"] <= GROSS_TOL, s
    if np.isfinite(s["false"]):
        assert s["false"] <= FALSE_TOL, s


@pytest.mark.parametrize("kind", SYNTHETIC)
def test_robust_detector_on_synthetic_non_retina(kind):
    s = score_case([synthetic_case(kind, 77 * SYNTHETIC.index(kind) + i) for i in range(3)], "robust")
    assert s["mae"] <= MAE_TOL_PX and s["gross"] <= GROSS_TOL, s


@needs_real
def test_unperturbed_case_equals_the_real_data_score(real):
    """The study's scoring of "none" is evaluate.score_real's (same images, same convention)."""
    cases = [perturb("none", img, b, 0, dz) for _, img, b, dz in real]
    want = score_real(REAL_OCT, methods=("robust",))["robust"]
    got = score_case(cases, "robust")
    assert got["columns"] == want["columns"] == 11322
    assert got["mae"] == pytest.approx(want["pooled_mae"], abs=1e-9)


def _step(rows=80, cols=60, s=30.25):
    r = np.arange(rows)[:, None]
    return np.broadcast_to(np.clip(r - s + 0.5, 0, 1) * 200.0 + 10.0, (rows, cols)).astype(np.float32), np.full(cols, s)


def test_perturbations_are_seeded_and_carry_the_boundary():
    img, b = _step()
    for name in PERTURBATIONS:
        p1, p2 = perturb(name, img, b, seed=3), perturb(name, img, b, seed=3)
        np.testing.assert_array_equal(p1.image, p2.image, err_msg=name)
        assert p1.truth.shape == (p1.image.shape[1],), name
    # geometry: the half-level crossing of the step sits where the carried boundary says
    for name in ("rows x2", "rows x0.5", "crop top (surface 4 px)", "shift down 200 px", "flip left-right"):
        p = perturb(name, img, b, seed=1)
        col = p.image[:, p.image.shape[1] // 2].astype(float)
        half = 110.0
        i = int(np.argmax(col > half))
        cross = i - 1 + (half - col[i - 1]) / (col[i] - col[i - 1])
        assert cross == pytest.approx(p.truth[p.image.shape[1] // 2], abs=0.3 * max(1, p.row_scale)), name
    p = perturb("cols x2", img, b)
    assert p.image.shape[1] == 120 and np.allclose(p.truth, b[0])
    with pytest.raises(KeyError, match="unknown perturbation 'blur'"):
        perturb("blur", img, b)


def test_perturbed_row_spacing_follows_the_resampling():
    img, b = _step()
    assert perturb("none", img, b, axial_spacing_mm=0.004).axial_spacing_mm == 0.004
    assert perturb("rows x0.5", img, b, axial_spacing_mm=0.004).axial_spacing_mm == pytest.approx(0.008)
    assert perturb("rows x2", img, b, axial_spacing_mm=0.004).axial_spacing_mm == pytest.approx(0.002)
    assert perturb("rows x2", img, b).axial_spacing_mm == 0.0


def test_echo_window_is_capped_in_depth_when_the_row_spacing_is_known():
    from cavityplan.oct.surface import ECHO_SPAN_MM, RobustOptions, _echo_rows

    assert _echo_rows(RobustOptions()) == 4  # unknown spacing: rows as given
    assert _echo_rows(RobustOptions(axial_spacing_mm=0.0038716)) == 4  # the real data's rows
    assert _echo_rows(RobustOptions(axial_spacing_mm=0.0035)) == 4  # the simulator's full set
    assert _echo_rows(RobustOptions(axial_spacing_mm=2 * 0.0038716)) == 2
    assert _echo_rows(RobustOptions(axial_spacing_mm=0.001)) == 4  # never more than echo_window
    assert _echo_rows(RobustOptions(axial_spacing_mm=10 * ECHO_SPAN_MM)) == 1
    assert _echo_rows(RobustOptions(axial_spacing_mm=0.01, echo_window=0)) == 0
    for bad in (-0.001, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="axial_spacing_mm"):
            RobustOptions(axial_spacing_mm=bad)


def test_adding_a_black_level_leaves_the_surface_unchanged(rng):
    """A constant offset (another device's black level) changes no gradient; it used to become the
    top row's step contrast (no rows above it were taken as 0) and pull the path to row 0."""
    from cavityplan.oct import detect_surface

    s = 40 + 6 * np.sin(np.arange(120) / 11.0)
    r = np.arange(100)[:, None]
    img = 8.0 + np.clip(r - s[None, :] + 0.5, 0, 1) * 60.0 * np.exp(-np.maximum(r - s, 0) / 50.0)
    img = (img + rng.normal(0, 3.0, img.shape)).astype(np.float32)
    base = detect_surface(img)
    assert np.nanmedian(np.abs(base - s)) < 0.5
    for offset in (60.0, 1000.0):
        np.testing.assert_allclose(detect_surface(img + offset), base, atol=1e-2, err_msg=str(offset))


def test_bad_input_is_named():
    from cavityplan.oct import detect_surface, detect_surfaces

    img = np.random.default_rng(0).random((20, 10)).astype(np.float32)
    bad = img.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match=r"image: contains 1 non-finite"):
        detect_surface(bad)
    with pytest.raises(ValueError, match=r"images: contains 1 non-finite"):
        detect_surfaces(bad[None])
    with pytest.raises(ValueError, match=r"image: expected a 2-D"):
        detect_surface(img[None])
    with pytest.raises(ValueError, match=r"images: expected \(n_bscans, rows, cols\)"):
        detect_surfaces(img)
    with pytest.raises(ValueError, match=r"image: empty"):
        detect_surface(np.zeros((0, 10)))
    with pytest.raises(ValueError, match=r"images: empty"):
        detect_surfaces(np.zeros((0, 20, 10)))
    for method in ("robust", "argmax"):
        with pytest.raises(ValueError, match=r"image: constant \(every pixel is 7\)"):
            detect_surface(np.full((20, 10), 7.0), method)
    with pytest.raises(ValueError, match=r"image: expected real-valued pixels"):
        detect_surface(np.full((20, 10), "a"))
    # a constant B-scan inside a stack is not an error: it has no surface (NaN rows)
    st = np.stack([img * 100, np.full_like(img, 5.0)])
    assert np.isnan(detect_surfaces(st)[1]).all()
    # min_snr = 0 (no noise test) is a valid setting; it used to make the core reject its floor
    assert detect_surface(img * 100, min_snr=0.0).shape == (10,)


def test_speckle_contrast_tells_linear_from_log(rng):
    """Fully developed speckle: contrast 1 in linear intensity (exponential), 0.52 in amplitude
    (Rayleigh); its log display has a constant ~5.6 dB spread on a level tens of dB up: small."""
    from cavityplan.oct.surface import LINEAR_CONTRAST, log_compress, speckle_contrast

    level = np.where(np.arange(200)[:, None] < 80, 1e-4, np.exp(-np.arange(200)[:, None] / 150.0))
    lin = level * rng.exponential(1.0, (200, 300))
    c_int = speckle_contrast(lin)
    c_amp = speckle_contrast(np.sqrt(lin))
    disp = np.clip(255 * (1 + 10 * np.log10(lin) / 40.0), 0, 255)
    c_log = speckle_contrast(disp)
    assert 0.8 < c_int < 1.1 and 0.4 < c_amp < 0.6, (c_int, c_amp)
    # linear amplitude sits at the threshold ("auto" may take it for a display: pass
    # intensity="linear"); linear intensity is well above it, a log display well below
    assert c_log < 0.3 < LINEAR_CONTRAST < c_int, c_log
    # gain and black level do not change it
    assert speckle_contrast(7.0 * lin + 3e-4) == pytest.approx(c_int, rel=0.05)
    assert speckle_contrast(0.5 * disp + 60) == pytest.approx(c_log, rel=1e-6)
    # log_compress: monotone, 0..255, and its span is the dB range it covers
    out, span = log_compress(lin[None])
    assert out.shape == (1, 200, 300) and out.min() == 0 and out.max() == pytest.approx(255)
    order = np.argsort(lin.ravel())
    assert np.all(np.diff(out.ravel()[order]) >= -1e-4)
    assert 40 < span < 60


def test_linear_input_is_detected_and_scored_like_its_display(rng):
    """Linear intensities of a B-scan give (nearly) the rows of its log display (on the real
    B-scans, without the compression the robust detector takes the RPE: docs/studies/oct.md)."""
    from cavityplan.oct import detect_surface

    s = np.full(150, 50.0)
    r = np.arange(160)[:, None]
    db = np.where(r < s, -40.0, -22.0) + np.where(np.abs(r - s - 40) < 3, 18.0, 0.0)  # dim tissue, bright layer 40 rows down
    lin = 10 ** (db / 10) * rng.exponential(1.0, (160, 150))
    disp = np.clip(255 * (1 + 10 * np.log10(lin) / 40.0), 0, 255).astype(np.float32)
    want = detect_surface(disp)
    got = detect_surface(lin.astype(np.float32))
    assert np.nanmedian(np.abs(want - s)) < 1.0
    assert np.nanmedian(np.abs(got - want)) < 0.5
    np.testing.assert_array_equal(detect_surface(lin.astype(np.float32), intensity="linear"), got)
    with pytest.raises(ValueError, match="intensity"):
        detect_surface(disp, intensity="sqrt")


def test_constant_columns_have_no_surface(rng):
    """Registration padding at the sides (exact zeros): no row there, not even next to tissue."""
    from cavityplan.oct import detect_surface, detect_surfaces

    s = np.full(100, 40.0)
    r = np.arange(90)[:, None]
    img = (10.0 + np.clip(r - s + 0.5, 0, 1) * 120.0 + rng.normal(0, 4.0, (90, 100))).astype(np.float32)
    img[:, :12] = 0.0
    img[:, -7:] = 0.0
    out = detect_surface(img)
    assert np.isnan(out[:12]).all() and np.isnan(out[-7:]).all()
    assert np.nanmax(np.abs(out[14:-9] - 40.0)) < 1.0
    st = detect_surfaces(np.stack([img, img[:, ::-1]]))
    assert np.isnan(st[0, :12]).all() and np.isnan(st[1, -12:]).all()
