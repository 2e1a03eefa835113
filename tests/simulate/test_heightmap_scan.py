"""OCT of any height map: a multi-shot surface reconstructs within the single-shot reconstruction error."""

import json

import numpy as np
import pytest

from cavityplan import HeightMap
from cavityplan.oct import read_scan, reconstruct
from cavityplan.simulate import SimShot, fire_shots, render_height_map_scan


@pytest.fixture(scope="module")
def fired():
    g = -1.8 + 0.02 * np.arange(181)
    X, Y = np.meshgrid(g, g)
    pre = HeightMap(g, g, 0.02 * X + 0.01 * Y)
    shots = [SimShot([x, y, 0], [0, 0, -1], "agar-2.5-low") for x in (-0.4, 0.4) for y in (-0.3, 0.3)]
    shots.append(SimShot([0, 0, 0], [0, 0.26, -0.966], "agar-2.5-low"))
    return pre, fire_shots(pre, shots, seed=1).post


def test_a_multi_shot_surface_reconstructs_within_the_single_shot_error(fired, tmp_path):
    pre, post = fired
    assert (pre.z - post.z).max() > 0.5  # overlapping shots: deeper than one crater of this setting
    out = render_height_map_scan(post, tmp_path / "scan", tissue="agar-2.5%", seed=3, reference=pre)
    meta = json.loads((out / "scan.json").read_text())
    assert meta["format"] == "oct-bscan-stack" and len(meta["images"]) == len(list((out / "bscans").iterdir()))
    rec = reconstruct(read_scan(out), "robust")
    X, Y = np.meshgrid(rec.x, rec.y)
    zt = post.sample(X, Y)
    ok = np.isfinite(rec.height_map) & np.isfinite(zt)
    err = np.abs(rec.height_map - zt) * 1000.0
    gy, gx = np.gradient(zt, rec.y, rec.x)
    gentle = ok & (np.degrees(np.arctan(np.hypot(gx, gy))) < 20.0)
    # The single-shot bounds of tests/oct/test_oct_simulated.py (robust detector, quick scans:
    # median < 3 um, p95 < 4.5 um on slopes under 20 deg, coverage > 0.98).
    # Measured here: median 2.1 um, gentle p95 2.7 um, coverage 0.998.
    assert np.median(err[ok]) < 3.0
    assert np.percentile(err[gentle], 95) < 4.5
    assert ok.mean() > 0.98


def test_scan_files_refuse_overwrite_and_bad_input(fired, tmp_path):
    pre, post = fired
    small = HeightMap(pre.x[:60], pre.y[:60], post.z[:60, :60])
    out = render_height_map_scan(small, tmp_path / "s", tissue="agar-2.5", seed=0)
    first = (out / "bscans" / "0000.png").read_bytes()
    with pytest.raises(FileExistsError, match="not overwriting"):
        render_height_map_scan(small, out, tissue="agar-2.5", seed=0)
    render_height_map_scan(small, out, tissue="agar-2.5", seed=0, overwrite=True)
    assert (out / "bscans" / "0000.png").read_bytes() == first  # deterministic per seed
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        render_height_map_scan(small, other, tissue="agar-2.5", seed=0, overwrite=True)
    z = small.z.copy()
    z[5, 5] = np.nan
    with pytest.raises(ValueError, match="1 of .* heights are NaN"):
        render_height_map_scan(small.with_z(z), tmp_path / "n", tissue="agar-2.5", seed=0)
    with pytest.raises(ValueError, match="tissue: unknown tissue 'agar-9'"):
        render_height_map_scan(small, tmp_path / "t", tissue="agar-9", seed=0)
    src = tmp_path / "in"
    f = small.save(src / "surface.npz")
    with pytest.raises(ValueError, match="outputs never go inside inputs"):
        render_height_map_scan(f, src, tissue="agar-2.5", seed=0, overwrite=True)
