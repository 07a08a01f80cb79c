"""GeoJSON point layers (stem maps), written atomically, in the cloud's projected CRS.

RFC 7946 GeoJSON assumes WGS 84 longitude/latitude; stem maps stay in the survey's projected metres,
so the file names its CRS with the (pre-RFC, 2008 specification) ``crs`` member, which QGIS and GDAL
read: ``{"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::3067"}}``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Mapping

import numpy as np
from numpy.typing import ArrayLike

from ..errors import OutputError
from .atomic import atomic_output

__all__ = ["epsg_from_wkt", "write_point_geojson"]

# The authority of the whole CRS is the last AUTHORITY in WKT1 (inner ones name datum, units, …);
# WKT2 writes ID["EPSG",3067] at the end likewise.
_AUTHORITY = re.compile(r'(?:AUTHORITY|ID)\[\s*"EPSG"\s*,\s*"?(\d+)"?\s*\]', re.IGNORECASE)


def epsg_from_wkt(wkt: str | None) -> int | None:
    """The EPSG code of a WKT coordinate system (its outermost authority), None when it names none.

    >>> epsg_from_wkt('PROJCS["x",GEOGCS["y",AUTHORITY["EPSG","4258"]],AUTHORITY["EPSG","3067"]]')
    3067
    """
    if not wkt:
        return None
    codes = _AUTHORITY.findall(wkt)
    return int(codes[-1]) if codes else None


def _value(v):
    """A JSON value from a numpy scalar: NaN and infinities become null, floats keep 6 decimals."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float):
        return round(v, 6) if math.isfinite(v) else None
    return v


def write_point_geojson(
    path: str | Path,
    x_m: ArrayLike,
    y_m: ArrayLike,
    properties: Mapping[str, ArrayLike],
    *,
    z_m: ArrayLike | None = None,
    epsg: int | None = None,
    protect: tuple[str | Path, ...] = (),
) -> Path:
    """Write a FeatureCollection of points, one feature per row, atomically.

    Parameters
    ----------
    path : output file (``.geojson``).
    x_m, y_m : (n,) world coordinates (e.g. easting, northing in metres); z_m optional (n,).
    properties : name → (n,) values of each feature's properties (NaN written as null).
    epsg : the coordinates' CRS; None writes no ``crs`` member.
    protect : input files the output must never replace.

    Returns
    -------
    Path of the written file.
    """
    x, y = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
    z = None if z_m is None else np.asarray(z_m, dtype=np.float64)
    n = len(x)
    columns = {name: np.asarray(v) for name, v in properties.items()}
    bad = {name: a.shape for name, a in columns.items() if a.shape != (n,)}
    if y.shape != (n,) or (z is not None and z.shape != (n,)) or bad:
        raise OutputError(
            f"cannot write {path}: coordinates and properties must all have {n} rows "
            f"(y {y.shape}{', z ' + str(z.shape) if z is not None else ''}"
            f"{', ' + str(bad) if bad else ''})"
        )
    features = []
    for i in range(n):
        coords = [round(float(x[i]), 3), round(float(y[i]), 3)]
        if z is not None:
            coords.append(round(float(z[i]), 3))
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": coords},
                "properties": {name: _value(a[i]) for name, a in columns.items()},
            }
        )
    collection: dict = {"type": "FeatureCollection"}
    if epsg is not None:
        collection["crs"] = {"type": "name", "properties": {"name": f"urn:ogc:def:crs:EPSG::{int(epsg)}"}}
    collection["features"] = features
    path = Path(path)
    with atomic_output(path, protect=protect) as tmp:
        tmp.write_text(json.dumps(collection, allow_nan=False) + "\n", encoding="utf-8")
    return path
