"""Speed work must not change plans: the planner's output on two full-size cases (6 x 6 mm at
0.02 mm, the models fitted by ``reproduce`` in a resection study) against what main's code
before the speed5 changes (f0f2e8d) wrote, stored in ``data/plan_equality/expected.json``:
the same shots to 1e-12 mm, the same number of compositions, insertions and removals, the
same cost and predicted metrics to 1e-12 (relative).

One vertical case with a floor and slope-term models (the vessel: floor guard, the slope
path of the composition, its parallel first pass) and one tilted case (tilt tangents, the
moved-surface height map). Regenerate the file only for a change that is meant to move plans,
and say so in the commit. Speed6 changed counts only, with every plan value as before: a
trial the floor guard refuses is no longer composed, and a refinement that found no step is not
run again for the same shots and cost, so the vessel's ``nfev`` (compositions) is 53 instead of
86, its ``nit`` 14 instead of 15 and its ``qp_solves`` 31 instead of 40 (``changes`` in the
file)."""

import json
from pathlib import Path

import numpy as np
import pytest

import cavityplan
from cavityplan.simulate.resection_cases import resection_case

DATA = Path(__file__).parent / "data" / "plan_equality"

#: name -> (case kind, seed, max shots, max tilt in degrees)
CASES = {
    "vessel-vertical": ("vessel", 1, 60, 0.0),
    "bowl-tilted": ("bowl", 1, 4, 10.0),
}


def run_case(name: str) -> dict:
    kind, seed, max_shots, tilt = CASES[name]
    c = resection_case(kind, seed=seed)
    files = [DATA / f"{s}-H1.json" for s in c["case"]["settings"]]
    p = cavityplan.plan_resection(
        c["surface"], c["target"], files, floor=c.get("floor"), max_shots=max_shots, max_tilt_deg=tilt, floor_margin_mm=0.05,
        floor_margin_rel=0.0,  # the fixed-margin rule the stored plans were made with (resect5 made the relative margin the default)
    )
    d = p.to_dict()["planner"]
    return {
        "shots": [{"model": s["model"], "center_mm": s["center_mm"], "incident_vector": s["incident_vector"]} for s in p.shots],
        "status": p.status,
        "metrics": p.metrics.to_dict(),
        "counts": {k: d[k] for k in ("nfev", "nit", "insertions", "removals", "reseats", "lookaheads", "qp_solves")},
        "cost_mm3": d["cost_mm3"],
        "predicted_sum": float(np.nansum(p.predicted.z)),
        "predicted_nan": int(np.isnan(p.predicted.z).sum()),
    }


@pytest.mark.parametrize("name", list(CASES))
def test_plan_equals_the_stored_plan_of_the_previous_code(name):
    want = json.loads((DATA / "expected.json").read_text(encoding="utf-8"))["cases"][name]
    got = run_case(name)
    assert got["status"] == want["status"]
    assert got["counts"] == want["counts"]
    assert len(got["shots"]) == len(want["shots"]) > 0
    for g, w in zip(got["shots"], want["shots"]):
        assert g["model"] == w["model"]
        np.testing.assert_allclose(g["center_mm"], w["center_mm"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(g["incident_vector"], w["incident_vector"], rtol=0, atol=1e-12)
    for k, v in want["metrics"].items():
        assert got["metrics"][k] == pytest.approx(v, rel=1e-12, abs=1e-12), k
    assert got["cost_mm3"] == pytest.approx(want["cost_mm3"], rel=1e-12)
    assert got["predicted_nan"] == want["predicted_nan"]
    assert got["predicted_sum"] == pytest.approx(want["predicted_sum"], rel=1e-12)
