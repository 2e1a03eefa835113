"""cavityplan: predict the 3-D cavity a surgical laser shot cuts, and plan the shot that cuts a wanted cavity.

Implements and extends Ma et al., "3D Laser-and-tissue Agnostic Data-driven
Method for Robotic Laser Surgical Planning" (arXiv 2305.01524). Units are mm;
z points up, out of the tissue; the incident vector points into it.
"""

from . import _core
from .dataset import CavityDataset, ProcessedCavity, process_cavity
from .fitting import LMSettings
from .heightmap import HeightMap, ResectionMetrics, load_height_map, resection_metrics
from .kinematics import LEVER, PredictedCavity, cavity_jacobian, normal_equations, predict_cavity
from .model import DepthModel, fit_depth_model
from .planning import PlanConstraints, PlanResult, PlanSettings, PlanStatus, plan, plan_many
from .resection import ResectionPlan, plan_resection, predict_shots
from .volume import (
    GridDepth,
    LaserPlane,
    RadialDepth,
    VolumeMetrics,
    depth_of_cut,
    laser_plane,
    measured_depth_field,
    volume_metrics,
)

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
