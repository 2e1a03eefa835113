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


# The core's bindings themselves (the conversion layer, src/python/convert.rs), called directly:
# the Python wrappers check most of these first, so the bindings' own checks are tested here.
NET = MODEL._net
GRID = (-0.2, -0.2, 0.1, 0.1)
Z = np.zeros((5, 5))
LOWER, UPPER = np.full(6, -np.inf), np.full(6, np.inf)
EQ_A, EQ_B = np.array([[1.0, 0, 0, 0, 0, 0]]), np.array([0.0])
COST = np.ones((2, 6, 4), np.float32)
PLANE = cp._core.LaserPlane(C, V)
FIELD = cp._core.DepthField.cone(0.5, 0.4, np.zeros(2), 1.0)


def _resect(**kw):
    a = dict(grid=GRID, z=Z, target=Z - 0.1, floor=None, nets=[NET])
    a.update(kw)
    return cp._core.plan_resection(
        a["grid"], a["z"], a["target"], a["floor"], a["nets"], max_shots=2, max_tilt_deg=0.0,
        floor_margin=0.0, overcut_weight=1.0, delta=0.02, min_gain=None, max_iter=2, refine_iter=1,
        reseat_passes=0, ftol=None,
    )


CORE_ENTRY_POINTS = {
    "plan_many": (
        cp._core.plan_many,
        dict(pre_points=np.stack([PTS, PTS]), targets=np.stack([TG, TG]), net=NET, x0=np.stack([X0, X0])),
    ),
    "damped_step": (
        cp._core.damped_step,
        dict(pre_points=PTS, targets=TG, net=NET, x=X0, lower=LOWER, upper=UPPER, eq_a=EQ_A, eq_b=EQ_B,
             ineq_a=EQ_A, ineq_b=EQ_B, lam=1e-3),
    ),
    "predict_shots": (
        cp._core.predict_shots,
        dict(grid=GRID, z=Z, centers=np.zeros((1, 3)), directions=np.array([[0.0, 0.0, -1.0]]), models=[0],
             nets=[NET]),
    ),
    "plan_resection": (_resect, dict(z=Z, target=Z - 0.1, floor=Z - 1.0)),
    "to_world": (PLANE.to_world, dict(uw=np.zeros((3, 2)))),
    "evaluate": (FIELD.evaluate, dict(uw=np.zeros((3, 2)))),
    "depth_on_surface": (NET.depth_on_surface, dict(s=np.linspace(0, 1, 4), cos_theta=np.ones(4))),
    "surface_paths": (
        cp._core.surface_paths,
        dict(cost=COST, jump_costs=np.ones(2, np.float32), prior=np.ones((2, 4), np.float32), prior_weight=0.1),
    ),
}
# Sizes that another valid call accepts (a batch of another size, another grid or point set,
# a shape that broadcasts) are skipped by the rule in `_core_valid_other`.
CORE_CASES = [
    (name, arg, i, bad)
    for name, (fn, kw) in CORE_ENTRY_POINTS.items()
    for arg, val in kw.items()
    if isinstance(val, np.ndarray) and arg not in ("jump_costs", "cost")
    for i, bad in enumerate(_shapes(val))
]


def _core_valid_other(name, arg, bad, kw):
    if name == "plan_many" and arg in ("pre_points", "targets", "x0"):
        return bad.shape[-1] == kw[arg].shape[-1] and (bad.ndim == kw[arg].ndim or bad.ndim == kw[arg].ndim - 1) and (
            bad.shape[0] in (1, 2) or bad.ndim < kw[arg].ndim) and bad.shape[1:] == kw[arg].shape[1:]
    if name == "predict_shots" and arg == "z":
        return bad.ndim == 2
    if name == "plan_resection" and arg == "z":
        return False
    if name in ("to_world", "evaluate"):
        return bad.ndim == 2 and bad.shape[1] == 2
    if name == "depth_on_surface":
        return False
    return False


@pytest.mark.parametrize("name,arg,i,bad", CORE_CASES, ids=[f"core-{c[0]}-{c[1]}-{c[2]}" for c in CORE_CASES])
def test_core_binding_one_size_changed_names_the_argument(name, arg, i, bad):
    fn, kw = CORE_ENTRY_POINTS[name]
    fn(**kw)  # the valid call
    if _core_valid_other(name, arg, bad, kw):
        pytest.skip("another valid call")
    bad = bad.astype(kw[arg].dtype)
    with pytest.raises(ValueError) as e:
        fn(**{**kw, arg: bad})
    msg = str(e.value)
    assert arg in msg, msg
    assert "expected" in msg or "differ" in msg or "does not match" in msg, msg


@pytest.mark.parametrize(
    "call,arg",
    [
        (lambda: cp._core.plan_many(PTS, TG, NET, np.stack([X0, X0 + np.nan])), "x0: row 1"),
        (lambda: cp._core.damped_step(PTS, TG, NET, X0, LOWER, UPPER, EQ_A, EQ_B + np.inf, EQ_A, EQ_B, 1e-3),
         "eq_b: row 0"),
        (lambda: cp._core.damped_step(PTS, TG, NET, X0, LOWER + np.nan, UPPER, EQ_A, EQ_B, EQ_A, EQ_B, 1e-3),
         "lower: contains NaN"),
        (lambda: PLANE.to_world(np.array([[0.0, 0.0], [np.nan, 0.0]])), "uw: row 1"),
        (lambda: PLANE.to_world(np.zeros((2, 2)), along=np.inf), "along: must be finite"),
        (lambda: cp._core.rasterize(np.zeros((3, 2)), np.zeros(3), np.array([[0, 1, -2]]), np.zeros(2), 0.1, 4, 4,
                                    0.0), "triangles: row 0 has a negative index -2"),
        (lambda: cp._core.predict_shots(GRID, Z, np.zeros((2, 3)), np.array([[0.0, 0.0, -1.0]]), [0], [NET]),
         "shots: the lengths differ (centers 2, directions 1, models 1)"),
        (lambda: cp._core.predict_shots(GRID, np.asfortranarray(np.zeros((5, 4))), np.zeros((1, 3)),
                                        np.array([[0.0, 0.0, -1.0]]), [0], [NET]), "z: expected a C-contiguous"),
        (lambda: cp._core.surface_cost_stack(COST, np.array([0, -1]), np.ones(2, np.float32),
                                             np.ones(2, np.float32), 1.0, 3, 1.0, 2.0, 1), "pad: entry 1 is negative"),
    ],
    ids=["x0-row", "eq_b-row", "lower-nan", "uw-row", "along", "triangles", "shots", "surface-order", "pad"],
)
def test_core_binding_bad_values_name_the_argument(call, arg):
    with pytest.raises(ValueError, match=arg.replace("(", r"\(").replace(")", r"\)")):
        call()
