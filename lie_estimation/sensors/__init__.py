"""Measurement models behind one LandmarkModel protocol, registered by name, and the landmark map.

Importing the package registers the built-in models (:func:`lie_estimation.sensors.base.landmark_model_names`):
``cartesian``, ``polar``, ``biased_polar``, ``stereo``, ``calibrated``, ``sensor_pose_offset``.
"""

from . import calibrated, cartesian, polar, sensor_offset, stereo  # noqa: F401  (registers the built-in models)
