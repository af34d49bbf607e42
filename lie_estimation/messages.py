"""Deprecated alias of :mod:`lie_estimation.io.messages` and the cloud codecs now in :mod:`lie_estimation.io.clouds`
and :mod:`lie_estimation.io.stereo_clouds` (moved in 0.2.0; this alias goes in 0.3.0)."""
from lie_estimation.io.messages import *  # noqa: F401,F403
from lie_estimation.io.clouds import *  # noqa: F401,F403
from lie_estimation.io.stereo_clouds import *  # noqa: F401,F403
