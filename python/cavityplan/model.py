"""The depth model d = f(s): a one-hidden-layer tansig network in mapminmax transforms.

See ``spec/model.md`` section 2::

    x = (s - s_min) / (s_max - s_min) * 2 - 1
    y = W2 . tanh(W1 x + b1) + b2
    d = (y + 1) / 2 * (d_max - d_min) + d_min

On a sloped surface (a shot landing on the wall of an earlier crater) the depth is
:meth:`DepthModel.depth_on_surface` ``(s, cos_theta)``: f(s) plus the slope term
``l g(cos theta)`` inside the crater (``g`` = ln, continued linearly below cos theta = 0.1),
clamped at 0, with ``l = absorption_length_mm`` (0 = the paper's model); see
``docs/slope-model.md`` and ``src/depth.rs``.

Evaluation runs in the Rust core (``cavityplan._core.DepthNet``).

File format: version 2 adds ``absorption_length_mm`` (and optional ``slope_fit``);
version 3 adds ``normal_scale_mm`` (the lateral scale over which a composed prediction,
:func:`cavityplan.predict_shots`, averages the surface slope; 0 = node-scale normals).
Version-1 and -2 files load unchanged (absorption length 0 / normal scale 0).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import _core
from ._files import atomic_write, read_json
from ._validate import as_float_array
from .fitting import fit_network

FORMAT = "cavityplan-depth-model"
FORMAT_VERSION = 3
#: Versions :meth:`DepthModel.from_dict` reads (1: no slope term; 2: no normal scale).
READ_VERSIONS = (1, 2, 3)


class DepthModel:
    """Depth of cut (mm) as a function of the distance to the laser centre s (mm).

    Parameters
    ----------
    w1, b1, w2 : array_like, shape (H,)
        Input weights, hidden biases and output weights of the H hidden units.
    b2 : float
        Output bias.
    s_range, d_range : array_like, shape (2,)
        ``(min, max)`` of the mapminmax transforms of input s and output d (mm).
    absorption_length_mm : float
        Absorption length l of the slope term (mm, >= 0); 0 (default) is the paper's
        flat model, for which :meth:`depth_on_surface` is f(s) everywhere.
    normal_scale_mm : float
        Lateral scale sigma (mm, >= 0) over which :func:`cavityplan.predict_shots` averages
        the slope of the surface a shot lands on before taking cos theta (a square window of
        standard deviation sigma; the deposited energy spreads sideways by heat conduction).
        0 (default) = node-scale normals. Does not change :meth:`depth_on_surface`.

    Raises
    ------
    ValueError
        On mismatched lengths, non-finite values, a range with max <= min or a
        negative or non-finite ``absorption_length_mm`` or ``normal_scale_mm``.
    """

    def __init__(self, w1, b1, w2, b2, s_range, d_range, absorption_length_mm: float = 0.0, normal_scale_mm: float = 0.0):
        w1 = np.atleast_1d(as_float_array("w1", w1))
        b1 = np.atleast_1d(as_float_array("b1", b1))
        w2 = np.atleast_1d(as_float_array("w2", w2))
        b2 = float(as_float_array("b2", b2, ndim=0))
        s_range = as_float_array("s_range", s_range, ndim=1, shape=(2,))
        d_range = as_float_array("d_range", d_range, ndim=1, shape=(2,))
        absorption_length_mm = float(as_float_array("absorption_length_mm", absorption_length_mm, ndim=0))
        normal_scale_mm = float(as_float_array("normal_scale_mm", normal_scale_mm, ndim=0))
        self._net = _core.DepthNet(w1, b1, w2, b2, s_range, d_range, absorption_length_mm, normal_scale_mm)
        self.absorption_length_mm = absorption_length_mm
        self.normal_scale_mm = normal_scale_mm
        self.w1, self.b1, self.w2, self.b2 = w1, b1, w2, b2
        self.s_range, self.d_range = s_range, d_range
        for a in (self.w1, self.b1, self.w2, self.s_range, self.d_range):
            a.flags.writeable = False
        #: Filled by :meth:`fit`: training curve, stopping epoch, restarts, ...
        self.fit_info_: dict | None = None

    @property
    def hidden(self) -> int:
        """Number of hidden units H (1 is the paper's SLP)."""
        return int(self.w1.shape[0])

    def __call__(self, s) -> np.ndarray:
        """Depth of cut f(s) (mm), elementwise over an array of s (mm)."""
        return self._net.value(as_float_array("s", s))

    def derivative(self, s) -> np.ndarray:
        """df/ds elementwise (mm per mm)."""
        return self._net.derivative(as_float_array("s", s))

    def depth_on_surface(self, s, cos_theta):
        """Depth of cut of a shot landing on a surface at local incidence cos theta.

        theta is the angle between the beam (-v) and the upward unit normal of the
        surface the shot lands on. ``d = f(s)`` where ``f(s) <= 0`` (rim, undisturbed
        surface); inside the crater ``d = max(f(s) + l g(cos theta), 0)`` with
        ``g = ln`` for cos theta >= 0.1, its tangent line below (bounded, C1) and
        ``g(0)`` for cos theta < 0. Exactly ``(f(s), f'(s), 0)`` where cos theta >= 1
        or ``absorption_length_mm == 0``.

        Parameters
        ----------
        s : array_like
            Distance to the beam axis (mm).
        cos_theta : array_like, same shape as ``s`` (a scalar is broadcast)
            Cosine of the local incidence angle.

        Returns
        -------
        d, dd_ds, dd_dcos : ndarray, shape of ``s``
            Depth along the beam (mm) and its partial derivatives (mm/mm, mm).

        Raises
        ------
        ValueError
            Non-finite values, or shapes that do not broadcast.
        """
        s = as_float_array("s", s)
        c = as_float_array("cos_theta", cos_theta)
        try:
            s, c = np.broadcast_arrays(s, c)
        except ValueError:
            raise ValueError(f"cos_theta: shape {c.shape} does not broadcast to s's {s.shape}") from None
        return self._net.depth_on_surface(np.ascontiguousarray(s), np.ascontiguousarray(c))

    def with_slope_term(self, absorption_length_mm: float | None = None, normal_scale_mm: float | None = None) -> DepthModel:
        """The same f with another slope term (``None`` keeps the current value).

        The copy keeps ``fit_info_`` (a shallow copy); the caller records where the new
        values come from. Raises ``ValueError`` on a negative or non-finite value.
        """
        m = DepthModel(
            self.w1, self.b1, self.w2, self.b2, self.s_range, self.d_range,
            absorption_length_mm=self.absorption_length_mm if absorption_length_mm is None else absorption_length_mm,
            normal_scale_mm=self.normal_scale_mm if normal_scale_mm is None else normal_scale_mm,
        )
        m.fit_info_ = dict(self.fit_info_) if self.fit_info_ is not None else None
        return m

    def params(self) -> dict:
        return {
            "hidden": self.hidden,
            "w1": self.w1.tolist(),
            "b1": self.b1.tolist(),
            "w2": self.w2.tolist(),
            "b2": self.b2,
            "s_range": self.s_range.tolist(),
            "d_range": self.d_range.tolist(),
            "absorption_length_mm": self.absorption_length_mm,
            "normal_scale_mm": self.normal_scale_mm,
        }

    def to_dict(self) -> dict:
        d = {"format": FORMAT, "version": FORMAT_VERSION, **self.params()}
        if self.fit_info_ is not None:
            d["fit_info"] = _jsonable(self.fit_info_)
        return d

    def save(self, path, *, overwrite: bool = False) -> Path:
        """Writes the model as a versioned JSON file (floats round-trip exactly).

        Raises ``FileExistsError`` if ``path`` exists and ``overwrite`` is False, or exists
        as something other than a file.
        """
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path}: exists; pass overwrite=True to replace it")
        # A unique temporary name beside the target, then an atomic replace: a user's own
        # "<path>.tmp" (or any other file) is never touched.
        return atomic_write(path, json.dumps(self.to_dict(), indent=2), overwrite=overwrite)

    @classmethod
    def fit(cls, s, d, hidden: int = 1, **kwargs) -> DepthModel:
        """Fits the network to (s, d) tuples (mm) by Levenberg-Marquardt with early stopping.

        The one fitting entry point (:func:`fit_depth_model` is the same call). See
        :func:`cavityplan.fitting.fit_network` for the keyword arguments ``seed``,
        ``restarts``, ``val_fraction``, ``max_fail``, ``epochs``, ``groups``, ``settings``,
        ``robust``, ``cos_theta`` and what is raised. The returned model carries the
        training curve, stopping epoch and restarts on ``fit_info_``.
        """
        return fit_network(s, d, hidden, make=cls, **kwargs)

    @classmethod
    def from_dict(cls, d: dict, source: str = "model") -> DepthModel:
        if d.get("format") != FORMAT:
            raise ValueError(f"{source}: field 'format' must be {FORMAT!r}, got {d.get('format')!r}")
        if isinstance(d.get("version"), bool) or d.get("version") not in READ_VERSIONS:
            raise ValueError(f"{source}: unsupported version {d.get('version')!r} (this reader knows {list(READ_VERSIONS)})")
        for key in ("w1", "b1", "w2", "b2", "s_range", "d_range"):
            if key not in d:
                raise ValueError(f"{source}: missing field {key!r}")
        for key in ("w1", "b1", "w2", "s_range", "d_range"):
            if not isinstance(d[key], list) or not all(_is_number(v) for v in d[key]):
                raise ValueError(f"{source}: field {key!r} must be a list of numbers, got {json.dumps(d[key])[:80]}")
        if not _is_number(d["b2"]):
            raise ValueError(f"{source}: field 'b2' must be a number, got {json.dumps(d['b2'])[:80]}")
        l_abs = d.get("absorption_length_mm", 0.0) if d["version"] >= 2 else 0.0
        if not _is_number(l_abs):
            raise ValueError(f"{source}: field 'absorption_length_mm' must be a number, got {json.dumps(l_abs)[:80]}")
        sigma = d.get("normal_scale_mm", 0.0) if d["version"] >= 3 else 0.0
        if not _is_number(sigma):
            raise ValueError(f"{source}: field 'normal_scale_mm' must be a number, got {json.dumps(sigma)[:80]}")
        try:
            m = cls(d["w1"], d["b1"], d["w2"], d["b2"], d["s_range"], d["d_range"], l_abs, sigma)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
        if "hidden" in d:
            h = d["hidden"]
            if isinstance(h, bool) or not isinstance(h, int):
                raise ValueError(f"{source}: field 'hidden' must be an integer, got {json.dumps(h)[:80]}")
            if h != m.hidden:
                raise ValueError(f"{source}: field 'hidden' is {h} but w1 has {m.hidden} units")
        m.fit_info_ = d.get("fit_info")
        return m

    @classmethod
    def load(cls, path) -> DepthModel:
        """Reads a file written by :meth:`save`; errors name the file and the field."""
        path = Path(path)
        d = read_json(path, what="model file")
        if not isinstance(d, dict):
            raise ValueError(f"{path}: expected a JSON object")
        return cls.from_dict(d, source=str(path))

    def __repr__(self) -> str:
        slope = f", absorption_length_mm={self.absorption_length_mm}" if self.absorption_length_mm else ""
        if self.normal_scale_mm:
            slope += f", normal_scale_mm={self.normal_scale_mm}"
        return f"DepthModel(hidden={self.hidden}, s_range={self.s_range.tolist()}, d_range={self.d_range.tolist()}{slope})"


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def fit_depth_model(s, d, hidden: int = 1, **kwargs) -> DepthModel:
    """Fits a :class:`DepthModel` to (s, d) tuples (mm): the same as :meth:`DepthModel.fit`.

    See :func:`cavityplan.fitting.fit_network` for the keyword arguments and what is raised.
    """
    return DepthModel.fit(s, d, hidden, **kwargs)
