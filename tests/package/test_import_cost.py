"""`import cavityplan` and the CLI's start-up stay cheap: heavy modules are imported where used."""

import subprocess
import sys

import pytest

HEAVY = ("scipy.optimize", "scipy.spatial", "scipy.ndimage", "scipy.interpolate", "matplotlib", "cv2", "tifffile")


def _loaded_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys\nprint(' '.join(sorted(sys.modules)))"],
        capture_output=True, text=True, check=True, timeout=120,
    )  # fmt: skip
    return set(out.stdout.split())


@pytest.mark.parametrize("code", ["import cavityplan", "from cavityplan.cli import build_parser; build_parser()"])
def test_import_does_not_load_heavy_modules(code):
    loaded = _loaded_after(code)
    heavy = sorted(m for m in HEAVY if m in loaded)
    assert not heavy, f"{code!r} imported {heavy}: import them inside the functions that use them"


def test_the_check_sees_a_heavy_import():
    # The check itself can fail: a module that imports scipy.optimize is caught.
    assert "scipy.optimize" in _loaded_after("import cavityplan, scipy.optimize")
