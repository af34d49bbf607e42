"""The Lie groups and their algebra (numpy only): SO(2), SE(2), SO(3), SE(3), SE_2(3), R^n, bundles, Jacobians,
covariances."""

from .se2 import SE2
from .se23 import SE23
from .se3 import SE3
from .so2 import SO2
from .so3 import SO3

GROUPS = {"se2": SE2, "se3": SE3}
"""The pose groups by the name of their mode (``mode: se2`` / ``se3`` in every parameter file)."""

ALL_GROUPS = {"so2": SO2, "se2": SE2, "so3": SO3, "se3": SE3, "se23": SE23}
"""Every single (non-bundle, non-Rⁿ) group of the library by name, the pose groups of :data:`GROUPS` among them.
SE_2(3) is here and not in GROUPS: it is the state of the IMU process model, not a mode (a map's pose group)."""
