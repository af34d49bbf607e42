"""Deprecated alias of :mod:`lie_estimation.io.polar_clouds` (moved in 0.2.0; this alias goes in 0.3.0)."""
from lie_estimation.io.polar_clouds import *  # noqa: F401,F403
