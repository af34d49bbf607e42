"""The filter: process models, the ESKF and its scalar SE(2) form, the Timeline, state augmentations.

Importing the package registers the built-in process models (:func:`lie_estimation.filter.process.process_model_names`):
``twist``, ``biased_twist``, ``odometry_calibration``, ``sensor_pose_offset``, ``imu``, ``gyro_odometry``.
"""

from . import calibration, imu, process, sensor_offset  # noqa: F401  (registers the built-in process models)
