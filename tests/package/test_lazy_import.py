"""`cavityplan`'s public names are imported on first use: the `resect` CLI call loads only what it needs."""

import subprocess
import sys

import pytest
from conftest import modules_loaded_after

import cavityplan

# Modules a plan call does not need at import: the OCT and dataset side, and what they import.
NOT_ON_THE_RESECT_PATH = ("scipy", "cv2", "matplotlib", "tifffile", "cavityplan.dataset", "cavityplan.oct", "cavityplan.simulate")


@pytest.mark.parametrize(
    "code",
    [
        "import cavityplan",
        "import cavityplan.resection_cli",
        "from cavityplan.cli import _resect_parser; _resect_parser(); import cavityplan.resection",
    ],
)
def test_the_resect_path_does_not_import_the_dataset_side(code):
    loaded = modules_loaded_after(code)
    bad = sorted(m for m in NOT_ON_THE_RESECT_PATH if m in loaded)
    assert not bad, f"{code!r} imported {bad}"


def test_the_check_sees_an_eager_import():
    assert "cavityplan.dataset" in modules_loaded_after("import cavityplan; cavityplan.CavityDataset")


def test_every_public_name_resolves_and_is_listed():
    for name in cavityplan.__all__:
        obj = getattr(cavityplan, name)
        assert getattr(obj, "__name__", name) == name or name == "LEVER", name
    assert set(cavityplan.__all__) <= set(dir(cavityplan))
    ns: dict = {}
    exec("from cavityplan import *", ns)
    assert set(cavityplan.__all__) <= set(ns)
    from cavityplan import DepthModel, plan_resection  # noqa: F401 (the import form)
    from cavityplan.model import DepthModel as D

    assert DepthModel is D


def test_submodules_and_unknown_names():
    assert cavityplan.heightmap.HeightMap is cavityplan.HeightMap
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        cavityplan.not_a_name  # noqa: B018


BLAS_VARS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")


def _blas_env_after_resect(own: dict, argv=("resect", "--help")):
    code = (
        "import os, sys\n"
        "from cavityplan import cli\n"
        f"try:\n    cli.main({list(argv)!r})\nexcept SystemExit:\n    pass\n"
        "import numpy\n"
        "tasks = len(os.listdir('/proc/self/task')) if os.path.isdir('/proc/self/task') else 'na'\n"
        f"print(*[os.environ.get(v, '-') for v in {BLAS_VARS!r}], tasks)\n"
    )
    env = {k: v for k, v in __import__("os").environ.items() if k not in BLAS_VARS}
    env.update(own)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env, timeout=120)
    *values, tasks = out.stdout.split()[-4:]
    return values, tasks


def test_the_resect_call_starts_numpy_with_one_blas_thread_unless_the_caller_says():
    values, tasks = _blas_env_after_resect({})
    assert values == ["1", "1", "1"]
    assert tasks in ("1", "na")  # set before numpy's import: no BLAS worker thread
    # A caller's thread policy (any of the three) is left as it is, the others unset.
    assert _blas_env_after_resect({"OPENBLAS_NUM_THREADS": "2"})[0] == ["2", "-", "-"]
    assert _blas_env_after_resect({"OMP_NUM_THREADS": "3"})[0] == ["-", "-", "3"]
    assert _blas_env_after_resect({"MKL_NUM_THREADS": "2", "OMP_NUM_THREADS": "4"})[0] == ["-", "2", "4"]
    # Only for resect: another subcommand (or none) sets nothing.
    assert _blas_env_after_resect({}, argv=("score", "--help"))[0] == ["-", "-", "-"]
