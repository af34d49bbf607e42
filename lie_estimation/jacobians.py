"""Deprecated alias of :mod:`lie_estimation.lie.jacobians` (moved in 0.2.0; this alias goes in 0.3.0)."""
from lie_estimation.lie.jacobians import *  # noqa: F401,F403
