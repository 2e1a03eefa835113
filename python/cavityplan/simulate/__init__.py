"""Phantom and OCT simulator with an answer key: the package's own source of realistic data.

Simulates the paper's experiment (three agarose phantoms x three shot energies x six
galvo-steered cavities), images each cavity as an OCT B-scan stack, and writes it in the
scan format of ``shared/spec/oct-scan-format.md`` with its answer key (``truth.json`` +
``truth_depth.npy``). See ``physics`` (ablation model), ``render`` (image formation),
``dataset`` (layout and files) and the README section "Simulator" for every parameter.
"""

from .dataset import (
    LASER_SETTINGS,
    MODELS,
    QUICK_LASER_SETTINGS,
    QUICK_MODELS,
    QUICK_SETTINGS,
    LaserSetting,
    Model,
    ScanSettings,
    SimulatedCavity,
    incident_vector_for,
    model_summary,
    simulate_cavity,
    simulate_dataset,
    write_cavity,
)
from .families import FAMILIES, Family, family_settings
from .heightmap_scan import HeightMapScanSettings, render_height_map_scan
from .multishot import FireResult, Phantom, SimShot, fire_plan, fire_shots, plan_shots
from .physics import BEAM, LASER, TISSUES
from .render import OctSettings
from .surfaces import HeightMapSurface, PlaneSurface
from .truth import Truth, read_truth

__all__ = [
    "BEAM",
    "FAMILIES",
    "LASER",
    "LASER_SETTINGS",
    "MODELS",
    "QUICK_LASER_SETTINGS",
    "QUICK_MODELS",
    "QUICK_SETTINGS",
    "TISSUES",
    "Family",
    "FireResult",
    "HeightMapScanSettings",
    "HeightMapSurface",
    "LaserSetting",
    "Model",
    "OctSettings",
    "Phantom",
    "PlaneSurface",
    "ScanSettings",
    "SimShot",
    "SimulatedCavity",
    "Truth",
    "family_settings",
    "fire_plan",
    "fire_shots",
    "incident_vector_for",
    "model_summary",
    "plan_shots",
    "read_truth",
    "render_height_map_scan",
    "simulate_cavity",
    "simulate_dataset",
    "write_cavity",
]
