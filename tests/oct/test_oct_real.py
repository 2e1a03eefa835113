"""The surface detectors on the 18 real retinal B-scans with hand-drawn top boundaries.

The data live in <repo>/../shared/data/real-oct (CI has them there too). The robust detector is
held to its achieved pooled MAE plus a margin so that regressions fail; the paper's argmax is
checked to reproduce the data README's baseline (50.8 px: it finds the RPE, not the ILM).
Figures: ``python -m cavityplan.experiments.oct_real real``.
"""


import pytest
from conftest import REAL_OCT, needs_real

from cavityplan.experiments.oct_real import score_real

pytestmark = needs_real

# Achieved when this test was written (docs/studies/oct.md): robust 1.088 px pooled (rows + 0.8 px
# delineation convention), 86.8 % of columns within 2 px; argmax 50.78 px.
ROBUST_MAE_PX = 1.088
MARGIN_PX = 0.15


@pytest.fixture(scope="module")
def scores():
    return score_real(REAL_OCT)


def test_robust_within_margin_of_achieved_mae(scores):
    r = scores["robust"]
    assert r["columns"] == 11322
    assert r["pooled_mae"] <= ROBUST_MAE_PX + MARGIN_PX, r["pooled_mae"]
    assert r["within_2px"] >= 0.84
    assert r["missing"] <= 0.01
    # every image but the one with a bright membrane above the ILM (s08_b10) within 2 px
    bad = {k: v for k, v in r["per_image"].items() if v > 2.0}
    assert set(bad) <= {"octlayers_s08_b10"}, bad


def test_argmax_reproduces_the_papers_failure_on_retina(scores):
    a = scores["argmax"]
    assert a["pooled_mae"] == pytest.approx(50.8, abs=0.1)  # the data README's baseline
    assert a["within_2px"] < 0.01
