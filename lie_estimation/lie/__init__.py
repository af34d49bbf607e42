"""The Lie groups and their algebra (numpy only): SO(2), SE(2), SO(3), SE(3), R^n, bundles, Jacobians, covariances."""

from .se2 import SE2
from .se3 import SE3

GROUPS = {"se2": SE2, "se3": SE3}
"""The pose groups by the name of their mode (``mode: se2`` / ``se3`` in every parameter file)."""
