"""OCT volumes as labs have them -> the scan format (``docs/spec/oct-scan-format.md``).

:func:`read_volume` reads a NumPy ``.npy`` volume, a (multi-page) TIFF stack, or a vendor file
through the maintained reader oct-converter (PyPI) (the
optional extra ``pip install "cavityplan[vendor]"``): Topcon ``.fds``/``.fda``, Heidelberg
``.e2e``, Zeiss ``.img``, Bioptigen/Optovue ``.oct`` and DICOM. :func:`import_volume` writes it as
a scan folder with the spacings the caller gives (the raw formats carry none the project trusts).
``cavityplan import-scan`` is the command line of it.

Volumes are (n_bscans, rows, cols) after ``axes``: row 0 the shallowest (the air side), columns
along a B-scan (x), B-scans across (y). 8- and 16-bit integer volumes keep their values; any other
volume (floats, wider integers) is mapped linearly from its [min, max] onto 0..65535 (16 bit), and
the mapping is recorded in ``scan.json``'s labels.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

#: Vendor readers of oct-converter by name: (class, whether read_oct_volume returns a list).
VENDORS = {
    "fds": ("FDS", False),
    "fda": ("FDA", False),
    "e2e": ("E2E", True),
    "img": ("IMG", False),
    "boct": ("BOCT", True),
    "poct": ("POCT", True),
    "dicom": ("Dicom", False),
}
#: File extension -> vendor reader (".oct" is ambiguous: Bioptigen or Optovue, so it needs ``vendor=``).
VENDOR_EXTENSIONS = {".fds": "fds", ".fda": "fda", ".e2e": "e2e", ".img": "img", ".dcm": "dicom"}
#: ``labels.import_tool`` of a scan this module wrote (``overwrite`` replaces only such a scan).
IMPORT_TOOL = "cavityplan import-scan"
_AXES = ("bscan", "row", "col")


def _parse_axes(axes) -> tuple[int, int, int]:
    names = [a.strip() for a in axes.split(",")] if isinstance(axes, str) else list(axes)
    if sorted(names) != sorted(_AXES):
        raise ValueError(f"axes: expected a permutation of 'bscan,row,col' naming the volume's axes in order, got {axes!r}")
    return tuple(names.index(a) for a in _AXES)


def _vendor_volume(path: Path, vendor: str, *, volume: int, img_shape) -> np.ndarray:
    try:
        import oct_converter.readers as readers
    except ImportError:
        raise ValueError(
            f"{path}: reading {vendor!r} files needs the optional reader oct-converter: pip install \"cavityplan[vendor]\" "
            "(or pip install oct-converter)"
        ) from None
    cls_name, many = VENDORS[vendor]
    reader = getattr(readers, cls_name)(path)
    try:
        if vendor == "img":
            if img_shape is None:
                raise ValueError(f"{path}: a Zeiss .img file is raw bytes; give its B-scan shape (rows, cols) (--img-shape ROWS COLS)")
            got = reader.read_oct_volume(rows=int(img_shape[0]), cols=int(img_shape[1]))
        else:
            got = reader.read_oct_volume()
    except ValueError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise ValueError(f"{path}: oct-converter's {cls_name} reader failed: {exc}") from None
    except (OSError, KeyError, IndexError, TypeError, AttributeError, EOFError) as exc:
        raise ValueError(f"{path}: oct-converter's {cls_name} reader failed ({type(exc).__name__}: {exc})") from None
    vols = list(got) if many or isinstance(got, list) else [got]
    if not vols:
        raise ValueError(f"{path}: holds no OCT volume")
    if not 0 <= volume < len(vols):
        raise ValueError(f"volume: {path} holds {len(vols)} volume(s) (0..{len(vols) - 1}), got {volume}")
    slices = vols[volume].volume
    try:
        return np.stack([np.asarray(s) for s in slices])
    except ValueError as exc:
        raise ValueError(f"{path}: the B-scans of volume {volume} differ in shape ({exc})") from None


def read_volume(path, *, axes="bscan,row,col", vendor: str | None = None, volume: int = 0, img_shape=None) -> np.ndarray:
    """Reads an OCT volume as an (n_bscans, rows, cols) array.

    Parameters
    ----------
    path : str or Path
        A ``.npy`` array (2-D: one B-scan; 3-D: a volume), a ``.tif``/``.tiff`` (multi-page: one
        page per B-scan), or a vendor file (see ``vendor``).
    axes : str
        The order of the file's axes as names, e.g. ``"row,col,bscan"`` (default
        ``"bscan,row,col"``) (``.npy`` and TIFF; vendor volumes come as B-scans of rows x cols).
    vendor : {"fds", "fda", "e2e", "img", "boct", "poct", "dicom"}, optional
        Read through oct-converter's reader of that name (default: from the extension, see
        :data:`VENDOR_EXTENSIONS`).
    volume : int
        Which volume of a file that holds several (E2E, Bioptigen).
    img_shape : (rows, cols), optional
        The B-scan shape of a raw Zeiss ``.img`` file.

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        An unreadable file, a volume that is not 2-D/3-D single-channel numbers (e.g. RGB),
        non-finite values, empty axes, bad ``axes``, or a vendor file without the optional reader;
        every message names the file or the argument.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such volume file")
    ext = p.suffix.lower()
    if vendor is not None and vendor not in VENDORS:
        raise ValueError(f"vendor: expected one of {', '.join(VENDORS)}, got {vendor!r}")
    if vendor is None and ext == ".oct":
        raise ValueError(f"{p}: a .oct file may be Bioptigen or Optovue; say which with vendor='boct' or 'poct' (--vendor)")
    vendor = vendor or VENDOR_EXTENSIONS.get(ext)
    order = _parse_axes(axes)
    if vendor is not None:
        a = _vendor_volume(p, vendor, volume=volume, img_shape=img_shape)
    elif ext == ".npy":
        try:
            a = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise ValueError(f"{p}: not a readable .npy array ({exc})") from None
    elif ext in (".tif", ".tiff"):
        import tifffile

        try:
            a = tifffile.imread(p)
        except (ValueError, OSError, tifffile.TiffFileError) as exc:
            raise ValueError(f"{p}: not a readable TIFF ({exc})") from None
    else:
        raise ValueError(f"{p}: unknown volume type {ext or '(no extension)'!r}: expected .npy, .tif/.tiff or a vendor file ({', '.join(VENDOR_EXTENSIONS)}, .oct)")
    a = np.asarray(a)
    if a.dtype.kind not in "uif" or a.dtype == np.bool_:
        raise ValueError(f"{p}: expected numbers, got an array of {a.dtype}")
    one_bscan = a.ndim == 2
    if one_bscan:
        a = a[None]  # one B-scan (rows, cols): ``axes`` orders volumes only
    if a.ndim != 3:
        hint = " (colour images? the format needs one channel)" if a.ndim == 4 and a.shape[-1] in (3, 4) else ""
        raise ValueError(f"{p}: expected a 3-D volume (or one 2-D B-scan), got shape {a.shape}{hint}")
    if vendor is None and not one_bscan:
        a = np.transpose(a, order)
    if min(a.shape) < 1 or a.shape[1] < 2:
        raise ValueError(f"{p}: expected at least 1 B-scan of 2 x 1 pixels (n_bscans, rows, cols), got {a.shape}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise ValueError(f"{p}: the volume holds non-finite values")
    return a


def to_bit_depth(a: np.ndarray) -> tuple[np.ndarray, int, dict]:
    """(pixels, bit depth, labels): 8/16-bit integers kept; anything else mapped linearly onto 0..65535."""
    if a.dtype == np.uint8:
        return a, 8, {}
    if a.dtype == np.uint16:
        return a, 16, {}
    lo, hi = float(a.min()), float(a.max())
    scale = 65535.0 / (hi - lo) if hi > lo else 0.0
    px = np.rint((a.astype(np.float64) - lo) * scale)
    labels = {"import_intensity": f"linear: value {lo:.9g} -> 0, {hi:.9g} -> 65535 (from {a.dtype})"}
    return px, 16, labels


def _remove_previous_import(out: Path) -> None:
    """With overwrite: removes a scan this module wrote before (scan.json, its images), else refuses."""
    from .._files import read_json, remove_written

    manifest = out / "scan.json"
    meta = read_json(manifest, what="scan.json") if manifest.is_file() else None
    labels = meta.get("labels") if isinstance(meta, dict) else None
    if not (isinstance(labels, dict) and labels.get("import_tool") == IMPORT_TOOL):
        raise FileExistsError(f"{out}: not empty and not a scan written by {IMPORT_TOOL}; not replacing it (choose a new folder)")
    files = [f for f in meta.get("images", []) if isinstance(f, str)] + ([meta["stack"]] if isinstance(meta.get("stack"), str) else [])
    remove_written(out, files + ["scan.json"], field="images", source=manifest)


def import_volume(
    src,
    out,
    *,
    lateral_spacing_mm: float,
    axial_spacing_mm: float,
    bscan_spacing_mm: float,
    axes="bscan,row,col",
    flip_rows: bool = False,
    origin_mm=(0.0, 0.0, 0.0),
    refractive_index: float = 1.0,
    incident_vector=None,
    center_mm=None,
    labels: dict | None = None,
    stack: bool = False,
    overwrite: bool = False,
    vendor: str | None = None,
    volume: int = 0,
    img_shape=None,
) -> Path:
    """Reads a volume (:func:`read_volume`) and writes it as a scan folder ``out``.

    Parameters
    ----------
    src : str or Path
        The volume file.
    out : str or Path
        The scan folder: new or empty; with ``overwrite``, a folder this function wrote before
        (anything else is refused).
    lateral_spacing_mm, axial_spacing_mm, bscan_spacing_mm : float
        Pixel spacings (mm, > 0): along a B-scan (x), down a column (optical path in air), between B-scans (y).
    axes, vendor, volume, img_shape
        See :func:`read_volume`.
    flip_rows : bool
        The file's row 0 is the deepest row: flip so that row 0 is on the air side.
    origin_mm, refractive_index, incident_vector, center_mm, labels
        Written to ``scan.json`` (spec fields; ``labels`` strings and numbers).
    stack : bool
        Write one multi-page ``volume.tif`` instead of ``bscans/*.png``.

    Returns
    -------
    Path
        The scan folder (``cavityplan.oct.read_scan`` reads it).

    Raises
    ------
    FileNotFoundError, ValueError
        From :func:`read_volume`, bad spacings or vectors (named), ``out`` inside ``src``'s folder
        is allowed but ``out`` being ``src`` is not.
    FileExistsError
        ``out`` is not empty (without ``overwrite``, or not an earlier import).
    """
    from .._files import check_not_inside, prepare_output_dir
    from .io import write_scan

    src, out = Path(src), Path(out)
    check_not_inside([out], [src], what="out")
    for name, v in (("lateral_spacing_mm", lateral_spacing_mm), ("axial_spacing_mm", axial_spacing_mm), ("bscan_spacing_mm", bscan_spacing_mm), ("refractive_index", refractive_index)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")
    for name, v in (("origin_mm", origin_mm), ("incident_vector", incident_vector), ("center_mm", center_mm)):
        if v is not None:
            arr = np.asarray(v, float)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: expected 3 finite numbers, got {v!r}")
    if incident_vector is not None:
        v = np.asarray(incident_vector, float)
        if not (np.linalg.norm(v) > 0 and v[2] < 0):
            raise ValueError(f"incident_vector: must point into the tissue (z < 0), got {list(v)}")
        incident_vector = v / np.linalg.norm(v)
    bad = [k for k, v in dict(labels or {}).items() if not isinstance(k, str) or not isinstance(v, (str, int, float)) or isinstance(v, bool)]
    if bad:
        raise ValueError(f"labels: values must be strings or numbers, got {bad[0]!r}: {json.dumps(labels[bad[0]])[:40]}")
    a = read_volume(src, axes=axes, vendor=vendor, volume=volume, img_shape=img_shape)
    if flip_rows:
        a = a[:, ::-1, :]
    px, bits, extra = to_bit_depth(a)
    lab = {**dict(labels or {}), **extra, "import_tool": IMPORT_TOOL, "import_source": src.name}
    if not prepare_output_dir(out, overwrite, replaces="a scan imported before"):
        _remove_previous_import(out)
    return write_scan(
        out, px, lateral_spacing_mm=lateral_spacing_mm, axial_spacing_mm=axial_spacing_mm, bscan_spacing_mm=bscan_spacing_mm,
        origin_mm=origin_mm, refractive_index=refractive_index, incident_vector=incident_vector, center_mm=center_mm,
        labels=lab, bit_depth=bits, stack=stack,
    )  # fmt: skip
