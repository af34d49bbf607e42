"""The polar field sets of the landmark PointCloud2: ``range, bearing`` (2D) and ``range, bearing, elevation`` (3D).

An alternative to the Cartesian ``x, y, z`` fields of ``docs/bag_schema.md`` for sensors that measure in polar form
(conventions of :mod:`lie_estimation.sensors.polar`):

| field | datatype | meaning |
|---|---|---|
| ``range`` | FLOAT64 (FLOAT32 accepted) | distance from the sensor origin [m], > 0 |
| ``bearing`` | FLOAT64 (FLOAT32 accepted) | atan2(y, x) in the sensor frame [rad] |
| ``elevation`` | FLOAT64 (FLOAT32 accepted) | 3D only: atan2(z, hypot(x, y)) [rad], in [-π/2, π/2] |
| ``id`` | UINT32 | landmark id, as in the map |
| ``var_range``, ``var_bearing`` (, ``var_elevation``) | FLOAT64 | independent noise variances [m², rad²] |

A cloud with the 3D fields is also a valid 2D cloud (range and bearing are used; the caller must know that the
landmarks lie in the sensor's plane). Every ``count`` is 1, little-endian, dense layout, extra fields ignored,
as for the Cartesian set; the layout checks and the variance cap are those of :mod:`lie_estimation.io.clouds`.
Errors raise :class:`lie_estimation.io.messages.MessageError` with the reason codes of the Cartesian decoder plus
``bad_range`` (a range that is not > 0) and ``bad_elevation`` (outside [-π/2, π/2]). Registered as the field set
``polar``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .clouds import (FLOAT64, MAX_VARIANCE, UINT32, LandmarkReading, RecordLayout, cloud_message, cloud_records,
                     encoder_arrays, guarded, register_field_set, value_variance_dtype)
from .messages import BASE_FRAME, MAX_CLOUD_POINTS, MessageError, as_types

__all__ = ["POLAR_FIELDS", "VARIANCE_FIELDS", "is_polar_cloud", "polar_landmarks_from_cloud", "polar_landmark_cloud"]

POLAR_FIELDS = {2: ("range", "bearing"), 3: ("range", "bearing", "elevation")}


VARIANCE_FIELDS = {2: ("var_range", "var_bearing"), 3: ("var_range", "var_bearing", "var_elevation")}


def is_polar_cloud(msg: Any) -> bool:
    """Whether a PointCloud2 carries the polar field set (``range`` and ``bearing``)."""
    names = {str(f.name) for f in msg.fields}
    return "range" in names and "bearing" in names


_POLAR_LAYOUTS: dict[tuple, RecordLayout] = {}


def _polar_layout(dim: int, point_step: int, key_fields: tuple) -> RecordLayout:
    return RecordLayout(value_variance_dtype(point_step, key_fields, POLAR_FIELDS[dim], VARIANCE_FIELDS[dim]))


def polar_landmarks_from_cloud(msg: Any, dim: int, max_points: int = MAX_CLOUD_POINTS) -> LandmarkReading:
    """A polar landmark PointCloud2 -> :class:`LandmarkReading`.

    ``points`` (k, dim) hold (range, bearing[, elevation]) and ``covariances`` (k, dim, dim) the diagonal of the
    variances. Raises :class:`~lie_estimation.io.messages.MessageError` for a cloud that breaks the schema.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    return guarded(_decode_polar, msg, dim, max_points)


def _decode_polar(msg: Any, dim: int, max_points: int) -> LandmarkReading:
    stamp, frame, rec, layout = cloud_records(msg, dim, max_points, _polar_layout, _POLAR_LAYOUTS)
    k = len(rec)
    points = np.empty((k, dim))
    for i, name in enumerate(POLAR_FIELDS[dim]):
        points[:, i] = rec[name]
    if not math.isfinite(points.sum()):
        raise MessageError("nonfinite_point")
    if k and not (points[:, 0] > 0.0).all():
        raise MessageError("bad_range", "range must be > 0")
    if dim == 3 and k and not (np.abs(points[:, 2]) <= 0.5 * math.pi).all():
        raise MessageError("bad_elevation", "elevation must be in [-pi/2, pi/2]")
    var = np.empty((k, dim))
    for i, name in enumerate(VARIANCE_FIELDS[dim]):
        var[:, i] = rec[name]
    if k and not (np.isfinite(var).all() and (var > 0.0).all() and (var <= MAX_VARIANCE).all()):
        raise MessageError("bad_variance", "zero, negative, huge or non-finite variance")
    C = np.zeros((k, dim, dim))
    idx = np.arange(dim)
    C[:, idx, idx] = var
    return LandmarkReading(stamp, frame, rec["id"].astype(np.uint32), points, C)


def polar_landmark_cloud(
    ids: Any,
    measurements: Any,
    variances: Any,
    *,
    stamp_ns: int,
    frame_id: str = BASE_FRAME,
    types: Any = None,
    validate: bool = True,
) -> Any:
    """Build a polar landmark PointCloud2 (one row, little-endian, dense, FLOAT64 values).

    ``measurements`` (k, 2) (range, bearing) or (k, 3) (+ elevation), ``ids`` (k,), ``variances`` (dim,) for all
    points or (k, dim). ``validate=False`` skips the value checks so tests can build malformed clouds.
    """
    t = as_types(types)
    m, ids = encoder_arrays(measurements, ids, "measurements", (2, 3))
    k, dim = m.shape
    var = np.broadcast_to(np.asarray(variances, dtype=np.float64), (k, dim))
    if validate:
        if k and ((ids < 0).any() or (ids > np.iinfo(np.uint32).max).any()):
            raise ValueError("ids must fit uint32")
        if not np.isfinite(m).all():
            raise ValueError("measurements must be finite")
        if k and not (m[:, 0] > 0.0).all():
            raise ValueError("ranges must be > 0")
        if dim == 3 and k and not (np.abs(m[:, 2]) <= 0.5 * math.pi).all():
            raise ValueError("elevations must be in [-pi/2, pi/2]")
        if k and not (np.isfinite(var).all() and (var > 0.0).all()):
            raise ValueError("variances must be finite and positive")
    names = list(POLAR_FIELDS[dim]) + list(VARIANCE_FIELDS[dim]) + ["id"]
    offsets = [8 * i for i in range(len(names))]
    formats = ["<f8"] * (2 * dim) + ["<u4"]
    codes = [FLOAT64] * (2 * dim) + [UINT32]
    point_step = 8 * len(names)
    rec = np.zeros(k, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}))
    for i, name in enumerate(POLAR_FIELDS[dim]):
        rec[name] = m[:, i]
    for i, name in enumerate(VARIANCE_FIELDS[dim]):
        rec[name] = var[:, i]
    rec["id"] = ids
    return cloud_message(rec, names, offsets, codes, stamp_ns, frame_id, t)


def _polar_dimension(msg: Any) -> tuple[int, str]:
    names = {str(f.name) for f in msg.fields}
    return (3, "polar fields with elevation") if "elevation" in names else (2, "polar fields without elevation")


register_field_set("polar", polar_landmarks_from_cloud, is_polar_cloud, _polar_dimension)
