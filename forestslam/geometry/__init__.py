"""Geometry shared by every stage: rotation conventions, trajectories and their interpolation
(:mod:`.pose`); circles fitted to points (:mod:`.circles`, their numba kernels in :mod:`.circle_kernels`)
and leaning, tapering cylinders (:mod:`.cylinder`); points grouped in x, y and in time (:mod:`.clusters`);
surface normals (:mod:`.normals`)."""
