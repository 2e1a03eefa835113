"""Forward kinematics of a laser shot and its analytical Jacobian (spec sections 1 and 3).

All arrays are float64, millimetres. The core computes; this module converts
and documents.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import _core
from .model import DepthModel

#: Lever length L between laser origin p_o and centre p_c (mm); s does not depend on it.
LEVER = _core.LEVER


class PredictedCavity(NamedTuple):
    """Result of :func:`predict_cavity`: a named tuple ``(points, depth, s, jacobian)``.

    A tuple rather than a dataclass because it is built on every call, and a frozen
    dataclass costs a microsecond, a tenth of the whole call at M = 660.
    """

    #: Post-ablation points q_k = p_k + d_k v_c, shape (M, 3).
    points: np.ndarray
    #: Depth of cut d_k = f(s_k), shape (M,).
    depth: np.ndarray
    #: Distance of p_k to the beam axis through p_c, shape (M,).
    s: np.ndarray
    #: dq_k/dX, shape (M, 3, 6), when asked for with ``jacobian=True``.
    jacobian: np.ndarray | None = None


# tuple.__new__ skips the named tuple's Python-level __new__ (a few hundred ns per call).
_new = tuple.__new__


def _model(model) -> DepthModel:
    if not isinstance(model, DepthModel):
        raise TypeError(f"model: expected a cavityplan.DepthModel, got {type(model).__name__}")
    return model


def _f64(value, arg: str) -> np.ndarray:
    # Only the dtype is settled here; the core checks shapes and finiteness and names the argument.
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{arg}: expected an array of numbers ({exc})") from None


def _inputs(pre_points, center, direction):
    return _f64(pre_points, "pre_points"), _f64(center, "center"), _f64(direction, "direction")


def _normals(normals, m: int) -> np.ndarray:
    """(M, 3) upward normals from (M, 3) or one (3,) normal (a plane)."""
    n = _f64(normals, "normals")
    if n.shape == (3,):
        n = np.broadcast_to(n, (m, 3))
    return np.ascontiguousarray(n)


def predict_cavity(
    pre_points, center, direction, model, *, jacobian: bool = False, parallel: bool = True, normals=None
) -> PredictedCavity:
    """Predicted post-ablation surface of one shot.

    Parameters
    ----------
    pre_points : array_like, shape (M, 3)
        Pre-ablation surface points p_k (mm).
    center : array_like, shape (3,)
        Ablation centre p_c (mm).
    direction : array_like, shape (3,)
        Incident vector v_c (into the tissue; need not be unit: q scales with |v_c|).
    model : DepthModel
    jacobian : bool
        Also return dq/dX (M, 3, 6) from the same pass (cheaper than a second call).
    parallel : bool
        Let large M (>= 32768) use all cores.
    normals : array_like, shape (M, 3) or (3,), optional
        Upward normals of the pre-surface at p_k (any length; one (3,) normal for a plane).
        Given, the depth is the slope-aware ``model.depth_on_surface(s_k, cos theta_k)`` with
        cos theta_k = -v_hat . n_k (and the Jacobian includes its dependence on v_c); a
        model with ``absorption_length_mm == 0`` gives the flat numbers. Default: f(s_k).

    Returns
    -------
    PredictedCavity with ``points`` (M, 3), ``depth`` (M,), ``s`` (M,) and, if asked,
    ``jacobian`` (M, 3, 6).

    Raises
    ------
    ValueError
        Wrong shapes, NaN/inf, an empty point set, or a (near-)zero direction.
    TypeError
        ``model`` is not a DepthModel.
    """
    net = _model(model)._net
    if normals is not None:
        p, c, v = _inputs(pre_points, center, direction)
        q, d, s, jac = _core.forward_on_surface(p, _normals(normals, p.shape[0] if p.ndim == 2 else 0), c, v, net, jacobian)
        return PredictedCavity(q, d, s, jac)
    # The core takes any array-like (float64 arrays as they are, others through numpy.asarray)
    # and checks shapes and finiteness, naming the argument.
    if jacobian:
        return _new(PredictedCavity, _core.forward_jacobian(pre_points, center, direction, net, parallel))
    return _new(PredictedCavity, _core.forward(pre_points, center, direction, net, parallel) + (None,))


def cavity_jacobian(pre_points, center, direction, model, *, parallel: bool = True, normals=None) -> np.ndarray:
    """Analytical Jacobian dq_k/dX, shape (M, 3, 6), columns (p_c x, y, z, v_c x, y, z).

    At points on the beam axis (s = 0) the zero subgradient of s is used. ``normals`` as in
    :func:`predict_cavity` (the slope term). Raises as :func:`predict_cavity`.
    """
    p, c, v = _inputs(pre_points, center, direction)
    if normals is not None:
        return predict_cavity(p, c, v, model, jacobian=True, normals=normals).jacobian
    return _core.jacobian(p, c, v, _model(model)._net, parallel)


def normal_equations(pre_points, targets, center, direction, model, *, parallel: bool = True, normals=None):
    """Gauss-Newton products of F(X) = sum_k |q_k(X) - q*_k|^2 without building J.

    ``normals`` as in :func:`predict_cavity` (the slope term; then a plain serial pass).

    Returns
    -------
    jtj : ndarray (6, 6)
        J^T J.
    jtr : ndarray (6,)
        J^T r with r = q - q*; the gradient of F is ``2 * jtr``.
    cost : float
        F.
    """
    p, c, v = _inputs(pre_points, center, direction)
    if normals is not None:
        n = _normals(normals, p.shape[0] if p.ndim == 2 else 0)
        return _core.normal_equations_on_surface(p, n, _f64(targets, "targets"), c, v, _model(model)._net)
    return _core.normal_equations(p, _f64(targets, "targets"), c, v, _model(model)._net, parallel)
