"""The README's own-data quickstart, run verbatim (simulated scans -> reconstruct -> tuples -> fit -> predict -> plan).

The block between ``<!-- quickstart:own-data -->`` and ``<!-- /quickstart:own-data -->`` is read from
README.md. The default suite runs its commands in this process (``cavityplan.cli.main`` with each
line's arguments: the same commands without eight interpreter start-ups); ``-m slow`` runs the
block through ``bash`` in a fresh folder, as a user would.
"""

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cavityplan.cli import main

ROOT = Path(__file__).resolve().parents[2]
START, END = "<!-- quickstart:own-data -->", "<!-- /quickstart:own-data -->"


def quickstart_block() -> str:
    """The bash code between the markers (fences removed)."""
    text = (ROOT / "README.md").read_text()
    assert text.count(START) == 1 and text.count(END) == 1, "README.md: the own-data quickstart markers must appear once each"
    block = text.split(START, 1)[1].split(END, 1)[0].strip()
    assert block.startswith("```bash\n") and block.endswith("```"), "the quickstart block must be one ```bash fence"
    return block[len("```bash\n") : -3]


def quickstart_commands() -> list[list[str]]:
    """Each command line of the block as argv (comments dropped, continuations joined)."""
    lines, cur = [], ""
    for raw in quickstart_block().splitlines():
        cur += raw.rstrip()
        if cur.endswith("\\"):
            cur = cur[:-1] + " "
            continue
        if cur.strip():
            lines.append(shlex.split(cur, comments=True))
        cur = ""
    return [a for a in lines if a]


def _check_outputs(folder: Path):
    shot = json.loads((folder / "shot.json").read_text())
    assert shot["format"] == "cavityplan-shot" and shot["success"] is True, shot
    # The plan recovers the configuration the target was predicted with (up to the centre's
    # position along the beam axis, which the cavity does not depend on).
    v = np.array([0.0, 0.26, -0.97])
    np.testing.assert_allclose(shot["incident_vector"], v, atol=1e-6)
    c = np.array(shot["center_mm"])
    assert np.linalg.norm(c - (c @ v) / (v @ v) * v) < 1e-6
    with np.load(folder / "cavity.npz") as f:
        assert f["points"].shape == f["pre_points"].shape and float(f["depth"].max()) > 0.2  # a real crater (mm)


def test_the_block_is_the_pipeline():
    cmds = quickstart_commands()
    assert all(c[0] == "cavityplan" for c in cmds), "every quickstart line is one cavityplan command"
    assert [c[1] for c in cmds] == ["simulate", "reconstruct", "reconstruct", "tuples", "fit", "predict", "plan"]


def test_readme_quickstart_commands_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for argv in quickstart_commands():
        assert main(argv[1:]) == 0, argv
    _check_outputs(tmp_path)


@pytest.mark.slow
def test_readme_quickstart_runs_verbatim_in_bash(tmp_path):
    bindir = Path(sys.executable).parent
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}"}
    r = subprocess.run(["bash", "-e", "-c", quickstart_block()], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    _check_outputs(tmp_path)
