"""Display-gamma estimate (`display_gamma`) and the gamma-undone tissue-bright threshold.

Figures: ``cavityplan study oct-robustness --gamma auto`` (docs/studies/oct.md, "Robustness of the surface
detector"): with ``gamma="auto"`` gamma 0.5 / gamma 2 / fall-off 15 dB measured 1.93 / 2.08 /
1.63 px pooled MAE (default gamma 1: 6.99 / 10.92 / 3.95), unperturbed 1.08 px.
"""


import cv2
import numpy as np
import pytest
from conftest import needs_real

from cavityplan.experiments.oct_robustness import case_seed, perturb, score_case
from cavityplan.oct.surface import (
    GAMMA_RANGE,
    RobustOptions,
    _bright_threshold,
    _otsu,
    display_gamma,
)


def _log_speckle(rng, looks, rows=300, cols=400):
    """Log display (40 dB over 0..255) of fully developed speckle on a layered level profile."""
    r = np.arange(rows)[:, None]
    level_db = np.where(r < 60, -35.0, -30.0 + 25.0 * np.exp(-(r - 60) / 120.0))
    intensity = 10.0 ** (level_db / 10.0) * rng.gamma(looks, 1.0 / looks, (rows, cols))
    return np.clip(255.0 * (1.0 + 10.0 * np.log10(intensity) / 40.0), 0.0, 255.0)


@pytest.mark.parametrize("looks", [1, 4])
def test_display_gamma_is_recovered_from_log_speckle(rng, looks):
    disp = _log_speckle(rng, looks)
    for g, lo, hi in ((0.5, 0.4, 0.75), (1.0, 0.85, 1.2), (2.0, 1.7, 2.9)):
        img = 255.0 * (disp / 255.0) ** g
        sm = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 2.0, sigmaY=1.5)
        for x in (img, sm):
            assert lo < display_gamma(x) < hi, (looks, g)
    # a gain and an offset do not change it; a stack gives the median of its B-scans
    assert display_gamma(0.3 * disp + 50.0) == pytest.approx(display_gamma(disp), rel=0.02)
    stack = np.stack([disp, 255.0 * (disp / 255.0) ** 2, 255.0 * (disp / 255.0) ** 2])
    assert display_gamma(stack) == pytest.approx(display_gamma(stack[1]))


def test_display_gamma_without_evidence_is_one():
    assert display_gamma(np.zeros((50, 50))) == 1.0
    assert display_gamma(np.full((50, 50), 7.0)) == 1.0
    assert display_gamma(np.ones((1, 80))) == 1.0
    assert GAMMA_RANGE[0] <= display_gamma(np.random.default_rng(1).uniform(0, 255, (200, 200))) <= GAMMA_RANGE[1]


def test_threshold_with_the_gamma_undone_is_the_plain_threshold_raised_to_it(rng):
    u = np.clip(_log_speckle(rng, 1) / 255.0, 0.0, 1.0).astype(np.float32)
    pad = np.zeros(1, dtype=np.int64)
    t_u = _bright_threshold(u[None], pad, 1.0)[0]
    assert t_u == pytest.approx(_otsu(u[::2, ::2]))
    for g in (0.5, 2.0):
        x = (255.0 * u**g).astype(np.float32)
        t = _bright_threshold(x[None], pad, g)[0]
        lo, hi = float(x.min()), float(x.max())
        u_lo, u_hi = (lo / 255.0) ** (1 / g), (hi / 255.0) ** (1 / g)
        # same threshold in u, up to one histogram bin of the range
        assert ((t / 255.0) ** (1 / g)) == pytest.approx(t_u, abs=1.5 * (u_hi - u_lo) / 255.0 + 1e-3), g


def test_gamma_option_is_validated():
    assert RobustOptions().gamma == 1.0
    RobustOptions(gamma="auto")
    RobustOptions(gamma=2)
    for bad in (0.0, -1.0, float("nan"), "2", None):
        with pytest.raises(ValueError, match="gamma"):
            RobustOptions(gamma=bad)


@needs_real
@pytest.mark.parametrize("name,default_mae", [("gamma0.5", 6.99), ("gamma2", 10.92), ("fall-off 15 dB", 3.95), ("none", 1.09)])
def test_auto_gamma_on_the_real_b_scans(real, name, default_mae):
    """Measured with gamma="auto": 1.93 / 2.08 / 1.63 / 1.08 px (default in the parameters)."""
    cases = [perturb(name, img, b, case_seed(name, i), dz) for i, (_, img, b, dz) in enumerate(real)]
    s = score_case(cases, "robust", gamma="auto")
    assert s["mae"] <= (2.5 if name != "none" else 1.09 + 0.15), s
    assert s["mae"] < default_mae + 1e-9 or name == "none", s
