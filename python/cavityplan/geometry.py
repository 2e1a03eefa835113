"""The one vocabulary of pre-ablation surface models, shared by every stage.

A *pre-surface model* is what the measured surface around a cavity is fitted with, both by
the OCT segmentation (:func:`cavityplan.oct.fit_pre_surface`, in world x, y, z) and by the
tuple building (:func:`cavityplan.dataset.fit_local_surface`, in the local plane's frame):

``"plane"``
    The spec's local plane (section 6).
``"quadric"``
    A quadratic height field ``h = c0 + c1 u + c2 w + c3 u^2 + c4 u w + c5 w^2`` (curved samples).
``"auto"``
    The quadric where the surround is measurably curved (:func:`curvature_is_significant`), else
    the plane.

The older spelling ``"quadratic"`` (the OCT stage's, before one vocabulary) is accepted as
an alias of ``"quadric"`` by :func:`surface_kind`.

This module imports nothing from the rest of the package, so every stage can use it.
"""

from __future__ import annotations

import math

import numpy as np

#: Pre-surface models, in the order the CLI lists them.
SURFACE_KINDS = ("auto", "plane", "quadric")
#: Accepted older spellings and what they mean.
SURFACE_ALIASES = {"quadratic": "quadric"}

#: ``"auto"`` keeps the quadric when its departure from the best plane over the fitted
#: points (RMS) exceeds this many robust noise sigmas of the quadric's residuals.
CURVATURE_SIGNIFICANCE = 2.0


def surface_kind(value, arg: str = "surface") -> str:
    """The canonical pre-surface model name of ``value`` (``"quadratic"`` -> ``"quadric"``).

    Raises
    ------
    ValueError
        ``value`` is not one of :data:`SURFACE_KINDS` (or an alias); the message names ``arg``.
    """
    kind = SURFACE_ALIASES.get(value, value) if isinstance(value, str) else value
    if kind not in SURFACE_KINDS:
        raise ValueError(f"{arg}: expected 'plane', 'quadric' or 'auto', got {value!r}")
    return kind


def curvature_is_significant(design, h, sigma: float) -> bool:
    """The nested-model test behind ``"auto"``: is the quadric's curvature above the noise?

    On points already restricted to the quadric's inliers, fits the full quadric and the
    plane (its first three columns) by least squares and compares their residual sums of
    squares: the RMS gap between the two surfaces, ``sqrt((RSS_plane - RSS_quadric) / N)``,
    must exceed :data:`CURVATURE_SIGNIFICANCE` times ``sigma`` (the robust noise scale).
    On a plane the gap is noise fitted by three extra terms, ~sigma sqrt(3 / N).

    Parameters
    ----------
    design : ndarray (N, 6)
        Columns ``1, u, w, u^2, u w, w^2`` of the inliers (any in-surface coordinates u, w, mm).
    h : ndarray (N,)
        Heights of the inliers (mm).
    sigma : float
        Robust residual scale (mm).
    """
    a = np.asarray(design, float)
    z = np.asarray(h, float)
    rq = z - a @ np.linalg.lstsq(a, z, rcond=None)[0]
    lin = a[:, :3]
    rp = z - lin @ np.linalg.lstsq(lin, z, rcond=None)[0]
    gap = math.sqrt(max(float(rp @ rp - rq @ rq), 0.0) / z.shape[0])
    return gap > CURVATURE_SIGNIFICANCE * max(float(sigma), 1e-12)
