"""Control stems: surveyed stem positions tied to the landmarks of the trees they match, in the last
round, and the residuals a surveyor checks afterwards."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..config import Config
from ..frontend.stems import StemFits
from ..geometry.pose import CorrectionField, Trajectory
from .association import CONTROL_STATUS, match_control_stems
from .association import UNMATCHED as UNMATCHED_OBSERVATION
from .landmarks import ControlPriors
from .rounds import AttachedObservations, ControlTie, world_centres

if TYPE_CHECKING:
    from ..io.stems_table import StemTable

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

CONTROL_LEFT_OUT = (*CONTROL_STATUS.values(), "no landmark", "ambiguous landmark")  # why a control stem was not tied


#: stems_near(correction field, points xy, reach): the stems at 1.3 m of the cloud as the field moves it,
#: refitted within reach of the points (:func:`forestslam.frontend.refit.refit_stems_near`)
StemsNear = Callable[[CorrectionField, F64, float], StemFits]


def control_tie(
    stems_near: StemsNear, trajectory: Trajectory, control: "StemTable", sigma: F64, cfg: Config
) -> ControlTie:
    """The ``tie`` of :func:`~forestslam.backend.rounds.run_backend` for surveyed control stems
    (``control`` around the survey's local origin, ``sigma`` their horizontal 1-σ).

    The stems are refitted at 1.3 m in the cloud as the current correction moves it, matched to the
    control stems (:func:`forestslam.backend.association.match_control_stems`), and each matched tree's landmark
    (its circle 3-3.5 m up) is tied to the surveyed position carried up the tree's own lean: the
    landmark's centre minus the refitted 1.3 m centre, both in the corrected cloud, where the block's
    offset cancels.
    """
    # Stems are refitted only this far around the control stems: whatever a control stem can match.
    reach = cfg.control.search_m + cfg.stems.max_diameter_m

    def tie(
        current: Trajectory, landmarks: F64, att: AttachedObservations, landmark: I64
    ) -> tuple[ControlPriors | None, dict, I64]:
        stems = stems_near(CorrectionField.between(trajectory, current), control.xy_m, reach)
        match = match_control_stems(control.xy_m, control.dbh_m, stems.xy_m, np.asarray(stems.dbh_m), cfg.control)
        status = {str(control.id[i]): CONTROL_STATUS[int(c)] for i, c in enumerate(match.stem) if c < 0}
        report = {
            "control_stems": len(control),
            "offset_before_m": None
            if not np.all(np.isfinite(match.offset_m))
            else np.round(match.offset_m, 4).tolist(),
            "support": match.support,
        }
        tied = np.flatnonzero(match.stem >= 0)
        centres = world_centres(att, current)[:, :2]
        ties = _landmark_ties(
            control, tied, stems.xy_m[match.stem[tied]], landmarks, centres, att, landmark, status, cfg
        )
        return _kept_ties(control, ties, status, report, sigma, cfg)

    return tie


@dataclass(frozen=True)
class _Ties:
    """The control stems tied to landmarks: control row, landmark and target (the surveyed position
    carried up the lean) of each tie, in the order found; and the landmark of every observation."""

    rows: list[np.integer]
    landmark_of: list[int]
    targets: list[F64]
    landmark: I64


def _landmark_ties(
    control: "StemTable",
    tied: I64,
    stem_xy: F64,
    landmarks: F64,
    centres: F64,
    att: AttachedObservations,
    landmark: I64,
    status: dict,
    cfg: Config,
) -> _Ties:
    """Each matched control stem (rows ``tied``, matched to the stems at ``stem_xy``) tied to its
    tree's landmark (:func:`_tree_landmark`), unless it has none or shares it with another control
    stem: then neither is trusted. ``status`` gets each one's outcome."""
    landmark = landmark.copy()
    targets: list[F64] = []
    lm_of: list[int] = []
    rows: list[np.integer] = []
    for i, xy, dbh in zip(tied, stem_xy, control.dbh_m[tied]):
        found = _tree_landmark(xy, dbh, landmarks, centres, att, landmark, cfg)
        if isinstance(found, str):
            status[str(control.id[i])] = found
            continue
        j, lean = found
        if j in lm_of:  # two control stems on one landmark: neither is trusted
            status[str(control.id[i])] = status[str(control.id[rows[lm_of.index(j)]])] = "ambiguous landmark"
            continue
        status[str(control.id[i])] = "tied"
        targets.append(control.xy_m[i] + lean)
        lm_of.append(j)
        rows.append(i)
    return _Ties(rows, lm_of, targets, landmark)


def _tree_landmark(
    xy: F64, dbh: float, landmarks: F64, centres: F64, att: AttachedObservations, landmark: I64, cfg: Config
) -> tuple[int, F64] | str:
    """The landmark of the tree whose refitted 1.3 m centre is ``xy``, and the lean from there up to it;
    or why there is none ("ambiguous landmark", "no landmark").

    The nearest landmark within the last association gate, clearly nearer than any other; a tree seen
    on one pass only has none, and its one pass's unassociated observations there (``centres`` of the
    observations) become one: ``landmark`` is updated in place.
    """
    gate, ratio = cfg.association.gates_m[-1], cfg.association.ambiguity_ratio
    d = np.hypot(*(landmarks[:, :2] - xy).T) if len(landmarks) else np.empty(0)
    near = np.argsort(d)[:2]
    near = near[d[near] <= gate]
    if len(near) == 2 and d[near[1]] < ratio * max(d[near[0]], cfg.association.min_separation_m):
        return "ambiguous landmark"
    if len(near):
        j = int(near[0])
        return j, landmarks[j, :2] - xy
    alone = np.flatnonzero(
        (landmark == UNMATCHED_OBSERVATION)
        & (np.hypot(*(centres - xy).T) <= gate)
        & (
            np.abs(att.radius_m - dbh / 2)
            <= np.maximum(cfg.association.radius_tolerance_m, cfg.association.radius_tolerance_fraction * att.radius_m)
        )
    )
    # One pass's observations: its bands (one stack), not two stems'.
    lone = len(alone) > 0 and (
        att.stack is None and len(alone) == 1 or att.stack is not None and len(np.unique(att.stack[alone])) == 1
    )
    if not lone:
        return "no landmark" if len(alone) == 0 else "ambiguous landmark"
    j = int(landmark.max()) + 1
    landmark[alone] = j
    return j, centres[alone].mean(axis=0) - xy


def _kept_ties(
    control: "StemTable", ties: _Ties, status: dict, report: dict, sigma: F64, cfg: Config
) -> tuple[ControlPriors | None, dict, I64]:
    """The tie's answer: the priors of the ties still "tied" (None when fewer than ``control.min_ties``:
    one tie cannot be checked against another, and a blunder in it would move the whole stand), the
    report, and the landmark of every observation."""
    keep = [k for k, i in enumerate(ties.rows) if status[str(control.id[i])] == "tied"]
    report.update(tied=len(keep), status=status)
    report.update({name: sum(1 for v in status.values() if v == name) for name in CONTROL_LEFT_OUT})
    if len(keep) < min(cfg.control.min_ties, len(control)):
        for k in keep:
            status[str(control.id[ties.rows[k]])] = "too few ties"
        report.update(tied=0, ties_found=len(keep))
        logger.warning(
            "control stems: %d tie(s) found, fewer than control.min_ties = %d; the GNSS alone holds the stand",
            len(keep),
            cfg.control.min_ties,
        )
        return None, report, ties.landmark
    rows_kept = np.asarray(ties.rows)[keep]
    priors = ControlPriors(
        np.asarray(ties.landmark_of, np.int64)[keep],
        np.asarray(ties.targets)[keep],
        sigma[rows_kept],
        cfg.control.huber_k,
    )
    return priors, report, ties.landmark


def control_residuals(control: "StemTable", stems: StemFits, match_m: float) -> dict:
    """Control stem minus the nearest corrected stem at 1.3 m (within ``match_m``): the check a
    surveyor reads. The tied stems were fitted to these positions, so their residuals are optimistic;
    stems left out of the ties are an independent check."""
    if len(control) == 0 or len(stems) == 0:
        return {"matched": 0}
    dist, k = cKDTree(stems.xy_m).query(control.xy_m, distance_upper_bound=match_m)
    ok = np.isfinite(dist)
    d = control.xy_m[ok] - stems.xy_m[k[ok]]
    out: dict = {"matched": int(ok.sum())}
    if ok.any():
        err = np.hypot(*d.T)
        out.update(
            mean_m=round(float(err.mean()), 4),
            rms_m=round(float(np.sqrt(np.mean(err**2))), 4),
            max_m=round(float(err.max()), 4),
            mean_offset_m=np.round(d.mean(axis=0), 4).tolist(),
            by_stem={str(i): round(float(e), 4) for i, e in zip(control.id[ok], err)},
        )
    return out


def control_report(ties: dict, control: "StemTable | None", sigma: F64, path, stems: StemFits, cfg: Config) -> dict:
    """The control stems' part of report.json, with a plain-words ``summary`` line; ``ties`` is what the
    tie did (:attr:`~forestslam.backend.rounds.BackEnd.control`)."""
    if control is None:
        return {}
    residual = control_residuals(control, stems, cfg.control.match_m)
    # A tied stem far off after the fit disagrees with the others: a blunder in its survey or its tree.
    sigma_of = dict(zip((str(i) for i in control.id), sigma))
    suspect = sorted(
        k
        for k, e in residual.get("by_stem", {}).items()
        if (ties.get("status") or {}).get(k) == "tied" and e > 3 * sigma_of[k]
    )
    residual["beyond_3_sigma"] = suspect
    out = {"file": str(path), **ties, "residual_at_1_3m_after": residual}
    n, tied = len(control), out.get("tied", 0)
    why = ", ".join(f"{k} {out[k]}" for k in CONTROL_LEFT_OUT if out.get(k))
    if tied:
        off = out.get("offset_before_m")
        res = out["residual_at_1_3m_after"]
        out["summary"] = (
            f"control stems: {tied} of {n} tied"
            + (f" ({why} left out)" if why else "")
            + (f"; before the tie the stand lay {100 * np.hypot(*off):.1f} cm off them" if off else "")
            + (
                f"; now the corrected stems lie {100 * res['mean_m']:.1f} cm (mean) from them at 1.3 m"
                if res.get("matched")
                else ""
            )
            + (
                f"; {', '.join(suspect)} still more than 3 sigma off: check "
                f"{'its' if len(suspect) == 1 else 'their'} survey"
                if suspect
                else ""
            )
        )
    elif out.get("ties_found"):
        out["summary"] = (
            f"control stems: only {out['ties_found']} of {n} could be tied ({why}), fewer than "
            f"control.min_ties = {cfg.control.min_ties}: none applied, the GNSS alone holds the stand"
        )
    else:
        out["summary"] = (
            f"control stems: none of {n} tied ({why or 'no stems'}): the GNSS alone holds the stand; "
            "check their coordinates (the cloud's CRS, at 1.3 m) and DBH"
        )
    return out
