"""Every array argument of the public entry points, one size changed at a time (issue 14,
"every array check in the conversion layer"): the error is a ValueError that names the
argument. The valid call is run first, so a case can only fail on the size it changes."""

import numpy as np
import pytest

import cavityplan as cp

M = 12
MODEL = cp.DepthModel([-2.5], [0.3], [1.1], 0.05, [0.0, 1.5], [0.0, 0.8])
PTS = np.column_stack([np.linspace(-0.5, 0.5, M), np.linspace(0.3, -0.3, M), np.zeros(M)])
C = np.array([0.0, 0.0, 0.0])
V = np.array([0.0, 0.1, -1.0]) / np.linalg.norm([0.0, 0.1, -1.0])
TG = cp.predict_cavity(PTS, C, V, MODEL).points
X0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


def _shapes(a):
    """The array with one size changed at a time: each axis one longer and one shorter (never
    empty), one axis more, one axis fewer."""
    a = np.asarray(a, dtype=float)
    out = []
    for ax in range(a.ndim):
        out.append(np.concatenate([a, np.take(a, [0], axis=ax)], axis=ax))
        if a.shape[ax] > 1:
            out.append(np.take(a, range(a.shape[ax] - 1), axis=ax))
    out.append(a[..., None])
    if a.ndim > 1:
        out.append(a.reshape(-1))
    return out


ENTRY_POINTS = {
    "predict_cavity": (cp.predict_cavity, dict(pre_points=PTS, center=C, direction=V, model=MODEL)),
    "cavity_jacobian": (cp.cavity_jacobian, dict(pre_points=PTS, center=C, direction=V, model=MODEL)),
    "normal_equations": (
        cp.normal_equations,
        dict(pre_points=PTS, targets=TG, center=C, direction=V, model=MODEL),
    ),
    "plan": (cp.plan, dict(pre_points=PTS, targets=TG, model=MODEL, x0=X0)),
    "laser_plane": (cp.laser_plane, dict(center=C, direction=V)),
    "depth_of_cut": (
        cp.depth_of_cut,
        dict(post_points=PTS, plane_point=C, plane_normal=np.array([0.0, 0.0, 1.0]), direction=V),
    ),
    "GridDepth": (cp.GridDepth, dict(values=np.ones((4, 5)), origin=np.array([-1.0, -1.0]), step=0.5)),
}

CASES = [
    (name, arg, i, bad)
    for name, (fn, kw) in ENTRY_POINTS.items()
    for arg, val in kw.items()
    if isinstance(val, np.ndarray)
    for i, bad in enumerate(_shapes(val))
]


@pytest.mark.parametrize("name,arg,i,bad", CASES, ids=[f"{c[0]}-{c[1]}-{c[2]}" for c in CASES])
def test_one_size_changed_names_the_argument(name, arg, i, bad):
    fn, kw = ENTRY_POINTS[name]
    fn(**kw)  # the valid call
    if name == "GridDepth" and arg == "values" and bad.ndim == 2 and min(bad.shape) >= 2:
        pytest.skip("another valid grid")
    if name == "depth_of_cut" and arg == "post_points" and bad.ndim == 2 and bad.shape[1] == 3:
        pytest.skip("another valid point set")
    if name in ("predict_cavity", "cavity_jacobian") and arg == "pre_points" and bad.ndim == 2 and bad.shape[1] == 3:
        pytest.skip("another valid point set")
    with pytest.raises(ValueError) as e:
        fn(**{**kw, arg: bad})
    msg = str(e.value)
    assert arg in msg, msg
    assert "shape" in msg or "expected" in msg or "rows" in msg or "got" in msg, msg
