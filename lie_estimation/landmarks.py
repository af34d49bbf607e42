"""Deprecated alias of :mod:`lie_estimation.sensors.landmarks` (moved in 0.2.0; this alias goes in 0.3.0)."""
from lie_estimation.sensors.landmarks import *  # noqa: F401,F403
