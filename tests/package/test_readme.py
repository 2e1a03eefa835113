"""The README's promises: its test command is the one CI runs, and its links and the docs' stay inside the
repository and resolve."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = text.split("```bash", 1)[1].split("```", 1)[0]
    return [line.split("  #")[0].strip() for line in block.strip().splitlines()]


def test_readme_first_lines_are_the_two_fresh_machine_commands():
    install_run, install_test = _readme_commands()
    assert install_run.startswith("pip install . && cavityplan ")
    ci = (ROOT / ".ci" / "run").read_text()
    # CI runs the README's test command with python3 -m pip (the same pip); the rest is identical.
    assert install_test.replace("pip install", "python3 -m pip install", 1) in ci, install_test


def _markdown_files() -> list[Path]:
    return [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]


@pytest.mark.parametrize("md", _markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve_inside_the_repository(md: Path):
    for target in LINK.findall(md.read_text()):
        if target.startswith("#"):
            continue
        assert "://" not in target, f"{md.relative_to(ROOT)}: link out of the repository: {target}"
        path = (md.parent / target.split("#", 1)[0]).resolve()
        assert path.is_relative_to(ROOT), f"{md.relative_to(ROOT)}: {target} leaves the repository"
        assert path.exists(), f"{md.relative_to(ROOT)}: {target} does not exist"


def test_readme_is_a_users_page():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250
