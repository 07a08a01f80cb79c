"""Stem circles: exact arcs back to 1e-6, noisy arcs to millimetres, clutter rejected, DBH on real TLS."""

from __future__ import annotations

import doctest
import json
from pathlib import Path

import numpy as np
import pytest

import forestslam.frontend.quality as quality_module
import forestslam.geometry.circles as circles_module
import forestslam.geometry.clusters as clusters_module
import forestslam.geometry.cylinder as cylinder_module
from forestslam.config import SliceConfig, StemConfig, config_from_dict
from forestslam.errors import ConfigError
from forestslam.frontend.ground import GroundModel
from forestslam.frontend.quality import FROM_COLUMN, PARTIAL_ARC, QUALITY_FLAGS
from forestslam.frontend.slices import SlicePoints
from forestslam.frontend.stems import StemFits, fit_stems
from forestslam.geometry.circles import arc_fraction, fit_circle, fit_circle_algebraic, fit_circle_geometric

PINE_PLOT = Path("/work/shared/data/real/treels_pine_plot/pine_plot.laz")
CENTRE = np.array([385_012.3, 6_790_045.6])  # map-sized coordinates: the fits must stay well conditioned


def arc(centre, radius, fraction, n, noise_m=0.0, start_rad=0.3, seed=0):
    rng = np.random.default_rng(seed)
    t = start_rad + np.linspace(0, 2 * np.pi * fraction, n, endpoint=fraction < 1)
    p = np.column_stack([np.cos(t), np.sin(t)]) * radius + centre
    return p + rng.normal(0, noise_m, p.shape) if noise_m else p


def flat_ground(size_m: float = 40.0) -> GroundModel:
    return GroundModel(
        -size_m,
        -size_m,
        1.0,
        np.zeros((int(2 * size_m), int(2 * size_m))),
        np.ones((int(2 * size_m), int(2 * size_m)), bool),
    )


def slice_points(xyz: np.ndarray, times: np.ndarray | None = None) -> SlicePoints:
    return SlicePoints(xyz, times, xyz[:, 2].copy(), np.arange(len(xyz)))


def stem_points(cx, cy, radius, fraction, rng, n=400, noise_m=0.004, lean=(0.0, 0.0), z=(1.0, 1.6)):
    """Points on the visible part of a (leaning) cylinder in a height band."""
    a = rng.uniform(0, 2 * np.pi * fraction, n) + rng.uniform(0, 2 * np.pi)
    h = rng.uniform(*z, n)
    r = radius + rng.normal(0, noise_m, n)
    return np.column_stack([cx + lean[0] * (h - 1.3) + r * np.cos(a), cy + lean[1] * (h - 1.3) + r * np.sin(a), h])


@pytest.mark.parametrize("module", [circles_module, clusters_module, cylinder_module, quality_module])
def test_doctests(module):
    assert doctest.testmod(module).failed == 0


@pytest.mark.parametrize("fraction", [1.0, 0.3])
def test_exact_arcs_give_the_circle_back_to_1e6(fraction):
    xy = arc(CENTRE, 0.137, fraction, 40)
    c, r = fit_circle_algebraic(xy)
    np.testing.assert_allclose(c, CENTRE, rtol=0, atol=1e-6)
    assert abs(r - 0.137) < 1e-6
    fit = fit_circle(xy, threshold_m=0.01)
    np.testing.assert_allclose(fit.centre_xy_m, CENTRE, rtol=0, atol=1e-6)
    assert abs(fit.radius_m - 0.137) < 1e-6 and fit.rmse_m < 1e-6 and fit.inliers.all()
    assert abs(fit.arc_fraction - fraction) < 0.03


@pytest.mark.parametrize("fraction, tol_m", [(1.0, 0.001), (0.3, 0.004)])
def test_noisy_arcs_with_outliers_give_centre_and_radius_to_millimetres(fraction, tol_m):
    rng = np.random.default_rng(5)
    xy = arc(CENTRE, 0.11, fraction, 300, noise_m=0.003, seed=1)
    outliers = CENTRE + rng.uniform(-0.4, 0.4, (60, 2))  # a fifth of the points: branches, foliage
    outliers = outliers[np.hypot(*(outliers - CENTRE).T) > 0.16]
    fit = fit_circle(np.concatenate([xy, outliers]), threshold_m=0.01, rng=np.random.default_rng(2))
    assert np.hypot(*(fit.centre_xy_m - CENTRE)) < tol_m
    assert abs(fit.radius_m - 0.11) < tol_m
    assert fit.inliers[: len(xy)].mean() > 0.98 and fit.inliers[len(xy) :].mean() < 0.1
    assert 0.002 < fit.rmse_m < 0.004


def test_geometric_fit_recovers_a_leaning_axis():
    rng = np.random.default_rng(4)
    p = stem_points(10.0, -3.0, 0.15, 0.6, rng, n=600, noise_m=0.0, lean=(0.12, -0.05))
    c, r, tilt = fit_circle_geometric(p[:, :2], np.array([10.05, -3.05]), 0.12, height_m=p[:, 2] - 1.3)
    np.testing.assert_allclose(c, [10.0, -3.0], atol=1e-6)
    np.testing.assert_allclose(tilt, [0.12, -0.05], atol=1e-6)
    assert abs(r - 0.15) < 1e-6


def test_arc_fraction_bridges_small_gaps_only():
    t = np.radians(np.r_[np.arange(0, 60, 5.0), np.arange(120, 180, 5.0)])
    xy = np.column_stack([np.cos(t), np.sin(t)])
    assert arc_fraction(xy, np.zeros(2), bin_deg=10) == pytest.approx(1 - (65 + 185) / 360)
    assert arc_fraction(xy, np.zeros(2), bin_deg=70) == pytest.approx(1 - 185 / 360)
    assert arc_fraction(xy[:1], np.zeros(2)) == 0.0


@pytest.fixture(scope="module")
def synthetic_plot():
    """Three stems (full, 40 % and 30 % arcs, one leaning 6°) among a line, a wall, a blob and a thin sapling."""
    rng = np.random.default_rng(11)
    truth = [
        (2.0, 3.0, 0.15, 1.0, (0.0, 0.0)),
        (-4.0, 1.0, 0.09, 0.45, (0.1, 0.02)),
        (5.0, -4.0, 0.20, 0.36, (0.0, 0.0)),
    ]
    parts = [stem_points(cx, cy, r, f, rng, lean=lean) for cx, cy, r, f, lean in truth]
    s = rng.uniform(0, 1.5, 400)
    parts.append(np.column_stack([-6 + s, -6 + 0.2 * s, rng.uniform(1.0, 1.6, 400)]))  # a rail / fallen log face
    u, v = rng.uniform(0, 1.2, 600), rng.uniform(1.0, 1.6, 600)
    parts.append(np.column_stack([8 + 0 * u, 6 + u, v]) + rng.normal(0, 0.003, (600, 3)))  # a wall (plane patch)
    parts.append(
        np.column_stack([-3 + rng.normal(0, 0.15, 800), 7 + rng.normal(0, 0.15, 800), rng.uniform(1.0, 1.6, 800)])
    )  # a blob of foliage
    parts.append(stem_points(0.0, -8.0, 0.03, 1.0, rng, n=200))  # a sapling, 6 cm: below the DBH limit
    xyz = np.concatenate(parts)
    times = np.arange(len(xyz)) * 1e-4
    return truth, slice_points(xyz, times)


def test_fit_stems_finds_the_stems_and_nothing_else(synthetic_plot):
    truth, pts = synthetic_plot
    found = fit_stems(pts, flat_ground(), StemConfig(), SliceConfig())
    assert len(found) == len(truth)
    for cx, cy, r, f, _ in truth:
        k = int(np.argmin(np.hypot(found.x_m - cx, found.y_m - cy)))
        assert np.hypot(found.x_m[k] - cx, found.y_m[k] - cy) < 0.005
        assert abs(found.dbh_m[k] - 2 * r) < 0.006
        assert found.z_m[k] == pytest.approx(1.3)
        assert abs(found.arc_fraction[k] - min(f, 1.0)) < 0.1
        assert found.t_start_s[k] <= found.t_end_s[k]
    assert np.all(found.quality[found.arc_fraction < 0.5] & PARTIAL_ARC)
    np.testing.assert_array_equal(found.id, np.arange(1, 4))


@pytest.mark.parametrize("kind", ["line", "plane", "blob"])
def test_non_circular_clusters_are_rejected(kind):
    rng = np.random.default_rng(7)
    n = 800
    h = rng.uniform(1.0, 1.6, n)
    if kind == "line":
        s = rng.uniform(0, 1.0, n)
        xyz = np.column_stack([s, 0.3 * s + rng.normal(0, 0.003, n), h])
    elif kind == "plane":
        xyz = np.column_stack([rng.uniform(0, 0.8, n), rng.normal(0, 0.004, n), h])
    else:
        xyz = np.column_stack([rng.normal(0, 0.2, n), rng.normal(0, 0.2, n), h])
    assert len(fit_stems(slice_points(xyz), flat_ground(), StemConfig(), SliceConfig())) == 0


def test_stem_fits_validate_shapes_and_are_read_only():
    with pytest.raises(ValueError, match="x_m"):
        StemFits(np.arange(2), np.zeros(3), *[np.zeros(2)] * 9, np.zeros(2, np.uint8))
    e = StemFits.empty()
    assert len(e) == 0 and list(e.columns())[:5] == ["id", "x", "y", "z", "dbh"]
    with pytest.raises(ValueError, match="read-only"):
        e.dbh_m[:] = 1.0


@pytest.mark.parametrize(
    "values, message",
    [
        ({"min_diameter_m": 0.5, "max_diameter_m": 0.4}, "stems.min_diameter_m"),
        ({"min_arc_fraction": 1.5}, "stems.min_arc_fraction"),
        ({"max_normal_z": -0.1}, "stems.max_normal_z"),
        ({"ransac_iterations": 0}, "stems.ransac_iterations"),
        ({"cluster_eps_m": "0.1"}, "stems.cluster_eps_m"),
        ({"min_inlier_fraction": 0.5}, "unknown key stems.min_inlier_fraction"),
    ],
)
def test_config_rejects_bad_stem_keys(values, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict({"stems": values})


def _write_cloud(path: Path, xyz_local: np.ndarray, origin: np.ndarray, times=None) -> None:
    from forestslam.io.crs import EPSG_3067_WKT
    from forestslam.io.las_write import write_points

    write_points(
        path,
        xyz_local + origin,
        gps_time_s=times,
        point_format_id=6 if times is not None else 0,
        version="1.4" if times is not None else "1.2",
        crs_wkt=EPSG_3067_WKT,
    )


def test_cli_stems_writes_table_and_geojson(tmp_path, synthetic_plot):
    from forestslam.cli import main
    from forestslam.io.stems_table import read_reference_stems

    truth, pts = synthetic_plot
    rng = np.random.default_rng(3)
    ground = np.column_stack([rng.uniform(-9, 9, 40_000), rng.uniform(-9, 9, 40_000), rng.normal(0, 0.003, 40_000)])
    xyz = np.concatenate([ground, pts.xyz_m])
    origin = np.array([385_000.0, 6_790_000.0, 100.0])
    cloud = tmp_path / "plot.laz"
    _write_cloud(cloud, xyz, origin, times=np.arange(len(xyz)) * 1e-4)
    out, gj = tmp_path / "stems.csv", tmp_path / "stems.geojson"
    assert main(["stems", str(cloud), "--out", str(out), "--geojson", str(gj)]) == 0
    assert out.read_text().splitlines()[0].startswith("id,x,y,z,dbh")
    table = read_reference_stems(out, origin_m=origin)
    assert len(table) == len(truth)
    for cx, cy, r, _, _ in truth:
        k = int(np.argmin(np.hypot(*(table.xy_m - [cx, cy]).T)))
        assert np.hypot(*(table.xy_m[k] - [cx, cy])) < 0.01 and abs(table.dbh_m[k] - 2 * r) < 0.01
    doc = json.loads(gj.read_text())
    assert doc["crs"]["properties"]["name"] == "urn:ogc:def:crs:EPSG::3067"
    assert len(doc["features"]) == len(truth)
    x, y, z = doc["features"][0]["geometry"]["coordinates"]
    assert 385_000 - 10 < x < 385_000 + 10 and 6_790_000 - 10 < y < 6_790_000 + 10
    assert z == pytest.approx(101.3, abs=0.02)
    # The quality bit mask also by name.
    for feature in doc["features"]:
        bits, names = feature["properties"]["quality"], feature["properties"]["quality_flags"]
        assert names == ",".join(n for b, n in QUALITY_FLAGS.items() if bits & b)
    # An existing output is not replaced without --overwrite.
    assert main(["stems", str(cloud), "--out", str(out)]) == 2
    assert main(["stems", str(cloud), "--out", str(out), "--overwrite"]) == 0


def test_api_detect_stems_streams_in_chunks(tmp_path, synthetic_plot):
    from forestslam.config import Config
    from forestslam.frontend import detect_stems

    truth, pts = synthetic_plot
    rng = np.random.default_rng(9)
    ground = np.column_stack([rng.uniform(-9, 9, 30_000), rng.uniform(-9, 9, 30_000), rng.normal(0, 0.003, 30_000)])
    cloud = tmp_path / "plot.las"
    _write_cloud(cloud, np.concatenate([ground, pts.xyz_m]), np.array([500.0, 700.0, 0.0]))
    calls = []
    cfg = config_from_dict({"io": {"chunk_points": 10_000}})
    found = detect_stems(cloud, cfg, progress=lambda stage, done, total: calls.append((stage, done, total)))
    assert len(found) == len(truth) and np.all(np.isnan(found.t_start_s))
    from forestslam.io.las_header import read_las_info

    np.testing.assert_allclose(found.origin_m, read_las_info(cloud).default_origin())
    assert [c[0] for c in calls if c[1] == 0] == ["ground", "slices", "stems"]  # each stage reports its start
    assert calls[-1][1] == calls[-1][2]
    ground = [c for c in calls if c[0] == "ground"]
    assert len(ground) == 1 + int(np.ceil(ground[-1][2] / 10_000))  # the start, then one per chunk
    whole = detect_stems(cloud, Config())
    np.testing.assert_allclose(whole.dbh_m, found.dbh_m, atol=1e-9)


@pytest.mark.skipif(not PINE_PLOT.exists(), reason="shared real data not present")
def test_real_tls_pine_plot_stems():
    """TreeLS's pine plot (TLS, 10 × 10 m): about 15–17 stems of DBH 11–29 cm."""
    from forestslam.frontend import detect_stems

    found = detect_stems(PINE_PLOT)
    assert 13 <= len(found) <= 18
    assert np.all((found.dbh_m > 0.10) & (found.dbh_m < 0.32))
    assert 0.15 < np.median(found.dbh_m) < 0.22
    assert np.median(found.rmse_m) < 0.012
    spacing = np.hypot(*(found.xy_m[:, None, :] - found.xy_m[None, :, :]).transpose(2, 0, 1))
    assert np.min(spacing + 9 * np.eye(len(found))) > 0.5  # no stem found twice


def test_geojson_writer_names_the_crs_and_writes_nan_as_null(tmp_path):
    import forestslam.io.geojson as geojson_module
    from forestslam.io.crs import EPSG_3067_WKT
    from forestslam.io.geojson import epsg_from_wkt, write_point_geojson

    assert doctest.testmod(geojson_module).failed == 0
    assert epsg_from_wkt(EPSG_3067_WKT) == 3067 and epsg_from_wkt(None) is None and epsg_from_wkt("LOCAL_CS[]") is None
    path = write_point_geojson(
        tmp_path / "s.geojson", [385_000.5], [6_790_000.25], {"dbh": np.array([np.nan]), "id": np.array([7])}, epsg=3067
    )
    doc = json.loads(path.read_text())
    assert doc["features"][0]["properties"] == {"dbh": None, "id": 7}
    assert doc["features"][0]["geometry"]["coordinates"] == [385000.5, 6790000.25]


# --- stems from the column (1.0–4.0 m) ----------------------------------------------------------

LEANING = dict(centre=(3.0, -2.0), radius=0.12, lean=(0.08, -0.04), taper=-0.008)  # r(h) = 0.12 - 0.008 (h - 1.3)


def tapered_stem(
    rng, n, z, fraction, start_rad=0.4, noise_m=0.003, centre=(3.0, -2.0), radius=0.12, lean=(0.08, -0.04), taper=-0.008
):
    """n points on the visible arc of a leaning, linearly tapering stem between heights z."""
    a = start_rad + rng.uniform(0, 2 * np.pi * fraction, n)
    h = rng.uniform(*z, n)
    r = radius + taper * (h - 1.3) + rng.normal(0, noise_m, n)
    return np.column_stack(
        [centre[0] + lean[0] * (h - 1.3) + r * np.cos(a), centre[1] + lean[1] * (h - 1.3) + r * np.sin(a), h]
    )


def cut(xyz: np.ndarray, lo: float, hi: float) -> SlicePoints:
    """The points lo <= z < hi above the flat ground, with times."""
    p = xyz[(xyz[:, 2] >= lo) & (xyz[:, 2] < hi)]
    return slice_points(p, np.arange(len(p)) * 1e-4)


def slice_and_column(xyz: np.ndarray) -> tuple[SlicePoints, SlicePoints]:
    """The breast-height slice as the front-end gathers it (0.7–1.9 m) and the 1.0–4.0 m column."""
    return cut(xyz, 0.7, 1.9), cut(xyz, 1.0, 4.0)


@pytest.fixture(scope="module")
def hidden_stem():
    """A leaning (5°), tapering stem: 25 hits on a quarter of its circle at breast height (a shrub hides
    the rest), 1200 on 60 % of it from 1.6 to 4 m."""
    rng = np.random.default_rng(21)
    return np.concatenate([tapered_stem(rng, 25, (1.0, 1.6), 0.25), tapered_stem(rng, 1200, (1.6, 4.0), 0.6)])


def test_a_stem_hidden_at_breast_height_is_found_on_the_column(hidden_stem):
    dbh_slice, column = slice_and_column(hidden_stem)
    assert np.count_nonzero((hidden_stem[:, 2] >= 1.0) & (hidden_stem[:, 2] < 1.6)) == 25
    assert len(fit_stems(dbh_slice, flat_ground(), StemConfig(), SliceConfig())) == 0
    found = fit_stems(dbh_slice, flat_ground(), StemConfig(), SliceConfig(), column=column)
    assert len(found) == 1
    assert found.quality[0] & FROM_COLUMN
    assert QUALITY_FLAGS[FROM_COLUMN] == "from_column"
    # At 1.3 m above the ground at the stem, to millimetres of the exact cylinder.
    assert np.hypot(found.x_m[0] - 3.0, found.y_m[0] + 2.0) < 0.003
    assert abs(found.dbh_m[0] - 0.24) < 0.004
    assert found.z_m[0] == pytest.approx(1.3)
    assert found.n_points[0] > 1000 and 0.5 < found.arc_fraction[0] < 0.7
    assert 0 <= found.t_start_s[0] < found.t_end_s[0]


def test_tapered_axis_fit_recovers_lean_and_taper(hidden_stem):
    from forestslam.geometry.cylinder import fit_tapered_axis

    p = hidden_stem
    c, r, tilt, taper = fit_tapered_axis(p[:, :2], p[:, 2] - 1.3, np.array([3.03, -1.98]), 0.1)
    np.testing.assert_allclose(c, [3.0, -2.0], atol=0.002)
    np.testing.assert_allclose(tilt, [0.08, -0.04], atol=0.002)
    assert abs(r - 0.12) < 0.002 and abs(taper + 0.008) < 0.002


def _clutter(kind: str, rng) -> np.ndarray:
    if kind == "blob":  # a shrub or a low crown: returns scattered through its volume
        n = 4000
        return np.column_stack([-3 + rng.normal(0, 0.25, n), 4 + rng.normal(0, 0.25, n), rng.uniform(1.0, 3.5, n)])
    if kind == "shell":  # a dense shrub: returns from its near side, a few centimetres deep
        n = 4000
        a, z = rng.uniform(-np.pi / 2, np.pi / 2, n), rng.uniform(1.2, 3.4, n)
        r = 0.35 * np.sqrt(np.clip(1 - ((z - 2.3) / 1.2) ** 2, 0, 1)) - rng.exponential(0.03, n)
        return np.column_stack([-3 + r * np.cos(a), 4 + r * np.sin(a), z])
    # A horizontal branch, 10 cm thick, 2 m long, 2.5 m up: its upper and side surface.
    n = 3000
    s, a = rng.uniform(0, 2.0, n), rng.uniform(-0.2, np.pi + 0.2, n)
    r = 0.05 + rng.normal(0, 0.003, n)
    return np.column_stack([-2 + s, -5 + r * np.cos(a), 2.5 + r * np.sin(a)])


@pytest.mark.parametrize("kind", ["blob", "shell", "branch"])
def test_shrubs_and_branches_in_the_column_do_not_become_stems(kind):
    xyz = _clutter(kind, np.random.default_rng(8))
    found = fit_stems(
        *slice_and_column(xyz)[:1], flat_ground(), StemConfig(), SliceConfig(), column=slice_and_column(xyz)[1]
    )
    assert len(found) == 0


def test_column_stems_follow_the_breast_height_stems_unchanged(synthetic_plot, hidden_stem):
    _, pts = synthetic_plot
    clutter = np.concatenate(
        [
            _clutter(k, np.random.default_rng(8)) + shift
            for k, shift in (("blob", (-6, 0, 0)), ("shell", (0, 6, 0)), ("branch", (0, 0, 0)))
        ]
    )
    xyz = np.concatenate([pts.xyz_m, hidden_stem, clutter])
    dbh_slice, column = slice_and_column(xyz)
    before = fit_stems(dbh_slice, flat_ground(), StemConfig(), SliceConfig())
    none = fit_stems(dbh_slice, flat_ground(), StemConfig(), SliceConfig(), column=None)
    after = fit_stems(dbh_slice, flat_ground(), StemConfig(), SliceConfig(), column=column)
    n = len(before)
    assert n == 3 and len(after) == n + 1 and after.quality[n] & FROM_COLUMN
    for name, a in before.columns().items():
        np.testing.assert_array_equal(none.columns()[name], a)
        np.testing.assert_array_equal(after.columns()[name][:n], a)
    assert not np.any(after.quality[:n] & FROM_COLUMN)


def test_a_stem_found_at_breast_height_is_not_found_again_on_the_column():
    rng = np.random.default_rng(5)
    xyz = tapered_stem(rng, 3000, (0.7, 4.0), 0.55, lean=(0.12, 0.05), taper=-0.006)  # 7° lean, seen to 4 m
    dbh_slice, column = slice_and_column(xyz)
    without = fit_stems(dbh_slice, flat_ground(), StemConfig(), SliceConfig())
    found = fit_stems(dbh_slice, flat_ground(), StemConfig(), SliceConfig(), column=column)
    assert len(without) == 1 and len(found) == 1 and found.quality[0] == without.quality[0]
    with pytest.raises(ValueError, match="column_surface_mask"):
        fit_stems(
            dbh_slice, flat_ground(), StemConfig(), SliceConfig(), column=column, column_surface_mask=np.ones(3, bool)
        )
