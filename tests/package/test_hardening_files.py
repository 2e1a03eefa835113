"""Issue 13, classes 2, 6, 7 and 9: names from files, CLI options, destructive file handling, truth.json interop.

One test per class checks the shared mechanism (cavityplan._files, cli.number) and then
every place that uses it, not only the example of the issue.
"""

import json
from dataclasses import replace

import numpy as np
import pytest

import cavityplan
from cavityplan import _files
from cavityplan.cli import build_parser, main
from cavityplan.oct import ScanFormatError, read_dataset, read_scan, reconstruct

HOSTILE_NAMES = ["..", ".", "", "  ", "../x", "a/b", "a\\b", "/etc/passwd", "x\x00y", " lead", "tab\t", 3, None]


# ----------------------------------------------------------------------------- class 2: names from files


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_safe_name_refuses_anything_but_one_component(name):
    with pytest.raises(_files.UnsafeNameError, match="model"):
        _files.safe_name(name, field="model", source="dataset.json")


@pytest.mark.parametrize("rel", ["../x.png", "bscans/../../x.png", "/abs.png", "a\\..\\b.png", "", "C:x.png", "./.."])
def test_safe_relpath_stays_inside(tmp_path, rel):
    with pytest.raises(_files.UnsafeNameError):
        _files.safe_relpath(tmp_path, rel, field="images[0]")
    assert _files.safe_relpath(tmp_path, "bscans/./0001.png") == tmp_path / "bscans" / "0001.png"


def _copy_scan(src, dst, **changes):
    import shutil

    shutil.copytree(src, dst)
    meta = json.loads((dst / "scan.json").read_text())
    meta.update(changes)
    (dst / "scan.json").write_text(json.dumps(meta))
    return dst


def test_scan_json_image_names_cannot_leave_the_folder(scan, tmp_path):
    outside = tmp_path / "secret.png"
    outside.write_bytes((scan / "bscans" / "0000.png").read_bytes())
    bad = _copy_scan(scan, tmp_path / "s", images=["../secret.png"])
    with pytest.raises(ScanFormatError, match=r"images\[0\].*inside"):
        read_scan(bad)
    import tifffile

    tifffile.imwrite(tmp_path / "v.tif", np.zeros((2, 8, 8), np.uint8))
    meta = json.loads((bad / "scan.json").read_text())
    del meta["images"]
    meta["stack"] = "../v.tif"
    (bad / "scan.json").write_text(json.dumps(meta))
    with pytest.raises(ScanFormatError, match="stack.*inside"):
        read_scan(bad)


def _dataset(tmp_path, scan, **entry):
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(scan, root / "m" / "cavity-1")
    c = {"path": "m/cavity-1", "model": "m", "tissue": "agar", "energy_J": 1.0, "index": 1} | entry
    (root / "dataset.json").write_text(json.dumps({"format": "cavity-dataset", "version": 1, "cavities": [c]}))
    return root


def test_dataset_paths_and_model_names_are_checked(scan, tmp_path):
    assert read_dataset(_dataset(tmp_path / "ok", scan)).models == ["m"]
    with pytest.raises(ScanFormatError, match=r"cavities\[0\]\.model"):
        read_dataset(_dataset(tmp_path / "a", scan, model="../../x"))
    (tmp_path / "b").mkdir()
    import shutil

    shutil.copytree(scan, tmp_path / "b" / "elsewhere")
    with pytest.raises(ScanFormatError, match=r"cavities\[0\]\.path"):
        read_dataset(_dataset(tmp_path / "b", scan, path="../elsewhere"))


def test_reproduce_refuses_an_output_inside_its_input(scan, tmp_path):
    from cavityplan.experiments.reproduce import reproduce

    root = _dataset(tmp_path, scan)
    with pytest.raises(ValueError, match="--out.*inside the input"):
        reproduce(root / "out", root, quick=True, progress=False, table2=False)
    assert not (root / "out").exists()


def test_truth_json_file_names_cannot_leave_the_folder(tmp_path):
    from cavityplan.simulate import read_truth

    np.save(tmp_path / "evil.npy", np.zeros((3, 3)))
    d = tmp_path / "scan"
    d.mkdir()
    truth = {
        "laser": {"center_mm": [0, 0, 0], "incident_vector": [0, 0, -1]},
        "pre_surface": {"kind": "plane", "point_mm": [0, 0, 0], "normal": [0, 0, 1]},
        "depth_map": {"file": "../evil.npy", "x0_mm": 0, "y0_mm": 0, "step_mm": 0.1},
    }
    (d / "truth.json").write_text(json.dumps(truth))
    with pytest.raises(ValueError, match="depth_map.file.*inside"):
        read_truth(d)
    truth["depth_map"]["file"] = "d.npy"
    np.save(d / "d.npy", np.zeros((3, 3)))
    truth["pre_surface"] = {"kind": "height_map", "file": "/etc/passwd", "x0_mm": 0, "y0_mm": 0, "dx_mm": 1, "dy_mm": 1}
    (d / "truth.json").write_text(json.dumps(truth))
    with pytest.raises(ValueError, match="pre_surface.file"):
        read_truth(d)


def test_remove_written_refuses_a_tampered_record(tmp_path):
    (tmp_path / "keep.txt").write_text("x")
    root = tmp_path / "root"
    root.mkdir()
    with pytest.raises(_files.UnsafeNameError, match=r"files\[0\]"):
        _files.remove_written(root, ["../keep.txt"])
    assert (tmp_path / "keep.txt").exists()


# ----------------------------------------------------------------------------- class 7: destructive file handling


def test_reconstruct_refuses_output_inside_its_scan(scan, capsys):
    assert main(["reconstruct", str(scan), "-o", str(scan / "bscans"), "--no-progress"]) == 2
    assert "inside the input" in capsys.readouterr().err
    assert main(["reconstruct", str(scan / "scan.json"), "-o", str(scan), "--no-progress"]) == 2
    assert not (scan / "bscans" / "summary.json").exists() and not (scan / "summary.json").exists()
    rec = reconstruct(read_scan(scan))
    with pytest.raises(ValueError, match="inside the input"):
        rec.save(scan / "out")


def test_reconstruct_checks_every_output_before_writing_the_first(scan, tmp_path):
    rec = reconstruct(read_scan(scan))
    out = tmp_path / "o"
    (out / "preview.png").mkdir(parents=True)  # the last output is blocked
    with pytest.raises(FileExistsError, match="preview.png.*not a regular file"):
        rec.save(out, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["preview.png"], "nothing written before the check"
    (out / "preview.png").rmdir()
    paths = rec.save(out)
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in paths.values()), "no temporary left"
    with pytest.raises(FileExistsError, match="exists"):
        rec.save(out)
    rec.save(out, overwrite=True)


def test_model_save_uses_a_unique_temporary(tmp_path):
    m = cavityplan.DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    mine = tmp_path / "m.json.tmp"
    mine.write_text("the user's own file")
    m.save(tmp_path / "m.json")
    m.save(tmp_path / "m.json", overwrite=True)
    assert mine.read_text() == "the user's own file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.json.tmp"]
    with pytest.raises(FileExistsError):
        m.save(tmp_path / "m.json")
    (tmp_path / "d.json").mkdir()
    with pytest.raises(FileExistsError, match="not a regular file"):
        m.save(tmp_path / "d.json", overwrite=True)
    # the other writers share the mechanism
    (tmp_path / "t.csv.tmp").write_text("mine")
    cavityplan.CavityDataset.empty().save_csv(tmp_path / "t.csv")
    assert (tmp_path / "t.csv.tmp").read_text() == "mine"


def test_simulate_overwrite_removes_only_what_it_wrote(tmp_path):
    from cavityplan.simulate import QUICK_SETTINGS, simulate_dataset

    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4)
    out = tmp_path / "ds"
    simulate_dataset(out, models=["agar-2.5-mid"], settings=s, workers=1, progress=False)
    files = json.loads((out / "dataset.json").read_text())["generator"]["files"]
    written = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert set(written) <= set(files), "the manifest lists every file the run wrote"
    mine = [out / "agar-2.5-mid" / "notes.txt", out / "agar-2.5-mid" / "cavity-1" / "annotation.json", out / "agar-2.5-mid" / "cavity-2" / "bscans" / "extra.png"]
    for p in mine:
        p.write_text("user data")
    simulate_dataset(out, models=["agar-2.5-mid"], settings=s, workers=1, progress=False, overwrite=True, seed=1)
    assert all(p.read_text() == "user data" for p in mine)
    again = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert sorted(set(again) - {p.relative_to(out).as_posix() for p in mine}) == written


# ----------------------------------------------------------------------------- class 6: CLI options


BAD_OPTIONS = [
    ["reconstruct", "S", "-o", "O", "--threshold-mm", v] for v in ("nan", "inf", "-1", "0", "x")
] + [
    ["reconstruct", "S", "-o", "O", "--roi-circle", "0", "nan", "1"],
    ["reconstruct", "S", "-o", "O", "--roi-circle", "0", "0", "inf"],
    ["simulate", "O", "--seed", "-1"],
    ["simulate", "O", "--seed", "1.5"],
    ["simulate", "O", "--workers", "0"],
    ["simulate", "O", "--workers", "-3"],
    ["reproduce", "--seed", "-2"],
    ["reproduce", "--roi-radius", "nan"],
    ["reproduce", "--roi-radius", "-1"],
]


@pytest.mark.parametrize("argv", BAD_OPTIONS, ids=lambda a: " ".join(a))
def test_every_numeric_cli_option_is_validated(argv, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 2
    opt = next(a for a in argv if a.startswith("--"))
    assert opt in capsys.readouterr().err


def test_every_numeric_option_has_a_checked_type():
    """No subcommand (present or added later) takes a bare int/float: all go through cli.number."""
    import argparse

    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    for name, sp in sub.choices.items():
        for a in sp._actions:
            assert a.type not in (int, float), f"{name} {a.option_strings}: bare {a.type.__name__}; use cavityplan.cli.number"


def test_roi_values_checked_after_parsing(scan, tmp_path, capsys):
    assert main(["reconstruct", str(scan), "-o", str(tmp_path / "o"), "--roi-circle", "0", "0", "-1", "--no-progress"]) == 2
    assert "--roi-circle" in capsys.readouterr().err
    assert main(["reconstruct", str(scan), "-o", str(tmp_path / "o"), "--roi-polygon", "0,0;1,1", "--no-progress"]) == 2
    assert "--roi-polygon" in capsys.readouterr().err
    assert main(["reconstruct", str(scan), "-o", str(tmp_path / "o"), "--roi-polygon", "0,0;1,nan;1,0", "--no-progress"]) == 2
    with pytest.raises(ValueError, match="threshold_mm"):
        reconstruct(read_scan(scan), threshold_mm=float("nan"))
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- class 9: truth.json from another simulator


def test_truth_height_map_on_the_image_grid(scan, tmp_path):
    """The spec's height-map pre-surface: z on the image grid, no x0_mm; depth_map optional."""
    import shutil

    from cavityplan.simulate import read_truth

    d = tmp_path / "other"
    shutil.copytree(scan, d)
    meta = json.loads((d / "scan.json").read_text())
    nb = len(meta["images"])
    cols = read_scan(d).shape[2]
    ox, oy = meta["origin_mm"][:2]
    dx, dy = meta["lateral_spacing_mm"], meta["bscan_spacing_mm"]
    xx, yy = np.meshgrid(ox + dx * np.arange(cols), oy + dy * np.arange(nb))
    np.save(d / "pre.npy", 0.3 + 0.1 * xx - 0.2 * yy)
    truth = {
        "laser": {"center_mm": [0.1, 0.2, 0.3], "incident_vector": [0, 0, -1]},
        "pre_surface": {"kind": "height_map", "file": "pre.npy"},
    }
    (d / "truth.json").write_text(json.dumps(truth))
    tr = read_truth(d)
    xq, yq = ox + 3.5 * dx, oy + 2.25 * dy
    assert tr.pre_surface.z(np.array([xq]), np.array([yq]))[0] == pytest.approx(0.3 + 0.1 * xq - 0.2 * yq, abs=1e-12)
    assert tr.depth_map is None
    with pytest.raises(ValueError, match="no depth_map"):
        tr.depth_at([0.0], [0.0])
    np.save(d / "pre.npy", np.zeros((nb + 1, cols)))
    with pytest.raises(ValueError, match="one row per B-scan"):
        read_truth(d)


def test_simulate_resection_overwrite_removes_only_what_it_wrote(tmp_path):
    from cavityplan.simulate.resection_cases import simulate_resection

    out = tmp_path / "cases"
    simulate_resection(out, seed=0, quick=True, kinds=["bowl"], progress=False)
    files = json.loads((out / "cases.json").read_text())["generator"]["files"]
    written = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert written == sorted(files)
    case = next(p for p in out.iterdir() if p.is_dir())
    mine = [case / "my-notes.txt", out / "README.txt"]
    for p in mine:
        p.write_text("user data")
    simulate_resection(out, seed=1, quick=True, kinds=["bowl"], overwrite=True, progress=False)
    assert all(p.read_text() == "user data" for p in mine)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == sorted(written + [p.relative_to(out).as_posix() for p in mine])


def test_height_map_scan_overwrite_removes_only_what_it_wrote(tmp_path):
    from cavityplan import HeightMap
    from cavityplan.simulate import render_height_map_scan

    g = np.linspace(-0.5, 0.5, 26)
    hm = HeightMap(g, g, np.zeros((26, 26)))
    out = render_height_map_scan(hm, tmp_path / "s", tissue="agar-2.5", seed=0)
    mine = [out / "bscans" / "my-annotation.png", out / "notes.txt"]
    for p in mine:
        p.write_text("user data")
    render_height_map_scan(hm, out, tissue="agar-2.5", seed=1, overwrite=True)
    assert all(p.read_text() == "user data" for p in mine)
    assert read_scan(out).shape[0] == 26
