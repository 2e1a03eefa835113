import subprocess
import sys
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


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    """A small synthetic scan folder (6 B-scans of 80 x 48 pixels, seed 3, beam 15 deg off vertical)."""
    from cavityplan.oct import write_scan
    from cavityplan.simulate.synthetic import synthetic_stack

    d = synthetic_stack(n_bscans=6, rows=80, cols=48, seed=3)
    return write_scan(tmp_path_factory.mktemp("scan") / "scan", d["images"], incident_vector=(0.0, 0.259, -0.966), **d["meta"])


@pytest.fixture(scope="module")
def real():
    """The real OCT B-scans with their manual boundaries (``load_real``); use with ``needs_real``."""
    from cavityplan.experiments.oct_robustness import load_real

    return load_real(REAL_OCT)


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


def central_differences(pts, c, v, model, h=1e-6, **kwargs):
    """Central differences of ``predict_cavity`` in each coordinate j of X = (p_c, v_c).

    Yields ``(j, fd, qp, qm)``: ``fd`` (M, 3) = (q(X + h e_j) - q(X - h e_j)) / 2h, and the two
    predicted cavities (their ``depth`` tells where a kink makes the difference one-sided).
    ``kwargs`` go to ``predict_cavity`` (e.g. ``normals``).
    """
    from cavityplan import predict_cavity

    x = np.concatenate([np.asarray(c, float), np.asarray(v, float)])
    for j in range(6):
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        qp = predict_cavity(pts, xp[:3], xp[3:], model, **kwargs)
        qm = predict_cavity(pts, xm[:3], xm[3:], model, **kwargs)
        yield j, (qp.points - qm.points) / (2 * h), qp, qm


def modules_loaded_after(code: str) -> set[str]:
    """The modules a fresh interpreter holds after running ``code`` (the import-cost tests)."""
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys\nprint(' '.join(sorted(sys.modules)))"],
        capture_output=True, text=True, check=True, timeout=120,
    )  # fmt: skip
    return set(out.stdout.split())
