"""`import cavityplan` and the CLI's start-up stay cheap: heavy modules are imported where used."""

import pytest
from conftest import modules_loaded_after

HEAVY = ("scipy.optimize", "scipy.spatial", "scipy.ndimage", "scipy.interpolate", "matplotlib", "cv2", "tifffile")


@pytest.mark.parametrize("code", ["import cavityplan", "from cavityplan.cli import build_parser; build_parser()"])
def test_import_does_not_load_heavy_modules(code):
    loaded = modules_loaded_after(code)
    heavy = sorted(m for m in HEAVY if m in loaded)
    assert not heavy, f"{code!r} imported {heavy}: import them inside the functions that use them"


def test_the_check_sees_a_heavy_import():
    # The check itself can fail: a module that imports scipy.optimize is caught.
    assert "scipy.optimize" in modules_loaded_after("import cavityplan, scipy.optimize")
