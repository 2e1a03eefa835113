"""The CLI for a lab's own data: tuples, fit, predict, plan, import-scan, study (docs/cli.md).

Inputs are analytic: reconstruction files of cavities cut by a known depth model on a plane (the
forward kinematics of ``tests/reference.py``), so each step has a closed-form answer. The README's
own-data quickstart (simulated scans end to end) is run verbatim by ``test_readme_quickstart.py``.
"""

import json
from pathlib import Path

import numpy as np
import pytest
from reference import depth_ref, fk_ref

from cavityplan import DepthModel, HeightMap
from cavityplan.cli import main
from cavityplan.dataset import CavityDataset

# d = f(s): 0.49 mm on the axis, ~0 at s = 1 mm (as tests/dataset/test_dataset.py).
PARAMS = dict(w1=[3.0], b1=[1.0], w2=[-1.0], b2=0.0, s_range=[0.0, 1.0], d_range=[0.0, 0.5])
MODEL = DepthModel(**PARAMS)
STEP = 0.04
HALF = 1.6


def _grid():
    n = int(round(HALF / STEP))
    g = STEP * np.arange(-n, n + 1)
    xx, yy = np.meshgrid(g, g)
    return g, xx, yy


def _beam(theta_deg, phi_deg=90.0):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), -np.cos(t)])


def _write_reconstruction(folder: Path, center, v, *, with_vector=True):
    """A reconstruction.npz of the cavity MODEL cuts at (center, v) into the plane z = 0."""
    g, xx, yy = _grid()
    pre = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    q, d, _ = fk_ref(PARAMS, pre, center, v)
    cav = d > 0.01
    folder.mkdir(parents=True)
    np.savez_compressed(
        folder / "reconstruction.npz", x=g, y=g, height_map=q[:, 2].reshape(xx.shape), points=q, cavity_points=q[cav],
        surround_points=q[~cav], incident_vector=v if with_vector else np.full(3, np.nan),
    )  # fmt: skip
    return folder


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    recs = [_write_reconstruction(root / f"rec-{i}", c, _beam(t)) for i, (c, t) in enumerate([((0, 0, 0), 0), ((0.1, -0.05, 0), 15), ((-0.1, 0.08, 0), 25)], start=1)]
    g, xx, yy = _grid()
    HeightMap(g, g, np.zeros_like(xx)).save(root / "flat.npz")
    MODEL.save(root / "true-model.json")
    return root, recs


def test_tuples_from_reconstructions_follow_the_depth_model(work, tmp_path, capsys):
    root, recs = work
    out = tmp_path / "tuples.csv"
    assert main(["tuples", *map(str, recs), "--setting", "lab-a", "--out", str(out)]) == 0
    ds = CavityDataset.load_csv(out)
    assert ds.models == ["lab-a"] and ds.indices("lab-a") == [1, 2, 3] and len(ds) == 3 * 660
    # Exact cavities: d(s) is the model's own, up to the top-15 % centre estimate (on this 0.04 mm
    # grid it is off the axis by up to ~8 um, and |f'| <= 0.9, so a tuple's d by at most ~8 um).
    err = ds.d - depth_ref(PARAMS, ds.s)
    assert np.max(np.abs(err)) < 0.01 and np.sqrt(np.mean(err**2)) < 0.002, (np.max(np.abs(err)), np.sqrt(np.mean(err**2)))
    assert "wrote 1980 tuples of 3 cavities" in capsys.readouterr().out
    # Beside the CSV: each cavity's estimated centre, beam and local plane (the slope fit's incidences).
    side = json.loads((tmp_path / "tuples.cavities.json").read_text())
    assert side["format"] == "cavityplan-tuple-cavities" and [c["index"] for c in side["cavities"]] == [1, 2, 3]
    np.testing.assert_allclose(side["cavities"][2]["incident_vector"], _beam(25), atol=1e-12)
    np.testing.assert_allclose(side["cavities"][2]["center_mm"], [-0.1, 0.08, 0.0], atol=0.01)
    # Numbering and sampling options: --first-index, --samples; same seed, same bytes.
    out2 = tmp_path / "t2.csv"
    assert main(["tuples", str(recs[0]), "--first-index", "7", "--samples", "100", "--out", str(out2)]) == 0
    assert CavityDataset.load_csv(out2).indices("lab") == [7] and len(CavityDataset.load_csv(out2)) == 100
    assert main(["tuples", str(recs[0]), "--first-index", "7", "--samples", "100", "--out", str(out2), "--overwrite"]) == 0
    b = out2.read_bytes()
    assert main(["tuples", str(recs[0]), "--first-index", "7", "--samples", "100", "--out", str(out2), "--overwrite"]) == 0
    assert out2.read_bytes() == b


def test_tuples_errors_name_the_file(work, tmp_path, capsys):
    root, recs = work
    out = tmp_path / "t.csv"
    nov = _write_reconstruction(tmp_path / "no-vector", (0, 0, 0), _beam(0), with_vector=False)
    assert main(["tuples", str(nov), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no-vector/reconstruction.npz" in err and "--incident-vector" in err
    assert main(["tuples", str(nov), "--incident-vector", "0", "0", "-1", "--out", str(out)]) == 0  # given, it works
    assert main(["tuples", str(recs[0]), "--out", str(out)]) == 2  # exists
    assert "exists" in capsys.readouterr().err
    assert main(["tuples", str(recs[0]), "--out", str(recs[0] / "t.csv")]) == 2  # inside an input
    assert "inside the input" in capsys.readouterr().err
    assert main(["tuples", str(tmp_path / "missing"), "--out", str(tmp_path / "u.csv")]) == 2
    assert "missing: no reconstruction here" in capsys.readouterr().err
    assert main(["tuples", str(recs[0]), "--out", str(tmp_path / "t.txt")]) == 2
    assert ".csv" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["tuples", str(recs[0]), "--out", str(tmp_path / "v.csv"), "--roi-radius", "nan"])


@pytest.fixture(scope="module")
def tuples_csv(work, tmp_path_factory):
    root, recs = work
    out = tmp_path_factory.mktemp("t") / "tuples.csv"
    assert main(["tuples", *map(str, recs), "--setting", "lab-a", "--out", str(out)]) == 0
    return out


def test_fit_recovers_the_depth_model(tuples_csv, tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["fit", str(tuples_csv), "--out", str(out)]) == 0
    m = DepthModel.load(out)
    s = np.linspace(0, 1.2, 50)
    assert np.max(np.abs(m(s) - depth_ref(PARAMS, s))) < 0.01  # mm
    info = m.fit_info_
    assert info["hidden"] == 1 and info["data"] == {"source": str(tuples_csv), "setting": "lab-a", "cavities": [1, 2, 3], "tuples": 1980}
    assert info["n_val"] == round(0.2 * 1980)
    assert "RMSE" in capsys.readouterr().out


def test_fit_slope_term_from_the_cavities_incidences(tuples_csv, tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["fit", str(tuples_csv), "--slope", "--out", str(out)]) == 0
    slope = DepthModel.load(out).fit_info_["slope"]
    assert slope["n_cavities"] == 3
    # The cavities were cut by the flat model (no slope): the estimate is ~0 within its standard error.
    assert abs(slope["raw_mm"]) <= 3 * slope["se_mm"] + 1e-3, slope
    assert "absorption length" in capsys.readouterr().out
    bare = tmp_path / "bare.csv"
    bare.write_bytes(tuples_csv.read_bytes())  # the CSV without its .cavities.json
    assert main(["fit", str(bare), "--slope", "--out", str(tmp_path / "m2.json")]) == 2
    assert "bare.cavities.json" in capsys.readouterr().err


def test_fit_options_hold(tuples_csv, tmp_path):
    out = tmp_path / "m.json"
    argv = ["fit", str(tuples_csv), "--out", str(out), "--hidden", "3", "--no-early-stopping", "--epochs", "5", "--restarts", "2", "--cavities", "1,3"]
    assert main(argv) == 0
    info = DepthModel.load(out).fit_info_
    assert info["hidden"] == 3 and info["n_val"] == 0 and info["epochs"] <= 5  # the epoch limit holds
    assert info["data"]["cavities"] == [1, 3] and len(info["restarts"]) == 2
    assert main(argv + ["--overwrite", "--val-fraction", "0.3"]) == 0  # --no-early-stopping wins over the fraction
    assert DepthModel.load(out).fit_info_["n_val"] == 0


def test_fit_errors(tuples_csv, tmp_path, capsys):
    assert main(["fit", str(tmp_path / "none.csv"), "--out", str(tmp_path / "m.json")]) == 2
    assert "none.csv" in capsys.readouterr().err
    two = tmp_path / "two.csv"
    ds = CavityDataset.load_csv(tuples_csv)
    CavityDataset(np.where(ds.index == 1, "other", ds.model), ds.index, ds.s, ds.d).save_csv(two)
    assert main(["fit", str(two), "--out", str(tmp_path / "m.json")]) == 2
    assert "--setting" in capsys.readouterr().err
    assert main(["fit", str(two), "--setting", "nope", "--out", str(tmp_path / "m.json")]) == 2
    assert "'nope' not in the dataset" in capsys.readouterr().err
    assert main(["fit", str(tuples_csv), "--out", str(tuples_csv)]) == 2  # the input itself
    for bad in (["--hidden", "0"], ["--epochs", "-1"], ["--val-fraction", "0.6"], ["--val-fraction", "nan"]):
        with pytest.raises(SystemExit):
            main(["fit", str(tuples_csv), "--out", str(tmp_path / "m.json"), *bad])


def test_predict_matches_the_reference_forward_kinematics(work, tmp_path):
    root, _ = work
    c, v = [0.05, -0.1, 0.0], _beam(20, 30)
    out = tmp_path / "pred.npz"
    argv = ["predict", str(root / "true-model.json"), "--surface", str(root / "flat.npz"), "--center", *map(str, c), "--direction", *map(str, v)]
    assert main(argv + ["--out", str(out)]) == 0
    g, xx, yy = _grid()
    pre = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    q, d, s = fk_ref(PARAMS, pre, c, v)
    with np.load(out) as f:
        assert str(f["format"]) == "cavityplan-predicted-cavity"
        np.testing.assert_allclose(f["pre_points"], pre, atol=0)
        np.testing.assert_allclose(f["points"], q, atol=1e-12)
        np.testing.assert_allclose(f["depth"], d, atol=1e-12)
        np.testing.assert_allclose(f["s"], s, atol=1e-12)
        assert str(f["depth_law"]) == "f(s)"
    from cavityplan.oct import read_ply

    ply = tmp_path / "pred.ply"
    assert main(argv + ["--out", str(ply)]) == 0
    np.testing.assert_allclose(read_ply(ply), q, atol=1e-12)


def test_predict_says_when_the_models_slope_term_is_not_applied(work, tmp_path, capsys):
    root, _ = work
    sloped = tmp_path / "sloped.json"
    DepthModel(**PARAMS, absorption_length_mm=0.05).save(sloped)
    out = tmp_path / "p.npz"
    assert main(["predict", str(sloped), "--surface", str(root / "flat.npz"), "--center", "0", "0", "0", "--direction", "0", "0", "-1", "--out", str(out)]) == 0
    assert "slope term (absorption length 0.0500 mm)" in capsys.readouterr().out
    with np.load(out) as f:  # the depths are f(s), as the note says
        np.testing.assert_allclose(f["depth"], depth_ref(PARAMS, f["s"]), atol=1e-12)


def test_predict_on_a_reconstructions_fitted_pre_surface(work, tmp_path):
    root, recs = work
    # A reconstruction.npz's pre_surface fields: the plane z = 0.1 fitted around the crater.
    rec = tmp_path / "rec"
    rec.mkdir()
    with np.load(recs[0] / "reconstruction.npz") as f:
        np.savez(rec / "reconstruction.npz", **{k: f[k] for k in f.files}, pre_surface_coef=np.array([0.1, 0.0, 0.0]), pre_surface_origin=np.array([0.0, 0.0]))
    out = tmp_path / "p.npz"
    assert main(["predict", str(root / "true-model.json"), "--surface", str(rec), "--pre-surface", "--center", "0", "0", "0", "--direction", "0", "0", "-1", "--out", str(out)]) == 0
    with np.load(out) as f:
        np.testing.assert_allclose(f["pre_points"][:, 2], 0.1, atol=1e-15)
        assert str(f["surface_kind"]) == "fitted_pre_surface"


def test_predict_errors(work, tmp_path, capsys):
    root, _ = work
    m, flat = str(root / "true-model.json"), str(root / "flat.npz")
    assert main(["predict", m, "--surface", flat, "--out", str(tmp_path / "p.npz")]) == 2
    assert "--center and --direction" in capsys.readouterr().err
    assert main(["predict", m, "--surface", flat, "--center", "0", "0", "0", "--direction", "0", "0", "0", "--out", str(tmp_path / "p.npz")]) == 2
    assert "--direction" in capsys.readouterr().err
    assert main(["predict", m, "--surface", flat, "--center", "0", "0", "0", "--direction", "0", "0", "-1", "--out", str(tmp_path / "p.png")]) == 2
    assert ".npz or .ply" in capsys.readouterr().err
    assert main(["predict", m, "--surface", flat, "--pre-surface", "--center", "0", "0", "0", "--direction", "0", "0", "-1", "--out", str(tmp_path / "p.npz")]) == 2
    assert "pre_surface_coef" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "cavityplan-shot", "center_mm": [0, 0], "incident_vector": [0, 0, -1]}')
    assert main(["predict", m, "--surface", flat, "--shot", str(bad), "--out", str(tmp_path / "p.npz")]) == 2
    assert "center_mm" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["predict", m, "--surface", flat, "--center", "0", "nan", "0", "--direction", "0", "0", "-1", "--out", str(tmp_path / "p.npz")])


def test_plan_recovers_the_configuration_and_round_trips_through_predict(work, tmp_path):
    root, _ = work
    m, flat = str(root / "true-model.json"), str(root / "flat.npz")
    c, v = np.array([0.12, -0.07, 0.0]), _beam(18, 60)
    target = tmp_path / "target.npz"
    assert main(["predict", m, "--surface", flat, "--center", *map(str, c), "--direction", *map(str, v), "--out", str(target)]) == 0
    shot = tmp_path / "shot.json"
    assert main(["plan", m, "--surface", flat, "--target", str(target), "--out", str(shot)]) == 0
    rec = json.loads(shot.read_text())
    assert rec["format"] == "cavityplan-shot" and rec["success"] and rec["status"] == "converged"
    pc, vc = np.array(rec["center_mm"]), np.array(rec["incident_vector"])
    np.testing.assert_allclose(vc, v, atol=1e-6)
    # The centre is found up to its position along the beam axis (q does not depend on it).
    off = pc - c
    assert np.linalg.norm(off - (off @ v) * v) < 1e-6
    # predict --shot with the planned configuration reproduces the target.
    again = tmp_path / "again.npz"
    assert main(["predict", m, "--surface", flat, "--shot", str(shot), "--out", str(again)]) == 0
    with np.load(again) as a, np.load(target) as t:
        np.testing.assert_allclose(a["points"], t["points"], atol=1e-6)


def test_plan_reports_an_unconverged_run_honestly(work, tmp_path):
    root, _ = work
    m, flat = str(root / "true-model.json"), str(root / "flat.npz")
    g, xx, yy = _grid()
    pre = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    target = tmp_path / "target.npz"
    np.savez(target, pre_points=pre, points=pre - [0.0, 0.0, 2.0])  # 2 mm deep everywhere: no shot cuts that
    shot = tmp_path / "shot.json"
    rc = main(["plan", m, "--surface", flat, "--target", str(target), "--out", str(shot), "--max-iter", "3"])
    rec = json.loads(shot.read_text())
    assert rc == 1 and rec["success"] is False and rec["status"] != "converged" and rec["settings"]["max_iter"] == 3


def test_plan_errors(work, tmp_path, capsys):
    root, recs = work
    m, flat = str(root / "true-model.json"), str(root / "flat.npz")
    assert main(["plan", m, "--surface", flat, "--target", str(root / "flat.npz"), "--out", str(tmp_path / "s.json")]) == 2
    assert "missing field 'points'" in capsys.readouterr().err
    other = tmp_path / "other.npz"
    np.savez(other, points=np.zeros((5, 3)))
    assert main(["plan", m, "--surface", flat, "--target", str(other), "--out", str(tmp_path / "s.json")]) == 2
    assert "one per surface point" in capsys.readouterr().err
    assert main(["plan", m, "--surface", flat, "--target", str(other), "--out", str(tmp_path / "s.npz")]) == 2
    assert ".json" in capsys.readouterr().err


# ------------------------------------------------------------------ import-scan


def _volume(seed=0):
    from cavityplan.simulate.synthetic import synthetic_stack

    return np.asarray(synthetic_stack(n_bscans=6, rows=60, cols=40, seed=seed, surface_row=20.0)["images"])


SPACINGS = ["--lateral-spacing-mm", "0.01", "--axial-spacing-mm", "0.005", "--bscan-spacing-mm", "0.04"]


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_import_npy_with_axes_keeps_every_pixel(tmp_path, dtype):
    from cavityplan.oct import read_scan

    vol = np.clip(_volume(), 0, np.iinfo(dtype).max).astype(dtype)
    src = tmp_path / "vol.npy"
    np.save(src, np.transpose(vol, (1, 2, 0)))  # stored as (rows, cols, bscans)
    out = tmp_path / "scan"
    assert main(["import-scan", str(src), "--out", str(out), *SPACINGS, "--axes", "row,col,bscan", "--incident-vector", "0", "0.26", "-0.97", "--label", "tissue=agar", "--label", "energy_J=56"]) == 0
    scan = read_scan(out)
    assert scan.meta.full_scale == np.iinfo(dtype).max  # 8 bit stays 8 bit, 16 bit 16 bit
    np.testing.assert_array_equal(scan.images, vol)
    meta = json.loads((out / "scan.json").read_text())
    assert meta["lateral_spacing_mm"] == 0.01 and meta["bscan_spacing_mm"] == 0.04
    assert meta["labels"]["tissue"] == "agar" and meta["labels"]["energy_J"] == 56
    np.testing.assert_allclose(np.linalg.norm(scan.meta.incident_vector), 1.0)


def test_import_tiff_stack_float_volume_and_flip(tmp_path):
    import tifffile

    from cavityplan.oct import read_scan

    vol = _volume().astype(np.float32) / 7.0 + 3.0
    src = tmp_path / "vol.tif"
    tifffile.imwrite(src, vol[:, ::-1, :], photometric="minisblack")
    out = tmp_path / "scan"
    assert main(["import-scan", str(src), "--out", str(out), *SPACINGS, "--flip-rows", "--stack"]) == 0
    scan = read_scan(out)
    lo, hi = float(vol.min()), float(vol.max())
    np.testing.assert_array_equal(scan.images, np.rint((vol.astype(np.float64) - lo) * (65535.0 / (hi - lo))).astype(np.uint16))
    assert "linear" in json.loads((out / "scan.json").read_text())["labels"]["import_intensity"]
    assert (out / "volume.tif").is_file()


def test_import_overwrite_and_errors(tmp_path, capsys):
    src = tmp_path / "vol.npy"
    np.save(src, _volume().astype(np.uint8))
    out = tmp_path / "scan"
    assert main(["import-scan", str(src), "--out", str(out), *SPACINGS]) == 0
    assert main(["import-scan", str(src), "--out", str(out), *SPACINGS]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["import-scan", str(src), "--out", str(out), *SPACINGS, "--overwrite", "--stack"]) == 0
    assert not (out / "bscans").exists() and (out / "volume.tif").is_file()  # the earlier import's images went
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main(["import-scan", str(src), "--out", str(mine), *SPACINGS, "--overwrite"]) == 2
    assert "not a scan written by" in capsys.readouterr().err and (mine / "notes.txt").read_text() == "keep"
    rgb = tmp_path / "rgb.npy"
    np.save(rgb, np.zeros((4, 10, 8, 3), np.uint8))
    assert main(["import-scan", str(rgb), "--out", str(tmp_path / "s2"), *SPACINGS]) == 2
    assert "rgb.npy" in (err := capsys.readouterr().err) and "one channel" in err
    nan = tmp_path / "nan.npy"
    np.save(nan, np.full((2, 10, 8), np.nan))
    assert main(["import-scan", str(nan), "--out", str(tmp_path / "s3"), *SPACINGS]) == 2
    assert "non-finite" in capsys.readouterr().err
    assert main(["import-scan", str(src), "--out", str(tmp_path / "s4"), *SPACINGS, "--axes", "row,row,col"]) == 2
    assert "axes" in capsys.readouterr().err
    assert main(["import-scan", str(tmp_path / "x.oct"), "--out", str(tmp_path / "s5"), *SPACINGS]) == 2
    assert main(["import-scan", str(src), "--out", str(tmp_path / "s6"), *SPACINGS, "--incident-vector", "0", "0", "1"]) == 2
    assert "incident_vector" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["import-scan", str(src), "--out", str(tmp_path / "s7"), "--lateral-spacing-mm", "0", "--axial-spacing-mm", "1", "--bscan-spacing-mm", "1"])
    assert not any((tmp_path / f"s{i}").exists() for i in range(2, 8))  # nothing written on an error


def test_import_a_zeiss_img_through_oct_converter(tmp_path):
    """A vendor file through the optional reader (skips without it): a Zeiss .img is raw uint8 B-scans
    (rows x cols, Fortran order, one after another), which this test writes itself."""
    pytest.importorskip("oct_converter")
    from cavityplan.oct import read_scan

    vol = _volume().astype(np.uint8)  # (n, rows, cols)
    src = tmp_path / "P123_Macular Cube 512x128_1-2-2020_10-11-12_OD_sn1_cube_z.img"
    src.write_bytes(np.transpose(vol, (1, 2, 0)).tobytes(order="F"))
    out = tmp_path / "scan"
    assert main(["import-scan", str(src), "--out", str(out), *SPACINGS, "--img-shape", "60", "40"]) == 0
    np.testing.assert_array_equal(read_scan(out).images, vol)


def test_import_a_vendor_file_without_the_reader_says_how_to_get_it(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "oct_converter", None)  # as if not installed
    monkeypatch.setitem(sys.modules, "oct_converter.readers", None)
    src = tmp_path / "v.fds"
    src.write_bytes(b"\0" * 16)
    assert main(["import-scan", str(src), "--out", str(tmp_path / "s"), *SPACINGS]) == 2
    assert 'pip install "cavityplan[vendor]"' in capsys.readouterr().err


# ------------------------------------------------------------------ study


def test_study_lists_and_runs_by_name(capsys):
    assert main(["study"]) == 0
    out = capsys.readouterr().out
    for name in ("families", "oct-real", "oct-robustness", "resection", "slope", "table2"):
        assert name in out
    assert main(["study", "nope"]) == 2
    assert "unknown study 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["study", "table2", "--help"])
    assert e.value.code == 0 and "cavityplan study table2" in capsys.readouterr().out


def test_demo_predicts_the_built_in_cavity(capsys):
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    model = DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
    # the demo's patch and beam: the deepest point of a 61 x 61 grid over [-1.5, 1.5] mm under a 20 deg beam
    g = np.linspace(-1.5, 1.5, 61)
    xx, yy = np.meshgrid(g, g)
    pre = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    v = np.array([0.0, np.sin(np.radians(20.0)), -np.cos(np.radians(20.0))])
    _, d, _ = fk_ref(model.params(), pre, [0.0, 0.0, 0.0], v)
    assert f"points: 3721, max depth {d.max():.4f} mm, jacobian (3721, 3, 6)" in out


def test_every_subcommand_has_a_worked_example():
    """docs/cli.md's table lists every subcommand, and each page it names shows the command run."""
    import argparse
    import re

    from cavityplan.cli import build_parser

    docs = Path(__file__).resolve().parents[1] / "docs"
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    rows = dict(re.findall(r"^\| `([a-z0-9-]+)` \| [^|]+ \| (.+) \|$", (docs / "cli.md").read_text(), re.M))
    assert set(rows) == set(sub.choices), set(rows) ^ set(sub.choices)
    for name, where in rows.items():
        pages = {"cli.md" if target.startswith("#") else target.split("#")[0] for target in re.findall(r"\]\(([^)]+)\)", where)}
        assert pages, name
        for page in pages:
            text = (docs / page).read_text()
            assert re.search(rf"cavityplan {re.escape(name)}(?![a-z-])", text), f"{page} shows no `cavityplan {name}` run"
