"""Stem tables: write → read round trips and a named error for every malformed table."""

from __future__ import annotations

import numpy as np
import pytest

from forestslam.errors import InputFormatError, OutputError
from forestslam.io.stems_table import StemTable, read_reference_stems, write_stem_table

ORIGIN_M = np.array([385_000.0, 6_790_000.0, 100.0])


def _columns(n=30, seed=0, z=True):
    rng = np.random.default_rng(seed)
    columns = {
        "id": np.array([f"T{i:03d}" for i in range(n)]),
        "x": rng.uniform(0, 80, n),
        "y": rng.uniform(0, 80, n),
        "dbh": rng.uniform(0.08, 0.6, n),
        "n_observations": rng.integers(1, 9, n),
        "radius_sigma_m": rng.uniform(0.001, 0.02, n),
        "species": np.array(["pine", "spruce, Norway", "birch"] * (n // 3)),
    }
    if z:
        columns["z"] = rng.uniform(15, 25, n)
    return columns


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_round_trip_keeps_ids_positions_dbh_and_extra_columns(tmp_path):
    columns = _columns()
    path = write_stem_table(tmp_path / "stems.csv", columns, origin_m=ORIGIN_M)
    assert path.read_text().startswith("id,x,y,z,dbh,n_observations,radius_sigma_m,species\n")
    table = read_reference_stems(path, origin_m=ORIGIN_M)
    assert isinstance(table, StemTable) and len(table) == 30
    np.testing.assert_array_equal(table.id, columns["id"])
    np.testing.assert_allclose(table.xy_m, np.column_stack([columns["x"], columns["y"]]), rtol=0, atol=5e-4)
    np.testing.assert_allclose(table.z_m, columns["z"], rtol=0, atol=5e-4)
    np.testing.assert_allclose(table.dbh_m, columns["dbh"], rtol=0, atol=5e-5)
    np.testing.assert_array_equal(table.extra["n_observations"], columns["n_observations"].astype(str))
    np.testing.assert_array_equal(table.extra["species"], columns["species"])
    np.testing.assert_allclose(table.extra["radius_sigma_m"].astype(float), columns["radius_sigma_m"], atol=5e-7)


def test_world_coordinates_are_written_with_mm_precision(tmp_path):
    columns = {
        "id": np.array(["a"]),
        "x": np.array([1.23449]),
        "y": np.array([2.0]),
        "z": np.array([0.5]),
        "dbh": np.array([0.25]),
    }
    text = write_stem_table(tmp_path / "s.csv", columns, origin_m=ORIGIN_M).read_text()
    assert text == "id,x,y,z,dbh\na,385001.234,6790002.000,100.500,0.2500\n"


def test_default_origin_and_no_z_column(tmp_path):
    path = _write(tmp_path / "s.csv", "id,x,y,dbh\n1,385123.4,6790456.7,0.31\n2,385130.0,6790460.0,0.2\n")
    table = read_reference_stems(path)
    np.testing.assert_array_equal(table.origin_m, [385100.0, 6790400.0, 0.0])
    np.testing.assert_allclose(table.xy_m[0], [23.4, 56.7], atol=1e-9)
    np.testing.assert_allclose(table.world_xy_m[1], [385130.0, 6790460.0])
    assert table.z_m is None and table.extra == {}


def test_round_trip_without_z(tmp_path):
    columns = _columns(z=False)
    table = read_reference_stems(write_stem_table(tmp_path / "s.csv", columns, origin_m=ORIGIN_M), origin_m=ORIGIN_M)
    assert table.z_m is None
    np.testing.assert_allclose(table.xy_m[:, 0], columns["x"], atol=5e-4)


@pytest.mark.parametrize("separator", [",", ";", "\t", " "])
def test_separators_case_and_column_order(tmp_path, separator):
    rows = [
        ["DBH", "Y", "Id", "X", "Z"],
        ["0.25", "6790001.5", "7", "385002.5", "121"],
        ["0.3", "6790003.5", "8", "385004.5", "122"],
    ]
    path = _write(tmp_path / "s.txt", "\n".join(separator.join(r) for r in rows) + "\n")
    table = read_reference_stems(path, origin_m=ORIGIN_M)
    np.testing.assert_array_equal(table.id, ["7", "8"])
    np.testing.assert_allclose(table.xy_m, [[2.5, 1.5], [4.5, 3.5]], atol=1e-9)
    np.testing.assert_allclose(table.z_m, [21.0, 22.0], atol=1e-9)
    np.testing.assert_allclose(table.dbh_m, [0.25, 0.3])


def test_quoted_ids_comments_and_blank_lines(tmp_path):
    path = _write(tmp_path / "s.csv", '# plot 12\nid,x,y,dbh,note\n\n"tree, 1",1,2,0.2,"big, old"\n"tree 2",3,4,0.3,\n')
    table = read_reference_stems(path, origin_m=np.zeros(3))
    np.testing.assert_array_equal(table.id, ["tree, 1", "tree 2"])
    np.testing.assert_array_equal(table.extra["note"], ["big, old", ""])


HEADER = "id,x,y,dbh\n"
ERROR_CASES = [
    ("empty", "", ["empty"]),
    ("header only", HEADER, ["no stems"]),
    ("missing columns", "id,x,diameter\n1,2,3\n", ["y, dbh", "header found", "'id,x,diameter'"]),
    ("duplicate header column", "id,x,y,dbh,x\n", ["line 1", "'x' appears twice"]),
    ("non-numeric", HEADER + "1,10,20,0.3\n2,ten,20,0.3\n", ["line 3", "column 'x'", "'ten'"]),
    ("empty value", HEADER + "1,10,,0.3\n", ["line 2", "column 'y'", "empty"]),
    ("NaN", HEADER + "1,10,20,nan\n", ["line 2", "column 'dbh'", "not finite"]),
    ("duplicate ids", HEADER + "a,1,2,0.3\nb,1,2,0.3\n# c\na,5,6,0.2\n", ["'a' on line 5", "line 2", "unique"]),
    ("empty id", HEADER + ",1,2,0.3\n", ["line 2", "column 'id'", "empty"]),
    ("dbh zero", HEADER + "a,1,2,0.3\nb,1,2,0\n", ["line 3", "column 'dbh'", "(0, 3] m"]),
    ("dbh negative", HEADER + "a,1,2,-0.3\n", ["line 2", "-0.3"]),
    ("dbh in cm", HEADER + "a,1,2,25\nb,3,4,31.5\n", ["line 2", "centimetres", "divide by 100"]),
    ("dbh in mm", HEADER + "a,1,2,250\nb,3,4,315\nc,5,6,420\n", ["line 2", "millimetres", "divide by 1000"]),
    ("dbh just too big", HEADER + "a,1,2,0.3\nb,3,4,3.2\nc,5,6,0.4\n", ["line 3", "3.2 m"]),
    ("too few values", HEADER + "a,1,2\n", ["line 2", "3 values", "4 columns"]),
    ("too many values", HEADER + "a,1,2,0.3,9\n", ["line 2", "5 values"]),
]


@pytest.mark.parametrize("content, words", [c[1:] for c in ERROR_CASES], ids=[c[0] for c in ERROR_CASES])
def test_malformed_stem_tables_raise_named_errors(tmp_path, content, words):
    path = _write(tmp_path / "stems.csv", content)
    with pytest.raises(InputFormatError) as info:
        read_reference_stems(path)
    message = str(info.value)
    assert str(path) in message
    for word in words:
        assert word in message, f"{word!r} not in {message!r}"


def test_missing_file(tmp_path):
    with pytest.raises(InputFormatError, match="stem table .* does not exist"):
        read_reference_stems(tmp_path / "none.csv")


def test_write_needs_ids_of_one_length_and_spares_its_input(tmp_path):
    with pytest.raises(OutputError, match="lack 'id'"):
        write_stem_table(tmp_path / "s.csv", {"x": np.zeros(2)}, origin_m=ORIGIN_M)
    with pytest.raises(OutputError, match="length 2"):
        write_stem_table(tmp_path / "s.csv", {"id": np.array(["a", "b"]), "x": np.zeros(3)}, origin_m=ORIGIN_M)
    source = _write(tmp_path / "ref.csv", HEADER + "a,1,2,0.3\n")
    with pytest.raises(OutputError, match="input file"):
        write_stem_table(source, {"id": np.array(["a"])}, origin_m=ORIGIN_M, protect=(source,))
    assert source.read_text() == HEADER + "a,1,2,0.3\n"
