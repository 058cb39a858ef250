"""Sequence readers (one :class:`Frame` type for every layout) and writers (trajectories, PLY)."""
