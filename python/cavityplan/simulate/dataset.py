"""The simulated phantom dataset: 9 phantom-energy models x 6 cavities, as in the paper.

Layout (paper, "Data collection workflow" and its cavity map): on each phantom the
galvo mirrors aim 18 shots, one row of 6 per energy; the incident vector of a shot
is the direction from the galvo pivot, ``GALVO_HEIGHT_MM`` above the phantom centre,
to its target, which gives tilts from ~5 degrees (middle cavities of the middle row)
to ~30 degrees (corners). Odd cavities (1, 3, 5: training) and even ones (2, 4, 6:
testing) alternate along the row, so both halves span the tilt range.

Each cavity is imaged as its own OCT volume in its own frame (x along B-scans, y across,
z up; the field centred within 0.15 mm of the shot).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType

import cv2
import numpy as np

from .._files import (
    atomic_write,
    check_outputs,
    remove_written,
    replace_previous_run,
    safe_name,
    safe_relpath,
)
from .families import get_family
from .physics import BEAM, LASER, TISSUES, Tissue, ablation_depth, realise_shot
from .render import OctSettings, render_stack, scan_header
from .surfaces import curved_surface, tilted_plane
from .truth import DEPTH_FILE, PRE_SURFACE_FILE, TRUTH_FILE, Truth

__all__ = [
    "MODELS",
    "QUICK_MODELS",
    "QUICK_SETTINGS",
    "LASER_SETTINGS",
    "LaserSetting",
    "Model",
    "QUICK_LASER_SETTINGS",
    "ScanSettings",
    "SimulatedCavity",
    "incident_vector_for",
    "simulate_cavity",
    "simulate_dataset",
    "write_cavity",
]

ENERGIES_J = {"low": 25.0, "mid": 56.0, "high": 95.0}
#: Galvo pivot height above the phantom, mm, and the target layout (mm): with these,
#: tilts run from ~5 to ~30 degrees ("tilts up to about 30 degrees").
GALVO_HEIGHT_MM = 50.0
CAVITY_X_MM = (-25.0, -15.0, -5.0, 5.0, 15.0, 25.0)
ENERGY_ROW_Y_MM = {"low": -10.0, "mid": 0.0, "high": 10.0}
#: Targets are placed by hand/stage within this (uniform, mm) of the nominal layout.
LAYOUT_JITTER_MM = 0.8
CAVITIES_PER_MODEL = 6


@dataclass(frozen=True)
class LaserSetting:
    """One laser setting: a tissue (phantom) and a shot energy (``Model`` is its older name).

    In the package's vocabulary "model" means the fitted depth network; the simulator's
    phantom-energy groups are laser *settings* (``dataset.json`` keeps its spec'd key ``model``).
    """

    name: str
    tissue: Tissue
    energy_J: float
    level: str

    @property
    def tissue_label(self) -> str:
        return self.tissue.name


def _models() -> dict:
    out = {}
    for pct in ("0.5", "1.5", "2.5"):
        for level, e in ENERGIES_J.items():
            name = f"agar-{pct}-{level}"
            out[name] = LaserSetting(name, TISSUES[f"agar-{pct}%"], e, level)
    return out


#: The class's older name.
Model = LaserSetting


#: The nine models, in the paper's order; iterating gives the names.
MODELS = MappingProxyType(_models())
_MODEL_INDEX = {name: i for i, name in enumerate(MODELS)}
#: Models of the quick set: the shallowest-softest and the deepest-stiffest extremes.
QUICK_MODELS = ("agar-0.5-high", "agar-2.5-low")
#: The same registry and quick set under the package's vocabulary (laser settings, not models).
LASER_SETTINGS = MODELS
QUICK_LASER_SETTINGS = QUICK_MODELS


@dataclass(frozen=True)
class ScanSettings:
    """Scan geometry (mm) and file options; validated by :meth:`validate`.

    Defaults: 10 um lateral, 3.5 um axial (in air), 30 um between B-scans (the issue's
    typical spacings), a 3.2 mm square field (the 2 mm ROI plus the 30-degree
    footprint stretch and surface all round for the local plane fit), 512 rows.
    """

    field_mm: float = 3.2
    lateral_spacing_mm: float = 0.010
    bscan_spacing_mm: float = 0.030
    axial_spacing_mm: float = 0.0035
    rows: int = 512
    depth_step_mm: float = 0.010
    top_margin_mm: float = 0.10
    bit_depth: int = 16
    png_compression: int = 0
    oct: OctSettings = field(default_factory=OctSettings)

    @property
    def cols(self) -> int:
        return int(round(self.field_mm / self.lateral_spacing_mm))

    @property
    def n_bscans(self) -> int:
        return int(round(self.field_mm / self.bscan_spacing_mm))

    def validate(self) -> None:
        for name in ("field_mm", "lateral_spacing_mm", "bscan_spacing_mm", "axial_spacing_mm", "depth_step_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ScanSettings.{name}: must be a number > 0, got {v!r}")
        if not (isinstance(self.top_margin_mm, (int, float)) and math.isfinite(self.top_margin_mm) and self.top_margin_mm >= 0):
            raise ValueError(f"ScanSettings.top_margin_mm: must be >= 0, got {self.top_margin_mm!r}")
        if not isinstance(self.rows, int) or self.rows < 16:
            raise ValueError(f"ScanSettings.rows: must be an integer >= 16, got {self.rows!r}")
        if self.bit_depth not in (8, 16):
            raise ValueError(f"ScanSettings.bit_depth: expected 8 or 16, got {self.bit_depth!r}")
        if not (isinstance(self.png_compression, int) and 0 <= self.png_compression <= 9):
            raise ValueError(f"ScanSettings.png_compression: expected 0..9, got {self.png_compression!r}")
        for name in ("lateral_spacing_mm", "bscan_spacing_mm", "depth_step_mm"):
            if self.field_mm / getattr(self, name) < 8:
                raise ValueError(f"ScanSettings.{name}: {getattr(self, name)} mm leaves fewer than 8 samples across the {self.field_mm} mm field")
        if self.field_mm < 1.0:
            raise ValueError(f"ScanSettings.field_mm: {self.field_mm} mm cannot hold a 1-2 mm cavity")
        self.oct.validate()


#: Small volumes for tests: 20 um lateral, 80 um between B-scans, 7 um axial, 256 rows.
QUICK_SETTINGS = ScanSettings(
    lateral_spacing_mm=0.020,
    bscan_spacing_mm=0.080,
    axial_spacing_mm=0.007,
    rows=256,
    depth_step_mm=0.020,
    oct=OctSettings(axial_fwhm_mm=0.012, lateral_fwhm_mm=0.03),
)


def _model(name) -> Model:
    if not isinstance(name, str):
        raise TypeError(f"models: expected model names (str), got {type(name).__name__} {name!r}")
    if name not in MODELS:
        raise ValueError(f"models: unknown model {name!r}; known models are {', '.join(MODELS)}")
    return MODELS[name]


def _check_index(index) -> int:
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 1 <= int(index) <= CAVITIES_PER_MODEL:
        raise ValueError(f"index: expected a cavity number 1..{CAVITIES_PER_MODEL}, got {index!r}")
    return int(index)


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    return int(seed)


def incident_vector_for(model: str, index: int, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unit incident vector of cavity ``index`` of ``model`` from the galvo layout.

    Returns ``(v, target_xy)``; with ``rng`` the target is jittered by up to
    ``LAYOUT_JITTER_MM``.
    """
    m = _model(model)
    i = _check_index(index)
    target = np.array([CAVITY_X_MM[i - 1], ENERGY_ROW_Y_MM[m.level]])
    if rng is not None:
        target = target + rng.uniform(-LAYOUT_JITTER_MM, LAYOUT_JITTER_MM, 2)
    v = np.array([target[0], target[1], -GALVO_HEIGHT_MM])
    return v / np.linalg.norm(v), target


@dataclass
class SimulatedCavity:
    """One simulated cavity, before writing: truth, scan metadata and a B-scan renderer.

    ``truth.simulation["artifacts"]["saturated_columns"]`` ({B-scan: [columns]}) fills in
    as the B-scans are rendered (:func:`write_cavity` writes truth.json after them).
    """

    model: Model
    index: int
    truth: Truth
    scan_meta: dict
    settings: ScanSettings
    info: dict
    _render: object = field(repr=False, default=None)

    def bscans(self):
        """Yields the B-scans (rows, cols) in order (uint16, or uint8 for 8-bit)."""
        yield from self._render()

    def volume(self) -> np.ndarray:
        """All B-scans stacked, shape (n_bscans, rows, cols)."""
        return np.stack(list(self.bscans()))


_SURFACES = ("plane", "curved")


def simulate_cavity(
    model: str,
    index: int,
    *,
    seed: int = 0,
    surface: str = "plane",
    settings: ScanSettings | None = None,
    family: str = "default",
) -> SimulatedCavity:
    """Simulates one cavity: the shot, its answer key and (lazily) its OCT volume.

    Parameters
    ----------
    model : str
        One of :data:`MODELS` (``agar-{0.5,1.5,2.5}-{low,mid,high}``).
    index : int
        Cavity number 1..6 (its place in the galvo layout).
    seed : int
        Non-negative; the cavity's random streams derive from (seed, model, index, surface)
        only, so any subset of a dataset is reproducible on its own.
    surface : {"plane", "curved"}
        Pre-ablation surface: a slightly tilted plane (the paper) or a curved one.
    settings : ScanSettings, optional
        Some families need a wider field or a deeper window: see
        :func:`cavityplan.simulate.families.family_settings`.
    family : str
        The ablation/phantom physics (:data:`cavityplan.simulate.families.FAMILIES`):
        ``"default"`` or an alternative (flat-top beam, steady-state law, berm, elliptical
        spot, strongly tilted or curved surface, shallow, deep, another tissue). Families
        with their own surface (``tilted``, ``curved``) need ``surface="plane"`` here.

    Raises
    ------
    ValueError
        Unknown model, index out of 1..6, negative seed, unknown surface or family,
        invalid settings, a field too small for the cavity or too few rows for its depth.
    """
    m = _model(model)
    i = _check_index(index)
    seed = _check_seed(seed)
    if surface not in _SURFACES:
        raise ValueError(f"surface: expected 'plane' or 'curved', got {surface!r}")
    s = settings or ScanSettings()
    if not isinstance(s, ScanSettings):
        raise TypeError(f"settings: expected a ScanSettings, got {type(s).__name__}")
    s.validate()
    fam = get_family(family)
    if surface != "plane" and (fam.plane_tilt_deg is not None or fam.curvature_radius_mm is not None):
        raise ValueError(f"surface: family {fam.name!r} draws its own pre-surface; pass surface='plane', got {surface!r}")
    # Every family draws from the same streams (layout jitter, surface, noise, artefacts), so
    # families compare paired: what differs between them is the physics alone.
    ss = np.random.SeedSequence([seed, _MODEL_INDEX[m.name], i, _SURFACES.index(surface)])
    phys_ss, surf_ss, render_ss = ss.spawn(3)
    rng = np.random.default_rng(phys_ss)
    srng = np.random.default_rng(surf_ss)

    v, target = incident_vector_for(m.name, i, rng)
    cols, nb = s.cols, s.n_bscans
    x0 = y0 = -0.5 * s.field_mm
    xs_img = x0 + s.lateral_spacing_mm * np.arange(cols)
    ys_img = y0 + s.bscan_spacing_mm * np.arange(nb)
    tissue, beam, laser = fam.apply(m.tissue, BEAM, LASER)
    if fam.curvature_radius_mm is not None:
        surf = curved_surface(srng, xs_img, ys_img, radii=fam.curvature_radius_mm)
    elif fam.plane_tilt_deg is not None:
        lo, hi = fam.plane_tilt_deg
        for _ in range(200):
            surf = tilted_plane(srng, hi, min_tilt_deg=lo)
            inc = math.degrees(math.acos(min(1.0, -float(v @ surf.normal))))
            if (fam.max_incidence_deg is None or inc <= fam.max_incidence_deg) and (fam.min_incidence_deg is None or inc >= fam.min_incidence_deg):
                break
        else:
            raise ValueError(
                f"family {fam.name!r}: no plane tilt of {lo}-{hi} deg meets the beam at {fam.min_incidence_deg or 0}-{fam.max_incidence_deg} deg"
            )
    elif surface == "plane":
        surf = tilted_plane(srng)
    else:
        surf = curved_surface(srng, xs_img, ys_img)
    energy = m.energy_J * fam.energy_scale
    cxy = rng.uniform(-0.15, 0.15, 2)
    center = np.array([cxy[0], cxy[1], float(surf.z(cxy[0], cxy[1]))])
    x1 = float(max(xs_img[-1], ys_img[-1]))
    nd = int(math.floor((x1 - x0) / s.depth_step_mm + 1e-9)) + 1
    xs_d = x0 + s.depth_step_mm * np.arange(nd)
    shot = realise_shot(rng, tissue, energy, laser, beam)
    depth, info = ablation_depth(rng, tissue, shot, surf, center, v, xs_d, xs_d, laser=laser, law=fam.law)
    edge = np.concatenate([depth[0], depth[-1], depth[:, 0], depth[:, -1]])
    if np.any(np.abs(edge) > 1e-4):
        raise ValueError(
            f"ScanSettings.field_mm: the {s.field_mm} mm field is too small for cavity {i} of {m.name} "
            f"(its footprint reaches the edge of the scan)"
        )
    truth = Truth(center=center, incident_vector=v, pre_surface=surf, depth_map=depth, x0=x0, y0=y0, step=s.depth_step_mm)
    XI, YI = np.meshgrid(xs_img, ys_img)
    Zpost = truth.post_surface_z(XI, YI)
    origin_z = float(Zpost.max()) + s.top_margin_mm + float(rng.uniform(0.0, 0.03))
    n = tissue.group_index
    tail_mm = 0.15  # physical tissue to keep visible below the deepest floor
    need = (origin_z - float(Zpost.min())) / s.axial_spacing_mm + tail_mm * n / s.axial_spacing_mm
    if need > s.rows:
        raise ValueError(
            f"ScanSettings.rows: {s.rows} rows x {s.axial_spacing_mm} mm cannot hold cavity {i} of {m.name} "
            f"(needs {int(math.ceil(need))} rows: surface relief + depth + {tail_mm} mm of tissue below)"
        )
    # Slope at the scale of the lateral resolution (not of the B-scan spacing).
    h = s.lateral_spacing_mm
    gx = np.gradient(Zpost, s.lateral_spacing_mm, axis=1)
    gy = (truth.post_surface_z(XI, YI + h) - truth.post_surface_z(XI, YI - h)) / (2 * h)
    slope = np.hypot(gx, gy)
    ablated = truth.depth_at(XI, YI) > 0.005
    surface_rows = (origin_z - Zpost) / s.axial_spacing_mm
    ref_row, bscans = render_stack(np.random.default_rng(render_ss), render_ss, surface_rows, slope, ablated, rows=s.rows, scan=s, tissue=tissue)
    saturated: dict[int, list[int]] = {}

    def render():
        for j, (img, sat) in enumerate(bscans()):
            if sat:
                saturated[j] = sat
            yield img

    tilt = math.degrees(math.acos(-float(v[2])))
    info = dict(info)
    info.update(
        model=m.name,
        index=i,
        tilt_deg=tilt,
        surface_rows_range=[float(surface_rows.min()), float(surface_rows.max())],
    )
    truth.simulation = {
        "generator": "cavityplan.simulate",
        "model": m.name,
        "tissue": m.tissue.name,
        "energy_J": energy,
        "index": i,
        "seed": seed,
        "surface": surface,
        "family": fam.to_json(),
        "layout": {"galvo_height_mm": GALVO_HEIGHT_MM, "target_mm": [float(t) for t in target]},
        "shot": shot.to_json(),
        "summary": {k: (round(v_, 6) if isinstance(v_, float) else v_) for k, v_ in info.items()},
        "artifacts": {"reference_line_row": ref_row, "saturated_columns": saturated},
    }
    labels = {
        "tissue": m.tissue.name,
        "energy_J": energy,
        "cavity_index": i,
        "model": m.name,
        "surface": surface,
        "family": fam.name,
        "source": "cavityplan.simulate",
        "seed": seed,
    }
    images = [f"bscans/{j:04d}.png" for j in range(nb)]
    meta = scan_header(s, [x0, y0, round(origin_z, 9)], n, images, laser={"incident_vector": [float(c) for c in v]}, labels=labels)
    return SimulatedCavity(m, i, truth, meta, s, info, render)


def write_cavity(folder, sim: SimulatedCavity, keep_bscan: int | None = None) -> dict:
    """Writes one simulated cavity as a scan folder (scan.json, bscans/, truth.json, truth_depth.npy).

    Parameters
    ----------
    folder : str or Path
        Folder to write into (created); none of the files it writes may exist (others may).
    keep_bscan : int, optional
        Also return that B-scan (for previews).

    Returns
    -------
    dict
        ``info`` of the cavity, plus ``"bscan"`` when ``keep_bscan`` is given.

    Raises
    ------
    FileExistsError
        If one of the files it writes (:func:`cavity_files`) exists already.
    """
    d = Path(folder)
    if d.exists() and not d.is_dir():
        raise FileExistsError(f"{d}: exists and is not a folder")
    # Every output checked before the first is written; other files in the folder stay.
    check_outputs([d / f for f in cavity_files(sim.settings)], overwrite=False)
    (d / "bscans").mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_PNG_COMPRESSION, sim.settings.png_compression, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    kept = None
    for j, img in enumerate(sim.bscans()):
        name = d / sim.scan_meta["images"][j]
        if not cv2.imwrite(str(name), img, params):
            raise OSError(f"{name}: could not write")
        if keep_bscan is not None and j == keep_bscan:
            kept = img
    (d / "scan.json").write_text(json.dumps(sim.scan_meta, indent=2) + "\n")
    sim.truth.write(d)
    out = dict(sim.info)
    if kept is not None:
        out["bscan"] = kept
    return out


# ----------------------------------------------------------------------------- the dataset


def cavity_files(settings: ScanSettings) -> list[str]:
    """The files :func:`write_cavity` writes into a cavity folder (relative names)."""
    return [f"bscans/{j:04d}.png" for j in range(settings.n_bscans)] + ["scan.json", TRUTH_FILE, DEPTH_FILE, PRE_SURFACE_FILE]


def _run_files(names, settings: ScanSettings, preview: bool) -> list[str]:
    """Every file a :func:`simulate_dataset` run may write, relative to its output folder."""
    files = [f"{n}/cavity-{i}/{f}" for n in names for i in range(1, CAVITIES_PER_MODEL + 1) for f in cavity_files(settings)]
    if preview:
        files += [f"preview/{n}-{kind}.png" for n in names for kind in ("bscans", "depth")]
    return files + ["dataset.json"]


def _legacy_files(out: Path, obj: dict, manifest: Path) -> list[str]:
    """The files a simulator run wrote, for a manifest from before ``generator.files``: the
    simulator's own names in each listed cavity folder (B-scans as its scan.json lists them)."""
    files: list[str] = []
    models = set()
    for i, c in enumerate(obj.get("cavities", [])):
        rel = c.get("path") if isinstance(c, dict) else None
        folder = safe_relpath(out, rel, field=f"cavities[{i}].path", source=manifest)
        base = folder.relative_to(out).as_posix()
        images = []
        try:
            meta = json.loads((folder / "scan.json").read_text(encoding="utf-8"))
            images = [f for f in meta.get("images", []) if isinstance(f, str)]
        except (OSError, ValueError, AttributeError, RecursionError):
            pass
        for f in images:
            safe_relpath(folder, f, field="images", source=folder / "scan.json")
        files += [f"{base}/{f}" for f in images + ["scan.json", TRUTH_FILE, DEPTH_FILE, PRE_SURFACE_FILE]]
        if isinstance(c.get("model"), str):
            models.add(c["model"])
    files += [f"preview/{safe_name(m, field='model', source=manifest)}-{k}.png" for m in sorted(models) for k in ("bscans", "depth")]
    return files


def _prepare_output(out: Path, overwrite: bool) -> None:
    replace_previous_run(
        out,
        overwrite,
        manifest="dataset.json",
        fmt="cavity-dataset",
        generator="cavityplan.simulate",
        replaces="a simulated dataset",
        legacy=lambda obj: _legacy_files(out, obj, out / "dataset.json"),
    )


def _task(args):
    out, model, index, seed, surface, settings, family = args
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    sim = simulate_cavity(model, index, seed=seed, surface=surface, settings=settings, family=family)
    info = write_cavity(Path(out) / model / f"cavity-{index}", sim, keep_bscan=sim.settings.n_bscans // 2)
    info["depth_map"] = sim.truth.depth_map.astype(np.float32)
    info["extent"] = [sim.truth.x0, sim.truth.grid_x[-1], sim.truth.y0, sim.truth.grid_y[-1]]
    info["spacing"] = (sim.settings.lateral_spacing_mm, sim.settings.axial_spacing_mm)
    info["seconds"] = time.perf_counter() - t0
    return info


def simulate_dataset(
    out,
    *,
    seed: int = 0,
    models=None,
    quick: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    surface: str = "plane",
    workers: int | None = None,
    preview: bool = False,
    settings: ScanSettings | None = None,
    family: str = "default",
) -> Path:
    """Simulates the phantom dataset and writes it in the scan format.

    Writes ``out/dataset.json`` and ``out/<model>/cavity-<i>/`` (i = 1..6) scan folders
    with ``scan.json`` (incident vector known, centre not given), ``bscans/*.png``
    (16-bit), ``truth.json`` and ``truth_depth.npy`` (``shared/spec/oct-scan-format.md``).

    Parameters
    ----------
    out : str or Path
        Output folder: new or empty (or a previous simulated dataset with ``overwrite``).
    seed : int
        Non-negative; same seed, same files (whatever ``workers``).
    models : sequence of str, optional
        Model names (default: all nine; with ``quick``: :data:`QUICK_MODELS`).
    quick : bool
        Small volumes (:data:`QUICK_SETTINGS`) for tests: a few seconds in all.
    overwrite : bool
        Replace a dataset previously written by the simulator in ``out``.
    progress : bool
        Show a progress bar.
    surface : {"plane", "curved"}
    workers : int, optional
        Processes (default: up to 2, the cores available).
    preview : bool
        Also write ``out/preview/<model>-bscans.png`` and ``<model>-depth.png``.
    settings : ScanSettings, optional
        Overrides the scan settings (``quick`` then only changes the default models).
        Without it, the default (or quick) settings are widened/deepened as the family
        needs (:func:`cavityplan.simulate.families.family_settings`).
    family : str
        Ablation/phantom physics (:data:`cavityplan.simulate.families.FAMILIES`).

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    ValueError
        Unknown model names, a negative seed, an unknown surface, impossible settings.
    FileExistsError
        ``out`` exists and is not empty (and is not a simulated dataset to overwrite).

    A run that fails part-way (e.g. settings too small for one model's cavities) removes
    the model folders it wrote and writes no ``dataset.json``.
    """
    seed = _check_seed(seed)
    if surface not in _SURFACES:
        raise ValueError(f"surface: expected 'plane' or 'curved', got {surface!r}")
    if models is None:
        names = list(QUICK_MODELS if quick else MODELS)
    else:
        if isinstance(models, str):
            models = [models]
        names = [_model(n).name for n in models]
        if not names:
            raise ValueError("models: empty list; give at least one model name")
        if len(set(names)) != len(names):
            raise ValueError(f"models: duplicate model names in {names}")
    fam = get_family(family)
    if surface != "plane" and (fam.plane_tilt_deg is not None or fam.curvature_radius_mm is not None):
        raise ValueError(f"surface: family {fam.name!r} draws its own pre-surface; pass surface='plane', got {surface!r}")
    if settings is not None:
        s = settings
    else:
        from .families import family_settings

        s = family_settings(fam, QUICK_SETTINGS if quick else ScanSettings())
    if not isinstance(s, ScanSettings):
        raise TypeError(f"settings: expected a ScanSettings, got {type(s).__name__}")
    s.validate()
    if workers is None:
        workers = max(1, min(2, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)))
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected a positive integer, got {workers!r}")
    out = Path(out)
    _prepare_output(out, overwrite)
    tasks = [(str(out), name, i, seed, surface, s, fam.name) for name in names for i in range(1, CAVITIES_PER_MODEL + 1)]
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc="simulating cavities", unit="cavity", disable=not progress)
    results = {}
    t0 = time.perf_counter()
    try:
        if workers == 1 or len(tasks) == 1:
            for t in tasks:
                results[(t[1], t[2])] = _task(t)
                bar.update(1)
        else:
            import multiprocessing as mp

            # forkserver: a worker forked from this process inherits OpenCV's thread pool mid-use
            # (after any parallel cv2 call here) and can deadlock in its cv2.setNumThreads(1).
            ctx = mp.get_context("forkserver") if "forkserver" in mp.get_all_start_methods() else mp.get_context()
            with ctx.Pool(min(workers, len(tasks))) as pool:
                for info in pool.imap_unordered(_task, tasks):
                    results[(info["model"], info["index"])] = info
                    bar.update(1)
    except BaseException:
        # Leave no half-written dataset behind: remove the files this run wrote (nothing else).
        remove_written(out, _run_files(names, s, preview=False))
        raise
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    cavities = []
    for name in names:
        m = MODELS[name]
        for i in range(1, CAVITIES_PER_MODEL + 1):
            cavities.append({"path": f"{name}/cavity-{i}", "model": name, "tissue": m.tissue.name, "energy_J": m.energy_J * fam.energy_scale, "index": i})
    manifest = {
        "format": "cavity-dataset",
        "version": 1,
        "cavities": cavities,
        "generator": {
            "name": "cavityplan.simulate",
            "seed": seed,
            "surface": surface,
            "quick": bool(quick),
            "family": fam.name,
            # What --overwrite may remove later (and only this).
            "files": _run_files(names, s, preview),
        },
    }
    atomic_write(out / "dataset.json", json.dumps(manifest, indent=2) + "\n")
    if preview:
        from .preview import write_previews

        write_previews(out / "preview", names, results)
    simulate_dataset.last_run = {"seconds": wall, "cavities": len(tasks), "results": {k: _summary(v) for k, v in results.items()}}
    return out


def _summary(info: dict) -> dict:
    return {k: v for k, v in info.items() if k not in ("bscan", "depth_map")}


simulate_dataset.last_run = None


def model_summary(results: dict) -> dict:
    """Per model: (min, max) of depth and diameter over its cavities, from ``last_run['results']``."""
    out: dict = {}
    for (name, _i), info in sorted(results.items()):
        e = out.setdefault(name, {"depth_mm": [], "diameter_mm": [], "tilt_deg": []})
        e["depth_mm"].append(info["max_depth_mm"])
        e["diameter_mm"].append(info["diameter_mm"])
        e["tilt_deg"].append(info["tilt_deg"])
    return out


def with_settings(settings: ScanSettings, **changes) -> ScanSettings:
    """A copy of ``settings`` with fields changed (validated)."""
    s = replace(settings, **changes)
    s.validate()
    return s
