"""Slope-aware depth model study (issue 15): ``python -m cavityplan.experiments.slope``.

Three questions, on the simulator and on a second, independent physics:

1. **Absorption length.** Per laser setting, the slope term's l is fitted from the 6
   cavities of an ordinary single-shot dataset (galvo tilts ~5-30 degrees on near-level
   phantoms) (a) per setting (:func:`cavityplan.fitting.fit_absorption_length` through
   ``fit_depth_model(cos_theta=)``), (b) pooled over the nine settings of the laser
   (:func:`cavityplan.fitting.fit_absorption_lengths_pooled`), and (c) per setting with 6
   calibration cavities added (``--family calibration``: incidence 30-60 degrees); all are
   compared with the simulator's own effective length (``Tissue.effective_length`` of the
   shot's exposure, recorded in ``truth.json``).
2. **Sequences of overlapping shots.** Vertical shots with centres drawn uniformly inside a
   disc of 0.8 mm diameter are fired on a flat phantom by the multi-shot simulator
   (:func:`cavityplan.simulate.fire_shots`) and predicted by :func:`cavityplan.predict_shots`
   with the variants of :data:`VARIANTS`: the plain radial model (l = 0), the slope-aware
   model with l per setting / pooled / with calibration / the simulator's true l, and the
   pooled and true-l models with the slope averaged over the lateral scale sigma = l
   (``normal_scale_mm``, see ``docs/slope-model.md``). Score: removal dice of the predicted
   against the simulated surface (``resection_metrics(pre, simulated, target=predicted)``).
3. **Generalisation.** The same on :func:`reference_fire`, a second physics written here
   independently of the simulator: Gaussian beam, blow-off law with an absorption length
   that does not change with the energy, fluence per area falling with the cosine of the
   node-scale incidence, no lateral heat spread, rim, roughness or threshold field.

The single-shot tuples come from the simulator's answer key (``truth_depth.npy``: depth of
cut along v_c of the pre-surface grid, within 1 mm of the beam axis, 660 sampled per cavity),
not from OCT reconstructions: this isolates the depth model from the OCT pipeline (the
reproduce run fits the same estimator on reconstructed scans). The incidence cosine of a
cavity is -v_c . n with n the normal of its pre-surface plane.

Writes ``OUT/slope.json``, ``OUT/slope.md`` and ``OUT/slope-dice.png``; the fitted models
(and the single-shot tuples) are kept in ``OUT/models`` and reused by a later run there.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

SHOTS = (1, 5, 10, 20)
DISC_DIAMETER_MM = 0.8
VARIANTS = ("plain", "slope", "pooled", "pooled+scale", "slope+calibration", "true l", "true l+scale")
#: Variants whose l comes from ordinary single-shot data only (the issue's target case).
ORDINARY = ("plain", "slope", "pooled", "pooled+scale")


def truth_tuples(setting: str, index: int, *, seed: int, family: str = "default", roi: float = 1.0, n: int = 660):
    """(s, d, cos_theta, true l) of one simulated cavity's answer key (see the module docstring)."""
    from ..simulate import simulate_cavity
    from ..simulate.dataset import ScanSettings
    from ..simulate.families import family_settings

    t = simulate_cavity(setting, index, seed=seed, family=family, settings=family_settings(family, ScanSettings())).truth
    p = t.pre_points()
    v = np.asarray(t.incident_vector, float)
    w = p - np.asarray(t.center, float)
    s = np.linalg.norm(w - np.outer(w @ v, v), axis=1)
    d = t.depth_map.ravel()
    keep = np.flatnonzero(s <= roi)
    rng = np.random.default_rng([seed, index, 17])
    pick = np.sort(rng.choice(keep, size=min(n, keep.size), replace=False))
    cos = float(-(v @ np.asarray(t.pre_surface.normal, float)))
    return s[pick], d[pick], cos, float(t.simulation["shot"]["effective_length_mm"])


def fit_setting(setting: str, *, seed: int, hidden: int = 1, calibration: bool = True) -> dict:
    """Plain and slope-aware models of one setting, with and without calibration shots.

    ``out["tuples"]`` holds the ordinary cavities' (s, d, groups, cos_theta).
    """
    from .. import fit_depth_model

    rows = []
    for fam, idx in [("default", i) for i in range(1, 7)] + ([("calibration", i) for i in range(1, 7)] if calibration else []):
        s, d, c, ell = truth_tuples(setting, idx, seed=seed, family=fam)
        rows.append((fam, idx, s, d, c, ell))

    def stack(fams):
        sel = [r for r in rows if r[0] in fams]
        s = np.concatenate([r[2] for r in sel])
        d = np.concatenate([r[3] for r in sel])
        g = np.concatenate([np.full(r[2].size, k) for k, r in enumerate(sel)])
        c = np.concatenate([np.full(r[2].size, r[4]) for r in sel])
        return s, d, g, c

    s, d, g, c = stack({"default"})
    out = {"setting": setting, "true_l_mm": rows[0][5], "ordinary_incidence_deg": [math.degrees(math.acos(r[4])) for r in rows if r[0] == "default"]}
    out["tuples"] = (s, d, g, c)
    out["plain"] = fit_depth_model(s, d, hidden, groups=g, seed=seed, restarts=3)
    out["slope"] = fit_depth_model(s, d, hidden, groups=g, cos_theta=c, seed=seed, restarts=3)
    if calibration:
        s2, d2, g2, c2 = stack({"default", "calibration"})
        out["slope+calibration"] = fit_depth_model(s2, d2, hidden, groups=g2, cos_theta=c2, seed=seed, restarts=3)
        out["calibration_incidence_deg"] = [math.degrees(math.acos(r[4])) for r in rows if r[0] == "calibration"]
    return out


def _with_l(model, ell: float, scale: float = 0.0):
    return model.with_slope_term(absorption_length_mm=ell, normal_scale_mm=scale)


def refit_at_normal_incidence(tuples, ell: float, *, seed: int = 0, hidden: int = 1):
    """f refitted on the depths brought to normal incidence (``d - l ln cos`` where d > 0),
    as ``fit_depth_model(cos_theta=)`` does with its own l; carries l."""
    from .. import fit_depth_model

    s, d, g, c = tuples
    d_flat = np.where(d > 0, d - ell * np.log(c), d)
    return fit_depth_model(s, d_flat, hidden, groups=g, seed=seed, restarts=3).with_slope_term(absorption_length_mm=ell)


def predict_variants(models: dict, pre, centers, sim) -> dict:
    """Removal dice and floor error of each model's prediction against the fired surface."""
    from .. import predict_shots, resection_metrics

    v = np.array([0.0, 0.0, -1.0])
    shots = [(c, v, 0) for c in centers]
    out = {"dice": {}, "floor_error_mm": {}}
    for name, m in models.items():
        if m is None:
            continue
        pred = predict_shots(pre, shots, [m])
        met = resection_metrics(pre, sim, target=pred)
        out["dice"][name] = met.dice
        out["sim_removed_mm3"] = met.removed_mm3
        # deepest point, robust to single-node spikes: the 0.5th percentile of the height
        out["floor_error_mm"][name] = float(np.nanpercentile(pred.z, 0.5) - np.nanpercentile(sim.z, 0.5))
    return out


def sequence_centers(n_shots: int, seed: int) -> np.ndarray:
    """Shot centres uniform in the disc of :data:`DISC_DIAMETER_MM` (seeded)."""
    rng = np.random.default_rng([seed, n_shots, 5])
    r = 0.5 * DISC_DIAMETER_MM * np.sqrt(rng.uniform(0, 1, n_shots))
    a = rng.uniform(0, 2 * math.pi, n_shots)
    return np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros(n_shots)])


def flat_phantom(half_width: float = 2.2, step: float = 0.02):
    from .. import HeightMap

    g = np.arange(-half_width, half_width + 0.5 * step, step)
    return HeightMap(g, g, np.zeros((g.size, g.size)), source="flat phantom")


def sequence_scores(models: dict, setting: str, n_shots: int, seed: int) -> dict:
    """Removal dice of each variant's prediction against one simulated sequence."""
    from ..simulate import SimShot, fire_shots

    centers = sequence_centers(n_shots, seed)
    pre = flat_phantom()
    v = np.array([0.0, 0.0, -1.0])
    sim = fire_shots(pre, [SimShot(c, v, setting) for c in centers], seed=seed).post
    return {"shots": n_shots, "seed": seed, **predict_variants(models, pre, centers, sim)}


def profile_ratio_check(fits: dict, settings) -> dict:
    """Do the crater profiles of one laser give the ratios of the l_i? Fits the binned mean
    profiles D_i(s) (0.02 mm bins, where D_i >= 0.3 max D_i) as a_i + k_i q(s / lambda_i)
    with one even polynomial q(x) = sum_m c_m x^(2m), m = 1..4, for all settings; without
    (lambda_i = 1) and with the lateral stretch. Returns k_i / k_ref against l_i / l_ref
    (ref: the middle setting)."""
    from scipy.optimize import least_squares

    bins = np.linspace(0.0, 1.0, 51)
    bc = 0.5 * (bins[1:] + bins[:-1])
    prof, ls = [], []
    for st in settings:
        s, d = fits[st]["tuples"][0], fits[st]["tuples"][1]
        k = np.clip(np.digitize(s, bins) - 1, 0, 49)
        prof.append([float(d[k == j].mean()) if np.any(k == j) else np.nan for j in range(50)])
        ls.append(fits[st]["true_l_mm"])
    P, L = np.array(prof), np.array(ls)
    n, ref = len(settings), len(settings) // 2
    mask = np.isfinite(P) & (P >= 0.3 * np.nanmax(P, axis=1, keepdims=True))
    P0 = np.where(np.isfinite(P), P, 0.0)

    def model(p, stretch):
        a, k = p[:n], np.exp(p[n : 2 * n] - p[n + ref])
        lam = np.exp(p[2 * n : 3 * n] - p[2 * n + ref]) if stretch else np.ones(n)
        c = p[3 * n :] if stretch else p[2 * n :]
        x = (bc[None, :] / lam[:, None]) ** 2
        return a[:, None] + k[:, None] * sum(c[m] * x ** (m + 1) for m in range(len(c)))

    out = {"settings": list(settings), "true_ratio": (L / L[ref]).tolist()}
    for stretch in (False, True):
        p0 = np.concatenate([P0[:, 0], np.zeros(n), np.zeros(n) if stretch else [], [-1.0, 0.0, 0.0, 0.0]])
        r = least_squares(lambda p, st=stretch: ((model(p, st) - P0) * mask).ravel(), p0)
        k = np.exp(r.x[n : 2 * n] - r.x[n + ref])
        out["stretch" if stretch else "shared"] = (k / (L / L[ref]) - 1.0).tolist()
    return out


# ----------------------------------------------------------------------------- second physics

#: The reference physics' settings: (absorption length mm, energy J) per name. l does not
#: change with the energy here (unlike the simulator's, which grows with the exposure time).
REFERENCE_SETTINGS = {f"ref-{t}-{e}": (ell, energy) for t, ell in (("a", 0.16), ("b", 0.135), ("c", 0.11)) for e, energy in (("low", 25.0), ("mid", 56.0), ("high", 95.0))}
#: Gaussian beam 1/e^2 radius (mm) and threshold energy density: F_th / (coupled energy) per
#: mm^2 such that ln(F0 / F_th) = ln(E / REFERENCE_E_TH) at normal incidence.
REFERENCE_W_MM = 0.5
REFERENCE_E_TH = 1.2
REFERENCE_ENERGY_RMS = 0.05


def _reference_log_ratio(energy, jitter, cos_inc, rho):
    """ln(F / F_th) of the reference physics at beam-frame distance rho (mm)."""
    return np.log(energy * jitter / REFERENCE_E_TH) + np.log(np.clip(cos_inc, 1e-6, 1.0)) - 2.0 * rho**2 / REFERENCE_W_MM**2


def reference_tuples(name: str, *, seed: int, n_cavities: int = 6, n: int = 660):
    """An ordinary single-shot set of the reference physics: cavities on planes at galvo
    tilts 5-30 degrees; (s, d, groups, cos_theta) with s across the beam (mm)."""
    ell, energy = REFERENCE_SETTINGS[name]
    rng = np.random.default_rng([seed, list(REFERENCE_SETTINGS).index(name), 91])
    out = [], [], [], []
    for i in range(n_cavities):
        cos = math.cos(math.radians(rng.uniform(5.0, 30.0)))
        jit = max(0.5, 1.0 + REFERENCE_ENERGY_RMS * rng.standard_normal())
        s = np.sqrt(rng.uniform(0.0, 1.0, n))  # uniform over the 1 mm disc
        q = _reference_log_ratio(energy, jit, cos, s)
        d = np.where(q > 0, ell * q, 0.0) + 0.003 * rng.standard_normal(n)
        for a, b in zip(out, (s, d, np.full(n, i), np.full(n, cos))):
            a.append(b)
    return tuple(np.concatenate(a) for a in out)


def reference_fire(surface, centers, name: str, *, seed: int):
    """Vertical shots fired one after the other in the reference physics: each cuts
    ``l ln(F / F_th)`` along the beam where positive, with the fluence per area
    ``E jitter cos(theta) P(rho)`` and theta from central differences of the current surface."""
    ell, energy = REFERENCE_SETTINGS[name]
    rng = np.random.default_rng([seed, len(centers), 77])
    X, Y = surface.grid()
    z = np.array(surface.z, float)
    for c in centers:
        gy, gx = np.gradient(z, surface.dy, surface.dx)
        cos = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
        jit = max(0.5, 1.0 + REFERENCE_ENERGY_RMS * rng.standard_normal())
        q = _reference_log_ratio(energy, jit, cos, np.hypot(X - c[0], Y - c[1]))
        z = z - np.where(q > 0, ell * q, 0.0)
    return surface.with_z(z)


def reference_study(*, seeds=(0, 1, 2), shots=SHOTS, sequence_settings=("ref-a-mid", "ref-b-high", "ref-c-low"), progress: bool = True) -> dict:
    """Fits from the reference physics' ordinary sets and its sequences (question 3)."""
    from tqdm import tqdm

    from .. import fit_depth_model
    from ..fitting import fit_absorption_lengths_pooled

    sets, fits = {}, {}
    for name in tqdm(REFERENCE_SETTINGS, desc="reference fits", disable=not progress):
        s, d, g, c = reference_tuples(name, seed=0)
        fits[name] = {"plain": fit_depth_model(s, d, 1, groups=g, seed=0, restarts=3), "slope": fit_depth_model(s, d, 1, groups=g, cos_theta=c, seed=0, restarts=3)}
        sets[name] = (fits[name]["plain"], s, d, g, c)
    pooled = fit_absorption_lengths_pooled(sets)
    l_rows = []
    for name, (ell, energy) in REFERENCE_SETTINGS.items():
        est = fits[name]["slope"].fit_info_["slope"]
        pe = pooled["settings"][name]
        l_rows.append({"setting": name, "true_l_mm": ell, "energy_J": energy, "slope": {"raw_mm": est["raw_mm"], "se_mm": est["se_mm"]}, "pooled": {"raw_mm": pe["raw_mm"], "se_mm": pe["se_mm"]}})
    seq = []
    jobs = [(st, n, sd) for st in sequence_settings for n in shots for sd in seeds]
    models_of = {}
    for st in sequence_settings:
        ell = REFERENCE_SETTINGS[st][0]
        lp = pooled["settings"][st]["absorption_length_mm"]
        pm = refit_at_normal_incidence(sets[st][1:], lp)
        models_of[st] = {"plain": fits[st]["plain"], "slope": fits[st]["slope"], "pooled": pm, "pooled+scale": _with_l(pm, lp, lp), "true l": _with_l(pm, ell), "true l+scale": _with_l(pm, ell, ell)}
    for st, n, sd in tqdm(jobs, desc="reference sequences", disable=not progress):
        pre = flat_phantom()
        centers = sequence_centers(n, sd)
        sim = reference_fire(pre, centers, st, seed=sd)
        seq.append({"setting": st, "shots": n, "seed": sd, **predict_variants(models_of[st], pre, centers, sim)})
    return {"absorption_length": l_rows, "pooled": {k: v for k, v in pooled.items() if k != "settings"}, "sequences": seq, "mean_dice": summarise(seq, shots), "settings": list(sequence_settings), "seeds": list(seeds)}


# ----------------------------------------------------------------------------- study


def _cached_fit(st: str, folder: Path | None) -> dict:
    """fit_setting(st), kept as model files (and the ordinary tuples) in ``folder``."""
    from .. import DepthModel

    keys = ("plain", "slope", "slope+calibration")
    if folder is not None:
        meta = folder / f"{st}.json"
        tup = folder / f"{st}-tuples.npz"
        if meta.exists() and tup.exists():
            f = json.loads(meta.read_text())
            for k in keys:
                f[k] = DepthModel.load(folder / f"{st}-{k}.json")
            with np.load(tup) as z:
                f["tuples"] = tuple(z[k] for k in ("s", "d", "groups", "cos_theta"))
            return f
    f = fit_setting(st, seed=0)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        for k in keys:
            f[k].save(folder / f"{st}-{k}.json", overwrite=True)
        np.savez_compressed(tup, **dict(zip(("s", "d", "groups", "cos_theta"), f["tuples"])))
        meta.write_text(json.dumps({k: v for k, v in f.items() if k not in keys and k != "tuples"}))
    return f


def _cached_model(path: Path | None, make):
    from .. import DepthModel

    if path is not None and path.exists():
        return DepthModel.load(path)
    m = make()
    if path is not None:
        m.save(path, overwrite=True)
    return m


def summarise(seq: list, shots) -> dict:
    """Mean, minimum and mean floor error per shot count and variant."""
    summary = {}
    for n in shots:
        rows = [r for r in seq if r["shots"] == n]
        names = [v for v in VARIANTS if v in rows[0]["dice"]]
        summary[str(n)] = {v: float(np.mean([r["dice"][v] for r in rows])) for v in names}
        summary[str(n)]["min"] = {v: float(np.min([r["dice"][v] for r in rows])) for v in names}
        summary[str(n)]["floor_error_mm"] = {v: float(np.mean([r["floor_error_mm"][v] for r in rows])) for v in names}
    return summary


def dataset_seed_study(dataset_seeds, *, l_settings, settings, seeds, shots=(5, 10), folder: Path | None = None, progress: bool = True) -> list[dict]:
    """The pooled estimate from other ordinary datasets (simulator seeds): its error per
    setting and the sequence dice of the models it gives (how much the study's one dataset
    was luck)."""
    from tqdm import tqdm

    from .. import fit_depth_model
    from ..fitting import fit_absorption_lengths_pooled

    out = []
    for ds in dataset_seeds:
        sets, true_l = {}, {}
        for st in tqdm(l_settings, desc=f"fits of dataset seed {ds}", disable=not progress):
            rows = [truth_tuples(st, i, seed=ds) for i in range(1, 7)]
            s = np.concatenate([r[0] for r in rows])
            d = np.concatenate([r[1] for r in rows])
            g = np.concatenate([np.full(r[0].size, k) for k, r in enumerate(rows)])
            c = np.concatenate([np.full(r[0].size, r[2]) for r in rows])
            path = folder / f"seed{ds}-{st}-plain.json" if folder is not None else None
            m = _cached_model(path, lambda s=s, d=d, g=g: fit_depth_model(s, d, 1, groups=g, seed=0, restarts=3))
            sets[st] = (m, s, d, g, c)
            true_l[st] = rows[0][3]
        pooled = fit_absorption_lengths_pooled(sets)
        err = {st: pooled["settings"][st]["raw_mm"] / true_l[st] - 1.0 for st in l_settings}
        seq = []
        for st in settings:
            lp = pooled["settings"][st]["absorption_length_mm"]
            pm = refit_at_normal_incidence(sets[st][1:], lp)
            models = {"pooled": pm, "pooled+scale": _with_l(pm, lp, lp)}
            for n in shots:
                for sd in seeds:
                    seq.append({"setting": st, **sequence_scores(models, st, n, sd)})
        out.append({"dataset_seed": int(ds), "lambda": pooled["lambda_raw"], "lambda_se": pooled["lambda_se"], "relative_error": err, "relative_se": pooled["lambda_se"] / pooled["lambda_raw"] if pooled["lambda_raw"] > 0 else None, "mean_dice": summarise(seq, shots)})
    return out


def load_average():
    from .provenance import load_average as la

    return la()


def run(*, settings=("agar-0.5-mid", "agar-1.5-high", "agar-2.5-low"), seeds=(0, 1, 2), shots=SHOTS, l_settings=None, progress: bool = True, fits_dir=None, reference: bool = True, dataset_seeds=()) -> dict:
    """The whole study; see the module docstring. ``fits_dir`` keeps the fitted models."""
    from tqdm import tqdm

    from ..fitting import fit_absorption_lengths_pooled
    from ..simulate import MODELS
    from .provenance import provenance

    prov = provenance()
    l_settings = list(MODELS) if l_settings is None else list(l_settings)
    t0 = time.perf_counter()
    fits = {}
    folder = Path(fits_dir) if fits_dir is not None else None
    for st in tqdm(sorted(set(l_settings) | set(settings)), desc="fit", disable=not progress):
        fits[st] = _cached_fit(st, folder)
    pooled = fit_absorption_lengths_pooled({st: (fits[st]["plain"], *fits[st]["tuples"]) for st in l_settings})
    l_rows = []
    for st in l_settings:
        f = fits[st]
        row = {"setting": st, "true_l_mm": f["true_l_mm"]}
        for key in ("slope", "slope+calibration"):
            est = f[key].fit_info_["slope"]
            row[key] = {"l_mm": est["absorption_length_mm"], "raw_mm": est["raw_mm"], "se_mm": est["se_mm"], "n_cavities": est["n_cavities"]}
        pe = pooled["settings"][st]
        row["pooled"] = {"l_mm": pe["absorption_length_mm"], "raw_mm": pe["raw_mm"], "se_mm": pe["se_mm"], "peak_depth_mm": pe["peak_depth_mm"], "lambda_per_setting": pe["lambda_per_setting"]}
        l_rows.append(row)
    models_of = {}
    for st in settings:
        f = fits[st]
        lp = pooled["settings"][st]["absorption_length_mm"] if st in pooled["settings"] else None
        pm = None
        if lp is not None:
            pm = _cached_model(folder / f"{st}-pooled.json" if folder is not None else None, lambda f=f, lp=lp: refit_at_normal_incidence(f["tuples"], lp))
            if abs(pm.absorption_length_mm - lp) > 1e-12:  # a cache from another pooled estimate
                pm = refit_at_normal_incidence(f["tuples"], lp)
                if folder is not None:
                    pm.save(folder / f"{st}-pooled.json", overwrite=True)
        ell = f["true_l_mm"]
        models_of[st] = {
            "plain": f["plain"],
            "slope": f["slope"],
            "pooled": pm,
            "pooled+scale": _with_l(pm, lp, lp) if pm is not None else None,
            "slope+calibration": f.get("slope+calibration"),
            "true l": _with_l(f["slope"], ell),
            "true l+scale": _with_l(f["slope"], ell, ell),
        }
    seq = []
    jobs = [(st, n, sd) for st in settings for n in shots for sd in seeds]
    for st, n, sd in tqdm(jobs, desc="sequences", disable=not progress):
        seq.append({"setting": st, **sequence_scores(models_of[st], st, n, sd)})
    res = {
        "fresnel": fresnel_check(),
        "profile_ratios": profile_ratio_check(fits, l_settings),
        "absorption_length": l_rows,
        "pooled": {k: v for k, v in pooled.items() if k != "settings"},
        "sequences": seq,
        "mean_dice": summarise(seq, shots),
        "settings": list(settings),
        "seeds": list(seeds),
    }
    if dataset_seeds:
        res["dataset_seeds"] = dataset_seed_study(dataset_seeds, l_settings=l_settings, settings=settings, seeds=seeds, folder=folder, progress=progress)
    if reference:
        res["reference"] = reference_study(seeds=seeds, shots=shots, progress=progress)
    res["seconds"] = time.perf_counter() - t0
    res["provenance"] = prov
    res["load_average_end"] = load_average()
    return res


def fresnel_check(angles=(0, 20, 30, 40, 50, 60, 70)) -> list[dict]:
    """ln cos theta beside ln(T(theta)/T(0)) of water at 10.6 um (the simulator's Fresnel factor):
    how much of the angle dependence the slope term's ln cos leaves out."""
    from ..simulate.physics import fresnel_transmission

    t0 = float(fresnel_transmission(1.0))
    return [{"deg": a, "ln_cos": math.log(math.cos(math.radians(a))), "ln_T_rel": math.log(float(fresnel_transmission(math.cos(math.radians(a)))) / t0)} for a in angles]


def _dice_tables(title: str, summary: dict) -> list[str]:
    names = [v for v in VARIANTS if v in next(iter(summary.values()))]
    lines = [title, "", "| shots | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for n, row in summary.items():
        lines.append(f"| {n} | " + " | ".join(f"{row[v]:.3f} ({row['min'][v]:.3f})" for v in names) + " |")
    lines += ["", "Floor error (mm): 0.5th percentile of the predicted height minus that of the fired one (negative: predicted too deep), mean:", ""]
    lines += ["| shots | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for n, row in summary.items():
        lines.append(f"| {n} | " + " | ".join(f"{row['floor_error_mm'][v]:+.3f}" for v in names) + " |")
    return lines + [""]


def markdown(res: dict) -> str:
    pl = res["pooled"]
    from .provenance import markdown_stamp

    stamp = [markdown_stamp(res["provenance"], load_after=res.get("load_average_end")).strip(), f"Wall time {res['seconds']:.0f} s.", ""] if "provenance" in res else []
    lines = ["# Slope-aware depth model: study", "", *stamp, "Absorption length l per setting (mm): simulator's own value; fitted from 6 ordinary cavities per setting; pooled over the ordinary cavities of all settings; per setting with 6 calibration cavities (30-60 deg); raw (unclipped) value +- one standard error.", ""]
    lines += ["| setting | true l | ordinary, per setting | ordinary, pooled | + calibration |", "|---|---|---|---|---|"]
    for r in res["absorption_length"]:
        a, p, b = r["slope"], r["pooled"], r["slope+calibration"]
        lines.append(f"| {r['setting']} | {r['true_l_mm']:.3f} | {a['raw_mm']:.3f} +- {a['se_mm']:.3f} | {p['raw_mm']:.3f} +- {p['se_mm']:.3f} | {b['raw_mm']:.3f} +- {b['se_mm']:.3f} |")
    lines += ["", "Peak depth over true l (d0 / l = ln(F0/F_th) of the blow-off law; the pooled fit takes it common): " + ", ".join(f"{r['setting']} {r['pooled']['peak_depth_mm'] / r['true_l_mm']:.2f}" for r in res["absorption_length"]) + "."]
    pr = res.get("profile_ratios")
    if pr:
        lines += ["", "Profile-shape ratios (one beam term q for all settings; error of k_i/k_ref against l_i/l_ref): shared q " + ", ".join(f"{100 * e:+.0f} %" for e in pr["shared"]) + "; with a lateral stretch " + ", ".join(f"{100 * e:+.0f} %" for e in pr["stretch"]) + "."]
    lines += ["", f"Pooled: Lambda = 1/ln(F0/F_th) = {pl['lambda_raw']:.4f} +- {pl['lambda_se']:.4f} ({pl['n_cavities']} cavities, {pl['n_settings']} settings, {pl['dof']} dof, ln cos spread {pl['ln_cos_spread']:.3f}).", ""]
    lines += _dice_tables(f"Removal dice (predicted vs simulated), mean (minimum) over settings {', '.join(res['settings'])} and seeds {res['seeds']}:", res["mean_dice"])
    if res.get("dataset_seeds"):
        lines += ["Pooled estimate from other ordinary datasets (simulator seeds; dataset seed 0 is the one above): error of l per setting, and the removal dice at 5 / 10 shots of the models it gives (same sequences):", ""]
        lines += ["| dataset seed | Lambda +- SE | error of l over the settings | pooled: dice 5 / 10 | pooled+scale: dice 5 / 10 |", "|---|---|---|---|---|"]
        for r in res["dataset_seeds"]:
            e = list(r["relative_error"].values())
            md = r["mean_dice"]
            lines.append(f"| {r['dataset_seed']} | {r['lambda']:.3f} +- {r['lambda_se']:.3f} | {100 * min(e):+.0f} % .. {100 * max(e):+.0f} % | {md['5']['pooled']:.3f} / {md['10']['pooled']:.3f} | {md['5']['pooled+scale']:.3f} / {md['10']['pooled+scale']:.3f} |")
        lines.append("")
    ref = res.get("reference")
    if ref:
        lines += ["## Second physics (reference_fire: Gaussian beam, l independent of energy, node-scale incidence, no heat spread)", ""]
        lines += ["| setting | true l | ordinary, per setting | ordinary, pooled |", "|---|---|---|---|"]
        for r in ref["absorption_length"]:
            lines.append(f"| {r['setting']} | {r['true_l_mm']:.3f} | {r['slope']['raw_mm']:.3f} +- {r['slope']['se_mm']:.3f} | {r['pooled']['raw_mm']:.3f} +- {r['pooled']['se_mm']:.3f} |")
        lines += [""]
        lines += _dice_tables(f"Removal dice (predicted vs fired), mean (minimum) over {', '.join(ref['settings'])} and seeds {ref['seeds']}:", ref["mean_dice"])
    lines += ["Fresnel transmission of water at 10.6 um beside the obliquity term (left out of the model):", "", "| incidence (deg) | ln cos | ln T/T(0) |", "|---|---|---|"]
    for r in res.get("fresnel", []):
        lines.append(f"| {r['deg']} | {r['ln_cos']:.4f} | {r['ln_T_rel']:.4f} |")
    lines.append("")
    return "\n".join(lines)


def figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("simulator", res["mean_dice"])] + ([("second physics", res["reference"]["mean_dice"])] if res.get("reference") else [])
    fig, ax = plt.subplots(1, len(panels) + 1, figsize=(4.2 * (len(panels) + 1), 3.6))
    for a, (title, summ) in zip(ax, panels):
        ns = [int(n) for n in summ]
        for v in VARIANTS:
            if v not in summ[str(ns[0])]:
                continue
            a.plot(ns, [summ[str(n)][v] for n in ns], "o-" if v in ORDINARY else "s--", ms=3.5, label=v, color=f"C{VARIANTS.index(v)}")
        a.axhline(0.92, color="0.7", lw=0.8, ls="--")
        a.axhline(0.88, color="0.7", lw=0.8, ls=":")
        a.set_xlabel("overlapping vertical shots")
        a.set_ylabel("removal dice, predicted vs fired")
        a.set_title(title, fontsize=9)
    ax[0].legend(fontsize=6.5)
    rows = res["absorption_length"]
    x = np.arange(len(rows))
    b = ax[-1]
    b.plot(x, [r["true_l_mm"] for r in rows], "k_", ms=14, mew=2, label="simulator")
    for key, off, lab in (("slope", -0.2, "ordinary, per setting"), ("pooled", 0.0, "ordinary, pooled"), ("slope+calibration", 0.2, "+ calibration")):
        b.errorbar(x + off, [r[key]["raw_mm"] for r in rows], yerr=[r[key]["se_mm"] for r in rows], fmt="o", ms=3.5, label=lab)
    b.set_xticks(x, [r["setting"].replace("agar-", "") for r in rows], rotation=60, fontsize=7)
    b.set_ylabel("absorption length l (mm)")
    b.legend(fontsize=6.5)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cavityplan.experiments.slope", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="slope-study", help="output folder (created)")
    p.add_argument("--quick", action="store_true", help="one setting, one seed, l for 3 settings")
    p.add_argument("--overwrite", action="store_true", help="replace this study's outputs in --out")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-reference", action="store_true", help="skip the second physics")
    p.add_argument("--dataset-seeds", type=int, nargs="*", default=[], metavar="SEED", help="also pool l from the ordinary datasets of these simulator seeds (9 fits each, ~2-3 min per seed)")
    p.add_argument("--fits-only", action="store_true", help="only fit (and keep in OUT/models) the single-shot models")
    a = p.parse_args(argv)
    out = Path(a.out)
    files = [out / n for n in ("slope.json", "slope.md", "slope-dice.png")]
    if any(f.exists() for f in files) and not (a.overwrite or a.fits_only):
        raise SystemExit(f"{out}: holds a previous study's outputs; pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    kw = dict(settings=("agar-1.5-mid",), seeds=(0,), l_settings=("agar-0.5-mid", "agar-1.5-mid", "agar-2.5-mid")) if a.quick else {}
    if a.fits_only:
        from ..simulate import MODELS

        for st in kw.get("l_settings", MODELS):
            _cached_fit(st, out / "models")
        return 0
    res = run(progress=not a.no_progress, fits_dir=out / "models", reference=not a.no_reference, dataset_seeds=a.dataset_seeds, **kw)
    files[0].write_text(json.dumps(res, indent=1))
    files[1].write_text(markdown(res))
    figure(res, files[2])
    print(markdown(res))
    print(f"({res['seconds']:.0f} s) -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
