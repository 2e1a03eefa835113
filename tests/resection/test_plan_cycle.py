"""The resection planner's greedy insertion does not cycle (insert, remove, insert again).

The problem in ``data/replan_cycle`` is a closed-loop replan met on a held-out case (held1's
08-vessel, second plan call, see ``problem.json``). Before the guard the planner inserted 221
shots and removed 219 (each insertion gained less than ``min_gain`` once refined, so the next
removal pass took it out, and the same insertion came back), ran to its 400-iteration limit and
took 5-13 s for a 2-shot plan; now the insertion stops at the second removal pass that brings no
progress, with the same 2 shots.
"""

import json
from pathlib import Path

import numpy as np

import cavityplan
from cavityplan import DepthModel, HeightMap

DATA = Path(__file__).parent / "data" / "replan_cycle"


def _problem():
    d = np.load(DATA / "problem.npz")
    meta = json.loads((DATA / "problem.json").read_text())

    def heights(k):
        q = d[k]
        return np.where(q == -32768, np.nan, q * 1e-4)

    maps = [HeightMap(d["x"], d["y"], heights(k), source=k) for k in ("surface", "target", "floor")]
    models = [DepthModel.load(DATA / f"model-{i}.json") for i in range(3)]
    return maps, models, meta


def test_a_replan_that_cycled_stops_inserting_with_the_same_plan():
    (surface, target, floor), models, meta = _problem()
    r = cavityplan.plan_resection(
        surface, target, models, floor=floor, floor_margin_mm=meta["floor_margin_mm"], max_shots=meta["max_shots"],
        floor_margin_lateral_mm=0.0,  # the margin rule the replan was made with (no lateral part yet)
    )  # fmt: skip
    assert r.success and r.status == "converged"
    # 221 insertions, 219 removals and nit = 400 (the limit) before the guard.
    assert r.insertions <= 10 and r.removals <= 5 and r.nit < 50, (r.insertions, r.removals, r.nit)
    assert "insertion stopped" in r.message
    # The plan the cycling run ended with (the same two shots, to the planner's tolerance).
    centres = sorted((round(s["center_mm"][0], 3), round(s["center_mm"][1], 3), s["model"]) for s in r.shots)
    assert centres == [(-0.991, 0.591, 0), (0.472, 0.147, 2)]
    m = cavityplan.resection_metrics(surface, r.predicted, target, floor)
    assert m.floor_violation_mm3 == 0.0

