from pathlib import Path

import numpy as np
import pytest

from cavityplan.experiments.oct_real import find_real_oct

#: ``shared/data/real-oct`` beside the repository, or None (then the tests that need it skip).
REAL_OCT = find_real_oct(Path(__file__).resolve().parent)
#: Marks a test that needs the real OCT B-scans.
needs_real = pytest.mark.skipif(REAL_OCT is None, reason="real OCT data not found at <repo>/../shared/data/real-oct")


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
