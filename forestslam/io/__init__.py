"""Everything that opens a file lives here: LAS/LAZ, trajectories, stem tables."""
