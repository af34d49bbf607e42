"""lie_estimation: Lie groups with analytic Jacobians, and estimators built on them (ROS-free; numpy only).

The groups follow Solà, Deray, Atchuthan, "A micro Lie theory for state estimation in robotics" (2018); equation
numbers in docstrings refer to that paper. Conventions (storage, tangent order, Jacobian and covariance frames, the
mapping to ROS messages) are fixed in ``docs/conventions.md``.
"""

from . import covariance, jacobians
from .base import LieGroup
from .bundle import Bundle
from .rn import Rn
from .se2 import SE2
from .se3 import SE3
from .so2 import SO2
from .so3 import SO3

__all__ = ["LieGroup", "SO2", "SE2", "SO3", "SE3", "Rn", "Bundle", "covariance", "jacobians"]
__version__ = "0.1.0"
