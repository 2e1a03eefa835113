"""cavityplan: predict the 3-D cavity a surgical laser shot cuts, and plan the shot that cuts a wanted cavity.

Implements and extends Ma et al., "3D Laser-and-tissue Agnostic Data-driven
Method for Robotic Laser Surgical Planning" (arXiv 2305.01524). Units are mm;
z points up, out of the tissue; the incident vector points into it.
"""

from . import _core
from .kinematics import LEVER, PredictedCavity, cavity_jacobian, normal_equations, predict_cavity
from .model import DepthModel
from .planning import PlanResult, plan, plan_many

__version__ = _core.__version__

__all__ = [
    "LEVER",
    "DepthModel",
    "PlanResult",
    "PredictedCavity",
    "cavity_jacobian",
    "normal_equations",
    "plan",
    "plan_many",
    "predict_cavity",
]
