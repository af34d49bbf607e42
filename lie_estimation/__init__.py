"""lie_estimation: Lie groups with analytic Jacobians, and estimators built on them (ROS-free; numpy only).

The groups follow Solà, Deray, Atchuthan, "A micro Lie theory for state estimation in robotics" (2018); equation
numbers in docstrings refer to that paper. Conventions (storage, tangent order, Jacobian and covariance frames, the
mapping to ROS messages) are fixed in ``docs/conventions.md``.
"""

from .lie import covariance, jacobians
from .lie.base import LieGroup
from .lie.bundle import Bundle
from .lie.rn import Rn
from .lie.se2 import SE2
from .lie.se23 import SE23
from .lie.se3 import SE3
from .lie.so2 import SO2
from .lie.so3 import SO3

__all__ = ["LieGroup", "SO2", "SE2", "SO3", "SE3", "SE23", "Rn", "Bundle", "covariance", "jacobians"]
__version__ = "0.1.0"
