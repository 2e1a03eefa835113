"""reconstruct(): world frame, accuracy on synthetic scans with known truth, outputs, CLI."""

import json

import numpy as np
import pytest

from cavityplan.cli import main as cli_main
from cavityplan.oct import read_ply, read_scan, reconstruct, write_scan
from cavityplan.simulate.synthetic import synthetic_stack


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = synthetic_stack(seed=7)
    folder = write_scan(tmp_path_factory.mktemp("oct") / "scan", d["images"], incident_vector=(0.0, 0.259, -0.966), **d["meta"])
    return d, folder


def test_height_map_against_truth(synth):
    d, folder = synth
    rec = reconstruct(folder)
    assert rec.height_map.shape == d["true_z"].shape
    e = np.abs(rec.height_map - d["true_z"]) * 1000  # um
    assert np.isfinite(rec.height_map).all()
    assert np.median(e) < 1.5 and np.percentile(e, 95) < 5.0, (np.median(e), np.percentile(e, 95))
    # the paper's argmax is far worse on the same scan
    ea = np.abs(reconstruct(folder, "argmax").height_map - d["true_z"]) * 1000
    assert np.nanmedian(ea) > 5 * np.median(e)


def test_world_frame_follows_spec(synth):
    d, folder = synth
    rec = reconstruct(folder)
    m = read_scan(folder).meta
    np.testing.assert_allclose(rec.x, m.origin_mm[0] + np.arange(rec.x.size) * m.lateral_spacing_mm)
    np.testing.assert_allclose(rec.y, m.origin_mm[1] + np.arange(rec.y.size) * m.bscan_spacing_mm)
    # rows -> z through air: z = origin_z - r * axial
    ok = np.isfinite(rec.rows)
    np.testing.assert_allclose(np.median((m.origin_mm[2] - rec.rows[ok] * m.axial_spacing_mm) - d["true_z"][ok]), 0, atol=1e-3)
    assert rec.points.shape == (np.isfinite(rec.height_map).sum(), 3)
    np.testing.assert_allclose(rec.incident_vector, np.array([0.0, 0.259, -0.966]) / np.linalg.norm([0.0, 0.259, -0.966]))


def test_refractive_index_does_not_move_the_surface(synth, tmp_path):
    d, folder = synth
    f2 = write_scan(tmp_path / "n14", d["images"], refractive_index=1.4, **d["meta"])
    a, b = reconstruct(folder), reconstruct(f2)
    np.testing.assert_array_equal(a.height_map, b.height_map)


def test_origin_shift_moves_points(synth, tmp_path):
    d, folder = synth
    meta = dict(d["meta"])
    meta["origin_mm"] = (1.0, -2.0, 3.5)
    f2 = write_scan(tmp_path / "shift", d["images"], **meta)
    a, b = reconstruct(folder), reconstruct(f2)
    np.testing.assert_allclose(b.points - a.points, np.broadcast_to([1.0, -2.0, 2.5], a.points.shape), atol=1e-9)
    np.testing.assert_allclose(b.pre_surface.point - a.pre_surface.point, [1.0, -2.0, 2.5], atol=1e-6)


def test_cavity_segmentation_and_pre_surface(synth):
    d, folder = synth
    rec = reconstruct(folder)
    m = d["meta"]
    plane_rows = d["true_rows"] - (d["true_rows"] - (50.0 + 8.0 * (np.arange(120)[None, :] * 0.01 / (119 * 0.01) - 0.5) - 4.0 * (np.arange(24)[:, None] * 0.04 / (23 * 0.04) - 0.5)))
    true_pre = 1.0 - plane_rows * m["axial_spacing_mm"]
    xx, yy = np.meshgrid(rec.x, rec.y)
    np.testing.assert_allclose(rec.pre_surface.z(xx, yy), true_pre, atol=2e-3)
    assert rec.pre_surface.normal[2] > 0.99
    true_depth = (d["true_rows"] - plane_rows) * m["axial_spacing_mm"]
    deep = true_depth > 0.02
    shallow = true_depth < 0.002
    assert rec.cavity_mask[deep].mean() > 0.98
    assert rec.cavity_mask[shallow].mean() < 0.02
    k = rec.cavity_mask.sum()
    assert rec.cavity_points.shape == (k, 3)
    assert rec.surround_points.shape[0] + k <= rec.points.shape[0]
    # cavity points lie below the pre-surface; max depth close to the true 0.2 mm
    assert np.nanmax(rec.depth_map) == pytest.approx(0.2, abs=0.01)
    assert (rec.pre_surface.depth_below(rec.cavity_points) > 0).all()


def test_manual_roi(synth):
    d, folder = synth
    cx, cy = d["center_mm"]
    rec = reconstruct(folder, roi={"circle": [cx, cy, 0.2]})
    xx, yy = np.meshgrid(rec.x, rec.y)
    np.testing.assert_array_equal(rec.cavity_mask, (xx - cx) ** 2 + (yy - cy) ** 2 <= 0.04)


def test_save_outputs_and_never_overwrite(synth, tmp_path):
    d, folder = synth
    rec = reconstruct(folder)
    paths = rec.save(tmp_path / "out")
    for n in ("surface.ply", "cavity.ply", "reconstruction.npz", "preview.png", "summary.json"):
        assert paths[n].exists() and paths[n].stat().st_size > 0
    np.testing.assert_allclose(read_ply(paths["surface.ply"]), rec.points)
    np.testing.assert_allclose(read_ply(paths["cavity.ply"]), rec.cavity_points)
    z = np.load(paths["reconstruction.npz"])
    np.testing.assert_array_equal(z["cavity_mask"], rec.cavity_mask)
    np.testing.assert_allclose(z["pre_surface_normal"], rec.pre_surface.normal)
    s = json.loads(paths["summary.json"].read_text())
    assert s["cavity_cells"] == int(rec.cavity_mask.sum())
    assert paths["preview.png"].read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(FileExistsError, match="not overwriting"):
        rec.save(tmp_path / "out")
    rec.save(tmp_path / "out", overwrite=True)


def test_cli_reconstruct(synth, tmp_path, capsys):
    d, folder = synth
    assert cli_main(["reconstruct", str(folder), "-o", str(tmp_path / "o"), "--no-progress"]) == 0
    assert (tmp_path / "o" / "preview.png").exists()
    assert "cavity_cells" in capsys.readouterr().out
    # again into the same folder: refused, exit 2, message names the file
    assert cli_main(["reconstruct", str(folder), "-o", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "surface.ply: exists; not overwriting" in capsys.readouterr().err
    assert cli_main(["reconstruct", str(folder), "-o", str(tmp_path / "p"), "--no-progress", "--method", "argmax", "--roi-polygon", "0.4,0.3;0.8,0.3;0.8,0.6;0.4,0.6"]) == 0


def test_cli_bad_scan(tmp_path, capsys):
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "scan.json").write_text('{"format": "oct-bscan-stack", "version": 1}')
    assert cli_main(["reconstruct", str(tmp_path / "bad"), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "scan.json" in err and "lateral_spacing_mm" in err


def test_empty_surface_raises(tmp_path):
    f = write_scan(tmp_path / "air", np.full((2, 40, 30), 10.0), lateral_spacing_mm=0.01, axial_spacing_mm=0.005, bscan_spacing_mm=0.02)
    with pytest.raises(ValueError, match=r"air.*images: constant \(every pixel is 10\)"):
        reconstruct(f)  # a blank scan names its folder
    rng = np.random.default_rng(0)
    g = write_scan(tmp_path / "noise", rng.integers(8, 13, (2, 40, 30)).astype(np.uint8), lateral_spacing_mm=0.01, axial_spacing_mm=0.005, bscan_spacing_mm=0.02)
    with pytest.raises(ValueError, match="surface cells found"):
        reconstruct(g)
    with pytest.raises(ValueError, match="method"):
        reconstruct(f, "sobel")
