"""One vocabulary of pre-surfaces (issue 14): the simulator's true plane and the OCT stage's
fitted plane are one class, `cavityplan.geometry.PlaneSurface`, with one interface."""

import json

import numpy as np
import pytest

import cavityplan.oct as oct_
import cavityplan.simulate as sim
from cavityplan.geometry import PlaneSurface, QuadricSurface


def test_one_class_in_every_stage():
    assert oct_.PlaneSurface is sim.PlaneSurface is PlaneSurface
    assert oct_.QuadricSurface is QuadricSurface
    assert oct_.QuadraticSurface is QuadricSurface


def test_through_a_point_keeps_the_point_and_the_normal():
    n = np.array([0.03, -0.02, 1.0])
    p = np.array([0.4, -0.7, 0.12])
    s = PlaneSurface.through(p, n)
    np.testing.assert_array_equal(s.point, p)
    np.testing.assert_allclose(s.normal, n / np.linalg.norm(n), rtol=0, atol=1e-16)
    # the plane contains the point and is normal to n everywhere
    x, y = np.meshgrid(np.linspace(-1, 1, 5), np.linspace(-1, 1, 4))
    q = np.stack([x, y, s.z(x, y)], axis=-1).reshape(-1, 3)
    np.testing.assert_allclose((q - p) @ n, 0.0, atol=1e-15)
    np.testing.assert_allclose(s.depth_below(q), 0.0, atol=1e-15)
    np.testing.assert_allclose(s.depth_below(p[None] - 0.3 * s.normal), 0.3, atol=1e-15)


def test_the_truth_json_block_round_trips():
    s = PlaneSurface.through([0.0, 0.0, 0.05], [0.02, 0.01, 1.0])
    d = json.loads(json.dumps(s.to_json()))
    assert d["kind"] == "plane"
    t = PlaneSurface.through(d["point_mm"], d["normal"])
    np.testing.assert_allclose(t.coef, s.coef, rtol=0, atol=1e-15)


@pytest.mark.parametrize("cls,coef", [(PlaneSurface, [0.1, 0.02, -0.03]), (QuadricSurface, [0.1, 0.02, -0.03, 0.4, -0.2, 0.3])])
def test_gradient_and_normal_against_finite_differences(cls, coef):
    s = cls(coef=np.array(coef), x0=0.2, y0=-0.1)
    x, y = np.array([-0.5, 0.1, 0.7]), np.array([0.3, -0.4, 0.2])
    h = 1e-6
    gx, gy = s.gradient(x, y)
    np.testing.assert_allclose(gx, (s.z(x + h, y) - s.z(x - h, y)) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(gy, (s.z(x, y + h) - s.z(x, y - h)) / (2 * h), atol=1e-8)
    n = s.normal_at(x, y)
    want = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    np.testing.assert_allclose(n, want / np.linalg.norm(want, axis=-1, keepdims=True), atol=1e-15)


def test_bad_surfaces_are_refused_with_a_named_error():
    with pytest.raises(ValueError, match="plane normal: must point up"):
        PlaneSurface.through([0, 0, 0], [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="must be finite"):
        PlaneSurface.through([0, np.nan, 0], [0, 0, 1.0])
    with pytest.raises(ValueError, match="plane: coef must be 3 finite numbers"):
        PlaneSurface(coef=np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="quadric: coef must be 6 finite numbers"):
        QuadricSurface(coef=np.array([0.0, 1.0, np.inf, 0, 0, 0]))
    with pytest.raises(TypeError, match=r"x0 must be a number.*PlaneSurface.through"):
        PlaneSurface([0, 0, 0], [0, 0, 1.0])  # the simulator's old constructor
    with pytest.raises(TypeError, match="no quadric"):
        QuadricSurface(coef=np.zeros(6)).to_json()
