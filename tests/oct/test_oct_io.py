"""Reader/validator of the OCT scan format: round trips and every malformed input."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cavityplan.oct import ScanFormatError, read_dataset, read_scan, validate_scan, write_scan

SPACING = dict(lateral_spacing_mm=0.01, axial_spacing_mm=0.005, bscan_spacing_mm=0.02)


def _images(rng, n=3, rows=20, cols=15, top=255):
    return rng.integers(0, top + 1, size=(n, rows, cols))


def _meta(folder: Path) -> dict:
    return json.loads((folder / "scan.json").read_text())


def _rewrite(folder: Path, **changes):
    m = _meta(folder)
    for k, v in changes.items():
        if v is _DELETE:
            m.pop(k, None)
        else:
            m[k] = v
    (folder / "scan.json").write_text(json.dumps(m))


_DELETE = object()


@pytest.fixture
def scan_dir(tmp_path, rng):
    return write_scan(tmp_path / "scan", _images(rng), origin_mm=(1.0, 2.0, 3.0), incident_vector=(0.0, 0.6, -0.8), labels={"tissue": "agar"}, **SPACING)


def test_round_trip_png8(tmp_path, rng):
    imgs = _images(rng)
    write_scan(tmp_path / "s", imgs, origin_mm=(1.0, 2.0, 3.0), refractive_index=1.4, incident_vector=(0, 0.6, -0.8), center_mm=(0.1, 0.2, 0.3), labels={"energy_J": 56}, **SPACING)
    s = read_scan(tmp_path / "s")
    assert s.images.dtype == np.float32 and s.images.shape == (3, 20, 15)
    np.testing.assert_array_equal(s.images, imgs)
    m = s.meta
    assert (m.lateral_spacing_mm, m.axial_spacing_mm, m.bscan_spacing_mm) == (0.01, 0.005, 0.02)
    np.testing.assert_allclose(m.origin_mm, [1, 2, 3])
    np.testing.assert_allclose(m.incident_vector, [0, 0.6, -0.8])
    np.testing.assert_allclose(m.center_mm, [0.1, 0.2, 0.3])
    assert m.refractive_index == 1.4 and m.labels == {"energy_J": 56} and m.full_scale == 255
    assert s.path == (tmp_path / "s").resolve()
    # scan.json itself is accepted as the path too
    assert read_scan(tmp_path / "s" / "scan.json").shape == (3, 20, 15)


def test_round_trip_png16_and_multipage_tiff(tmp_path, rng):
    imgs = _images(rng, top=65535)
    write_scan(tmp_path / "a", imgs, bit_depth=16, **SPACING)
    write_scan(tmp_path / "b", imgs, bit_depth=16, stack=True, **SPACING)
    for name in "ab":
        s = read_scan(tmp_path / name)
        np.testing.assert_array_equal(s.images, imgs)
        assert s.meta.full_scale == 65535
    assert read_scan(tmp_path / "b").meta.stack == "volume.tif"


def test_defaults_and_directory_listing(tmp_path, rng):
    """No 'images': every bscans/*.png|tif|tiff sorted by name; defaults for optional fields."""
    import tifffile

    d = tmp_path / "s"
    (d / "bscans").mkdir(parents=True)
    imgs = _images(rng, n=3).astype(np.uint8)
    cv2.imwrite(str(d / "bscans" / "0002.png"), imgs[2])
    tifffile.imwrite(d / "bscans" / "0000.tif", imgs[0])
    cv2.imwrite(str(d / "bscans" / "0001.png"), imgs[1])
    (d / "bscans" / "notes.txt").write_text("ignored")
    (d / "scan.json").write_text(json.dumps({"format": "oct-bscan-stack", "version": 1, **SPACING}))
    s = read_scan(d)
    np.testing.assert_array_equal(s.images, imgs)
    np.testing.assert_array_equal(s.meta.origin_mm, [0, 0, 0])
    assert s.meta.refractive_index == 1.0 and s.meta.incident_vector is None and s.meta.center_mm is None
    assert s.meta.labels == {}
    validate_scan(d)


def test_world_coordinates_follow_spec(scan_dir):
    s = read_scan(scan_dir)
    np.testing.assert_allclose(s.x(), 1.0 + 0.01 * np.arange(15))
    np.testing.assert_allclose(s.y(), 2.0 + 0.02 * np.arange(3))
    np.testing.assert_allclose(s.surface_z([0, 4]), [3.0, 3.0 - 4 * 0.005])


def test_row_to_z_applies_index_only_below_surface(tmp_path, rng):
    write_scan(tmp_path / "s", _images(rng), refractive_index=1.5, origin_mm=(0, 0, 1.0), **SPACING)
    s = read_scan(tmp_path / "s")
    rs = 10.0
    np.testing.assert_allclose(s.row_to_z(4.0, rs), 1.0 - 4 * 0.005)
    np.testing.assert_allclose(s.row_to_z(10.0, rs), 1.0 - 10 * 0.005)
    np.testing.assert_allclose(s.row_to_z(16.0, rs), 1.0 - 10 * 0.005 - 6 * 0.005 / 1.5)


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("format", _DELETE, "format: required field is missing"),
        ("format", "oct", "format: expected"),
        ("version", 2, "version: unsupported version 2"),
        ("version", _DELETE, "version: required"),
        ("lateral_spacing_mm", _DELETE, "lateral_spacing_mm: required field is missing"),
        ("axial_spacing_mm", 0, "axial_spacing_mm: must be > 0"),
        ("bscan_spacing_mm", -0.1, "bscan_spacing_mm: must be > 0"),
        ("lateral_spacing_mm", "0.01", "lateral_spacing_mm: expected a number"),
        ("lateral_spacing_mm", True, "lateral_spacing_mm: expected a number"),
        ("refractive_index", 0.0, "refractive_index: must be > 0"),
        ("origin_mm", [0, 0], "origin_mm: expected a list of 3 numbers"),
        ("laser", {"incident_vector": [0, 0, 1]}, "laser.incident_vector: must point into the tissue"),
        ("laser", {"incident_vector": [0, 0, -2]}, "laser.incident_vector: must be a unit vector"),
        ("laser", {"incident": [0, 0, -1]}, "laser.incident: unknown field"),
        ("laser", [0, 0, -1], "laser: expected an object"),
        ("labels", "agar", "labels: expected an object"),
        ("spacing", 1.0, "spacing: unknown field"),
        ("images", [], "images: is empty"),
        ("images", "bscans/0000.png", "images: expected a list"),
        ("images", ["bscans/9999.png"], "9999.png: file not found"),
        ("images", [3], "images[0]: expected a non-empty relative path"),
        ("stack", "volume.tif", "give either 'images' or 'stack'"),
    ],
)
def test_bad_fields_name_file_and_field(scan_dir, field, value, words):
    _rewrite(scan_dir, **{field: value})
    with pytest.raises(ScanFormatError) as e:
        read_scan(scan_dir)
    msg = str(e.value)
    assert words in msg, msg
    assert "scan" in msg  # names the file


@pytest.mark.parametrize(("reader", "kind"), [(read_scan, "scan"), (read_dataset, "dataset")])
def test_missing_folder_and_manifest(tmp_path, reader, kind):
    with pytest.raises(ScanFormatError, match=f"{kind} folder not found"):
        reader(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ScanFormatError, match=rf"{kind}\.json: file not found"):
        reader(tmp_path / "empty")


def test_malformed_json(scan_dir):
    (scan_dir / "scan.json").write_text('{"format": "oct-bscan-stack",')
    with pytest.raises(ScanFormatError, match=r"scan\.json: invalid JSON at line 1"):
        read_scan(scan_dir)
    (scan_dir / "scan.json").write_text("[1, 2]")
    with pytest.raises(ScanFormatError, match="expected a JSON object"):
        read_scan(scan_dir)
    (scan_dir / "scan.json").write_text("")
    with pytest.raises(ScanFormatError, match="is empty"):
        read_scan(scan_dir)


def test_empty_or_missing_bscans_folder(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    (d / "scan.json").write_text(json.dumps({"format": "oct-bscan-stack", "version": 1, **SPACING}))
    with pytest.raises(ScanFormatError, match=r"bscans: folder not found"):
        read_scan(d)
    (d / "bscans").mkdir()
    with pytest.raises(ScanFormatError, match=r"bscans: contains no \.png"):
        read_scan(d)


def test_unequal_sizes(scan_dir, rng):
    cv2.imwrite(str(scan_dir / "bscans" / "0001.png"), _images(rng, 1, 21, 15)[0].astype(np.uint8))
    with pytest.raises(ScanFormatError, match=r"0001\.png: has size 21x15 .* but 0000\.png has 20x15"):
        read_scan(scan_dir)


def test_mixed_bit_depth(scan_dir, rng):
    cv2.imwrite(str(scan_dir / "bscans" / "0002.png"), _images(rng, 1, top=65535)[0].astype(np.uint16))
    with pytest.raises(ScanFormatError, match=r"0002\.png: has pixel type uint16"):
        read_scan(scan_dir)


def test_colour_image(scan_dir, rng):
    cv2.imwrite(str(scan_dir / "bscans" / "0001.png"), rng.integers(0, 255, (20, 15, 3)).astype(np.uint8))
    with pytest.raises(ScanFormatError, match=r"0001\.png: .*colour"):
        read_scan(scan_dir)


def test_colour_tiff_stack(tmp_path, rng):
    import tifffile

    write_scan(tmp_path / "s", _images(rng), stack=True, **SPACING)
    (tmp_path / "s" / "volume.tif").unlink()
    tifffile.imwrite(tmp_path / "s" / "volume.tif", rng.integers(0, 255, (20, 15, 3)).astype(np.uint8), photometric="rgb")
    with pytest.raises(ScanFormatError, match=r"volume\.tif: page 0 .*colour"):
        read_scan(tmp_path / "s")


def test_float_tiff_rejected(scan_dir, rng):
    import tifffile

    (scan_dir / "bscans" / "0001.png").unlink()
    tifffile.imwrite(scan_dir / "bscans" / "0001.tif", rng.random((20, 15)).astype(np.float32))
    _rewrite(scan_dir, images=["bscans/0000.png", "bscans/0001.tif", "bscans/0002.png"])
    with pytest.raises(ScanFormatError, match=r"0001\.tif: .*pixel type float32"):
        read_scan(scan_dir)


def test_truncated_and_corrupt_png(scan_dir):
    f = scan_dir / "bscans" / "0001.png"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanFormatError, match=r"0001\.png: is truncated"):
        read_scan(scan_dir)
    f.write_bytes(b"not a png at all")
    with pytest.raises(ScanFormatError, match=r"0001\.png: is not a PNG"):
        read_scan(scan_dir)
    f.write_bytes(b"")
    with pytest.raises(ScanFormatError, match=r"0001\.png: is empty"):
        read_scan(scan_dir)
    # a valid header and end but damaged pixel data
    bad = bytearray(data)
    mid = len(bad) // 2
    bad[mid : mid + 40] = b"\x00" * 40
    f.write_bytes(bytes(bad))
    with pytest.raises(ScanFormatError, match=r"0001\.png: corrupt PNG"):
        read_scan(scan_dir)


def test_truncated_tiff(tmp_path, rng):
    write_scan(tmp_path / "s", _images(rng), stack=True, **SPACING)
    f = tmp_path / "s" / "volume.tif"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 3])
    with pytest.raises(ScanFormatError, match=r"volume\.tif: corrupt or truncated TIFF"):
        read_scan(tmp_path / "s")


def test_multipage_tiff_in_image_list_rejected(scan_dir, rng):
    import tifffile

    tifffile.imwrite(scan_dir / "bscans" / "0003.tif", _images(rng, 2).astype(np.uint8), photometric="minisblack")
    _rewrite(scan_dir, images=["bscans/0000.png", "bscans/0003.tif"])
    with pytest.raises(ScanFormatError, match=r"0003\.tif: has 2 pages"):
        read_scan(scan_dir)


def test_never_reads_truth(scan_dir):
    (scan_dir / "truth.json").write_text("this is not json and must never be opened")
    read_scan(scan_dir)


def test_write_scan_never_overwrites(scan_dir, rng):
    with pytest.raises(FileExistsError):
        write_scan(scan_dir, _images(rng), **SPACING)


# ----------------------------------------------------------------------------- dataset.json


def _dataset(tmp_path, rng, entries=None):
    root = tmp_path / "ds"
    for m in ("agar-0.5-low", "agar-1.5-mid"):
        for i in (1, 2):
            write_scan(root / m / f"cavity-{i}", _images(rng, 1), **SPACING)
    if entries is None:
        entries = [
            {"path": f"{m}/cavity-{i}", "model": m, "tissue": m[:8], "energy_J": 25, "index": i}
            for m in ("agar-0.5-low", "agar-1.5-mid")
            for i in (1, 2)
        ]
    (root / "dataset.json").write_text(json.dumps({"format": "cavity-dataset", "version": 1, "cavities": entries}))
    return root


def test_read_dataset(tmp_path, rng):
    root = _dataset(tmp_path, rng)
    ds = read_dataset(root)
    assert len(ds) == 4 and ds.models == ["agar-0.5-low", "agar-1.5-mid"]
    c = ds.cavities[1]
    assert c.path.is_absolute() and c.path == (root / "agar-0.5-low" / "cavity-2").resolve()
    assert (c.model, c.tissue, c.energy_J, c.index) == ("agar-0.5-low", "agar-0.5", 25.0, 2)
    assert [x.index for x in ds.by_model("agar-1.5-mid")] == [1, 2]
    assert c.read().shape == (1, 20, 15)
    assert read_dataset(root / "dataset.json").path == ds.path


@pytest.mark.parametrize(
    "mutate, words",
    [
        (lambda e: e[0].pop("model"), r"cavities\[0\]\.model: required field is missing"),
        (lambda e: e[1].pop("energy_J"), r"cavities\[1\]\.energy_J: required"),
        (lambda e: e[2].update(index="2"), r"cavities\[2\]\.index: expected an integer"),
        (lambda e: e[0].update(path="agar-0.5-low/cavity-9"), r"cavity-9: cavity folder not found"),
        (lambda e: e[3].update(index=1), r"duplicate model 'agar-1.5-mid' index 1"),
        (lambda e: e.clear(), r"cavities: is empty"),
    ],
)
def test_bad_dataset(tmp_path, rng, mutate, words):
    entries = [
        {"path": f"{m}/cavity-{i}", "model": m, "tissue": "agar", "energy_J": 25, "index": i}
        for m in ("agar-0.5-low", "agar-1.5-mid")
        for i in (1, 2)
    ]
    mutate(entries)
    root = _dataset(tmp_path, rng, entries)
    with pytest.raises(ScanFormatError, match=words):
        read_dataset(root)


def test_dataset_missing_scan_json(tmp_path, rng):
    root = _dataset(tmp_path, rng)
    (root / "agar-1.5-mid" / "cavity-2" / "scan.json").unlink()
    with pytest.raises(ScanFormatError, match=r"cavity-2/scan\.json: file not found"):
        read_dataset(root)
    (root / "dataset.json").write_text(json.dumps({"format": "x", "version": 1, "cavities": []}))
    with pytest.raises(ScanFormatError, match="format: expected"):
        read_dataset(root)
