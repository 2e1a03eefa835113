"""cavityplan predict-plan (issue 15): model files resolved inside the plan's folder; the CLI."""

import json

import numpy as np
import pytest

import cavityplan
from cavityplan import DepthModel, HeightMap
from cavityplan.cli import main
from cavityplan.plan_prediction import load_plan, plan_models

BASE = dict(w1=[-2.5], b1=[0.3], w2=[1.1], b2=0.05, s_range=[0.0, 1.5], d_range=[0.0, 0.8])


def write_plan(folder, files, shots=()):
    plan = {
        "format": "cavityplan-resection-plan",
        "version": 1,
        "models": [{"name": f"m{k}", "file": f} for k, f in enumerate(files)],
        "shots": [{"center_mm": list(c), "incident_vector": [0.0, 0.0, -1.0], "model": 0} for c in shots],
    }
    p = folder / "plan.json"
    p.write_text(json.dumps(plan))
    return p


def test_models_resolve_inside_the_plan_folder_only(tmp_path):
    (tmp_path / "plans" / "models").mkdir(parents=True)
    DepthModel(**BASE).save(tmp_path / "plans" / "models" / "a.json")
    DepthModel(**BASE, absorption_length_mm=0.1).save(tmp_path / "outside.json")
    p = write_plan(tmp_path / "plans", ["models/a.json"])
    d, folder = load_plan(p)
    (m,) = plan_models(d, folder)
    assert m.absorption_length_mm == 0.0
    for bad, why in (("../outside.json", "outside"), (str(tmp_path / "outside.json"), "absolute")):
        p = write_plan(tmp_path / "plans", [bad])
        d, folder = load_plan(p)
        with pytest.raises(ValueError, match=rf"models\[0\]\.file.*{why}"):
            plan_models(d, folder)
        # the user may name the file explicitly
        (m,) = plan_models(d, folder, models={0: tmp_path / "outside.json"})
        assert m.absorption_length_mm == 0.1
    with pytest.raises(ValueError, match="override index"):
        plan_models(d, folder, models={3: tmp_path / "outside.json"})
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="format"):
        load_plan(p)


@pytest.mark.skipif(not hasattr(cavityplan, "predict_shots"), reason="needs cavityplan.predict_shots (interface 5)")
def test_cli_writes_the_prediction_and_refuses_to_overwrite(tmp_path, capsys):
    DepthModel(**BASE).save(tmp_path / "a.json")
    g = np.linspace(-1.5, 1.5, 61)
    HeightMap(g, g, np.zeros((61, 61))).save(tmp_path / "s.npz")
    p = write_plan(tmp_path, ["a.json"], shots=[(0.0, 0.0, 0.0), (0.3, 0.0, 0.0)])
    out = tmp_path / "pred.npz"
    assert main(["predict-plan", str(p), "--surface", str(tmp_path / "s.npz"), "--out", str(out)]) == 0
    pred = HeightMap.load(out)
    want = cavityplan.predict_shots(HeightMap.load(tmp_path / "s.npz"), json.loads(p.read_text()), [DepthModel.load(tmp_path / "a.json")])
    np.testing.assert_array_equal(pred.z, want.z)
    assert np.nanmin(pred.z) < -0.3
    assert main(["predict-plan", str(p), "--surface", str(tmp_path / "s.npz"), "--out", str(out)]) == 2
    assert "overwrite" in capsys.readouterr().err
    assert main(["predict-plan", str(p), "--surface", str(tmp_path / "s.npz"), "--out", str(tmp_path / "s.npz"), "--overwrite"]) == 2
    assert main(["predict-plan", str(p), "--surface", str(tmp_path / "s.npz"), "--out", str(out), "--overwrite"]) == 0
