"""`cavityplan reproduce`: output-folder safety, and the quick run end to end (slow)."""

import json

import pytest

from cavityplan.cli import main
from cavityplan.experiments.reproduce import MARKER, reproduce


def test_reproduce_refuses_a_non_empty_folder(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"exists and is not empty; pass overwrite=True \(--overwrite\) to replace a previous reproduce run"):
        reproduce(out, quick=True, progress=False)
    assert main(["reproduce", "--out", str(out), "--quick", "--no-progress"]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    # --overwrite is not enough for a folder that no reproduce run wrote.
    with pytest.raises(FileExistsError, match="holds no reproduce.json of a previous run; refusing"):
        reproduce(out, quick=True, overwrite=True, progress=False)
    assert (out / "notes.txt").read_text() == "mine"


def test_reproduce_refuses_a_file_and_a_missing_dataset(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(FileExistsError, match="exists and is not a folder"):
        reproduce(f, progress=False)
    with pytest.raises(FileNotFoundError, match="no such dataset folder"):
        reproduce(tmp_path / "out", data=tmp_path / "nope", progress=False)
    assert not (tmp_path / "out").exists()


def test_overwrite_clears_only_a_previous_runs_outputs(tmp_path):
    from cavityplan.experiments.reproduce import _prepare

    out = tmp_path / "out"
    (out / "models").mkdir(parents=True)
    (out / "models" / "a-H1.json").write_text("{}")
    (out / "table1.md").write_text("old")
    (out / "dataset").mkdir()
    (out / "notes.txt").write_text("mine")
    (out / MARKER).write_text(json.dumps({"generator": "cavityplan reproduce", "simulated": True}))
    _prepare(out, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


@pytest.mark.slow
def test_quick_reproduce_end_to_end(tmp_path):
    out = tmp_path / "run"
    rec = reproduce(out, quick=True, progress=False)
    t1 = json.loads((out / "table1.json").read_text())
    assert len(t1["models"]) == 2
    for m in t1["models"]:
        assert [r["hidden"] for r in m["regression"]] == [1, 3, 6]
        assert all(0 < r["rmse_mm"] < 0.2 for r in m["regression"])
        for t in m["test_cavities"]:
            assert 0.5 < t["dice"] <= 1 and "truth" in t
        for h in (1, 3, 6):
            assert (out / "models" / f"{m['model']}-H{h}.json").exists()
        assert (out / "figures" / f"regression-{m['model']}.png").exists()
        # the slope term's l is pooled over the settings' training cavities (issue 15) and is
        # the one the model files carry
        for h in ("1", "3", "6"):
            sl = m["slope"][h]
            assert sl["method"] == "pooled" and sl["n_cavities"] == 3
            saved = json.loads((out / "models" / f"{m['model']}-H{h}.json").read_text())
            assert saved["absorption_length_mm"] == sl["absorption_length_mm"]
            assert saved["fit_info"]["slope"]["pooled"]["n_settings"] == 2
    t2 = json.loads((out / "table2.json").read_text())
    assert [r["model"] for r in t2["models"]] == [m["model"] for m in t1["models"]]
    assert all(r["cases"] == 225 for r in t2["models"])
    for name in ("table1.md", "table1.csv", "table2.md", "tuples.csv"):
        assert (out / name).stat().st_size > 0
    assert rec["table1_summary"]["models"] == 2
    # A second run into the same folder needs --overwrite, and then succeeds.
    with pytest.raises(FileExistsError):
        reproduce(out, quick=True, progress=False)
    again = reproduce(out, quick=True, overwrite=True, progress=False, table2=False, figures=False)
    assert again["table1_summary"] == rec["table1_summary"]


def test_cli_roi_radius_argument():
    import argparse

    from cavityplan.cli import _radius

    assert _radius("auto") == "auto" and _radius("1.25") == 1.25
    for bad in ("-1", "0", "inf", "nan", "wide"):
        with pytest.raises(argparse.ArgumentTypeError, match="radius"):
            _radius(bad)
