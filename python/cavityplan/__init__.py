"""cavityplan: predict the 3-D cavity a surgical laser shot cuts, and plan the shot that cuts a wanted cavity.

Implements and extends Ma et al., "3D Laser-and-tissue Agnostic Data-driven
Method for Robotic Laser Surgical Planning" (arXiv 2305.01524). Units are mm;
z points up, out of the tissue; the incident vector points into it.
"""

from . import _core
from .dataset import CavityDataset, ProcessedCavity, process_cavity
from .fitting import LMSettings, fit_depth_model
from .kinematics import LEVER, PredictedCavity, cavity_jacobian, normal_equations, predict_cavity
from .model import DepthModel
from .planning import PlanResult, plan, plan_many

__version__ = _core.__version__

__all__ = [
    "CavityDataset",
    "DepthModel",
    "LEVER",
    "LMSettings",
    "PlanResult",
    "PredictedCavity",
    "ProcessedCavity",
    "cavity_jacobian",
    "fit_depth_model",
    "normal_equations",
    "plan",
    "plan_many",
    "predict_cavity",
    "process_cavity",
]
