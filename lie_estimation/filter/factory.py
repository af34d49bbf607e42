"""The ESKF factory: the scalar SE(2) or the lean SE(3) implementation for a plain pose state, the generic one
otherwise.

:class:`~lie_estimation.filter.eskf.ESKF` is the filter for any group; for a plain SE2 state its arithmetic is
also written on Python floats (:class:`~lie_estimation.filter.scalar_se2.ScalarSE2ESKF`), the same numbers to
rounding at a fraction of the cost, and for a plain SE3 state without the generic path's dispatch
(:class:`~lie_estimation.filter.fast_se3.FastSE3ESKF`), the same numbers bit for bit. Choosing between them is this function's job, so that the base class does not
know its subclass.
"""

from __future__ import annotations

from typing import Any, Optional

from ..lie.base import LieGroup
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from .adaptation import adaptive_class
from .eskf import ESKF
from .fast_imu import GYRO_STATE, IMU_STATE, FastGyroOdometryESKF, FastImuESKF
from .fast_se3 import FastSE3ESKF
from .imu import GyroOdometryModel, ImuModel
from .scalar_se2 import ScalarSE2ESKF

__all__ = ["make_eskf"]


def make_eskf(X0: LieGroup, P0: Any, *, fast: bool = True, adaptation: Optional[dict] = None,
              whiteness: bool = False, **options: Any) -> ESKF:
    """An ESKF for X0, P0: when ``fast``, :class:`~lie_estimation.filter.scalar_se2.ScalarSE2ESKF` for a plain SE2
    X0 and :class:`~lie_estimation.filter.fast_se3.FastSE3ESKF` for a plain SE3 one; else the generic one.
    ``options`` are the ESKF's keyword arguments (``gate_probability``, ``process_model``, ``landmark_model``:
    :class:`~lie_estimation.filter.eskf.ESKF`). ``adaptation``
    (:func:`lie_estimation.filter.adaptation.adaptation_options`) or ``whiteness`` (the innovation whiteness
    monitor alone) put :class:`~lie_estimation.filter.adaptation.NoiseAdaptationMixin` in front."""
    cls = (ScalarSE2ESKF if type(X0) is SE2 else FastSE3ESKF if type(X0) is SE3 else ESKF) if fast else ESKF
    process = type(options.get("process_model"))
    if fast and type(X0) is IMU_STATE and process is ImuModel:
        cls = FastImuESKF  # the lean IMU predictions (filter/fast_imu.py)
    elif fast and type(X0) is GYRO_STATE and process is GyroOdometryModel:
        cls = FastGyroOdometryESKF
    if adaptation is not None or whiteness:
        return adaptive_class(cls)(X0, P0, fast=fast, adaptation=adaptation, **options)
    return cls(X0, P0, fast=fast, **options)
