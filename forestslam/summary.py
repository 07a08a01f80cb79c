"""What a survey (and its trajectory) hold, told with the checks ``correct`` makes before its long stages.

One checker: :func:`forestslam.validation.validate_inputs` for a cloud and its trajectory, and its
trajectory-free part :func:`forestslam.validation.validate_cloud` for a cloud alone, so ``summary``
passes exactly what ``correct`` would.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .config import Config
from .validation import validate_cloud, validate_inputs


def survey_summary(survey_path: str | Path, trajectory_path: str | Path | None, config: Config) -> dict[str, Any]:
    """Check a cloud, and with ``trajectory_path`` the pair, as ``correct`` would; describe them.

    Returns a JSON-ready dict (``survey``, and with a trajectory ``trajectory`` and ``overlap``;
    ``notes``) with ``text``: the lines the CLI prints.
    """
    if trajectory_path is None:
        cloud = validate_cloud(survey_path, config)
        info, scan, out = cloud.info, cloud.scan, cloud.to_dict()
    else:
        checked = validate_inputs(survey_path, trajectory_path, config)
        info, scan, out = checked.info, checked.scan, checked.to_dict()
    extent = info.maxs - info.mins
    text = [
        *out["notes"][:1],
        f"  {info.gps_time_type.replace('_', ' ')} GPS time; extent {extent[0]:.1f} x {extent[1]:.1f} x "
        f"{extent[2]:.1f} m from ({info.mins[0]:.1f}, {info.mins[1]:.1f}, {info.mins[2]:.1f}); "
        f"CRS {'WKT present' if info.crs_wkt else 'not stated'}",
        *out["notes"][1:],
    ]
    if trajectory_path is not None:
        o = out["overlap"]
        text.append(
            f"time overlap covers {100 * o['cloud_fraction_covered']:.1f} % of the cloud; "
            f"{out['survey']['points_outside_trajectory']:,} points lie outside the trajectory span"
            + ("" if scan.exact else " (estimated from windows spread over the file)")
        )
    else:
        text.append("no trajectory given: the cloud alone was checked (add --trajectory to check the pair)")
    return {**out, "text": text}
