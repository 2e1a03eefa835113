"""The detectors on the simulator's scans, scored against its answer key (truth.json).

Full figures: ``cavityplan study oct-real sim OUT`` (docs/studies/oct.md). Here: one quick model.
"""

import pytest

from cavityplan.experiments.oct_real import score_simulated

simulate = pytest.importorskip("cavityplan.simulate")


@pytest.fixture(scope="module")
def scores(tmp_path_factory):
    return score_simulated(tmp_path_factory.mktemp("sim") / "ds", quick=True, models=["agar-2.5-low"])


def test_robust_beats_argmax_on_simulated_cavities(scores):
    r = scores["agar-2.5-low"]["robust"]
    a = scores["agar-2.5-low"]["argmax"]
    assert r["median_um"] < a["median_um"] and r["p95_um"] <= a["p95_um"], (r, a)
    # achieved: robust median 2.0 um, p95 31 um (steep walls); on gentle slopes p95 3.0 um
    assert r["median_um"] < 3.0
    assert r["gentle_p95_um"] < 4.5
    assert r["coverage"] > 0.98
