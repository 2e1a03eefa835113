"""``cavityplan resect`` as a command (``console_main``): the fast exit after a plan loses
nothing (stdout complete through a pipe, the plan file whole and equal to an in-process
plan's), failures exit normally with their message, and glibc keeps freed memory."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cavityplan import cli, plan_resection
from cavityplan.simulate.resection_cases import resection_case

DATA = Path(__file__).parent / "data" / "plan_equality"


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("vessel")
    c = resection_case("vessel", seed=2, quick=True)
    for k in ("surface", "target", "floor"):
        c[k].save(d / f"{k}.npz")
    models = [str(DATA / f"{s}-H1.json") for s in c["case"]["settings"]]
    return d, models


def _cmd(d, models, out):
    cmd = [sys.executable, "-m", "cavityplan", "resect", "--surface", str(d / "surface.npz"), "--target", str(d / "target.npz")]
    for m in models:
        cmd += ["--model", m]
    return cmd + ["--floor", str(d / "floor.npz"), "--floor-margin", "0.05", "--out", str(out)]


def test_fast_exit_flushes_stdout_and_writes_the_whole_plan(case, tmp_path):
    d, models = case
    out = tmp_path / "plan.json"
    r = subprocess.run(_cmd(d, models, out), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("plan: ") and lines[-1] == f"wrote {out}"
    assert any(line.startswith("predicted: {") for line in lines)
    plan = json.loads(out.read_text(encoding="utf-8"))
    ref = plan_resection(d / "surface.npz", d / "target.npz", models, floor=d / "floor.npz", floor_margin_mm=0.05)
    assert len(plan["shots"]) == len(ref.shots) > 0
    for a, b in zip(plan["shots"], ref.shots):
        assert a["model"] == b["model"] and a["center_mm"] == pytest.approx(b["center_mm"], abs=1e-12)


def test_a_failure_exits_normally_with_its_message(case, tmp_path):
    d, models = case
    out = tmp_path / "plan.json"
    out.write_text("keep")
    r = subprocess.run(_cmd(d, models, out), capture_output=True, text=True)
    assert r.returncode == 2 and "exists" in r.stderr
    assert out.read_text() == "keep"


def test_main_itself_returns_in_process(case, tmp_path, capsys):
    # main (what tests and callers use) never ends the process.
    d, models = case
    out = tmp_path / "p.json"
    assert cli.main(_cmd(d, models, out)[3:]) == 0
    assert capsys.readouterr().out.rstrip().endswith(f"wrote {out}")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_keep_freed_memory_is_set_on_glibc():
    import ctypes

    if not hasattr(ctypes.CDLL(None), "gnu_get_libc_version"):
        pytest.skip("not glibc")
    code = "from cavityplan.cli import _keep_freed_memory as k; print(k())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.strip() == "True", r.stderr


@pytest.mark.parametrize("own", [None, "2"])
def test_resect_runs_our_core_on_one_thread_unless_the_caller_says(own):
    code = (
        "import os\nfrom cavityplan import cli\ntry:\n    cli.main(['resect', '--surface', 'x'])\nexcept SystemExit:\n    pass\n"
        "print(os.environ.get('RAYON_NUM_THREADS'), os.environ.get('OPENBLAS_NUM_THREADS'))"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("RAYON_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    if own is not None:
        env["RAYON_NUM_THREADS"] = own
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.stdout.split() == [own or "1", "1"], r.stderr
