"""Safe names and safe writes: the one place where names from files become paths and outputs are written.

Every reader that takes a file or folder name out of an input file (``scan.json`` image
names, ``dataset.json`` cavity paths and model names, ``truth.json`` array files) goes
through :func:`safe_name` (one plain file-name component, e.g. a model name that becomes
``models/<name>-H1.json``) or :func:`safe_relpath` (a relative path that stays inside the
folder the user named, e.g. ``bscans/0000.png``). Every writer goes through
:func:`check_outputs` (all output paths checked before the first byte is written; outputs
never inside inputs) and :func:`atomic_path` / :func:`atomic_write` (unique temporary
name in the target folder, then ``os.replace``; a user's ``x.tmp`` is never touched).
:func:`remove_written` removes only the files a tool recorded as its own.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path, PurePosixPath

__all__ = [
    "UnsafeNameError",
    "read_json",
    "atomic_path",
    "atomic_write",
    "check_not_inside",
    "check_outputs",
    "prepare_output_dir",
    "read_marker",
    "replace_previous_run",
    "remove_outputs",
    "remove_written",
    "safe_name",
    "safe_relpath",
]


class UnsafeNameError(ValueError):
    """A name read from an input file would leave the folder it belongs to (or is no name at all)."""


def _where(source, field) -> str:
    s = f"{source}: " if source else ""
    return s + (f"{field}: " if field else "")


def safe_name(name, *, field: str = "name", source=None) -> str:
    """Checks that ``name`` (read from an input file) is one plain file-name component.

    Parameters
    ----------
    name : str
        The name as read.
    field, source : str
        The field and file it came from, for the message.

    Returns
    -------
    str
        ``name`` unchanged.

    Raises
    ------
    UnsafeNameError (a ValueError)
        Not a string, empty or blank, ``.`` or ``..``, containing ``/``, ``\\``, a NUL or
        another control character, or with leading/trailing white space.
    """
    w = _where(source, field)
    if not isinstance(name, str):
        raise UnsafeNameError(f"{w}expected a file-name string, got {type(name).__name__}")
    if not name or not name.strip():
        raise UnsafeNameError(f"{w}expected a non-empty name, got {name!r}")
    if name != name.strip():
        raise UnsafeNameError(f"{w}a name may not start or end with white space, got {name!r}")
    if name in (".", ".."):
        raise UnsafeNameError(f"{w}{name!r} is not a file name")
    bad = next((c for c in name if c in "/\\" or ord(c) < 32 or ord(c) == 127), None)
    if bad is not None:
        raise UnsafeNameError(f"{w}must be a plain file name (no folders), got {name!r} (contains {bad!r})")
    return name


def safe_relpath(folder, rel, *, field: str = "path", source=None) -> Path:
    """``folder / rel`` for a relative path ``rel`` read from an input file, kept inside ``folder``.

    ``rel`` uses ``/`` between components (``bscans/0000.png``); every component must pass
    :func:`safe_name` (so no ``..``, no absolute path, no ``\\``). The check is lexical: a
    symbolic link the user placed inside ``folder`` is the user's choice and is followed.

    Raises
    ------
    UnsafeNameError (a ValueError)
        Naming ``source``, ``field`` and the offending path.
    """
    w = _where(source, field)
    if not isinstance(rel, str):
        raise UnsafeNameError(f"{w}expected a relative path string, got {type(rel).__name__}")
    if not rel or not rel.strip():
        raise UnsafeNameError(f"{w}expected a non-empty relative path, got {rel!r}")
    if rel.startswith("/") or (len(rel) > 1 and rel[1] == ":") or rel.startswith("\\"):
        raise UnsafeNameError(f"{w}must be relative to {folder}, got {rel!r}")
    parts = [p for p in PurePosixPath(rel).parts if p != "."]
    if not parts:
        raise UnsafeNameError(f"{w}names no file, got {rel!r}")
    for part in parts:
        try:
            safe_name(part, field=field, source=source)
        except UnsafeNameError:
            raise UnsafeNameError(f"{w}must stay inside {folder} (plain names joined by '/'), got {rel!r}") from None
    return Path(folder).joinpath(*parts)


def read_json(path, *, what: str = "JSON file"):
    """Reads a JSON file; every failure is a ValueError (FileNotFoundError if missing) naming the file.

    Binary content (not UTF-8), invalid JSON and nesting too deep for the parser (a
    RecursionError inside ``json``) are reported as what they are, never as a bare
    UnicodeDecodeError or RecursionError.
    """
    import json

    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: no such {what}") from None
    except IsADirectoryError:
        raise ValueError(f"{p}: is a folder, expected a {what}") from None
    except OSError as exc:
        raise ValueError(f"{p}: cannot read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{p}: not a text {what} (byte {exc.start} is not UTF-8; a binary file?)") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON (line {exc.lineno} column {exc.colno}: {exc.msg})") from None
    except RecursionError:
        raise ValueError(f"{p}: JSON nested too deeply to read") from None


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def check_not_inside(outputs, inputs, *, what: str = "output") -> None:
    """Raises ValueError if any of ``outputs`` is (or lies inside) one of ``inputs``.

    Both are resolved (symbolic links followed), so ``-o SCAN/bscans`` and a link to it
    are caught alike.
    """
    ins = [(Path(i), Path(i).resolve()) for i in inputs if i is not None]
    for o in outputs:
        ro = Path(o).resolve()
        for raw, ri in ins:
            if _inside(ro, ri):
                raise ValueError(f"{o}: {what} lies inside the input {raw}; choose a folder outside it")


def check_outputs(paths, *, overwrite: bool, inputs=(), what: str = "output") -> list[Path]:
    """Checks every output path before anything is written.

    Parameters
    ----------
    paths : iterable of path-like
        The files a writer is about to create.
    overwrite : bool
        Whether existing files may be replaced.
    inputs : iterable of path-like
        Input files or folders the outputs must stay out of.

    Returns
    -------
    list of Path

    Raises
    ------
    FileExistsError
        An output exists and ``overwrite`` is False, or it exists as something other than
        a regular file (a folder, say), or an ancestor folder exists as a file.
    ValueError
        An output lies inside an input.
    """
    out = [Path(p) for p in paths]
    check_not_inside(out, inputs, what=what)
    for p in out:
        if p.exists() or p.is_symlink():
            if not p.is_file():
                raise FileExistsError(f"{p}: exists and is not a regular file; not replacing it")
            if not overwrite:
                raise FileExistsError(f"{p}: exists; not overwriting (use overwrite / --overwrite)")
        for a in p.parents:
            if a.exists():
                if not a.is_dir():
                    raise FileExistsError(f"{a}: exists and is not a folder (needed for {p})")
                break
    return out


def prepare_output_dir(out, overwrite: bool, *, replaces: str) -> bool:
    """Readies the folder ``out`` for a tool's outputs.

    Returns True when ``out`` was missing or empty (it now exists, empty). A non-empty folder
    raises FileExistsError unless ``overwrite``; with ``overwrite`` it returns False and the
    caller checks its own manifest there and removes only what it wrote before (see
    :func:`remove_written`). ``replaces`` names what may be replaced, for the message.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        out.mkdir(parents=True, exist_ok=True)
        return True
    if not overwrite:
        raise FileExistsError(f"{out}: exists and is not empty; pass overwrite=True (--overwrite) to replace {replaces} there")
    return False


def read_marker(path) -> dict | None:
    """The JSON object a tool left at ``path`` to mark a folder as its own, or None.

    None when the file is missing, unreadable, not JSON, nested too deeply or not a JSON object:
    whatever it holds, it is not a marker the caller may trust to overwrite the folder.
    """
    import json

    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    return obj if isinstance(obj, dict) else None


def remove_outputs(out, names) -> None:
    """Removes the top-level outputs ``names`` (the tool's own fixed file and folder names) from ``out``.

    For a tool whose outputs are whole files and folders of fixed names; a tool that writes
    beside a user's files records what it wrote and uses :func:`remove_written`.
    """
    import shutil

    out = Path(out)
    for name in names:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def replace_previous_run(out, overwrite: bool, *, manifest: str, fmt: str, generator: str, replaces: str, legacy=None) -> None:
    """Readies ``out`` for a tool that records every file it writes in a manifest.

    New or empty: created (:func:`prepare_output_dir`). Otherwise, with ``overwrite``, the
    folder must hold ``manifest`` of format ``fmt`` written by ``generator`` (its
    ``generator.name``); the files it lists in ``generator.files`` are removed (then folders
    left empty, :func:`remove_written`) and the manifest last: a user's own files beside them
    stay. ``legacy(obj)`` gives the file list of a manifest from before ``generator.files``.
    Anything else is a FileExistsError naming the folder or the manifest.
    """
    out = Path(out)
    if prepare_output_dir(out, overwrite, replaces=replaces):
        return
    path = out / manifest
    obj = read_marker(path) or {}
    gen = obj.get("generator")
    if obj.get("format") != fmt or not isinstance(gen, dict) or gen.get("name") != generator:
        raise FileExistsError(f"{out}: is not empty and holds no {manifest} written by {generator}; refusing to overwrite it even with overwrite=True")
    files = gen.get("files")
    if files is None and legacy is not None:
        files = legacy(obj)
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise FileExistsError(f"{path}: generator.files: expected a list of relative file names; refusing to overwrite")
    remove_written(out, files, field="generator.files", source=path)
    path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path, *, overwrite: bool = True):
    """Context manager yielding a unique temporary path beside ``path`` (same suffix).

    Write the file there (with any library that wants a file name: cv2, matplotlib,
    numpy); on a clean exit it replaces ``path`` atomically, on an error it is removed.
    Nothing else in the folder is touched. Creates the parent folder.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``overwrite`` is False (checked before and again before the replace).
    """
    p = Path(path)
    if not overwrite and (p.exists() or p.is_symlink()):
        raise FileExistsError(f"{p}: exists; not overwriting (use overwrite / --overwrite)")
    if p.exists() and not p.is_file():
        raise FileExistsError(f"{p}: exists and is not a regular file; not replacing it")
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=f".tmp{p.suffix}", dir=p.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        if not overwrite and (p.exists() or p.is_symlink()):
            raise FileExistsError(f"{p}: appeared while writing; not overwriting")
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path, data, *, overwrite: bool = True) -> Path:
    """Writes ``data`` (str as UTF-8, or bytes) to ``path`` through :func:`atomic_path`."""
    p = Path(path)
    with atomic_path(p, overwrite=overwrite) as tmp:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)
    return p


def remove_written(root, files, *, field: str = "files", source=None) -> int:
    """Removes the files a tool recorded as written under ``root``, then the folders left empty.

    ``files`` are relative paths (checked by :func:`safe_relpath`, so a tampered record cannot
    reach outside ``root``). Files not listed, and folders that still hold anything, stay.

    Returns
    -------
    int
        The number of files removed.
    """
    root = Path(root)
    dirs: set[Path] = set()
    n = 0
    for i, rel in enumerate(files):
        p = safe_relpath(root, rel, field=f"{field}[{i}]", source=source)
        if p.is_file() or p.is_symlink():
            p.unlink()
            n += 1
        for a in p.parents:
            if a == root or root not in a.parents:
                break
            dirs.add(a)
    for d in sorted(dirs, key=lambda q: len(q.parts), reverse=True):
        with contextlib.suppress(OSError):
            d.rmdir()  # only succeeds on an empty folder
    return n
