"""Simulator families (other ablation/phantom physics): each one's physics, its answer key, bad input."""

import math
from dataclasses import replace

import numpy as np
import pytest

from cavityplan.simulate import (
    FAMILIES,
    QUICK_SETTINGS,
    PlaneSurface,
    family_settings,
    simulate_cavity,
    simulate_dataset,
)
from cavityplan.simulate import physics as ph
from cavityplan.simulate.families import Family, get_family
from cavityplan.simulate.physics import beam_frame

# Physics only needs the depth map: sparse B-scans keep these tests fast.
SPARSE = replace(QUICK_SETTINGS, bscan_spacing_mm=0.4)
CASES = [("agar-1.5-mid", 1), ("agar-0.5-high", 3), ("agar-2.5-low", 6)]


def _truths(family):
    s = family_settings(family, SPARSE)
    return [simulate_cavity(m, i, settings=s, family=family).truth for m, i in CASES]


def _shape(t):
    """Signature of a crater: max depth, share of the cut deeper than 80 % of it, fill factor
    (volume / (max depth x cut area)), rim height / depth, footprint axis ratio across the beam."""
    d = t.depth_map
    cut = d > 0
    mx = float(d.max())
    p = t.pre_points()[cut.ravel()] - t.center
    e1, e2 = beam_frame(t.incident_vector)
    ev = np.linalg.eigvalsh(np.cov(np.column_stack([p @ e1, p @ e2]).T))
    return {
        "depth": mx,
        "flat": float(np.mean(d[cut] > 0.8 * mx)),
        "fill": float(d[cut].sum() / (mx * cut.sum())),
        "rim": float(-d.min() / mx),
        "axis": math.sqrt(ev[1] / ev[0]),
    }


@pytest.fixture(scope="module")
def shapes():
    return {f: [_shape(t) for t in _truths(f)] for f in ("default", "tophat", "steady", "berm", "elliptic", "shallow", "deep")}


def test_names_and_bad_input():
    assert list(FAMILIES)[0] == "default" and len(FAMILIES) == 11  # + calibration (issue 15)
    assert all(f.why for f in FAMILIES.values())
    with pytest.raises(ValueError, match="family: unknown family 'laser-x'; known families are default, tophat"):
        simulate_cavity("agar-1.5-mid", 1, settings=SPARSE, family="laser-x")
    with pytest.raises(ValueError, match="surface: family 'tilted' draws its own pre-surface"):
        simulate_cavity("agar-1.5-mid", 1, settings=SPARSE, family="tilted", surface="curved")
    with pytest.raises(ValueError, match="law must be 'blowoff' or 'steady'"):
        Family("x", "why", law="linear")
    with pytest.raises(ValueError, match="energy_scale must be > 0"):
        Family("x", "why", energy_scale=0.0)
    assert get_family(FAMILIES["berm"]) is FAMILIES["berm"]
    # The default settings are returned as they are; the others are widened / deepened.
    assert family_settings("default", SPARSE) is SPARSE
    assert family_settings("tilted", SPARSE).field_mm == 4.0 and family_settings("tilted", SPARSE).rows > SPARSE.rows


def test_families_share_the_random_streams():
    """Paired comparison: the same galvo target, centre (x, y) and artefacts in every family."""
    ref = simulate_cavity("agar-1.5-mid", 4, settings=SPARSE)
    for f in FAMILIES:
        t = simulate_cavity("agar-1.5-mid", 4, settings=family_settings(f, SPARSE), family=f)
        np.testing.assert_array_equal(t.truth.incident_vector, ref.truth.incident_vector)
        np.testing.assert_array_equal(t.truth.center[:2], ref.truth.center[:2])
        assert t.truth.simulation["artifacts"]["reference_line_row"] == ref.truth.simulation["artifacts"]["reference_line_row"]
        assert t.truth.simulation["family"]["name"] == f and t.scan_meta["labels"]["family"] == f


def test_steady_state_law_closed_form_gaussian():
    """Gaussian beam, no blur, roughness or rim: d = l (F / F_th - 1) where F > F_th."""
    tissue = replace(ph.TISSUES["agar-1.5%"], lateral_spread=0.0, threshold_rms=0.0, roughness_rms=0.0, rim_fraction=0.0)
    t = 5.6
    beam = ph.ShotBeam(0.5, 2.0, 0.0, 0.0, 0.0, 1.0, np.zeros(2))
    shot = ph.Shot(56.0, 56.0, t, tissue.effective_length(t), tissue.threshold_fluence(t), beam, 0.0)
    laser = replace(ph.LASER, coupling=0.03)
    g = np.arange(-1.6, 1.6001, 0.01)
    plane = PlaneSurface.through([0, 0, 0], [0, 0, 1.0])
    d, _ = ph.ablation_depth(np.random.default_rng(0), tissue, shot, plane, np.zeros(3), np.array([0, 0, -1.0]), g, g, laser=laser, law="steady")
    X, Y = np.meshgrid(g, g)
    f = 0.03 * 56.0 * ph.fresnel_transmission(1.0) * 2 / (math.pi * 0.25) * np.exp(-2 * (X**2 + Y**2) / 0.25)
    ratio = f / shot.threshold_J_per_mm2
    ref = np.where(ratio > 1, shot.effective_length_mm * (ratio - 1), 0.0)
    np.testing.assert_allclose(d, ref, atol=2e-3)
    with pytest.raises(ValueError, match="law: expected 'blowoff' or 'steady'"):
        ph.ablation_depth(np.random.default_rng(0), tissue, shot, plane, np.zeros(3), np.array([0, 0, -1.0]), g, g, law="x")


def test_crater_shapes_differ_as_documented(shapes):
    """Figures of CASES (measured 01:50 UTC): default flat 0.17-0.22, fill 0.48-0.50, rim <= 0.07,
    axis 1.03-1.09; tophat flat up to 0.42, fill 0.50-0.65; steady fill 0.37-0.41; berm rim
    0.09-0.13; elliptic axis 1.13-1.36; shallow 0.14-0.42 mm deep; deep 0.58-1.27 mm."""

    def rng_(f, k):
        v = [s[k] for s in shapes[f]]
        return min(v), max(v)

    # Flat-top: flatter floor, fuller crater than the default, case by case.
    for a, b in zip(shapes["tophat"], shapes["default"]):
        assert a["fill"] > b["fill"] and a["flat"] >= b["flat"]
    assert rng_("tophat", "fill")[1] > 0.6
    # Steady state: a Gaussian-shaped (pointed, long-tailed) crater, emptier than the log law's.
    assert rng_("steady", "fill")[1] < rng_("default", "fill")[0] - 0.05
    # Berm: a rim of about 8 % of the depth (x 0.65-1.35 random texture), above the default's.
    assert rng_("berm", "rim")[0] > 0.08 and rng_("berm", "rim")[0] > rng_("default", "rim")[1]
    # Astigmatic spot: elongated footprint across the beam.
    assert rng_("elliptic", "axis")[0] > rng_("default", "axis")[1]
    for a, b in zip(shapes["elliptic"], shapes["default"]):
        assert a["axis"] > b["axis"] + 0.05  # measured: +0.078 at least
    # Energy: shallow / deep craters, case by case against the default.
    for lo, mid, hi in zip(shapes["shallow"], shapes["default"], shapes["deep"]):
        assert lo["depth"] < 0.5 * mid["depth"] and hi["depth"] > 1.3 * mid["depth"]
    assert rng_("shallow", "depth")[0] > 0.08


def test_tilted_and_curved_surfaces_are_as_documented():
    for t in _truths("tilted"):
        n = t.pre_surface.normal
        tilt = math.degrees(math.acos(n[2]))
        inc = math.degrees(math.acos(-float(t.incident_vector @ n)))
        assert 20.0 <= tilt <= 40.0 and inc <= 50.0
    for t in _truths("curved"):
        desc = t.pre_surface.description
        lo, hi = FAMILIES["curved"].curvature_radius_mm[desc["shape"]]
        assert lo <= desc["radius_mm"] <= hi
        # The cavity is aimed at the surface: its centre lies on it.
        assert t.center[2] == pytest.approx(float(t.pre_surface.z(t.center[0], t.center[1])), abs=1e-12)


def test_tissue_family_attenuates_the_oct_signal_faster():
    """Paired scans (same speckle and noise streams): the bulk 0.15-0.35 mm below the surface is
    darker in the 12 /mm tissue than in the 4.8 /mm phantom, by about 2 (12 - 4.8) x 0.2 mm x 4.34 dB."""
    out = {}
    for f in ("default", "tissue"):
        sim = simulate_cavity("agar-2.5-low", 2, settings=SPARSE, family=f)
        vol = sim.volume().astype(float)
        meta = sim.scan_meta
        dz = meta["axial_spacing_mm"]
        n = meta["refractive_index"]
        x = meta["origin_mm"][0] + meta["lateral_spacing_mm"] * np.arange(vol.shape[2])
        y = meta["origin_mm"][1] + meta["bscan_spacing_mm"] * np.arange(vol.shape[0])
        X, Y = np.meshgrid(x, y)
        r0 = (meta["origin_mm"][2] - sim.truth.post_surface_z(X, Y)) / dz
        vals = []
        for j in range(vol.shape[0]):
            for c in range(0, vol.shape[2], 4):
                a = int(r0[j, c] + 0.15 * n / dz)
                b = int(r0[j, c] + 0.35 * n / dz)
                if b < vol.shape[1]:
                    vals.append(vol[j, a:b, c].mean())
        out[f] = np.mean(vals) * 55.0 / 65535.0  # display units -> dB
    drop = 2 * (12.0 - 4.8) * 0.2 * 10 / math.log(10)
    assert out["default"] - out["tissue"] == pytest.approx(drop, rel=0.35)


def test_berm_post_surface_is_the_first_interface():
    """Brute force down a column: the first raised material over a folding berm (oblique beam)."""
    t = simulate_cavity("agar-0.5-high", 1, settings=family_settings("berm", SPARSE), family="berm").truth
    v = t.incident_vector
    rng = np.random.default_rng(0)
    r = rng.uniform(0.9, 1.4, 300)
    a = rng.uniform(0, 2 * math.pi, 300)
    x, y = t.center[0] + r * np.cos(a), t.center[1] + r * np.sin(a)
    z = t.post_surface_z(x, y)
    ts = np.linspace(-0.2, 0.0, 4001)
    err = []
    for xx, yy, zz in zip(x, y, z):
        if t.depth_at(xx, yy) > 0:
            continue
        g = np.minimum(t.depth_at(xx - ts * v[0], yy - ts * v[1]), 0.0) - ts
        k = int(np.argmax(g <= 0))
        ref = float(t.pre_surface.z(xx - ts[k] * v[0], yy - ts[k] * v[1])) + ts[k] * v[2]
        err.append(abs(ref - zz))
    assert len(err) > 100
    # 5e-5 mm grid of the brute force; the old fixed-point iteration was off by up to 0.02 mm here.
    assert max(err) < 1e-4


def test_families_fit_their_scan_window(tmp_path):
    """Every family's cavities fit the (widened) quick scans of both quick models."""
    for f in FAMILIES:
        if f == "default":
            continue
        s = family_settings(f, SPARSE)
        for m in ("agar-0.5-high", "agar-2.5-low"):
            for i in (1, 6):
                sim = simulate_cavity(m, i, settings=s, family=f)
                lo, hi = sim.info["surface_rows_range"]
                assert 0 < lo and hi < s.rows


def test_dataset_records_the_family(tmp_path):
    import json

    out = simulate_dataset(tmp_path / "ds", models=["agar-2.5-low"], quick=True, family="shallow", progress=False, workers=1)
    man = json.loads((out / "dataset.json").read_text())
    assert man["generator"]["family"] == "shallow"
    assert man["cavities"][0]["energy_J"] == pytest.approx(0.2 * 25.0)
    truth = json.loads((out / "agar-2.5-low" / "cavity-1" / "truth.json").read_text())
    assert truth["simulation"]["family"]["energy_scale"] == 0.2


# Per-family truth-vs-pipeline bounds. Measured at 02:00 UTC (seed 0, quick scans, model agar-2.5-low,
# `python -m cavityplan.experiments.families --models agar-2.5-low`), in the order
# (ROI IoU min, centre error max mm, normal error max deg, plane gap max mm, RMSE vs truth mm,
#  dice vs measured min, dice vs truth min):
MEASURED = {
    "default": (0.870, 0.028, 0.002, 0.0022, 0.0245, 0.927, 0.891),
    "tophat": (0.898, 0.076, 0.002, 0.0022, 0.0232, 0.927, 0.909),
    "steady": (0.802, 0.028, 0.002, 0.0022, 0.0218, 0.877, 0.787),
    "berm": (0.873, 0.020, 0.001, 0.0021, 0.0279, 0.944, 0.886),
    "elliptic": (0.863, 0.013, 0.001, 0.0022, 0.0420, 0.848, 0.829),
    "tilted": (0.865, 0.046, 0.298, 0.0257, 0.0208, 0.902, 0.898),
    "curved": (0.754, 0.036, 0.544, 0.0109, 0.0212, 0.918, 0.904),  # 3.6 mm field (02:16 UTC)
    "shallow": (0.808, 0.031, 0.002, 0.0022, 0.0100, 0.898, 0.867),
    "deep": (0.902, 0.026, 0.001, 0.0022, 0.0389, 0.944, 0.904),
    "tissue": (0.865, 0.029, 0.002, 0.0020, 0.0235, 0.923, 0.890),
    # A combination (02:16 UTC): a berm on a strongly curved phantom, both fixes at once.
    "berm+curved": (0.555, 0.022, 0.606, 0.0371, 0.0222, 0.936, 0.937),
}


@pytest.mark.parametrize("family", [pytest.param(f, marks=pytest.mark.slow) if f in ("tilted", "berm+curved") else f for f in MEASURED])
def test_pipeline_against_the_truth_per_family(family, tmp_path):
    """The whole pipeline (OCT reconstruction, automatic local surface, top-15 % centre, signed ROI
    tuples, H = 1 fit, Table I) on one model of each family, scored against the answer key.
    Bounds: the measured figure (MEASURED) with a margin of 3 points of IoU, 2 points of dice,
    1.5x the centre error, 2x the normal error (at least 0.01 deg), +3 um of plane gap and 1.25x
    the RMSE: room for numerical noise across machines, not for a stage that breaks (the
    failures these fixes removed cost 5-90 points: curved 9/12 cavities lost, berm -3 dice)."""
    from cavityplan.experiments.families import family_markdown, run_family

    roi, centre, normal, gap, rmse, dice, dice_t = MEASURED[family]
    run = run_family(family, tmp_path, models=["agar-2.5-low"])
    s = run["summary"]
    assert not (tmp_path / family).exists()  # the simulated set is removed unless keep=True
    assert family_markdown([run]).splitlines()[2].startswith(f"| {family} | ")
    assert run["cavities"][0]["error"] is None
    assert s["cavities"] == 6 and s["failures"] == 0 and s["skipped_models"] == 0 and s["test_cavities_scored"] == 3
    assert s["roi_iou_min"] > roi - 0.03
    assert s["center_err_mm_max"] < 1.5 * centre
    assert s["normal_err_deg_max"] < max(2 * normal, 0.01)
    assert s["plane_offset_mm_max_abs"] < gap + 0.003
    assert s["rmse_truth_mm"] < 1.25 * rmse
    assert s["dice_min"] > dice - 0.02 and s["dice_truth_min"] > dice_t - 0.02


def test_families_combine():
    from cavityplan.simulate.families import combine_families

    bc = get_family("berm+curved")
    assert bc.name == "berm+curved" and bc.tissue == FAMILIES["berm"].tissue
    assert bc.curvature_radius_mm == FAMILIES["curved"].curvature_radius_mm
    # Field widenings add up (berm 0.8 mm, curved 0.4 mm over 3.2 mm); windows multiply.
    assert bc.min_field_mm == pytest.approx(4.4) and bc.window_scale == pytest.approx(1.6)
    sd = get_family("steady+deep")
    assert sd.law == "steady" and sd.energy_scale == pytest.approx(2.2) and sd.window_scale == pytest.approx(1.3 * 1.6)
    assert get_family("shallow+deep").energy_scale == pytest.approx(0.44)
    assert get_family("default+berm") is FAMILIES["berm"]
    with pytest.raises(ValueError, match="sets beam.order to both 10.0 and 2.0"):
        get_family("tophat+steady")
    with pytest.raises(ValueError, match="tilted and curved both draw the pre-surface"):
        get_family("tilted+curved")
    with pytest.raises(ValueError, match="names a family twice"):
        combine_families(["berm", "berm"])
    with pytest.raises(ValueError, match="unknown family 'rim'"):
        get_family("berm+rim")
    t = simulate_cavity("agar-1.5-mid", 2, settings=family_settings(bc, SPARSE), family="berm+curved").truth
    assert t.simulation["family"]["name"] == "berm+curved" and t.pre_surface.kind == "height_map"
    assert -t.depth_map.min() > 0.08 * t.depth_map.max()


def test_cli_simulates_a_family(tmp_path, capsys):
    from cavityplan import cli

    out = tmp_path / "ds"
    assert cli.main(["simulate", str(out), "--quick", "--models", "agar-2.5-low", "--family", "shallow", "--no-progress", "--workers", "1"]) == 0
    assert "agar-2.5-low" in capsys.readouterr().out
    assert cli.main(["simulate", str(tmp_path / "x"), "--quick", "--family", "laser-x", "--no-progress"]) == 2
    assert "unknown family 'laser-x'" in capsys.readouterr().err


def test_family_script_prints_the_table_and_refuses_to_overwrite(tmp_path, capsys):
    import json

    from cavityplan.experiments import families as fx

    out = tmp_path / "fam.json"
    assert fx.main(["--families", "shallow", "--models", "agar-2.5-low", "--json", str(out), "--workdir", str(tmp_path / "w")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("| family | depth (mm) | fail |") and lines[2].startswith("| shallow | 0.13-0.15 | 0/6 |")
    runs = json.loads(out.read_text())
    assert runs[0]["family"] == "shallow" and len(runs[0]["cavities"]) == 6 and "table1" not in runs[0]
    assert (tmp_path / "w" / "shallow" / "dataset.json").exists()  # --workdir keeps the data
    assert fx.main(["--families", "shallow", "--json", str(out)]) == 2
    assert "exists; not overwriting" in capsys.readouterr().err
