"""Geometry shared by every stage: rotation conventions, trajectories and their interpolation
(:mod:`.pose`)."""
