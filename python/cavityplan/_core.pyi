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
def surface_paths(
    cost: npt.NDArray[np.float32],
    jump_costs: npt.NDArray[np.float32],
    prior: npt.NDArray[np.float32] | None = None,
    prior_weight: float = 0.0,
    prior_rows: float = 1.0,
    parallel: bool = True,
) -> npt.NDArray[np.int64]: ...
def surface_cost_stack(
    images: npt.NDArray[np.float32],
    pad: npt.NDArray[np.int64],
    bright_threshold: npt.NDArray[np.float32],
    floor: npt.NDArray[np.float32],
    step_weight: float,
    step_window: int,
    above_weight: float,
    above_pixels: float,
    above_margin: int,
    parallel: bool = True,
) -> npt.NDArray[np.float32]: ...
