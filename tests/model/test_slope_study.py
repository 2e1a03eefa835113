"""The slope study end to end (issue 15), quick form: ``python -m cavityplan.experiments.slope --quick`` (slow)."""

import json

import pytest


@pytest.mark.slow
def test_quick_slope_study_writes_pooled_estimates_and_scores(tmp_path):
    from cavityplan.experiments.slope import main

    out = tmp_path / "study"
    assert main(["--quick", "--out", str(out), "--no-progress"]) == 0
    res = json.loads((out / "slope.json").read_text())
    assert res["pooled"]["n_settings"] == 3 and res["pooled"]["n_cavities"] == 18
    for row in res["absorption_length"]:
        assert row["pooled"]["se_mm"] > 0 and row["true_l_mm"] > 0
    dice = res["mean_dice"]
    # composing with the slope term (pooled l) beats the plain radial composition at 10 shots
    assert dice["10"]["pooled"] > dice["10"]["plain"]
    assert dice["10"]["pooled+scale"] > dice["10"]["plain"]
    assert res["reference"]["mean_dice"]["10"]["pooled"] > res["reference"]["mean_dice"]["10"]["plain"]
    assert "Measured" in (out / "slope.md").read_text() and (out / "slope-dice.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="overwrite"):
        main(["--quick", "--out", str(out), "--no-progress"])
