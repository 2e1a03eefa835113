"""cavityplan: predict the 3-D cavity a surgical laser shot cuts, and plan the shot that cuts a wanted cavity.

Implements and extends Ma et al., "3D Laser-and-tissue Agnostic Data-driven
Method for Robotic Laser Surgical Planning" (arXiv 2305.01524). Units are mm;
z points up, out of the tissue; the incident vector points into it.
"""

from . import _core

# The public names, imported on first use (PEP 562): `import cavityplan` and the `cavityplan
# resect` CLI call load only what they use (the dataset and fitting modules, and what those
# import, cost ~0.1 s of a CLI call's start-up). `from cavityplan import X`, `cavityplan.X` and
# `dir(cavityplan)` work as before.
_LAZY = {
    "CavityDataset": "dataset",
    "ProcessedCavity": "dataset",
    "process_cavity": "dataset",
    "LMSettings": "fitting",
    "HeightMap": "heightmap",
    "ResectionMetrics": "heightmap",
    "load_height_map": "heightmap",
    "resection_metrics": "heightmap",
    "LEVER": "kinematics",
    "PredictedCavity": "kinematics",
    "cavity_jacobian": "kinematics",
    "normal_equations": "kinematics",
    "predict_cavity": "kinematics",
    "DepthModel": "model",
    "fit_depth_model": "model",
    "PlanConstraints": "planning",
    "PlanResult": "planning",
    "PlanSettings": "planning",
    "PlanStatus": "planning",
    "plan": "planning",
    "plan_many": "planning",
    "ResectionPlan": "resection",
    "plan_resection": "resection",
    "predict_shots": "resection",
    "GridDepth": "volume",
    "LaserPlane": "volume",
    "RadialDepth": "volume",
    "VolumeMetrics": "volume",
    "depth_of_cut": "volume",
    "laser_plane": "volume",
    "measured_depth_field": "volume",
    "volume_metrics": "volume",
}


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        # A submodule not imported yet (``cavityplan.dataset`` after a bare ``import cavityplan``).
        import importlib.util

        if not name.startswith("__") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
            import importlib

            return importlib.import_module(f"{__name__}.{name}")
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


__version__ = _core.__version__

__all__ = [
    "cavity_jacobian",
    "CavityDataset",
    "depth_of_cut",
    "DepthModel",
    "fit_depth_model",
    "GridDepth",
    "HeightMap",
    "laser_plane",
    "load_height_map",
    "LaserPlane",
    "LEVER",
    "LMSettings",
    "measured_depth_field",
    "normal_equations",
    "plan",
    "plan_many",
    "plan_resection",
    "PlanConstraints",
    "PlanResult",
    "PlanSettings",
    "PlanStatus",
    "predict_cavity",
    "predict_shots",
    "PredictedCavity",
    "process_cavity",
    "ProcessedCavity",
    "RadialDepth",
    "ResectionPlan",
    "resection_metrics",
    "ResectionMetrics",
    "volume_metrics",
    "VolumeMetrics",
]
