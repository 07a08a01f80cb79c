"""Re-simulation: a real forest cloud taken as the true world, scanned again along a synthetic MLS survey.

The simulator's stems are ideal; a real cloud has irregular stems, branches, undergrowth and its own
shadows. Here a real cloud (no trajectory, no times) is the truth, and a survey of it is rebuilt:

1. ground under the cloud (its DTM, smoothed) → the platform's height;
2. lanes along x across the cloud, back and forth, joined by U-turns outside the cloud's x extent, with
   open road before and after → the truth trajectory (200 Hz, heading along travel, roll = pitch = 0:
   a walker keeps the scanner upright);
3. a 2-D profiler on each lane, scan plane vertical and across the lane: every real point falls in the
   profile nearest along track; per (profile, beam-angle bin) only the nearest point within range is
   kept, and a nearer point also hides its neighbours' cells over the patch it stands for → the
   points each lane sees, stamped with their profile's time (a point seen from two lanes appears twice);
4. a smooth GNSS-IMU error, good on the road and degrading over the stand → the navigation trajectory;
5. georeferencing with it: p_err = T_nav(t) · T_true(t)⁻¹ · p_true.

Slab and bins, and what they imply
----------------------------------
At 1 m/s and 50 profiles/s the profiles lie 2 cm apart, so each one owns a 2 cm slab of the cloud;
at 0.25° a beam bin is 2.2 cm tall at 5 m and 13 cm at 30 m. The profiler cannot see more than one
point per (profile, bin); where the real cloud is denser (near the scanner, dense TLS) it is thinned to
the profiler's pattern, and where it is sparser (far off, thinned TLS, the TLS's own shadows) bins stay
empty: the re-simulated cloud is a subset of the real one, never denser than either, and no beam hits
what the real scanner did not record. Profiles are taken on the lanes' straights only, not in turns.

A 2 cm slab of a cloud with 2-6 cm spacing holds few points of each stem, so "nearest per bin" alone lets
much of a stem's far side through the gaps of its near side. Each point therefore also stands for a
surface patch ``point_footprint_m`` across and hides the cells that patch covers (±h profiles along
track; across the beam as many bins as the patch spans, given its normal, so ground seen edge-on hides
little) when it lies more than that size nearer. Measured, share of the stem points 1-4 m up that lie on
the side facing away from the lane, nearest-per-bin alone → with the 8 cm footprint: pine_plot 43 → 19 %,
MLSSparseCloud 31 → 11 %, LPine1 24 → 5 %; of what is left, half (LPine1) to two thirds (pine_plot)
has no real near-side point within 5 cm (a TLS shadow: nothing there can hide it). The price: 45-60 %
of the points kept, fewer ground returns far off (rough ground at grazing incidence hides itself a
little too much), and silhouettes eroded by about half the footprint (a 30 cm stem 3 m off is seen over
±73° instead of ±90°). No range noise is added: the real points carry their scanner's own.

Modules by step: ``params`` (the layout, scanner and GNSS parameters), ``lanes`` (1-2: ground, lanes,
route, truth trajectory), ``profiler`` (3: scanning with occlusion), ``survey`` (4-5: the GNSS-IMU error,
the whole re-simulation, its summary and files), ``reference`` (the reference stems).
"""

from .lanes import Route, drive_route, ground_from_cloud, plan_lanes, plan_route
from .params import ResimulationParams
from .profiler import scan_lane, scan_lanes, surface_normals
from .reference import reference_stems
from .survey import (
    RESIMULATED_FILES,
    ResimulatedSurvey,
    canopy_over_cloud,
    navigation_over_canopy,
    resimulate,
    save_resimulated,
    summarize,
)

__all__ = [
    "RESIMULATED_FILES",
    "ResimulatedSurvey",
    "ResimulationParams",
    "Route",
    "canopy_over_cloud",
    "drive_route",
    "ground_from_cloud",
    "navigation_over_canopy",
    "plan_lanes",
    "plan_route",
    "reference_stems",
    "resimulate",
    "save_resimulated",
    "scan_lane",
    "scan_lanes",
    "summarize",
    "surface_normals",
]
