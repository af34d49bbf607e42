"""Deprecated alias of :mod:`lie_estimation.experiments.experiment` (moved in 0.2.0; this alias goes in 0.3.0)."""
from lie_estimation.experiments.experiment import *  # noqa: F401,F403
