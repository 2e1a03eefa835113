"""Where a measurement came from: host, cores, load, versions, commit and date.

Studies and benches stamp what they write with :func:`provenance`, so that a dated figure in
``docs/studies/`` or ``benches/results/`` says on which machine, under which load and from which
code it was measured (the machines this project runs on are shared and noisy: a time without its
load average means little).

>>> from cavityplan.experiments.provenance import provenance, markdown_stamp
>>> p = provenance("python benches/bench_simulate.py")
>>> sorted(p)[:4]
['cavityplan', 'command', 'commit', 'cores']
"""

from __future__ import annotations

import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["provenance", "git_commit", "load_average", "markdown_stamp", "write_markdown"]


def git_commit(*places: str | os.PathLike) -> str:
    """Short commit of the first git work tree among ``places`` (default: this package's folder,
    then the current directory), with ``+dirty`` when tracked files differ from it; ``"unknown"``
    outside a work tree (an installed wheel)."""
    candidates = list(places) or [Path(__file__).resolve().parent, Path.cwd()]
    for where in candidates:
        try:
            head = subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10
            )
            if head.returncode != 0:
                continue
            dirty = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=where, capture_output=True, text=True, timeout=10,
            )
        except (OSError, subprocess.SubprocessError):
            continue
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    return "unknown"


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (None where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def provenance(command: str | None = None) -> dict:
    """A JSON-able record of the run: ``command`` (default: this process's argv), ``date`` (UTC),
    ``host``, ``cores``, ``load_average`` (1/5/15 min, at the call), ``python``, ``numpy``,
    ``cavityplan`` (version) and ``commit`` (see :func:`git_commit`)."""
    import numpy as np

    from .. import __version__

    return {
        "command": command if command is not None else " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "host": socket.gethostname(),
        "cores": os.cpu_count(),
        "load_average": load_average(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cavityplan": __version__,
        "commit": git_commit(),
    }


def markdown_stamp(record: dict, *, load_after: list[float] | None = None) -> str:
    """One markdown paragraph stating the record (and the load at the end, when given)."""
    load = record.get("load_average")
    parts = [
        f"Measured {record['date']} by `{record['command']}`",
        f"on {record['host']} ({record['cores']} cores",
        f"load average {' / '.join(f'{x:.2f}' for x in load)} at the start" if load else "load unknown",
    ]
    text = parts[0] + " " + parts[1] + ", " + parts[2]
    if load_after:
        text += f", {' / '.join(f'{x:.2f}' for x in load_after)} at the end"
    text += (
        f"); cavityplan {record['cavityplan']} at commit {record['commit']}, "
        f"Python {record['python']}, numpy {record['numpy']}."
    )
    return text + "\n"


def write_markdown(path: str | os.PathLike, title: str, body: str, record: dict, *, overwrite: bool = False) -> Path:
    """Write a result page: ``# title``, the stamp of ``record`` (with the load now as the end
    load), then ``body`` (markdown). An existing file is kept unless ``overwrite``."""
    from .._files import atomic_write

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; pass overwrite=True (or --overwrite) to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    text = f"# {title}\n\n" + markdown_stamp(record, load_after=load_average()) + "\n" + body.rstrip("\n") + "\n"
    atomic_write(path, text, overwrite=True)
    return path
