"""Resection cases (files of the spec, figures, refusals) and the fire / score commands."""

import json

import numpy as np
import pytest

from cavityplan import HeightMap, cli, resection_metrics
from cavityplan.simulate.resection_cases import CASE_KINDS, resection_case, simulate_resection


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    out = tmp_path_factory.mktemp("cases") / "set"
    assert cli.main(["simulate-resection", str(out), "--seed", "3", "--quick", "--no-progress"]) == 0
    return out


def test_case_set_has_the_spec_files(cases):
    manifest = json.loads((cases / "cases.json").read_text())
    assert [c["kind"] for c in manifest["cases"]] == list(CASE_KINDS)
    for c in manifest["cases"]:
        d = cases / c["path"]
        info = json.loads((d / "case.json").read_text())
        assert info["tissue"] in ("agar-0.5%", "agar-1.5%", "agar-2.5%")
        assert info["settings"] and all(s.startswith(info["tissue"].rstrip("%")) for s in info["settings"])
        pre, tgt = HeightMap.load(d / "surface.npz"), HeightMap.load(d / "target.npz")
        assert pre.same_grid(tgt) and np.all(np.isfinite(pre.z)) and np.all(tgt.z <= pre.z + 1e-12)
        # Several overlapping shots: deeper or wider than one simulator crater (<= 0.9 mm, <= 2 mm).
        depth = pre.z - tgt.z
        assert depth.max() > 0.3
        assert (depth > 0.01).sum() * pre.cell_area > 1.5 or depth.max() > 1.2
        assert info["target_mm3"] == pytest.approx(depth.sum() * pre.cell_area, rel=1e-4)
        # A case scores itself: post = target is a perfect resection.
        m = resection_metrics(pre, tgt, tgt)
        assert m.dice == pytest.approx(1.0) and m.undercut_mm3 == pytest.approx(0.0, abs=1e-12)
        assert (d / "figure.png").stat().st_size < 300_000
        assert ((d / "floor.npz").exists()) == (c["kind"] in ("protected", "vessel"))


def test_floors_protect_beside_and_bind_under(cases):
    for kind, binds in (("protected", False), ("vessel", True)):
        d = next(p for p in cases.iterdir() if p.name.endswith(kind))
        pre, tgt, fl = (HeightMap.load(d / f) for f in ("surface.npz", "target.npz", "floor.npz"))
        has = np.isfinite(fl.z)
        assert has.any() and not has.all()
        below = np.maximum(fl.z - tgt.z, 0.0)[has].sum() * pre.cell_area
        assert (below > 0.01) == binds, (kind, below)


def test_cases_are_seeded():
    a = resection_case("vessel", seed=1, quick=True)
    b = resection_case("vessel", seed=1, quick=True)
    c = resection_case("vessel", seed=2, quick=True)
    assert np.array_equal(a["target"].z, b["target"].z) and a["case"] == b["case"]
    assert not np.array_equal(a["target"].z, c["target"].z)
    full = resection_case("pocket", seed=1)
    assert full["surface"].shape == (301, 301) and full["surface"].dx == pytest.approx(0.02)


def test_simulate_resection_refuses_to_overwrite(cases, tmp_path, capsys):
    assert cli.main(["simulate-resection", str(cases), "--seed", "3", "--quick"]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        simulate_resection(other, seed=0, quick=True, overwrite=True, kinds=["bowl"], progress=False)
    assert (other / "notes.txt").read_text() == "keep"
    again = tmp_path / "again"
    simulate_resection(again, seed=0, quick=True, kinds=["bowl"], progress=False)
    simulate_resection(again, seed=1, quick=True, overwrite=True, kinds=["skim"], progress=False)
    assert sorted(p.name for p in again.iterdir()) == ["01-skim", "cases.json"]
    with pytest.raises(ValueError, match="kinds"):
        simulate_resection(tmp_path / "k", kinds=["donut"], progress=False)


def _plan(tmp_path, shots, models=None):
    p = tmp_path / "plan.json"
    plan = {
        "format": "cavityplan-resection-plan",
        "version": 1,
        "models": models or [{"name": "agar-1.5-high", "file": "models/agar-1.5-high-H1.json"}],
        "shots": shots,
    }
    p.write_text(json.dumps(plan))
    return p


def test_fire_and_score_commands(cases, tmp_path, capsys):
    d = next(p for p in cases.iterdir() if p.name.endswith("pocket"))
    pre = HeightMap.load(d / "surface.npz")
    c = [0.0, 0.0, float(pre.sample(0.0, 0.0))]
    plan = _plan(tmp_path, [{"center_mm": c, "incident_vector": [0, 0, -1], "model": 0}, {"center_mm": [0.6, 0, c[2]], "incident_vector": [0, 0.2, -0.9798], "model": 0}])
    post = tmp_path / "post.npz"
    args = ["fire", str(plan), "--surface", str(d / "surface.npz"), "--tissue", "agar-1.5%", "--seed", "4", "--out", str(post), "--no-progress"]
    assert cli.main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["shots"] == 2 and summary["cut"] == 2 and summary["settings"] == ["agar-1.5-high"]
    assert cli.main(args) == 2 and "not overwriting" in capsys.readouterr().err
    assert cli.main(args + ["--overwrite", "--setting", "0=agar-1.5-low", "--scan", str(tmp_path / "scan")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["settings"] == ["agar-1.5-low"] and (tmp_path / "scan" / "scan.json").exists()
    assert cli.main(["score", str(d / "surface.npz"), str(post), str(d / "target.npz")]) == 0
    m = json.loads(capsys.readouterr().out)
    ref = resection_metrics(d / "surface.npz", post, d / "target.npz").to_dict()
    assert m == pytest.approx(ref) and set(m) == {"dice", "jaccard", "removed_mm3", "target_mm3", "overcut_mm3", "undercut_mm3"}
    assert 0 < m["dice"] < 1 and m["removed_mm3"] > 0.2
    v = next(p for p in cases.iterdir() if p.name.endswith("vessel"))
    assert cli.main(["score", str(v / "surface.npz"), str(v / "target.npz"), str(v / "target.npz"), "--floor", str(v / "floor.npz")]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["dice"] == pytest.approx(1.0) and m["floor_violation_mm3"] > 0.01 and m["min_floor_clearance_mm"] < 0


def test_fire_errors_name_the_input(cases, tmp_path, capsys):
    d = next(p for p in cases.iterdir() if p.name.endswith("bowl"))
    s = str(d / "surface.npz")
    base = ["--surface", s, "--tissue", "agar-1.5", "--seed", "0", "--no-progress"]
    empty = _plan(tmp_path, [])
    assert cli.main(["fire", str(empty), *base, "--out", str(tmp_path / "a.npz")]) == 2
    assert "the plan is empty" in capsys.readouterr().err
    unknown = _plan(tmp_path, [{"center_mm": [0, 0, 0], "incident_vector": [0, 0, -1], "model": 0}], models=[{"name": "mine", "file": "fit.json"}])
    assert cli.main(["fire", str(unknown), *base, "--out", str(tmp_path / "a.npz")]) == 2
    err = capsys.readouterr().err
    assert "models[0] (name 'mine'" in err and "--setting 0=NAME" in err
    assert cli.main(["fire", str(unknown), *base, "--out", str(tmp_path / "a.npz"), "--setting", "0=agar-7"]) == 2
    assert "unknown laser setting 'agar-7'" in capsys.readouterr().err
    bad = _plan(tmp_path, [{"center_mm": [0, 0, 0], "incident_vector": [0, 0, 1], "model": 0}])
    assert cli.main(["fire", str(bad), *base, "--out", str(tmp_path / "a.npz")]) == 2
    assert "shots[0]: incident_vector: must point into the tissue" in capsys.readouterr().err
    assert cli.main(["fire", str(bad), *base, "--out", s]) == 2
    assert "is the input --surface" in capsys.readouterr().err
    assert cli.main(["fire", str(bad), *base[:3], "agar-4", *base[4:], "--out", str(tmp_path / "a.npz")]) == 2
    assert "--tissue: unknown tissue 'agar-4'" in capsys.readouterr().err
    # NaN surface and mismatched grids.
    pre = HeightMap.load(s)
    z = pre.z.copy()
    z[2, 3] = np.nan
    nan = pre.with_z(z).save(tmp_path / "nan.npz")
    ok = _plan(tmp_path, [{"center_mm": [0, 0, 0], "incident_vector": [0, 0, -1], "model": 0}])
    assert cli.main(["fire", str(ok), "--surface", str(nan), "--tissue", "agar-1.5", "--seed", "0", "--out", str(tmp_path / "b.npz")]) == 2
    assert "heights are NaN" in capsys.readouterr().err
    far = HeightMap(pre.x + 100.0, pre.y, pre.z).save(tmp_path / "far.npz")
    assert cli.main(["score", s, str(far), str(d / "target.npz")]) == 2
    assert "nothing to score" in capsys.readouterr().err


def test_fire_phantom_seed_keeps_the_phantom_over_rounds(cases, tmp_path, capsys):
    from cavityplan.simulate import Phantom, SimShot, fire_shots

    d = next(p for p in cases.iterdir() if p.name.endswith("skim"))
    pre = HeightMap.load(d / "surface.npz")
    c = [0.2, -0.1, float(pre.sample(0.2, -0.1))]
    plan = _plan(tmp_path, [{"center_mm": c, "incident_vector": [0, 0, -1], "model": 0}])
    post = tmp_path / "round.npz"
    args = ["fire", str(plan), "--surface", str(d / "surface.npz"), "--tissue", "agar-1.5", "--seed", "5", "--phantom-seed", "9", "--out", str(post), "--no-progress"]
    assert cli.main(args) == 0
    capsys.readouterr()
    x0, x1, y0, y1 = pre.extent
    phantom = Phantom("agar-1.5%", 9, (x0, x1, y0, y1), pre.dx)
    ref = fire_shots(pre, [SimShot(c, [0, 0, -1], "agar-1.5-high")], seed=5, phantom=phantom)
    assert np.array_equal(HeightMap.load(post).z, ref.post.z)
    other = fire_shots(pre, [SimShot(c, [0, 0, -1], "agar-1.5-high")], seed=5)  # phantom seeded by --seed
    assert not np.array_equal(other.post.z, ref.post.z)
