"""The provenance stamp that studies and benches write beside their figures."""

import json

import pytest

from cavityplan.experiments.provenance import git_commit, markdown_stamp, provenance, write_markdown


def test_record_has_what_a_dated_figure_needs():
    r = provenance("bench x --y")
    assert r["command"] == "bench x --y"
    for key in ("date", "host", "cores", "load_average", "python", "numpy", "cavityplan", "commit"):
        assert key in r
    assert r["cores"] >= 1 and r["date"].endswith("UTC")
    json.dumps(r)  # JSON-able


def test_commit_outside_a_work_tree_is_unknown(tmp_path):
    assert git_commit(tmp_path) == "unknown"


def test_stamp_states_load_commit_and_command():
    r = provenance("cmd")
    r["load_average"] = [1.0, 2.5, 3.0]
    text = markdown_stamp(r, load_after=[4.0, 2.0, 1.0])
    assert "`cmd`" in text and "1.00 / 2.50 / 3.00 at the start" in text and "4.00 / 2.00 / 1.00 at the end" in text
    assert r["commit"] in text and f"{r['cores']} cores" in text


def test_write_markdown_keeps_an_existing_file_unless_asked(tmp_path):
    p = tmp_path / "results" / "x.md"
    write_markdown(p, "T", "| a |\n|---|\n| 1 |\n", provenance("c"))
    first = p.read_text()
    assert first.startswith("# T\n\nMeasured ") and first.endswith("| 1 |\n")
    with pytest.raises(FileExistsError, match="x.md"):
        write_markdown(p, "T", "other", provenance("c"))
    assert p.read_text() == first
    write_markdown(p, "T", "other", provenance("c"), overwrite=True)
    assert p.read_text().endswith("other\n")
