"""Type stubs of the Rust extension ``cavityplan._core`` (checked against the built module in tests)."""

import numpy as np
import numpy.typing as npt

__version__: str
LEVER: float

_F = npt.NDArray[np.float64]

class DepthNet:
    def __init__(self, w1: _F, b1: _F, w2: _F, b2: float, s_range: _F, d_range: _F) -> None: ...
    @property
    def hidden(self) -> int: ...
    def value(self, s: _F) -> _F: ...
    def derivative(self, s: _F) -> _F: ...

def forward(pre_points: _F, center: _F, direction: _F, net: DepthNet, parallel: bool = True) -> tuple[_F, _F, _F]: ...
def jacobian(pre_points: _F, center: _F, direction: _F, net: DepthNet, parallel: bool = True) -> _F: ...
def forward_jacobian(
    pre_points: _F, center: _F, direction: _F, net: DepthNet, parallel: bool = True
) -> tuple[_F, _F, _F, _F]: ...
def normal_equations(
    pre_points: _F, targets: _F, center: _F, direction: _F, net: DepthNet, parallel: bool = True
) -> tuple[_F, _F, float]: ...
def plan(
    pre_points: _F, targets: _F, net: DepthNet, x0: _F, lower: _F, upper: _F, eq_a: _F, eq_b: _F, ineq_a: _F, ineq_b: _F,
    mode: str = "free", tol: float = 1e-10, gtol: float = 1e-10, max_iter: int = 100, recover: bool = True,
    max_restarts: int = 6, coarse: bool = True, trace: bool = False,
) -> dict: ...
def plan_many(
    pre_points: _F, targets: _F, net: DepthNet, x0: _F, lower: _F, upper: _F, eq_a: _F, eq_b: _F, ineq_a: _F, ineq_b: _F,
    mode: str = "free", tol: float = 1e-10, gtol: float = 1e-10, max_iter: int = 100, recover: bool = True,
    max_restarts: int = 6, coarse: bool = True,
) -> list[dict]: ...
def damped_step(
    pre_points: _F, targets: _F, net: DepthNet, x: _F, lower: _F, upper: _F, eq_a: _F, eq_b: _F, ineq_a: _F, ineq_b: _F,
    lam: float,
) -> dict: ...
