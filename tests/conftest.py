import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(20230502)


def random_model(rng, hidden=1):
    import cavityplan

    return cavityplan.DepthModel(
        rng.uniform(-2.5, 2.5, hidden),
        rng.uniform(-1.0, 1.0, hidden),
        rng.uniform(-1.0, 1.0, hidden),
        float(rng.uniform(-0.2, 0.2)),
        [0.0, float(rng.uniform(0.8, 1.6))],
        [0.0, float(rng.uniform(0.3, 1.0))],
    )
