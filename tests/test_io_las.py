"""LAS/LAZ I/O: lossless round trips, local coordinates, chunking, and one named error per bad file."""

from __future__ import annotations

import datetime
import doctest
import hashlib
import struct
import uuid
from pathlib import Path

import laspy
import numpy as np
import pytest

from forestslam.errors import InputFormatError, OutputError
from forestslam.io import las_header, las_read, las_write
from forestslam.io.las_header import read_las_info
from forestslam.io.las_read import PointBlock, iter_point_chunks, read_points
from forestslam.io.las_write import CoordinateRangeError, rewrite_xyz, write_points

WKT = (
    'PROJCS["ETRS89 / TM35FIN(E,N)",GEOGCS["ETRS89",DATUM["European_Terrestrial_Reference_System_1989",'
    'SPHEROID["GRS 1980",6378137,298.257222101]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],'
    'PROJECTION["Transverse_Mercator"],PARAMETER["central_meridian",27],PARAMETER["scale_factor",0.9996],'
    'PARAMETER["false_easting",500000],UNIT["metre",1],AUTHORITY["EPSG","3067"]]'
)
ORIGIN_M = np.array([385_000.0, 6_790_000.0, 0.0])
GPS_TYPES = {"adjusted_standard": laspy.header.GpsTimeType.STANDARD, "week_seconds": laspy.header.GpsTimeType.WEEK_TIME}
LASZIP_USER_ID = b"laszip encoded"
# (point format, version): the legacy formats in 1.2, the 1.4 formats, and a legacy format in 1.4.
FORMATS = [(0, "1.2"), (1, "1.2"), (3, "1.2"), (3, "1.4"), (6, "1.4"), (7, "1.4"), (8, "1.4")]


# --- helpers ------------------------------------------------------------------------------------


def _random_source(path: Path, pf: int, version: str, gps_time_type: str, n: int, seed: int = 0) -> Path:
    """A file with random bytes in every standard dimension, two extra-bytes dims, VLRs and an EVLR."""
    rng = np.random.default_rng(seed)
    header = laspy.LasHeader(point_format=pf, version=version)
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams("range_m", np.float64, description="range from the scanner"),
            laspy.ExtraBytesParams("beam", np.uint8, description="laser beam id"),
        ]
    )
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([385_000.0, 6_790_000.0, 0.0])
    header.global_encoding.gps_time_type = GPS_TYPES[gps_time_type]
    header.file_source_id = 4711
    header.uuid = uuid.UUID(bytes=rng.bytes(16))
    header.system_identifier = "test scanner"
    header.generating_software = "test generator"
    header.creation_date = datetime.date(2021, 6, 15)
    header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(WKT))
    header.vlrs.append(laspy.VLR("forestslam_test", 7, "opaque payload", rng.bytes(37)))
    if version == "1.4":
        header.global_encoding.wkt = True

    points = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    # Random bytes reach every bit of every dimension: flags, reserved bits, NaN payloads.
    points.array.view(np.uint8)[:] = rng.integers(0, 256, points.array.nbytes, dtype=np.uint8)
    points.array["X"] = rng.integers(0, 900_000, n)
    points.array["Y"] = rng.integers(0, 900_000, n)
    points.array["Z"] = rng.integers(50_000, 90_000, n)
    if "gps_time" in points.array.dtype.names:
        points.array["gps_time"] = np.sort(rng.uniform(3.0e8, 3.0e8 + 600.0, n))

    with laspy.open(path, mode="w", header=header, do_compress=path.suffix == ".laz") as writer:
        writer.write_points(points)
        if version == "1.4":
            evlr = laspy.VLR("forestslam_test", 8, "an evlr", rng.bytes(5000))
            writer.write_evlrs(laspy.vlrs.vlrlist.VLRList([evlr]))
    return path


def _raw_records(path: Path) -> list[tuple[bytes, int, bytes, bytes]]:
    """(user_id, record_id, description, payload) of every VLR and EVLR, parsed from the file's bytes."""
    data = path.read_bytes()
    (header_size,) = struct.unpack_from("<H", data, 94)
    (count,) = struct.unpack_from("<I", data, 100)
    records, pos = [], header_size
    for _ in range(count):
        user_id, record_id, length, description = struct.unpack_from("<16sHH32s", data, pos + 2)
        records.append(
            (user_id.rstrip(b"\0"), record_id, description.rstrip(b"\0"), data[pos + 54 : pos + 54 + length])
        )
        pos += 54 + length
    if data[25] >= 4:  # LAS 1.4: EVLRs after the points
        pos, n_evlrs = struct.unpack_from("<QI", data, 235)
        for _ in range(n_evlrs):
            user_id, record_id, length, description = struct.unpack_from("<16sHQ32s", data, pos + 2)
            records.append(
                (user_id.rstrip(b"\0"), record_id, description.rstrip(b"\0"), data[pos + 60 : pos + 60 + length])
            )
            pos += 60 + length
    # The LASzip VLR describes the compression, not the data; it is rebuilt by every writer.
    return [r for r in records if r[0] != LASZIP_USER_ID]


def _assert_same_file_content(src: Path, dst: Path, changed: tuple[str, ...] = ()) -> None:
    """Header, every dimension's raw bytes (except ``changed``) and every VLR/EVLR are identical."""
    a, b = laspy.read(src), laspy.read(dst)
    ha, hb = a.header, b.header
    assert str(hb.version) == str(ha.version)
    assert hb.point_format.id == ha.point_format.id
    assert hb.point_count == ha.point_count
    np.testing.assert_array_equal(hb.scales, ha.scales)
    np.testing.assert_array_equal(hb.offsets, ha.offsets)
    assert hb.global_encoding.value == ha.global_encoding.value
    assert hb.uuid == ha.uuid
    assert hb.file_source_id == ha.file_source_id
    assert hb.system_identifier == ha.system_identifier
    assert hb.generating_software == ha.generating_software
    assert hb.creation_date == ha.creation_date
    assert tuple(hb.point_format.dimension_names) == tuple(ha.point_format.dimension_names)
    for name in ha.point_format.dimension_names:
        same = np.asarray(a.points[name]).tobytes() == np.asarray(b.points[name]).tobytes()
        expected = "changed" if name in changed else "equal"
        assert same != (name in changed), f"dimension {name}: expected {expected}"
    for name in a.points.array.dtype.names:  # packed bit fields too, raw
        if name not in changed:
            assert a.points.array[name].tobytes() == b.points.array[name].tobytes(), name
    assert _raw_records(dst) == _raw_records(src)
    # Bounds describe the new coordinates.
    for i, axis in enumerate("XYZ"):
        world = b.points.array[axis] * hb.scales[i] + hb.offsets[i]
        assert hb.mins[i] == pytest.approx(world.min(), abs=1e-9)
        assert hb.maxs[i] == pytest.approx(world.max(), abs=1e-9)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _identity(block: PointBlock) -> np.ndarray:
    return block.xyz_m


# --- round trips --------------------------------------------------------------------------------


@pytest.mark.parametrize("gps_time_type", ["adjusted_standard", "week_seconds"])
@pytest.mark.parametrize("suffix", [".las", ".laz"])
@pytest.mark.parametrize("pf, version", FORMATS)
def test_identity_rewrite_keeps_everything(tmp_path, pf, version, suffix, gps_time_type):
    src = _random_source(tmp_path / f"src{suffix}", pf, version, gps_time_type, n=7_001)
    dst = tmp_path / f"dst{suffix}"

    written = rewrite_xyz(src, dst, _identity, origin_m=ORIGIN_M, chunk_points=2_000, fields=("intensity", "range_m"))

    assert written == 7_001
    _assert_same_file_content(src, dst)
    info = read_las_info(dst)
    assert info.crs_wkt == WKT
    assert info.gps_time_type == gps_time_type
    assert info.has_gps_time == (pf not in (0, 2))
    assert info.dimension_names[-2:] == ("range_m", "beam")


def test_rewrite_converts_las_to_laz_losslessly(tmp_path):
    src = _random_source(tmp_path / "src.las", 6, "1.4", "adjusted_standard", n=3_000)
    dst = tmp_path / "dst.laz"
    rewrite_xyz(src, dst, _identity, origin_m=ORIGIN_M)
    assert laspy.read(dst).header.are_points_compressed
    _assert_same_file_content(src, dst)


def test_three_million_point_laz_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    n = 3_000_000
    xyz_world = ORIGIN_M + rng.uniform([0, 0, 80], [500, 500, 130], (n, 3))
    gps_time_s = np.sort(rng.uniform(3.0e8, 3.0e8 + 1200.0, n))
    fields = {
        "intensity": rng.integers(0, 65_536, n, dtype=np.uint16),
        "return_number": rng.integers(1, 8, n, dtype=np.uint8),
        "number_of_returns": rng.integers(1, 8, n, dtype=np.uint8),
        "classification": rng.integers(0, 20, n, dtype=np.uint8),
        "scan_angle": rng.integers(-15_000, 15_000, n, dtype=np.int16),
        "user_data": rng.integers(0, 256, n, dtype=np.uint8),
        "point_source_id": rng.integers(0, 65_536, n, dtype=np.uint16),
    }
    src, dst = tmp_path / "survey.laz", tmp_path / "corrected.laz"

    write_points(src, xyz_world, gps_time_s=gps_time_s, crs_wkt=WKT, fields=fields, chunk_points=700_000)
    block = read_points(src, origin_m=ORIGIN_M, fields=tuple(fields))
    n_written = rewrite_xyz(src, dst, _identity, origin_m=ORIGIN_M, chunk_points=1_000_000)

    assert n_written == n
    np.testing.assert_allclose(block.xyz_m, xyz_world - ORIGIN_M, rtol=0, atol=0.0005 + 1e-9)
    np.testing.assert_array_equal(block.gps_time_s, gps_time_s)
    for name, values in fields.items():
        np.testing.assert_array_equal(block.fields[name], values, err_msg=name)
    info = read_las_info(src)
    assert (info.point_count, info.version, info.point_format_id) == (n, "1.4", 6)
    assert info.crs_wkt == WKT
    with laspy.open(src) as reader:  # header only: no need to decompress 3 M points again
        assert reader.header.global_encoding.wkt
    # Same header, same points, same VLRs and a deterministic compressor give the very same bytes,
    # which covers every dimension and VLR without decompressing both files once more.
    assert _sha256(dst) == _sha256(src)
    assert any(r[1] == 2112 and WKT.encode() in r[3] for r in _raw_records(dst))


def test_parallel_and_serial_laz_are_identical(tmp_path, monkeypatch):
    rng = np.random.default_rng(5)
    xyz = ORIGIN_M + rng.uniform(0, 100, (120_000, 3))
    kwargs = dict(gps_time_s=np.arange(len(xyz)) * 1e-5, chunk_points=50_000)
    write_points(tmp_path / "parallel.laz", xyz, **kwargs)
    for module in (las_header, las_write):  # the reader's and the writer's backends
        monkeypatch.setattr(module, "_laz_backends", lambda: (laspy.LazBackend.Lazrs,))
    write_points(tmp_path / "serial.laz", xyz, **kwargs)
    serial_read = read_points(tmp_path / "parallel.laz", origin_m=ORIGIN_M)
    monkeypatch.undo()
    parallel_read = read_points(tmp_path / "parallel.laz", origin_m=ORIGIN_M)

    assert (
        laspy.read(tmp_path / "parallel.laz").points.array.tobytes()
        == laspy.read(tmp_path / "serial.laz").points.array.tobytes()
    )
    np.testing.assert_array_equal(serial_read.xyz_m, parallel_read.xyz_m)
    np.testing.assert_array_equal(serial_read.gps_time_s, parallel_read.gps_time_s)


# --- chunks, coordinates ------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_chunks_concatenate_to_the_whole_file(tmp_path, suffix):
    src = _random_source(tmp_path / f"src{suffix}", 7, "1.4", "adjusted_standard", n=10_007)
    whole = read_points(src, origin_m=ORIGIN_M, fields=("intensity", "beam"))

    blocks = list(iter_point_chunks(src, 3_000, origin_m=ORIGIN_M, fields=("intensity", "beam")))

    assert [b.start for b in blocks] == [0, 3_000, 6_000, 9_000]
    assert [len(b) for b in blocks] == [3_000, 3_000, 3_000, 1_007]
    assert whole.start == 0
    np.testing.assert_array_equal(np.concatenate([b.xyz_m for b in blocks]), whole.xyz_m)
    np.testing.assert_array_equal(np.concatenate([b.gps_time_s for b in blocks]), whole.gps_time_s)
    for name in ("intensity", "beam"):
        np.testing.assert_array_equal(np.concatenate([b.fields[name] for b in blocks]), whole.fields[name])
    assert whole.xyz_m.dtype == np.float64 and whole.xyz_m.shape == (10_007, 3)


def test_default_origin_is_round_and_near_the_data(tmp_path):
    src = tmp_path / "a.las"
    xyz = np.array([[385_123.4567, 6_791_234.5678, 101.25], [385_900.0, 6_791_900.0, 130.0]])
    write_points(src, xyz, gps_time_s=np.array([1.0, 2.0]))
    info = read_las_info(src)
    np.testing.assert_array_equal(info.default_origin(), [385_100.0, 6_791_200.0, 100.0])
    np.testing.assert_allclose(read_points(src).xyz_m, xyz - info.default_origin(), rtol=0, atol=0.0005)
    assert doctest.testmod(las_header).failed == 0 and doctest.testmod(las_read).failed == 0


@pytest.mark.parametrize(
    "scale, expected_x, expected_y",
    [
        (0.001, 385_123.457, 6_791_234.568),  # millimetre grid: stored value is the rounded one
        (0.0001, 385_123.4567, 6_791_234.5678),  # fine enough to hold the value itself
    ],
)
def test_local_coordinates_lose_no_precision(tmp_path, scale, expected_x, expected_y):
    origin = np.array([385_100.0, 6_791_200.0, 0.0])
    src = tmp_path / "p.laz"
    write_points(
        src,
        np.array([[385_123.4567, 6_791_234.5678, 87.5]]),
        gps_time_s=np.array([0.0]),
        scales=(scale,) * 3,
        offsets=(385_000.0, 6_790_000.0, 0.0),
    )
    xyz = read_points(src, origin_m=origin).xyz_m[0]
    assert abs(xyz[0] - (expected_x - origin[0])) < 1e-9
    assert abs(xyz[1] - (expected_y - origin[1])) < 1e-9
    assert abs(xyz[2] - 87.5) < 1e-9


def test_shift_changes_only_x_and_bounds(tmp_path):
    src = _random_source(tmp_path / "src.laz", 6, "1.4", "adjusted_standard", n=5_000)
    dst = tmp_path / "dst.laz"
    before = read_points(src, origin_m=ORIGIN_M)

    rewrite_xyz(src, dst, lambda b: b.xyz_m + [0.25, 0.0, 0.0], origin_m=ORIGIN_M, chunk_points=1_234)

    after = read_points(dst, origin_m=ORIGIN_M)
    np.testing.assert_allclose(after.xyz_m[:, 0] - before.xyz_m[:, 0], 0.25, atol=1e-9)
    np.testing.assert_array_equal(after.xyz_m[:, 1:], before.xyz_m[:, 1:])
    _assert_same_file_content(src, dst, changed=("X",))
    src_header = laspy.read(src).header
    dst_header = laspy.read(dst).header
    assert dst_header.mins[0] == pytest.approx(src_header.mins[0] + 0.25, abs=1e-9)
    assert dst_header.maxs[0] == pytest.approx(src_header.maxs[0] + 0.25, abs=1e-9)


def test_rewrite_reports_progress(tmp_path):
    src = _random_source(tmp_path / "src.las", 1, "1.2", "week_seconds", n=2_500)
    done = []
    rewrite_xyz(src, tmp_path / "dst.las", _identity, origin_m=ORIGIN_M, chunk_points=1_000, progress=done.append)
    assert done == [1_000, 2_000, 2_500]


# --- selective decompression ----------------------------------------------------------------------

BACKENDS = [laspy.LazBackend.Lazrs, laspy.LazBackend.LazrsParallel]


def _full_read(path: Path) -> laspy.LasData:
    """Every dimension decompressed, by laspy alone: the reference for selected reads."""
    with laspy.open(path, decompression_selection=laspy.DecompressionSelection.all()) as reader:
        return reader.read()


def _same_bytes(a, b) -> bool:
    """Equal to the bit (random bytes hold NaN floats, which == never matches)."""
    return np.asarray(a).tobytes() == np.asarray(b).tobytes()


def _record_selections(monkeypatch) -> list:
    """The decompression_selection (None: laspy's default, all) of every file opened for reading from here on."""
    seen = []
    real_open = laspy.open

    def spy(*args, **kwargs):
        if kwargs.get("mode", "r") == "r":
            seen.append(kwargs.get("decompression_selection"))
        return real_open(*args, **kwargs)

    monkeypatch.setattr(laspy, "open", spy)
    return seen


@pytest.mark.parametrize("backend", BACKENDS, ids=lambda b: b.name)
def test_selected_read_gives_the_xyz_and_gps_time_of_a_full_read(tmp_path, monkeypatch, backend):
    src = _random_source(tmp_path / "pf6.laz", 6, "1.4", "adjusted_standard", n=25_013)
    full = _full_read(src)
    monkeypatch.setattr(las_header, "_laz_backends", lambda: (backend,))
    seen = _record_selections(monkeypatch)

    blocks = list(iter_point_chunks(src, 10_000, origin_m=ORIGIN_M))

    # The read really skipped layers (else this test would prove nothing) ...
    Layer = laspy.DecompressionSelection
    assert seen[-1] == Layer.XY_RETURNS_CHANNEL | Layer.Z | Layer.GPS_TIME
    with laspy.open(src, laz_backend=backend, decompression_selection=seen[-1]) as reader:
        skipped = reader.read()
    assert not _same_bytes(skipped.intensity, full.intensity)  # each chunk's first value, repeated
    assert len(np.unique(skipped.intensity)) == 1
    # ... and gave the very same coordinates and times.
    xyz = np.concatenate([b.xyz_m for b in blocks])
    expected = np.column_stack([full.X * 0.001, full.Y * 0.001, full.Z * 0.001]) + (full.header.offsets - ORIGIN_M)
    np.testing.assert_array_equal(xyz, expected)
    assert _same_bytes(np.concatenate([b.gps_time_s for b in blocks]), full.gps_time)


@pytest.mark.parametrize("backend", BACKENDS, ids=lambda b: b.name)
@pytest.mark.parametrize("pf", [6, 7, 8, 9, 10])
def test_each_requested_field_is_decompressed(tmp_path, monkeypatch, backend, pf):
    """Every dimension, asked for alone, equals the full read: the layer table misses none."""
    src = _random_source(tmp_path / f"pf{pf}.laz", pf, "1.4", "adjusted_standard", n=4_000)
    full = _full_read(src)
    monkeypatch.setattr(las_header, "_laz_backends", lambda: (backend,))
    for name in full.point_format.dimension_names:
        block = read_points(src, origin_m=ORIGIN_M, fields=(name,), gps_time=False)
        assert _same_bytes(block.fields[name], full[name]), name


def test_unrequested_fields_are_not_exposed(tmp_path):
    src = _random_source(tmp_path / "pf6.laz", 6, "1.4", "adjusted_standard", n=5_000)

    block = next(iter_point_chunks(src, 2_000, origin_m=ORIGIN_M, fields=("classification",), gps_time=False))
    whole = read_points(src, origin_m=ORIGIN_M, gps_time=False)

    assert block.gps_time_s is None and whole.gps_time_s is None  # not zeros from a skipped layer
    assert set(block.fields) == {"classification"} and whole.fields == {}
    assert _same_bytes(block.fields["classification"], _full_read(src).classification[:2_000])


@pytest.mark.parametrize("pf, version", [(0, "1.2"), (1, "1.2"), (3, "1.2"), (3, "1.4")])
def test_legacy_point_formats_are_read_whole_under_a_selection(tmp_path, monkeypatch, pf, version):
    """Formats 0–5 have no layers: the selection is ignored and every dimension still reads right."""
    src = _random_source(tmp_path / f"pf{pf}.laz", pf, version, "week_seconds", n=7_000)
    full = _full_read(src)
    seen = _record_selections(monkeypatch)

    blocks = list(iter_point_chunks(src, 3_000, origin_m=ORIGIN_M, fields=("intensity", "beam")))
    xyz_only = read_points(src, origin_m=ORIGIN_M, gps_time=False)

    assert seen[-1] is not None and not seen[-1].is_set(laspy.DecompressionSelection.INTENSITY)
    assert _same_bytes(np.concatenate([b.fields["intensity"] for b in blocks]), full.intensity)
    assert _same_bytes(np.concatenate([b.fields["beam"] for b in blocks]), full.beam)
    np.testing.assert_array_equal(np.concatenate([b.xyz_m for b in blocks]), xyz_only.xyz_m)
    if pf == 0:
        assert blocks[0].gps_time_s is None
    else:
        assert _same_bytes(np.concatenate([b.gps_time_s for b in blocks]), full.gps_time)
    assert xyz_only.gps_time_s is None


def test_rewrite_decompresses_every_field(tmp_path, monkeypatch):
    """rewrite_xyz copies every byte but X, Y, Z, so it must not skip a layer."""
    src = _random_source(tmp_path / "src.laz", 6, "1.4", "adjusted_standard", n=3_000)
    seen = _record_selections(monkeypatch)
    rewrite_xyz(src, tmp_path / "dst.laz", lambda b: b.xyz_m, origin_m=ORIGIN_M)
    assert seen == [None]
    _assert_same_file_content(src, tmp_path / "dst.laz")


# --- header facts -------------------------------------------------------------------------------


@pytest.mark.parametrize("gps_time_type", ["adjusted_standard", "week_seconds"])
def test_gps_time_type_is_detected(tmp_path, gps_time_type):
    path = tmp_path / "t.las"
    write_points(path, ORIGIN_M + np.ones((3, 3)), gps_time_s=np.array([1.0, 2.0, 3.0]), gps_time_type=gps_time_type)
    assert read_las_info(path).gps_time_type == gps_time_type
    expected_bit = gps_time_type == "adjusted_standard"
    assert bool(laspy.read(path).header.global_encoding.value & 1) == expected_bit


def test_file_without_gps_time(tmp_path):
    path = tmp_path / "no_time.laz"
    write_points(path, ORIGIN_M + np.ones((4, 3)), gps_time_s=None, point_format_id=0, version="1.2")
    info = read_las_info(path)
    assert not info.has_gps_time
    assert info.crs_wkt is None
    assert read_points(path).gps_time_s is None


def test_write_points_sets_header_strings_and_crs(tmp_path):
    path = tmp_path / "h.las"
    write_points(
        path,
        ORIGIN_M + np.ones((2, 3)),
        gps_time_s=np.zeros(2),
        crs_wkt=WKT,
        system_identifier="sim",
        generating_software="forestslam 0.1",
    )
    header = laspy.read(path).header
    assert (header.system_identifier, header.generating_software) == ("sim", "forestslam 0.1")
    assert header.global_encoding.wkt
    assert read_las_info(path).crs_wkt == WKT
    np.testing.assert_array_equal(header.offsets, [385_000.0, 6_790_000.0, 0.0])


# --- errors -------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".laz", ".las"])
def test_truncated_file_is_an_input_format_error(tmp_path, suffix):
    good = _random_source(tmp_path / f"good{suffix}", 6, "1.4", "adjusted_standard", n=20_000)
    cut = tmp_path / f"survey{suffix}"
    data = good.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputFormatError, match=f"survey\\{suffix}.*truncated"):
        read_points(cut)
    with pytest.raises(InputFormatError, match="truncated"):
        for _ in iter_point_chunks(cut, 1_000):
            pass
    with pytest.raises(InputFormatError, match="truncated"):
        rewrite_xyz(cut, tmp_path / f"out{suffix}", _identity, origin_m=ORIGIN_M)
    assert not (tmp_path / f"out{suffix}").exists()


def test_truncated_las_message_counts_points(tmp_path):
    good = _random_source(tmp_path / "good.las", 1, "1.2", "adjusted_standard", n=1_000)
    cut = tmp_path / "survey.las"
    header = laspy.read(good).header
    cut.write_bytes(good.read_bytes()[: header.offset_to_point_data + 400 * header.point_format.size + 7])
    with pytest.raises(InputFormatError, match="header says 1,000 points, only 400 could be read"):
        read_las_info(cut)


def test_text_file_is_not_a_las_file(tmp_path):
    path = tmp_path / "notes.las"
    path.write_text("x,y,z\n1,2,3\n")
    with pytest.raises(InputFormatError, match="notes.las"):
        read_las_info(path)
    with pytest.raises(InputFormatError, match="notes.las"):
        read_points(path)


def test_missing_file(tmp_path):
    with pytest.raises(InputFormatError, match="nowhere.laz.*does not exist"):
        read_points(tmp_path / "nowhere.laz")


def test_unknown_field_lists_the_available_ones(tmp_path):
    src = _random_source(tmp_path / "src.las", 6, "1.4", "adjusted_standard", n=10)
    with pytest.raises(InputFormatError, match="'colour'.*available: X, Y, Z, intensity.*range_m, beam"):
        read_points(src, fields=("colour",))
    with pytest.raises(InputFormatError, match="colour"):
        next(iter_point_chunks(src, 5, fields=("colour",)))


def test_output_cannot_replace_the_input(tmp_path):
    src = _random_source(tmp_path / "src.laz", 6, "1.4", "adjusted_standard", n=1_000)
    digest = _sha256(src)
    with pytest.raises(OutputError, match="input"):
        rewrite_xyz(src, src, _identity, origin_m=ORIGIN_M)
    with pytest.raises(OutputError, match="input"):
        rewrite_xyz(src, tmp_path / "." / "src.laz", _identity, origin_m=ORIGIN_M)
    assert _sha256(src) == digest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.laz"]


def test_failure_mid_stream_leaves_nothing(tmp_path):
    src = _random_source(tmp_path / "src.laz", 6, "1.4", "adjusted_standard", n=3_000)

    def fail_in_second_chunk(block):
        if block.start > 0:
            raise RuntimeError("solver exploded")
        return block.xyz_m

    with pytest.raises(RuntimeError, match="solver exploded"):
        rewrite_xyz(src, tmp_path / "dst.laz", fail_in_second_chunk, origin_m=ORIGIN_M, chunk_points=1_000)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.laz"]


@pytest.mark.parametrize("push_m", [3_000_000.0, np.nan, -np.inf])  # beyond offset ± 2147 km at scale 0.001
def test_rewrite_out_of_int32_range_names_points_and_coordinate(tmp_path, push_m):
    src = _random_source(tmp_path / "src.las", 3, "1.2", "adjusted_standard", n=100)

    def push_some_far(block):
        xyz = block.xyz_m.copy()
        xyz[:7, 1] += push_m
        return xyz

    with pytest.raises(OutputError, match=r"7 of 100 points have new y outside"):
        rewrite_xyz(src, tmp_path / "dst.las", push_some_far, origin_m=ORIGIN_M)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.las"]


def test_write_points_refuses_coordinates_that_do_not_fit(tmp_path):
    xyz = np.array([[385_000.0, 6_790_000.0, 0.0], [385_000.0, 9_790_000.0, 0.0]])
    with pytest.raises(CoordinateRangeError, match="1 of 2 points have y outside") as caught:
        write_points(tmp_path / "w.las", xyz, gps_time_s=np.zeros(2), offsets=(385_000.0, 6_790_000.0, 0.0))
    assert isinstance(caught.value, ValueError)
    assert not list(tmp_path.iterdir())
    # The default offsets move to the middle when the extent needs it.
    write_points(tmp_path / "w.las", xyz, gps_time_s=np.zeros(2))
    np.testing.assert_allclose(read_points(tmp_path / "w.las", origin_m=(0, 0, 0)).xyz_m, xyz, atol=1e-9)


def test_write_points_rejects_bad_arguments(tmp_path):
    xyz = ORIGIN_M + np.ones((2, 3))
    with pytest.raises(ValueError, match="pass gps_time_s"):
        write_points(tmp_path / "a.las", xyz, gps_time_s=None)
    with pytest.raises(ValueError, match="colour"):
        write_points(tmp_path / "a.las", xyz, gps_time_s=np.zeros(2), fields={"colour": np.zeros(2)})
    with pytest.raises(ValueError, match="version 1.2 with point format 6"):
        write_points(tmp_path / "a.las", xyz, gps_time_s=np.zeros(2), version="1.2")
    with pytest.raises(OutputError, match=r"\.las or \.laz"):
        write_points(tmp_path / "a.txt", xyz, gps_time_s=np.zeros(2))
    assert not list(tmp_path.iterdir())


def test_corrupt_header_counts_are_input_format_errors(tmp_path):
    src = _random_source(tmp_path / "src.laz", 6, "1.4", "adjusted_standard", n=100)
    data = bytearray(src.read_bytes())
    bad_vlrs, bad_evlrs = bytearray(data), bytearray(data)
    struct.pack_into("<I", bad_vlrs, 100, 50_000_000)
    struct.pack_into("<I", bad_evlrs, 243, 50_000_000)
    (tmp_path / "vlrs.laz").write_bytes(bad_vlrs)
    (tmp_path / "evlrs.laz").write_bytes(bad_evlrs)
    with pytest.raises(InputFormatError, match="vlrs.laz has a corrupt header: 50,000,000 VLRs"):
        read_las_info(tmp_path / "vlrs.laz")
    with pytest.raises(InputFormatError, match="evlrs.laz has a corrupt header: 50,000,000 EVLRs"):
        read_las_info(tmp_path / "evlrs.laz")


def test_iter_point_chunks_checks_arguments_at_call(tmp_path):
    with pytest.raises(InputFormatError, match="does not exist"):
        iter_point_chunks(tmp_path / "missing.las", 10)
    with pytest.raises(ValueError, match="chunk_points"):
        iter_point_chunks(tmp_path / "missing.las", 0)
