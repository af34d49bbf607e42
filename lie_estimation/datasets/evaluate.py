"""Deprecated alias of :mod:`lie_estimation.pipelines.study` (moved in 0.2.0; this alias goes in 0.3.0)."""
from lie_estimation.pipelines.study import *  # noqa: F401,F403
