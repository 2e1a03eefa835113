"""Laser planning: the configuration X = (p_c, v_c) whose predicted cavity matches a target.

Solves (spec section 4, the paper's "IK" summed over the surface)::

    min_X  F(X) = sum_k |q_k(X; p_k) - q*_k|^2
    s.t.   A1 X + b1 = 0        (default: p_c,z fixed at the start's z, the paper's A1, b1)
           A X + b <= 0         (bounds and linear limits on p_c and v_c)

with a projected Gauss-Newton method in the Rust core: each iteration takes J^T J and J^T r
from one pass over the points, solves the damped Gauss-Newton QP on the step under the linear
constraints (Clarabel, only when a constraint could become active), and accepts it by a
trust-region ratio with Levenberg-Marquardt damping. Runs that end on the no-crater plateau
(|v_c| collapsing, or the crater pushed off the point cloud) are detected and restarted from
data-driven starts; a plateau is never reported as success.

The keywords are written once, in :class:`PlanSettings` (how to solve) and
:class:`PlanConstraints` (what X may be); :func:`plan` and :func:`plan_many` take either the
objects (``settings=``, ``constraints=``) or their fields as keywords (which build them, or
change a given object). :class:`PlanResult` and the two option classes live in the Rust core.

Units: mm. v_c points into the tissue; in ``mode="free"`` it is a free 3-vector (its norm
scales the cut, as in the paper), in ``mode="unit"`` it stays a unit vector.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from . import _core
from ._core import PlanConstraints, PlanResult, PlanSettings
from .model import DepthModel

__all__ = [
    "PlanConstraints",
    "PlanResult",
    "PlanSettings",
    "PlanStatus",
    "default_bounds",
    "plan",
    "plan_many",
]

#: Half-width (mm) of the default box on p_c,x and p_c,y around the surface centre.
CENTER_HALF_WIDTH = 2.0  # the core's planner::problem::CENTER_HALF_WIDTH


class PlanStatus(IntEnum):
    """How a plan ended (``PlanResult.status``; scipy style: 0 is success, the text is in
    ``PlanResult.message``). ``str(status)`` is the lower-case name (``"converged"``)."""

    #: The convergence test holds (projected gradient or step at the rounding floor) off the
    #: no-crater plateau. The only status with ``success``.
    CONVERGED = 0
    #: An iteration limit stopped the plan: ``max_iter`` (all runs) or ``max_iter_run`` (one
    #: run); the message says which.
    MAX_ITERATIONS = 1
    #: Ended on the no-crater plateau (|v_c| collapsed, the crater pushed off the cloud, or a
    #: cost close to that of predicting no crater): not a solution.
    PLATEAU = 2
    #: No acceptable step away from a stationary point (damping at its limit).
    STALLED = 3
    #: The constraints admit no point; x is NaN.
    INFEASIBLE = 4
    #: Non-finite cost at the start, or a QP failure without fallback.
    NUMERICAL_FAILURE = 5
    #: Over 100 iterations the cost fell by less than a relative 1e-5 and the projected
    #: gradient did not halve (so even a huge limit ends).
    NO_PROGRESS = 6

    def __str__(self) -> str:
        return self.name.lower()

    def __format__(self, spec: str) -> str:
        return format(str(self), spec)


def default_bounds(pre_points) -> tuple[np.ndarray, np.ndarray]:
    """The paper's box: p_c,x and p_c,y within +-2 mm of the surface centre (the mean of the
    points' x, y), p_c,z free (the equality holds it), v_c in [-1, 1]^3.

    Returns ``(lower, upper)``, each (6,), with +-inf where there is no bound.
    """
    p = np.asarray(pre_points, dtype=np.float64)
    c = p.reshape(-1, 3)[:, :2].mean(axis=0)
    lo = np.array([c[0] - CENTER_HALF_WIDTH, c[1] - CENTER_HALF_WIDTH, -np.inf, -1.0, -1.0, -1.0])
    hi = np.array([c[0] + CENTER_HALF_WIDTH, c[1] + CENTER_HALF_WIDTH, np.inf, 1.0, 1.0, 1.0])
    return lo, hi


_SETTINGS = frozenset(PlanSettings._fields)
_CONSTRAINTS = frozenset(PlanConstraints._fields)


def _net(model):
    if not isinstance(model, DepthModel):
        raise TypeError(f"model: expected a cavityplan.DepthModel, got {type(model).__name__}")
    return model._net


def _with_options(fn, constraints, settings, options):
    """Splits keyword options into settings and constraint fields and builds (or changes) the
    objects; an unknown keyword is a TypeError naming it."""
    s_kw, c_kw = {}, {}
    for k, v in options.items():
        if k in _SETTINGS:
            s_kw[k] = v
        elif k in _CONSTRAINTS:
            c_kw[k] = v
        else:
            raise TypeError(
                f"{fn}() got an unexpected keyword argument {k!r} (settings: {', '.join(PlanSettings._fields)};"
                f" constraints: {', '.join(PlanConstraints._fields)})"
            )
    if s_kw:
        settings = PlanSettings(**s_kw) if settings is None else settings.replace(**s_kw)
    if c_kw:
        constraints = (
            PlanConstraints(**c_kw) if constraints is None else constraints.replace(**c_kw)
        )
    return constraints, settings


def plan(
    pre_points,
    targets,
    model,
    x0,
    *,
    constraints: PlanConstraints | None = None,
    settings: PlanSettings | None = None,
    trace: bool = False,
    **options,
) -> PlanResult:
    """Plans the laser configuration whose predicted cavity matches ``targets``.

    Parameters
    ----------
    pre_points : array_like, shape (M, 3)
        Pre-ablation surface points p_k (mm).
    targets : array_like, shape (M, 3)
        Target points q*_k, one per p_k (mm).
    model : DepthModel
    x0 : array_like, shape (6,)
        Start (p_c, v_c). A start outside the constraints is first projected onto them.
    constraints : PlanConstraints, optional
        What X may be (default ``PlanConstraints()``: p_c,z fixed at ``x0[2]``, the paper's
        box around the surface). See :class:`PlanConstraints` for the fields
        ``center_z``, ``center_bounds``, ``direction_bounds``, ``equality``, ``inequalities``.
    settings : PlanSettings, optional
        How to solve (default ``PlanSettings()``). See :class:`PlanSettings` for the fields
        ``mode``, ``tol``, ``gtol``, ``max_iter`` (iterations of the whole plan),
        ``max_iter_run`` (of one local run), ``recover``, ``max_restarts``,
        ``suspicious_ratio``, ``plateau_ratio``, ``collapse_ratio``, ``mu0``, ``coarse``.
    trace : bool
        Also return ``iterates`` (n, 6): every accepted point of every run.
    **options
        Any field of :class:`PlanSettings` or :class:`PlanConstraints` as a keyword
        (``plan(..., center_z=0.0, max_iter=50)``): builds the object, or changes the one given.

    Returns
    -------
    PlanResult
        ``x``, ``center``, ``direction``, ``success``, ``status`` (:class:`PlanStatus`),
        ``message``, ``nit``, ``nfev``, ``cost``, ``grad_norm``, ``constraint_violation``,
        ``flat_cost``, ``restarts``, ``qp_solves``, ``time_s`` (attributes and items).

    Raises
    ------
    ValueError
        Wrong shapes, non-finite input, bad settings or constraint rows (naming the argument).
        Contradictory constraints are *not* an exception: the result has
        ``status == PlanStatus.INFEASIBLE``.
    TypeError
        ``model`` is not a DepthModel; an unknown keyword; an array of non-numbers.
    """
    if options:
        constraints, settings = _with_options("plan", constraints, settings, options)
    return _core.plan(pre_points, targets, _net(model), x0, constraints, settings, trace)


def plan_many(
    pre_points,
    targets,
    model,
    x0,
    *,
    constraints: PlanConstraints | None = None,
    settings: PlanSettings | None = None,
    **options,
) -> list[PlanResult]:
    """Plans N problems at once, in parallel on all cores with the GIL released.

    Parameters
    ----------
    pre_points : array_like, shape (M, 3) or (N, M, 3)
        Shared surface or one per problem.
    targets : array_like, shape (M, 3) or (N, M, 3)
    model : DepthModel
    x0 : array_like, shape (6,) or (N, 6)
    constraints, settings, **options
        As in :func:`plan`, shared by every problem; with ``center_z=None`` each problem fixes
        p_c,z at its own ``x0[i, 2]``, and the default centre box follows each problem's surface.

    Returns
    -------
    list of PlanResult, in problem order.

    Raises
    ------
    ValueError
        As :func:`plan`, and when the batch sizes of the arguments disagree.
    """
    if options:
        constraints, settings = _with_options("plan_many", constraints, settings, options)
    return _core.plan_many(pre_points, targets, _net(model), x0, constraints, settings)
