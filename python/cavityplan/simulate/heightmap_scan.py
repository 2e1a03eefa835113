"""OCT B-scan stack of any height map (a partly resected surface), as a surgeon's OCT between shots.

The image formation is the simulator's (:func:`cavityplan.simulate.render.render_bscan`):
each column an A-scan of the first air-tissue interface at the height map's
(bilinear) height, its slope at the lateral resolution, tissue backscatter below,
speckle, roll-off, noise and the same artefacts. The folder follows
``shared/spec/oct-scan-format.md``, so ``cavityplan reconstruct`` (and
:func:`cavityplan.oct.reconstruct`) read it back to a height map.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .._files import remove_written
from ..heightmap import load_height_map
from .multishot import _check_seed, resolve_tissue
from .render import OctSettings, render_stack, scan_header

__all__ = ["HeightMapScanSettings", "render_height_map_scan"]

SOURCE = "cavityplan.simulate.render_height_map_scan"
TRUTH_SURFACE_FILE = "truth_surface.npz"


@dataclass(frozen=True)
class HeightMapScanSettings:
    """Scan geometry for a height map (mm).

    Defaults: 20 um lateral, 40 um between B-scans, 7 um axial (the simulator's quick
    scans, with half their B-scan spacing so that a 1.3 mm crater spans 30 B-scans);
    a 6 x 6 mm field gives 300 columns x 150 B-scans. ``rows`` None: as many as the
    surface's relief plus ``top_margin_mm`` above and ``tail_mm`` of tissue below need.
    """

    lateral_spacing_mm: float = 0.020
    bscan_spacing_mm: float = 0.040
    axial_spacing_mm: float = 0.007
    rows: int | None = None
    top_margin_mm: float = 0.10
    tail_mm: float = 0.15
    bit_depth: int = 16
    oct: OctSettings = field(default_factory=lambda: OctSettings(axial_fwhm_mm=0.012, lateral_fwhm_mm=0.03))

    def validate(self) -> None:
        for name in ("lateral_spacing_mm", "bscan_spacing_mm", "axial_spacing_mm", "tail_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"HeightMapScanSettings.{name}: must be a number > 0, got {v!r}")
        if not (isinstance(self.top_margin_mm, (int, float)) and math.isfinite(self.top_margin_mm) and self.top_margin_mm >= 0):
            raise ValueError(f"HeightMapScanSettings.top_margin_mm: must be >= 0, got {self.top_margin_mm!r}")
        if self.rows is not None and (isinstance(self.rows, bool) or not isinstance(self.rows, int) or self.rows < 16):
            raise ValueError(f"HeightMapScanSettings.rows: must be None or an integer >= 16, got {self.rows!r}")
        if self.bit_depth not in (8, 16):
            raise ValueError(f"HeightMapScanSettings.bit_depth: expected 8 or 16, got {self.bit_depth!r}")
        self.oct.validate()


def _prepare(out: Path, overwrite: bool, inputs: list[Path]) -> None:
    for p in inputs:
        try:
            p.resolve().relative_to(out.resolve())
        except ValueError:
            continue
        raise ValueError(f"{out}: holds the input {p}; write the scan elsewhere (outputs never go inside inputs)")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        out.mkdir(parents=True, exist_ok=True)
        return
    if not overwrite:
        raise FileExistsError(f"{out}: exists and is not empty; not overwriting (pass overwrite=True / --overwrite)")
    try:
        meta = json.loads((out / "scan.json").read_text(encoding="utf-8"))
        ours = meta.get("labels", {}).get("source") == SOURCE
    except (OSError, ValueError, AttributeError, RecursionError):
        ours = False
    if not ours:
        raise FileExistsError(f"{out}: is not empty and holds no scan written by render_height_map_scan; refusing to overwrite it")
    # Remove only what a previous render wrote: the B-scans its scan.json lists (each kept inside
    # the folder by safe_relpath), scan.json and the truth surface; a user's other files stay.
    images = meta.get("images", [])
    files = [f for f in images if isinstance(f, str)] if isinstance(images, list) else []
    remove_written(out, files + [TRUTH_SURFACE_FILE, "scan.json"], field="images", source=out / "scan.json")


def render_height_map_scan(
    surface,
    out_dir,
    *,
    tissue,
    seed: int,
    overwrite: bool = False,
    settings: HeightMapScanSettings | None = None,
    reference=None,
    progress: bool = False,
) -> Path:
    """Writes the OCT B-scan stack of a height map as a scan folder.

    Parameters
    ----------
    surface : HeightMap, .npz path or (x, y, z) tuple
        The tissue surface (mm), finite everywhere; the scan covers its extent (columns
        along x every ``lateral_spacing_mm``, B-scans along y every ``bscan_spacing_mm``).
    out_dir : str or Path
        New or empty folder (or a previous render with ``overwrite``).
    tissue : str or Tissue
        Its group index and attenuation (``agar-1.5%`` ...).
    seed : int
        Non-negative; speckle, noise, gain and artefacts. Same inputs, same files.
    settings : HeightMapScanSettings, optional
    reference : HeightMap, .npz path or tuple, optional
        The pristine surface: columns more than 5 um below it are rendered as the rough
        ablated floor (fully developed speckle). Default: no column is ablated.
    progress : bool
        Progress bar over the B-scans.

    Returns
    -------
    Path
        ``out_dir``, holding ``scan.json``, ``bscans/*.png`` and ``truth_surface.npz``
        (the rendered surface on the image grid, the answer key; readers ignore it).

    Raises
    ------
    ValueError
        NaN heights, bad settings, a field smaller than 8 samples, an input inside ``out_dir``.
    FileExistsError
        ``out_dir`` not empty (and not a previous render to overwrite).
    """
    t0 = time.perf_counter()
    hm = load_height_map(surface, "surface")
    seed = _check_seed(seed)
    tis = resolve_tissue(tissue)
    s = settings or HeightMapScanSettings()
    if not isinstance(s, HeightMapScanSettings):
        raise TypeError(f"settings: expected a HeightMapScanSettings, got {type(s).__name__}")
    s.validate()
    nan = int(np.count_nonzero(~np.isfinite(hm.z)))
    if nan:
        raise ValueError(f"surface ({hm.source}): {nan} of {hm.z.size} heights are NaN; a scan needs a complete surface")
    ref = None if reference is None else load_height_map(reference, "reference")
    x0, x1, y0, y1 = hm.extent
    cols = int(math.floor((x1 - x0) / s.lateral_spacing_mm + 1e-9)) + 1
    nb = int(math.floor((y1 - y0) / s.bscan_spacing_mm + 1e-9)) + 1
    if cols < 8 or nb < 8:
        raise ValueError(f"surface ({hm.source}): a {x1 - x0:g} x {y1 - y0:g} mm field gives {cols} columns x {nb} B-scans; need at least 8 of each")
    xs = x0 + s.lateral_spacing_mm * np.arange(cols)
    ys = y0 + s.bscan_spacing_mm * np.arange(nb)
    X, Y = np.meshgrid(xs, ys)
    Z = hm.sample(X, Y)
    h = s.lateral_spacing_mm
    # Slope at the scale of the lateral resolution (as the single-shot simulator does).
    gx = np.gradient(Z, h, axis=1)
    gy = (hm.sample(X, np.clip(Y + h, y0, y1)) - hm.sample(X, np.clip(Y - h, y0, y1))) / (np.clip(Y + h, y0, y1) - np.clip(Y - h, y0, y1))
    slope = np.hypot(gx, gy)
    if ref is None:
        ablated = np.zeros(Z.shape, dtype=bool)
    else:
        zr = ref.sample(X, Y)
        ablated = np.isfinite(zr) & (Z < zr - 0.005)
    ss = np.random.SeedSequence([seed, 7])
    rr = np.random.default_rng(ss)
    origin_z = float(Z.max()) + s.top_margin_mm + float(rr.uniform(0.0, 0.03))
    n = tis.group_index
    need = (origin_z - float(Z.min())) / s.axial_spacing_mm + s.tail_mm * n / s.axial_spacing_mm
    rows = s.rows if s.rows is not None else max(64, int(math.ceil(need)) + 8)
    if need > rows:
        raise ValueError(f"HeightMapScanSettings.rows: {rows} rows x {s.axial_spacing_mm} mm cannot hold the surface's relief (needs {int(math.ceil(need))})")
    surface_rows = (origin_z - Z) / s.axial_spacing_mm
    out = Path(out_dir)
    inputs = [Path(p.source) for p in (hm, ref) if p is not None and Path(p.source).exists()]
    _prepare(out, overwrite, inputs)
    (out / "bscans").mkdir(exist_ok=True)
    images = [f"bscans/{j:04d}.png" for j in range(nb)]
    params = [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    from tqdm import tqdm

    _, bscans = render_stack(rr, ss, surface_rows, slope, ablated, rows=rows, scan=s, tissue=tis)
    for j, (img, _) in enumerate(tqdm(bscans(), total=nb, desc="rendering B-scans", unit="B-scan", disable=not progress)):
        if not cv2.imwrite(str(out / images[j]), img, params):
            raise OSError(f"{out / images[j]}: could not write")
    labels = {"tissue": tis.name, "source": SOURCE, "seed": seed, "surface": hm.source}
    meta = scan_header(s, [float(x0), float(y0), round(origin_z, 9)], n, images, labels=labels)
    np.savez_compressed(out / TRUTH_SURFACE_FILE, x=xs, y=ys, z=Z)
    (out / "scan.json").write_text(json.dumps(meta, indent=2) + "\n")
    render_height_map_scan.last_run = {"seconds": time.perf_counter() - t0, "columns": cols, "bscans": nb, "rows": rows}
    return out


render_height_map_scan.last_run = None
