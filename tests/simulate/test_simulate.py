"""Simulator: files in the scan format, a truth that matches the images, physics ranges, bad input."""

import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from cavityplan import cli
from cavityplan.simulate import (
    MODELS,
    QUICK_MODELS,
    QUICK_SETTINGS,
    PlaneSurface,
    ScanSettings,
    Truth,
    read_truth,
    simulate_cavity,
    simulate_dataset,
    write_cavity,
)
from cavityplan.simulate import physics as ph

# Documented ranges (docs/studies/simulator.md): maximum depth and footprint diameter across the beam.
DEPTH_RANGE_MM = (0.30, 1.10)
DIAMETER_RANGE_MM = (1.0, 2.2)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "quick"
    simulate_dataset(out, quick=True, progress=False)
    return out


def _scan_dirs(root):
    manifest = json.loads((root / "dataset.json").read_text())
    return [root / c["path"] for c in manifest["cavities"]], manifest


def _load_stack(scan_dir):
    meta = json.loads((scan_dir / "scan.json").read_text())
    imgs = [cv2.imread(str(scan_dir / f), cv2.IMREAD_UNCHANGED) for f in meta["images"]]
    return meta, np.stack(imgs)


# ----------------------------------------------------------------------------- files


def test_names():
    assert list(MODELS) == [f"agar-{p}-{e}" for p in ("0.5", "1.5", "2.5") for e in ("low", "mid", "high")]
    assert [MODELS[n].energy_J for n in MODELS][:3] == [25.0, 56.0, 95.0]
    assert all(n in MODELS for n in QUICK_MODELS)


def test_manifest_and_layout(quick):
    dirs, manifest = _scan_dirs(quick)
    assert manifest["format"] == "cavity-dataset" and manifest["version"] == 1
    assert len(dirs) == 6 * len(QUICK_MODELS)
    for c in manifest["cavities"]:
        assert c["path"] == f"{c['model']}/cavity-{c['index']}"
        assert c["tissue"] == MODELS[c["model"]].tissue.name
        assert c["energy_J"] == MODELS[c["model"]].energy_J
    assert sorted(c["index"] for c in manifest["cavities"] if c["model"] == QUICK_MODELS[0]) == [1, 2, 3, 4, 5, 6]


def test_scan_json_follows_the_spec(quick):
    dirs, _ = _scan_dirs(quick)
    allowed = {"format", "version", "lateral_spacing_mm", "axial_spacing_mm", "bscan_spacing_mm", "origin_mm", "refractive_index", "images", "stack", "laser", "labels"}
    for d in dirs:
        meta, stack = _load_stack(d)
        assert set(meta) <= allowed
        assert meta["format"] == "oct-bscan-stack" and meta["version"] == 1
        assert set(meta["laser"]) == {"incident_vector"}, "the centre must not be given"
        v = np.array(meta["laser"]["incident_vector"])
        assert abs(np.linalg.norm(v) - 1) < 1e-9 and v[2] < 0
        assert meta["lateral_spacing_mm"] == QUICK_SETTINGS.lateral_spacing_mm
        assert len(meta["images"]) == QUICK_SETTINGS.n_bscans == stack.shape[0]
        assert stack.dtype == np.uint16 and stack.shape[1:] == (QUICK_SETTINGS.rows, QUICK_SETTINGS.cols)
        assert sorted((d / "bscans").iterdir()) == [d / f for f in meta["images"]]
        assert 1.3 < meta["refractive_index"] < 1.4
        assert meta["labels"]["cavity_index"] == int(d.name.split("-")[1])


def test_truth_json_follows_the_spec(quick):
    dirs, _ = _scan_dirs(quick)
    for d in dirs:
        obj = json.loads((d / "truth.json").read_text())
        assert set(obj["laser"]) == {"center_mm", "incident_vector"}
        assert obj["pre_surface"]["kind"] == "plane"
        dm = obj["depth_map"]
        assert dm["file"] == "truth_depth.npy"
        depth = np.load(d / dm["file"])
        meta = json.loads((d / "scan.json").read_text())
        # The depth map covers the scan's lateral field on its own grid.
        assert dm["x0_mm"] == pytest.approx(meta["origin_mm"][0])
        assert dm["y0_mm"] == pytest.approx(meta["origin_mm"][1])
        assert dm["step_mm"] == QUICK_SETTINGS.depth_step_mm
        assert depth.ndim == 2 and depth.dtype == np.float64
        assert np.all(depth[0] == 0) and np.all(depth[:, -1] == 0), "0 outside the cavity"
        assert obj["laser"]["incident_vector"] == meta["laser"]["incident_vector"]


def test_read_truth_round_trip(quick):
    dirs, _ = _scan_dirs(quick)
    for d in dirs[:3]:
        t = read_truth(d)
        obj = json.loads((d / "truth.json").read_text())
        np.testing.assert_array_equal(t.depth_map, np.load(d / "truth_depth.npy"))
        np.testing.assert_allclose(t.center, obj["laser"]["center_mm"])
        # The centre lies on the pre-surface.
        assert t.pre_surface.z(t.center[0], t.center[1]) == pytest.approx(t.center[2], abs=1e-12)
        # depth_at interpolates the grid exactly at its nodes and is 0 off the map.
        i, j = np.unravel_index(np.argmax(t.depth_map), t.depth_map.shape)
        assert t.depth_at(t.x0 + j * t.step, t.y0 + i * t.step) == pytest.approx(t.depth_map[i, j], abs=1e-12)
        assert t.depth_at(t.x0 - 1.0, t.y0) == 0.0
        # Outside the cavity the post-surface is the pre-surface.
        assert t.post_surface_z(t.x0 + 0.01, t.y0 + 0.01) == pytest.approx(t.pre_surface.z(t.x0 + 0.01, t.y0 + 0.01), abs=1e-12)


def test_read_truth_errors(tmp_path, quick):
    with pytest.raises(FileNotFoundError, match="truth.json"):
        read_truth(tmp_path)
    d = tmp_path / "bad"
    d.mkdir()
    (d / "truth.json").write_text("{not json")
    with pytest.raises(ValueError, match="truth.json"):
        read_truth(d)
    src = _scan_dirs(quick)[0][0]
    obj = json.loads((src / "truth.json").read_text())
    obj["laser"]["incident_vector"] = [0, 0, 1]
    (d / "truth.json").write_text(json.dumps(obj))
    with pytest.raises(ValueError, match="incident_vector"):
        read_truth(d)
    obj = json.loads((src / "truth.json").read_text())
    (d / "truth.json").write_text(json.dumps(obj))
    with pytest.raises(ValueError, match="truth_depth.npy: file not found"):
        read_truth(d)


# ----------------------------------------------------------------------------- truth is right


def _brightest_surface_check(scan_dir, max_slope_deg=20.0):
    """Rows of the brightest response per column vs the true post-surface row."""
    t = read_truth(scan_dir)
    meta, stack = _load_stack(scan_dir)
    lat, dz, dy = meta["lateral_spacing_mm"], meta["axial_spacing_mm"], meta["bscan_spacing_mm"]
    ox, oy, oz = meta["origin_mm"]
    nb, rows, cols = stack.shape
    x = ox + lat * np.arange(cols)
    y = oy + dy * np.arange(nb)
    X, Y = np.meshgrid(x, y)
    z = t.post_surface_z(X, Y)
    true_row = (oz - z) / dz
    gx = (t.post_surface_z(X + lat, Y) - t.post_surface_z(X - lat, Y)) / (2 * lat)
    gy = (t.post_surface_z(X, Y + lat) - t.post_surface_z(X, Y - lat)) / (2 * lat)
    ok_cols = np.degrees(np.arctan(np.hypot(gx, gy))) < max_slope_deg
    art = t.simulation["artifacts"]
    for j, cs in art["saturated_columns"].items():
        ok_cols[int(j), cs] = False
    img = stack.astype(np.float32)
    if art["reference_line_row"] is not None:
        r0 = int(round(art["reference_line_row"]))
        img[:, max(0, r0 - 3) : r0 + 4, :] = 0
    # A small axial smoothing (the paper bilateral-filters first); then the brightest row.
    img = cv2.GaussianBlur(img.reshape(nb * rows, cols), (1, 0), sigmaX=0.1, sigmaY=0.8).reshape(nb, rows, cols)
    found = np.argmax(img, axis=1).astype(float)
    err = np.abs(found - true_row)[ok_cols]
    return err, ok_cols.mean()


def test_truth_matches_brightest_surface_response(quick):
    dirs, _ = _scan_dirs(quick)
    for d in dirs:
        err, frac = _brightest_surface_check(d)
        assert frac > 0.5
        assert np.median(err) < 1.0, d
        assert np.mean(err <= 3.0) > 0.97, (d, np.mean(err <= 3.0))


def test_truth_matches_image_at_full_resolution_and_curved(tmp_path):
    """One full-resolution cavity on a plane and one on a curved surface."""
    for k, (model, index, surface) in enumerate([("agar-1.5-mid", 2, "plane"), ("agar-0.5-low", 5, "curved")]):
        sim = simulate_cavity(model, index, seed=3, surface=surface, settings=replace(ScanSettings(), bscan_spacing_mm=0.2))
        d = tmp_path / f"c{k}"
        write_cavity(d, sim)
        err, _ = _brightest_surface_check(d)
        assert np.median(err) < 1.0
        assert np.mean(err <= 3.0) > 0.97, np.mean(err <= 3.0)
        t = read_truth(d)
        if surface == "curved":
            assert t.pre_surface.kind == "height_map"
            h = np.load(d / "truth_pre_surface.npy")
            meta = json.loads((d / "scan.json").read_text())
            # Stored on the image grid (columns x B-scans).
            assert h.shape == (len(meta["images"]), sim.settings.cols)
            assert t.pre_surface.z(meta["origin_mm"][0], meta["origin_mm"][1]) == pytest.approx(h[0, 0])
            assert np.ptp(h) > 0.01, "curved"


def test_post_surface_inverts_forward_kinematics():
    """post_surface_z(q_xy) = q_z for q = p + d v on a smooth (fold-free) cavity."""
    v = np.array([math.sin(math.radians(25)), 0.1, 0.0])
    v[2] = -math.sqrt(1 - v[0] ** 2 - v[1] ** 2)
    g = np.arange(-1.5, 1.5001, 0.01)
    X, Y = np.meshgrid(g, g)
    depth = 0.6 * np.exp(-(X**2 + (Y / 0.9) ** 2) / 0.3)
    depth[depth < 1e-3] = 0.0
    plane = PlaneSurface.through([0, 0, 0.02], [0.02, -0.01, 1.0])
    t = Truth(np.array([0, 0, plane.z(0, 0)]), v, plane, depth, g[0], g[0], 0.01)
    rng = np.random.default_rng(1)
    px, py = rng.uniform(-1.0, 1.0, (2, 400))
    d = t.depth_at(px, py)
    q = np.column_stack([px, py, plane.z(px, py)]) + d[:, None] * v
    np.testing.assert_allclose(t.post_surface_z(q[:, 0], q[:, 1]), q[:, 2], atol=1e-6)


def test_post_surface_is_first_interface_under_an_overhang():
    """Brute force: the first air-to-tissue transition along the column, by fine sampling of t."""
    v = np.array([math.sin(math.radians(30)), 0.0, -math.cos(math.radians(30))])
    g = np.arange(-1.5, 1.5001, 0.01)
    X, Y = np.meshgrid(g, g)
    # Steep super-Gaussian walls: |v_xy| |grad d| > 1 on the far side (an overhang).
    depth = 0.8 * np.clip(1 - (np.hypot(X, Y) / 0.6) ** 6, 0, None)
    plane = PlaneSurface.through([0, 0, 0], [0, 0, 1.0])
    t = Truth(np.zeros(3), v, plane, depth, g[0], g[0], 0.01)
    xs = np.linspace(-0.7, 1.1, 61)
    z = t.post_surface_z(xs, np.zeros_like(xs))
    ts = np.arange(0, 1.0, 1e-5)
    for x, zz in zip(xs, z):
        g_ = t.depth_at(x - ts * v[0], np.zeros_like(ts)) - ts
        if g_[0] <= 0:
            ref = 0.0 if t.depth_at(x, 0.0) == 0 else None
            assert ref is None or zz == pytest.approx(ref, abs=1e-9)
            continue
        k = int(np.argmax(g_ <= 0))
        assert zz == pytest.approx(ts[k] * v[2], abs=2e-5)


# ----------------------------------------------------------------------------- physics


def test_depth_and_diameter_ranges_grow_with_energy():
    stats = {}
    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4)  # physics only needs the depth map
    for name in MODELS:
        depth, diam = [], []
        for i in range(1, 7):
            sim = simulate_cavity(name, i, seed=0, settings=s)
            depth.append(sim.info["max_depth_mm"])
            diam.append(sim.info["diameter_mm"])
        stats[name] = (np.array(depth), np.array(diam))
        assert DEPTH_RANGE_MM[0] <= min(depth) and max(depth) <= DEPTH_RANGE_MM[1], (name, depth)
        assert DIAMETER_RANGE_MM[0] <= min(diam) and max(diam) <= DIAMETER_RANGE_MM[1], (name, diam)
    for pct in ("0.5", "1.5", "2.5"):
        d = [stats[f"agar-{pct}-{e}"][0] for e in ("low", "mid", "high")]
        w = [stats[f"agar-{pct}-{e}"][1] for e in ("low", "mid", "high")]
        # Every cavity of a higher energy is deeper and wider than every one of the lower.
        assert d[0].max() < d[1].min() and d[1].max() < d[2].min(), pct
        assert w[0].max() < w[1].min() and w[1].max() < w[2].min(), pct


def test_beam_profile_is_normalised_and_not_gaussian():
    shot = ph.realise_shot(np.random.default_rng(0), ph.TISSUES["agar-1.5%"], 56.0)
    p = ph.beam_profile(shot.beam, 2.5, 0.01, shot.blur_sigma_mm)
    assert p.sum() * 0.01**2 == pytest.approx(1.0, rel=1e-9)
    # Not a Gaussian: ln P along an axis is not a parabola in r.
    c = p.shape[0] // 2
    r = np.arange(0, 120) * 0.01
    lnp = np.log(p[c, c : c + 120])
    fit = np.polyval(np.polyfit(r**2, lnp, 1), r**2)
    assert np.max(np.abs(fit - lnp)) > 0.2
    # Asymmetric (ellipticity + coma): the two axes differ.
    assert np.max(np.abs(p[c, c:] - p[c:, c])) > 0.01 * p.max()


def test_fresnel_normal_incidence_closed_form():
    n = ph.WATER_N_10_6UM
    r = ((n.real - 1) ** 2 + n.imag**2) / ((n.real + 1) ** 2 + n.imag**2)
    assert ph.fresnel_transmission(1.0) == pytest.approx(1 - r, rel=1e-12)
    assert ph.fresnel_transmission(math.cos(math.radians(60))) < ph.fresnel_transmission(1.0)


def _plain_tissue():
    t = ph.TISSUES["agar-1.5%"]
    return replace(t, lateral_spread=0.0, threshold_rms=0.0, roughness_rms=0.0, rim_fraction=0.0)


def _plain_shot(tissue, energy=56.0, w=0.5):
    t = energy / ph.LASER.power_W
    beam = ph.ShotBeam(w, 2.0, 0.0, 0.0, 0.0, 1.0, np.zeros(2))
    return ph.Shot(energy, energy, t, tissue.effective_length(t), tissue.threshold_fluence(t), beam, 0.0)


def test_blow_off_law_closed_form_gaussian():
    """Gaussian beam, no blur, roughness or rim: d = l ln(eta E T cos P0 exp(-2 r^2/w^2) / F_th)."""
    tissue = _plain_tissue()
    shot = _plain_shot(tissue)
    g = np.arange(-1.6, 1.6001, 0.01)
    v = np.array([0.0, 0.0, -1.0])
    plane = PlaneSurface.through([0, 0, 0], [0, 0, 1.0])
    d, info = ph.ablation_depth(np.random.default_rng(0), tissue, shot, plane, np.zeros(3), v, g, g)
    X, Y = np.meshgrid(g, g)
    p0 = 2 / (math.pi * 0.5**2)
    f = ph.LASER.coupling * shot.delivered_J * ph.fresnel_transmission(1.0) * p0 * np.exp(-2 * (X**2 + Y**2) / 0.25)
    ref = np.where(f > shot.threshold_J_per_mm2, shot.effective_length_mm * np.log(np.maximum(f / shot.threshold_J_per_mm2, 1)), 0)
    # The profile is normalised on its grid (discretisation ~1e-4 relative).
    np.testing.assert_allclose(d, ref, atol=2e-3)
    re = 0.5 * math.sqrt(0.5 * math.log(f.max() / shot.threshold_J_per_mm2))
    assert info["diameter_mm"] == pytest.approx(2 * re, rel=0.02)


def test_obliquity_stretches_footprint_and_reduces_fluence():
    tissue = _plain_tissue()
    shot = _plain_shot(tissue)
    g = np.arange(-1.6, 1.6001, 0.01)
    plane = PlaneSurface.through([0, 0, 0], [0, 0, 1.0])
    th = math.radians(30)
    d0, _ = ph.ablation_depth(np.random.default_rng(0), tissue, shot, plane, np.zeros(3), np.array([0, 0, -1.0]), g, g)
    d1, _ = ph.ablation_depth(np.random.default_rng(0), tissue, shot, plane, np.zeros(3), np.array([math.sin(th), 0, -math.cos(th)]), g, g)
    c = len(g) // 2
    ext0 = np.ptp(g[d0[c] > 0])
    ext1x = np.ptp(g[d1[c] > 0])
    ext1y = np.ptp(g[d1[:, c] > 0])
    # Along the tilt the footprint is stretched by 1/cos (at the lower fluence it is a bit smaller).
    assert ext1x / ext1y == pytest.approx(1 / math.cos(th), rel=0.03)
    # Peak depth drops by l ln(cos * T ratio).
    drop = shot.effective_length_mm * math.log(math.cos(th) * ph.fresnel_transmission(math.cos(th)) / ph.fresnel_transmission(1.0))
    assert d1.max() - d0.max() == pytest.approx(drop, abs=2e-3)
    assert ext1y < ext0


def test_oblique_cavities_have_no_large_fold(tmp_path):
    """The post-surface is a graph almost everywhere: |v_xy| |grad d| < 1 outside thin wall strips."""
    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4)
    for name in ("agar-0.5-high", "agar-2.5-low"):
        for i in (1, 6):
            sim = simulate_cavity(name, i, settings=s)
            t = sim.truth
            gy, gx = np.gradient(t.depth_map, t.step)
            lip = np.hypot(gx, gy) * np.linalg.norm(t.incident_vector[:2])
            assert np.mean(lip[t.depth_map > 0] > 1) < 0.05


# ----------------------------------------------------------------------------- determinism


def test_deterministic_per_seed():
    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4)
    a = simulate_cavity("agar-1.5-low", 3, seed=7, settings=s)
    b = simulate_cavity("agar-1.5-low", 3, seed=7, settings=s)
    c = simulate_cavity("agar-1.5-low", 3, seed=8, settings=s)
    np.testing.assert_array_equal(a.truth.depth_map, b.truth.depth_map)
    np.testing.assert_array_equal(a.volume(), b.volume())
    assert a.scan_meta == b.scan_meta
    assert not np.array_equal(a.truth.depth_map, c.truth.depth_map)


def test_same_files_whatever_the_worker_count(tmp_path):
    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4)
    simulate_dataset(tmp_path / "a", models=["agar-2.5-mid"], settings=s, workers=1, progress=False)
    simulate_dataset(tmp_path / "b", models=["agar-2.5-mid"], settings=s, workers=2, progress=False)
    fa = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    fb = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert fa == fb
    for f in fa:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


# ----------------------------------------------------------------------------- bad input


def test_unknown_model_names(tmp_path):
    with pytest.raises(ValueError, match="unknown model 'agar-3.0-low'"):
        simulate_dataset(tmp_path / "x", models=["agar-3.0-low"], progress=False)
    with pytest.raises(ValueError, match="models"):
        simulate_dataset(tmp_path / "x", models=[], progress=False)
    with pytest.raises(ValueError, match="duplicate"):
        simulate_dataset(tmp_path / "x", models=["agar-0.5-low", "agar-0.5-low"], progress=False)
    with pytest.raises(ValueError, match="unknown model"):
        simulate_cavity("agar", 1)
    assert not (tmp_path / "x").exists(), "nothing written on bad input"


def test_impossible_parameters(tmp_path):
    with pytest.raises(ValueError, match="index"):
        simulate_cavity("agar-0.5-low", 7)
    with pytest.raises(ValueError, match="seed"):
        simulate_dataset(tmp_path / "x", seed=-1, progress=False)
    with pytest.raises(ValueError, match="surface"):
        simulate_dataset(tmp_path / "x", surface="sphere", progress=False)
    with pytest.raises(ValueError, match="workers"):
        simulate_dataset(tmp_path / "x", workers=0, progress=False)
    with pytest.raises(ValueError, match="ScanSettings.lateral_spacing_mm"):
        simulate_cavity("agar-0.5-low", 1, settings=replace(QUICK_SETTINGS, lateral_spacing_mm=-0.01))
    with pytest.raises(ValueError, match="ScanSettings.rows"):
        simulate_cavity("agar-0.5-high", 1, settings=replace(QUICK_SETTINGS, rows=64))
    with pytest.raises(ValueError, match="ScanSettings.field_mm"):
        simulate_cavity("agar-0.5-high", 1, settings=replace(QUICK_SETTINGS, field_mm=1.6))
    with pytest.raises(ValueError, match="ScanSettings.bit_depth"):
        simulate_cavity("agar-0.5-high", 1, settings=replace(QUICK_SETTINGS, bit_depth=12))
    with pytest.raises(ValueError, match="energy_J"):
        ph.realise_shot(np.random.default_rng(0), ph.TISSUES["agar-0.5%"], -5.0)
    weak = _plain_shot(_plain_tissue(), energy=0.02)
    g = np.arange(-1, 1.001, 0.02)
    with pytest.raises(ValueError, match="threshold"):
        ph.ablation_depth(np.random.default_rng(0), _plain_tissue(), weak, PlaneSurface.through([0, 0, 0], [0, 0, 1]), np.zeros(3), np.array([0, 0, -1.0]), g, g)


def test_refuses_non_empty_output(tmp_path):
    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4)
    out = tmp_path / "ds"
    out.mkdir()
    (out / "mine.txt").write_text("user data")
    with pytest.raises(FileExistsError, match="not empty"):
        simulate_dataset(out, models=["agar-0.5-low"], settings=s, progress=False)
    # Even with overwrite: not a simulated dataset, so it is left alone.
    with pytest.raises(FileExistsError, match="refusing"):
        simulate_dataset(out, models=["agar-0.5-low"], settings=s, progress=False, overwrite=True)
    assert (out / "mine.txt").read_text() == "user data"
    ds = tmp_path / "ds2"
    simulate_dataset(ds, models=["agar-0.5-low"], settings=s, progress=False)
    with pytest.raises(FileExistsError, match="overwrite"):
        simulate_dataset(ds, models=["agar-0.5-low"], settings=s, progress=False)
    (ds / "notes.txt").write_text("keep me")
    simulate_dataset(ds, models=["agar-1.5-low"], settings=s, progress=False, overwrite=True)
    assert not (ds / "agar-0.5-low").exists() and (ds / "agar-1.5-low" / "cavity-6" / "scan.json").is_file()
    assert (ds / "notes.txt").read_text() == "keep me"


def test_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = cli.main(["simulate", str(out), "--quick", "--models", "agar-1.5-high", "--no-progress", "--preview", "--seed", "2"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "agar-1.5-high" in text and "depth" in text
    assert (out / "preview" / "agar-1.5-high-bscans.png").is_file()
    assert (out / "preview" / "agar-1.5-high-depth.png").is_file()
    assert json.loads((out / "dataset.json").read_text())["generator"]["seed"] == 2
    assert cli.main(["simulate", str(out), "--quick", "--no-progress"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert cli.main(["simulate", str(tmp_path / "y"), "--models", "agar-9-low", "--no-progress"]) == 2
    assert "unknown model" in capsys.readouterr().err


# ----------------------------------------------------------------------------- the package's reader


def test_files_pass_the_validator_and_round_trip_through_the_reader(quick):
    from cavityplan.oct import read_dataset, read_scan, validate_scan

    ds = read_dataset(quick)
    assert len(ds) == 6 * len(QUICK_MODELS)
    assert ds.models == list(QUICK_MODELS)
    for c in ds:
        validate_scan(c.path)
        scan = read_scan(c.path)
        meta = json.loads((c.path / "scan.json").read_text())
        _, stack = _load_stack(c.path)
        np.testing.assert_array_equal(scan.images, stack.astype(np.float32))
        assert scan.meta.full_scale == 65535.0
        assert scan.meta.center_mm is None
        np.testing.assert_allclose(scan.meta.incident_vector, meta["laser"]["incident_vector"], atol=1e-12)
        np.testing.assert_allclose(scan.meta.origin_mm, meta["origin_mm"])
        assert scan.meta.refractive_index == meta["refractive_index"]
        assert scan.meta.labels["cavity_index"] == c.index and c.model == meta["labels"]["model"]
        np.testing.assert_allclose(scan.x()[[0, -1]], [meta["origin_mm"][0], meta["origin_mm"][0] + (stack.shape[2] - 1) * meta["lateral_spacing_mm"]])


def test_attenuation_below_the_surface_is_compressed_by_the_index(quick):
    """Mean log intensity below a flat surface falls by 2 mu_t dz / n per row (plus the known roll-off)."""
    from cavityplan.oct import read_scan
    from cavityplan.simulate.physics import TISSUES

    o = QUICK_SETTINGS.oct
    for d in _scan_dirs(quick)[0][:2]:
        scan = read_scan(d)
        t = read_truth(d)
        meta = scan.meta
        X, Y = np.meshgrid(scan.x(), scan.y())
        flat = (t.depth_at(X, Y) == 0) & (np.abs(X - t.center[0]) > 1.3)
        rs = (meta.origin_mm[2] - t.post_surface_z(X, Y)) / meta.axial_spacing_mm
        db = scan.images / meta.full_scale * (o.display_hi_db - o.display_lo_db) + o.display_lo_db
        ks = np.arange(8, 50)
        prof = []
        jj, cc = np.nonzero(flat)
        art = t.simulation["artifacts"]
        sat = np.zeros(flat.shape, dtype=bool)
        for j, cs in art["saturated_columns"].items():
            sat[int(j), cs] = True
        ref = art["reference_line_row"]
        for k in ks:
            r = np.rint(rs[jj, cc]).astype(int) + k
            ok = (r < db.shape[1]) & ~sat[jj, cc]
            if ref is not None:
                ok &= np.abs(r - ref) > 4
            prof.append(np.mean(db[jj[ok], r[ok], cc[ok]]))
        prof = np.array(prof)
        r_mean = np.mean(rs[jj, cc]) + ks
        z_opt = (r_mean * meta.axial_spacing_mm + o.zero_delay_mm) / o.rolloff_6db_mm
        prof_corr = prof + 10 * np.log10(np.e) * np.log(4.0) * z_opt**2
        slope = np.polyfit(ks, prof_corr, 1)[0]
        mu = TISSUES[meta.labels["tissue"]].attenuation_per_mm
        expect = -10 * np.log10(np.e) * 2 * mu * meta.axial_spacing_mm / meta.refractive_index
        assert slope == pytest.approx(expect, rel=0.12), (slope, expect)
        assert abs(slope - expect * meta.refractive_index) > 0.5 * abs(expect) * (meta.refractive_index - 1)


def test_every_model_fits_the_scan_window_on_curved_surfaces():
    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4)
    kinds = set()
    for name in MODELS:
        for i in range(1, 7):
            sim = simulate_cavity(name, i, seed=1, surface="curved", settings=s)
            kinds.add(sim.truth.pre_surface.description["shape"])
            assert DEPTH_RANGE_MM[0] - 0.05 <= sim.info["max_depth_mm"] <= DEPTH_RANGE_MM[1]
    assert kinds == {"dome", "bowl", "cylinder", "wave"}


# ----------------------------------------------------------------------------- image formation


def _render(slope, *, rows=256, surface_row=60.0, ablated=False, seed=0, **kw):
    from cavityplan.simulate.render import OctSettings, render_bscan

    cols = 400
    o = kw.pop("oct", OctSettings())
    img, sat = render_bscan(
        np.random.default_rng(seed),
        np.full(cols, surface_row),
        np.full(cols, slope),
        np.full(cols, ablated),
        rows=rows,
        axial_spacing_mm=0.0035,
        lateral_spacing_mm=0.01,
        refractive_index=1.35,
        attenuation_per_mm=4.7,
        oct=o,
        **kw,
    )
    db = img.astype(np.float64) / 65535 * (o.display_hi_db - o.display_lo_db) + o.display_lo_db
    return db, sat, o


def test_image_formation_air_surface_bulk_and_walls():
    flat, _, o = _render(0.0)
    # Dark air above the surface: only the noise floor (exponential intensity of mean 1 = 0 dB),
    # displayed clipped at display_lo_db.
    x = np.random.default_rng(5).exponential(1.0, 1_000_000)
    expect = np.mean(np.maximum(10 * np.log10(x), o.display_lo_db))
    assert np.mean(flat[:50]) == pytest.approx(expect, abs=0.1)
    # Bright surface, well above the bulk just below it, itself well above the noise.
    surf = np.mean(flat[59:62].max(axis=0))
    bulk = np.mean(flat[70:80])
    assert surf > bulk + 12 and bulk > np.mean(flat[:50]) + 20
    # The surface response weakens as the wall steepens (specular lobe + axial smear).
    peaks = [np.mean(_render(np.tan(np.radians(a)))[0][50:72].max(axis=0)) for a in (0, 10, 20, 40, 60)]
    assert all(a > b for a, b in zip(peaks, peaks[1:])), peaks
    assert peaks[0] - peaks[-1] > 12
    # Fully developed speckle in the bulk: intensity contrast std/mean ~ 1 (exponential).
    lin = 10 ** (flat[75:80] / 10)
    c = np.std(lin, axis=1) / np.mean(lin, axis=1)
    assert np.all((0.8 < c) & (c < 1.2)), c


def test_image_formation_rolloff_and_artefacts():
    from cavityplan.simulate.render import OctSettings

    # Same tissue, surface deeper in the window: the bulk just below is dimmer by the roll-off.
    o = OctSettings()
    a, _, _ = _render(0.0, rows=512, surface_row=60.0)
    b, _, _ = _render(0.0, rows=512, surface_row=400.0)
    za, zb = (60 * 0.0035 + o.zero_delay_mm) / o.rolloff_6db_mm, (400 * 0.0035 + o.zero_delay_mm) / o.rolloff_6db_mm
    expect = 10 * np.log10(np.e) * np.log(4.0) * (zb**2 - za**2)
    got = np.mean(a[70:80]) - np.mean(b[410:420])
    assert got == pytest.approx(expect, abs=0.5)
    # A reference line at its row, across all columns; a saturated column group from top to bottom.
    img, sat, _ = _render(0.0, reference_row=30.0, saturate=True)
    assert np.all(img[30] > np.mean(img[:25]) + 25)
    assert 1 <= len(sat) <= 3
    assert np.all(img[:, sat][:50] > 40)


def test_no_hidden_air_pockets_so_one_interface_per_column_is_exact():
    """Along every column the removed region is one interval from the top: no overhang hides a
    second air-tissue interface (the renderer draws one interface per A-scan)."""
    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.2)
    for name in ("agar-0.5-high", "agar-2.5-high", "agar-1.5-low"):
        for i in (1, 6):
            for surface in ("plane", "curved"):
                t = simulate_cavity(name, i, settings=s, surface=surface).truth
                v = t.incident_vector
                X, Y = np.meshgrid(t.grid_x[::2], t.grid_y[::4])
                X, Y = X.ravel(), Y.ravel()
                ts = np.arange(0.0, t.depth_map.max() + 0.01, 0.002)
                pos = np.stack([t.depth_at(X - tk * v[0], Y - tk * v[1]) - tk > 0 for tk in ts])
                rises = np.sum(~pos[:-1] & pos[1:], axis=0)
                assert np.all(rises == 0), (name, i, surface, int(np.sum(rises > 0)))


def test_failed_run_leaves_nothing_half_written(tmp_path):
    # 170 rows x 7 um hold the shallow model's cavities but not the deep one's.
    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4, rows=170)
    out = tmp_path / "ds"
    for workers in (1, 2):
        with pytest.raises(ValueError, match="ScanSettings.rows"):
            simulate_dataset(out, models=["agar-2.5-low", "agar-0.5-high"], settings=s, workers=workers, progress=False)
        assert out.is_dir() and not any(out.iterdir())


def test_cavities_are_not_the_fitted_model_family():
    """An SLP fitted to the true (s, d) of cavities 1, 3, 5 leaves a real error on 2, 4, 6:
    the simulator is not a tansig of s (and not radially symmetric), yet the error is of
    the paper's order (tens of um), so the data-driven method is tested, not flattered."""
    from cavityplan.fitting import fit_depth_model

    s = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4)
    rng = np.random.default_rng(0)
    ts, td, test = [], [], []
    for i in range(1, 7):
        t = simulate_cavity("agar-0.5-mid", i, settings=s).truth
        w = t.pre_points() - t.center
        v = t.incident_vector
        sd = np.linalg.norm(w - np.outer(w @ v, v), axis=1)
        d = t.depth_map.ravel()
        keep = sd < 1.0
        if i % 2:
            k = rng.choice(np.count_nonzero(keep), 660, replace=False)
            ts.append(sd[keep][k])
            td.append(d[keep][k])
        else:
            test.append((sd[keep], d[keep]))
    m = fit_depth_model(np.concatenate(ts), np.concatenate(td), 1, seed=0)
    rmse = np.sqrt(np.mean(np.concatenate([m(a) - b for a, b in test]) ** 2))
    assert 0.008 < rmse < 0.08, rmse
