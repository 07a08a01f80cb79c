"""Surface normals: the points on a near-vertical surface, as stem bark is."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["stem_surface_mask"]

Points3 = NDArray[np.float64]  # (n, 3) metres


def stem_surface_mask(xyz_m: Points3, neighbours: int = 16, max_normal_z: float = 0.5) -> NDArray[np.bool_]:
    """(n,) True for points whose surface normal is near-horizontal (|n_z| ≤ ``max_normal_z``).

    Normals come from the ``neighbours`` nearest points (open3d, PCA). Stem bark is a near-vertical
    surface; ground, branch tops and scattered foliage or shrub returns mostly are not.
    """
    xyz = np.asarray(xyz_m, dtype=np.float64)
    if len(xyz) <= neighbours:
        return np.ones(len(xyz), dtype=bool)
    import open3d as o3d  # heavy: imported only where normals are needed

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz - xyz.mean(axis=0)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(neighbours)))
    return np.abs(np.asarray(pcd.normals)[:, 2]) <= max_normal_z
