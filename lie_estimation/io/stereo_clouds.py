"""The stereo pixel field set of the landmark PointCloud2: ``ul, vl, ur, vr, id, var_ul, var_vl, var_ur, var_vr``.

The pixel coordinates of a landmark in the left and right images of a rectified pair, with independent variances
(``docs/bag_schema.md``); the layout checks and the variance cap are those of :mod:`lie_estimation.io.clouds`.
Registered as the field set ``stereo`` (its decoder ignores the map's dimension: a reading has 4 numbers).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .clouds import (FLOAT64, MAX_VARIANCE, UINT32, LandmarkReading, RecordLayout, cloud_message, cloud_records,
                     encoder_arrays, guarded, register_field_set, value_variance_dtype)
from .messages import BASE_FRAME, MAX_CLOUD_POINTS, MessageError, as_types

__all__ = ["STEREO_FIELDS", "STEREO_VARIANCE_FIELDS", "is_stereo_cloud", "stereo_landmarks_from_cloud",
           "stereo_landmark_cloud"]

STEREO_FIELDS = ("ul", "vl", "ur", "vr")
"""The pixel coordinates of a landmark in the left and right images of a rectified pair (``docs/bag_schema.md``)."""


STEREO_VARIANCE_FIELDS = ("var_ul", "var_vl", "var_ur", "var_vr")

_STEREO_DIM = 4


_STEREO_LAYOUTS: dict[tuple, Any] = {}


def is_stereo_cloud(msg: Any) -> bool:
    """Whether a PointCloud2 carries the stereo pixel field set (``ul`` and ``ur``)."""
    names = {str(f.name) for f in msg.fields}
    return "ul" in names and "ur" in names


def stereo_landmarks_from_cloud(msg: Any, max_points: int = MAX_CLOUD_POINTS) -> LandmarkReading:
    """A stereo pixel PointCloud2 -> :class:`LandmarkReading` with ``points`` (k, 4) = (ul, vl, ur, vr) [px] and
    ``covariances`` (k, 4, 4) the diagonal of the variances [px²].

    Fields: ``ul, vl, ur, vr`` FLOAT64 (FLOAT32 accepted), ``id`` UINT32, ``var_ul, var_vl, var_ur, var_vr``
    FLOAT64; the layout checks of the other field sets. A measured disparity ul − ur ≤ 0 is *not* an error (pixel
    noise makes it so for a far point; the model predicts from the state). Raises :class:`MessageError` with the
    reason codes of :func:`landmarks_from_cloud` (``nonfinite_point``, ``bad_variance``, ...).
    """
    stamp, frame, rec, _ = guarded(
        cloud_records, msg, _STEREO_DIM, max_points,
        lambda d, s, f: RecordLayout(value_variance_dtype(s, f, STEREO_FIELDS, STEREO_VARIANCE_FIELDS)),
        _STEREO_LAYOUTS)
    k = len(rec)
    points = np.empty((k, 4))
    var = np.empty((k, 4))
    for i, (name, vname) in enumerate(zip(STEREO_FIELDS, STEREO_VARIANCE_FIELDS)):
        points[:, i] = rec[name]
        var[:, i] = rec[vname]
    if not math.isfinite(points.sum()):
        raise MessageError("nonfinite_point", "a pixel coordinate is NaN or Inf")
    bad = ~((var > 0.0) & (var <= MAX_VARIANCE)).all(axis=1)  # NaN fails both comparisons
    if bad.any():
        raise MessageError("bad_variance", f"point {int(np.argmax(bad))}: a pixel variance is zero, negative, huge "
                           "or not finite")
    return LandmarkReading(stamp, frame, rec["id"].astype(np.uint32), points, var[:, :, None] * np.eye(4))


def stereo_landmark_cloud(ids: Any, pixels: Any, variances: Any, *, stamp_ns: int, frame_id: str = BASE_FRAME,
                          types: Any = None, validate: bool = True) -> Any:
    """Build a stereo pixel PointCloud2 (one row, little-endian, dense, FLOAT64 values).

    ``pixels`` (k, 4) (ul, vl, ur, vr), ``ids`` (k,), ``variances`` (4,) for all points or (k, 4).
    ``validate=False`` skips the value checks so tests can build malformed clouds; shapes are always checked.
    """
    t = as_types(types)
    m, ids = encoder_arrays(pixels, ids, "pixels", (4,))
    k = len(m)
    var = np.broadcast_to(np.asarray(variances, dtype=np.float64), (k, 4))
    if validate:
        if k and ((ids < 0).any() or (ids > np.iinfo(np.uint32).max).any()):
            raise ValueError("ids must fit uint32")
        if not np.isfinite(m).all():
            raise ValueError("pixels must be finite")
        if k and not (np.isfinite(var).all() and (var > 0.0).all()):
            raise ValueError("variances must be finite and positive")
    names = list(STEREO_FIELDS) + list(STEREO_VARIANCE_FIELDS) + ["id"]
    offsets = [8 * i for i in range(len(names))]
    formats = ["<f8"] * 8 + ["<u4"]
    codes = [FLOAT64] * 8 + [UINT32]
    point_step = 8 * len(names)
    rec = np.zeros(k, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}))
    for i, (name, vname) in enumerate(zip(STEREO_FIELDS, STEREO_VARIANCE_FIELDS)):
        rec[name] = m[:, i]
        rec[vname] = var[:, i]
    rec["id"] = ids
    return cloud_message(rec, names, offsets, codes, stamp_ns, frame_id, t)


register_field_set("stereo", lambda msg, dim: stereo_landmarks_from_cloud(msg), is_stereo_cloud,
                   lambda msg: (3, "stereo pixel fields ul, vl, ur, vr"))
