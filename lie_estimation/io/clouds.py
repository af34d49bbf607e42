"""The landmark PointCloud2 field sets in one place: Cartesian, polar and stereo, their decoders and encoders.

A landmark reading travels as a sensor_msgs/PointCloud2 whose fields say what the sensor measures
(``docs/bag_schema.md``): the Cartesian set ``x, y[, z], id`` with ``cov_*`` or ``sigma``, the polar set
``range, bearing[, elevation], id, var_*`` and the stereo set ``ul, vl, ur, vr, id, var_*``. The layout checks
(endianness, counts, row_step, data length, datatypes, overlaps) and the variance cap :data:`MAX_VARIANCE` are
written once here and shared by every set. Every decoder returns a :class:`LandmarkReading`; errors raise
:class:`lie_estimation.io.messages.MessageError` with the reason codes of :data:`~lie_estimation.io.messages.REASONS`
(the polar set adds ``bad_range`` and ``bad_elevation``).

Field sets are registered by name (:func:`register_field_set`); a landmark model names its field set
(:mod:`lie_estimation.sensors.base`), :func:`field_set_of` tells a cloud's, and :func:`field_set_decoder` returns
the decoder of a name, so that a new sensor's clouds plug in with one registration.

The polar and stereo sets are in :mod:`lie_estimation.io.polar_clouds` and :mod:`lie_estimation.io.stereo_clouds`,
which register themselves when ``lie_estimation.io`` is imported; everything they share is here.

This module needs numpy only.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Optional, Sequence

import numpy as np

from .registry import Registry
from .messages import (BASE_FRAME, MAP_FRAME, MAX_CLOUD_POINTS, MessageError, MessageTypes, as_types, header_message,
                       stamp_to_ns)

__all__ = [
    "LandmarkReading", "FieldSet", "register_field_set", "field_set_names", "field_set_of", "field_set_decoder",
    "cloud_dimension", "decode_landmarks", "FLOAT32", "FLOAT64", "UINT32", "FORMATS", "MAX_VARIANCE",
    "cloud_fields", "records_dtype", "cloud_records", "cloud_message", "guarded", "encoder_arrays",
    "landmarks_from_cloud", "landmark_cloud", "landmark_map_cloud", "MAP_CLOUD_FIELDS", "value_variance_dtype",
    "RecordLayout",
]

# sensor_msgs/PointField datatype -> numpy little-endian format
FORMATS = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}


FLOAT32, FLOAT64, UINT32 = 7, 8, 6
"""sensor_msgs/PointField datatype codes of the landmark field sets."""


MAX_VARIANCE = 1e100
"""The largest variance any field set accepts: beyond it a product of two variances could overflow; no sensor
reports such values."""


class LandmarkReading(NamedTuple):
    """One landmark sensor reading: ``ids`` (k,) uint32, ``points`` (k, dim), ``covariances`` (k, dim, dim)."""

    stamp_ns: int
    frame_id: str
    ids: np.ndarray
    points: np.ndarray
    covariances: np.ndarray


# ---------------------------------------------------------------------------------------------------------------
# Shared by every field set: the layout checks, the record types, the message
# ---------------------------------------------------------------------------------------------------------------

def _buffer(data: Any) -> memoryview:
    try:
        view = memoryview(data)
    except TypeError:  # a list of ints (rclpy accepts those)
        return memoryview(np.asarray(data, dtype=np.uint8))
    if view.ndim != 1 or view.itemsize != 1:
        view = view.cast("B")
    return view


def guarded(decode: Callable[..., Any], *args: Any) -> Any:
    """``decode(*args)``, with any error a malformed message causes (a missing attribute, a wrong type, ...) as
    ``MessageError("malformed")``: no malformed message makes a decoder raise anything else."""
    try:
        return decode(*args)
    except MessageError:
        raise
    except (AttributeError, TypeError, ValueError, OverflowError, IndexError, KeyError) as err:
        raise MessageError("malformed", str(err)) from None


def cloud_fields(key_fields: tuple) -> dict[str, tuple[int, int, int]]:
    """PointCloud2 fields as ``{name: (offset, datatype, count)}``; a name given twice is a MessageError."""
    fields: dict[str, tuple[int, int, int]] = {}
    for name, offset, datatype, count in key_fields:
        name = str(name)
        if name in fields:
            raise MessageError("duplicate_field", name)
        fields[name] = (int(offset), int(datatype), int(count))
    return fields


def records_dtype(fields: dict, wanted: Sequence[str], point_step: int, datatypes: Callable[[str], tuple]) -> np.dtype:
    """The numpy record type reading ``wanted`` fields from points of ``point_step`` bytes, after the checks every
    landmark field set shares: each field present, of a datatype in ``datatypes(name)``, scalar, inside the point,
    and no two overlapping. Raises MessageError naming the field."""
    layout = []
    for name in wanted:
        if name not in fields:
            raise MessageError("missing_field", name)
        offset, datatype, count = fields[name]
        if datatype not in datatypes(name):
            raise MessageError("bad_datatype", f"{name} has datatype {datatype}")
        if count != 1:
            raise MessageError("bad_count", f"{name} has count {count}")
        size = int(FORMATS[datatype][-1])
        if offset < 0 or offset + size > point_step:
            raise MessageError("point_step", f"{name} at offset {offset} does not fit point_step {point_step}")
        layout.append((offset, size, name, FORMATS[datatype]))
    layout.sort()
    for (o1, s1, n1, _), (o2, _, n2, _) in zip(layout, layout[1:]):
        if o1 + s1 > o2:
            raise MessageError("field_overlap", f"{n1} and {n2}")
    return np.dtype(
        {
            "names": [n for _, _, n, _ in layout],
            "formats": [f for _, _, _, f in layout],
            "offsets": [o for o, _, _, _ in layout],
            "itemsize": point_step,
        }
    )


def cloud_records(msg: Any, dim: int, max_points: int, layout_of: Callable, cache: dict) -> tuple:
    """The checks every landmark field set shares: endianness, counts, row_step, data length.

    ``layout_of(dim, point_step, fields)`` builds the numpy record layout of a field set (raising MessageError for
    missing or mistyped fields); layouts are kept in ``cache`` by (dim, point_step, fields). Returns (stamp_ns,
    frame_id, records, layout).
    """
    stamp = stamp_to_ns(msg.header.stamp)
    frame = str(msg.header.frame_id)
    if msg.is_bigendian:
        raise MessageError("big_endian")
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    k = height * width
    if k > max_points:
        raise MessageError("too_many_points", f"{width}x{height} > {max_points}")
    key = (dim, point_step, tuple((f.name, f.offset, f.datatype, f.count) for f in msg.fields))
    layout = cache.get(key)
    if layout is None:
        layout = layout_of(dim, point_step, key[2])
        if len(cache) < 256:
            cache[key] = layout
    if row_step != width * point_step:
        raise MessageError("row_step", f"row_step {row_step} != width {width} * point_step {point_step}")
    buf = _buffer(msg.data)
    if buf.nbytes != height * row_step:
        raise MessageError("data_length", f"{buf.nbytes} bytes, expected {height} * {row_step}")
    return stamp, frame, np.frombuffer(buf, dtype=layout.dtype, count=k), layout


def encoder_arrays(values: Any, ids: Any, what: str, sizes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """An encoder's inputs as arrays, shapes checked: ``values`` (k, n) float64 for an n in ``sizes``, ``ids``
    (k,); ValueError naming ``what`` otherwise."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] not in sizes:
        raise ValueError(f"{what} must have shape {' or '.join(f'(k, {n})' for n in sizes)}, got {v.shape}")
    ids = np.asarray(ids)
    if ids.shape != (len(v),):
        raise ValueError(f"ids must have shape ({len(v)},), got {ids.shape}")
    return v, ids


def cloud_message(rec: np.ndarray, names: list, offsets: list, codes: list, stamp_ns: int, frame_id: str,
                  t: "MessageTypes") -> Any:
    """A one-row, little-endian, dense PointCloud2 holding the records ``rec`` (fields named, placed and typed by
    ``names``, ``offsets``, ``codes``), for every landmark field set."""
    k = len(rec)
    point_step = rec.dtype.itemsize
    PF = t["sensor_msgs/msg/PointField"]
    fields = [PF(name=n, offset=o, datatype=c, count=1) for n, o, c in zip(names, offsets, codes)]
    return t["sensor_msgs/msg/PointCloud2"](
        header=header_message(stamp_ns, frame_id, t),
        height=1,
        width=k,
        fields=fields,
        is_bigendian=False,
        point_step=point_step,
        row_step=point_step * k,
        data=t.uint8_sequence(rec.view(np.uint8).reshape(-1) if k else np.zeros(0, np.uint8)),
        is_dense=True,
    )


def _value_datatypes(name: str) -> tuple:
    """Datatypes of the value-and-variance field sets (polar, stereo): UINT32 ids, FLOAT64 variances, values
    FLOAT64 or FLOAT32."""
    return (UINT32,) if name == "id" else (FLOAT64,) if name.startswith("var_") else (FLOAT64, FLOAT32)


def value_variance_dtype(point_step: int, key_fields: tuple, values: Sequence[str], variances: Sequence[str]
                          ) -> np.dtype:
    """The record type of a field set of values, ``id`` and one variance per value (every missing field named)."""
    fields = cloud_fields(key_fields)
    wanted = list(values) + ["id"] + list(variances)
    missing = [n for n in wanted if n not in fields]
    if missing:  # all of them named at once, not only the first
        raise MessageError("missing_field", ", ".join(missing))
    return records_dtype(fields, wanted, point_step, _value_datatypes)


class RecordLayout(NamedTuple):
    """The numpy record type of a field set's points (what :func:`cloud_records` caches per layout)."""

    dtype: np.dtype


# ---------------------------------------------------------------------------------------------------------------
# The registry of field sets
# ---------------------------------------------------------------------------------------------------------------
class FieldSet(NamedTuple):
    """A registered field set: its ``name``, ``matches(msg)`` (whether a cloud carries it; None for the default,
    the Cartesian set, which is what a cloud is when no other set matches), ``decode(msg, dim)``, and
    ``dimension(msg)``: (2 or 3, what says so) of the landmarks a cloud measures, None when it cannot tell (the
    replay checks the map against it before it starts); None: the set does not tell."""

    name: str
    matches: Optional[Callable[[Any], bool]]
    decode: Callable[[Any, int], LandmarkReading]
    dimension: Optional[Callable[[Any], Optional[tuple[int, str]]]] = None


_FIELD_SETS = Registry("landmark field set")
_DEFAULT_FIELD_SET = "cartesian"


def register_field_set(name: str, decode: Callable[[Any, int], LandmarkReading],
                       matches: Optional[Callable[[Any], bool]] = None,
                       dimension: Optional[Callable[[Any], Optional[tuple[int, str]]]] = None) -> FieldSet:
    """Register the field set ``name``: ``decode(msg, dim) -> LandmarkReading``, ``matches(msg) -> bool`` and
    optionally ``dimension(msg)`` (:class:`FieldSet`).

    :func:`field_set_of` tries the registered sets in registration order (stereo, polar, then plug-ins); only the
    default (Cartesian) set may have no ``matches``.
    """
    if matches is None and name != _DEFAULT_FIELD_SET:
        raise ValueError(f"field set {name!r} needs a matches(msg) test")
    return _FIELD_SETS.add(name, FieldSet(name, matches, decode, dimension))


def field_set_names() -> tuple[str, ...]:
    """The registered field-set names, sorted."""
    return _FIELD_SETS.names()


def field_set_of(msg: Any) -> str:
    """The name of the field set a landmark cloud carries (the Cartesian one unless another matches)."""
    for fs in _FIELD_SETS:
        if fs.matches is not None and fs.matches(msg):
            return fs.name
    return _DEFAULT_FIELD_SET


def field_set_decoder(name: str) -> Callable[[Any, int], LandmarkReading]:
    """The decoder ``decode(msg, dim)`` of the field set ``name``; ValueError naming the known ones otherwise."""
    return _FIELD_SETS.get(name).decode


def cloud_dimension(msg: Any) -> Optional[tuple[int, str]]:
    """(2 or 3, what says so) of a landmark PointCloud2 (``docs/bag_schema.md``), from its field set; None when it
    cannot tell."""
    fs = _FIELD_SETS.get(field_set_of(msg))
    return fs.dimension(msg) if fs.dimension is not None else None


def decode_landmarks(msg: Any, dim: int) -> tuple[str, LandmarkReading]:
    """(field set name, reading) of a landmark cloud, decoded by its field set's decoder."""
    name = field_set_of(msg)
    return name, _FIELD_SETS.get(name).decode(msg, dim)



# ---------------------------------------------------------------------------------------------------------------
# The Cartesian field set
# ---------------------------------------------------------------------------------------------------------------
_AXES = ("x", "y", "z")


_COV_FIELDS = {
    2: ("cov_xx", "cov_xy", "cov_yy"),
    3: ("cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz"),
}


# (row, col) of each covariance field, upper triangle
_COV_INDEX = {
    2: ((0, 0), (0, 1), (1, 1)),
    3: ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)),
}


def _check_definite(C: np.ndarray) -> None:
    """Raise unless each (k, n, n) symmetric matrix is positive definite (leading minors, Sylvester's criterion)."""
    flat = C.reshape(len(C), -1)
    d = flat[:, :: C.shape[-1] + 1]
    if not math.isfinite(flat.sum()) or d.min() <= 0.0 or np.abs(flat).max() > MAX_VARIANCE:
        raise MessageError("bad_variance", "zero, negative, huge or non-finite variance")
    a, b, e = flat[:, 0], flat[:, 1], flat[:, C.shape[-1] + 1]
    m2 = a * e - b * b
    ok = m2 > 0.0
    if C.shape[-1] == 3:
        c, f, i = flat[:, 2], flat[:, 5], flat[:, 8]
        ok &= a * (e * i - f * f) - b * (b * i - f * c) + c * (b * f - e * c) > 0.0
    if not ok.all():
        raise MessageError("not_psd", f"point {int(np.argmin(ok))} has a covariance that is not positive definite")


def landmarks_from_cloud(msg: Any, dim: int, max_points: int = MAX_CLOUD_POINTS) -> LandmarkReading:
    """sensor_msgs/PointCloud2 of the landmark schema -> :class:`LandmarkReading` with points of size ``dim``.

    Fields: ``x, y`` (and ``z`` when dim is 3) FLOAT64 or FLOAT32, ``id`` UINT32, and either the upper-triangle
    covariance fields (``cov_xx, cov_xy, cov_yy``; for dim 3 ``cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz``)
    FLOAT64, or ``sigma`` (FLOAT64/FLOAT32, isotropic standard deviation). A cloud carrying the 3D covariance
    fields is also a valid 2D cloud (its xy block is used). Anything else raises :class:`MessageError`.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    return guarded(_decode_cloud, msg, dim, max_points)


class _CartesianLayout(NamedTuple):
    dtype: np.dtype
    full: bool  # cov_* fields, else sigma


# A bag uses one or two layouts; validating and building the dtype once per layout halves the decoding time.
_LAYOUTS: dict[tuple, _CartesianLayout] = {}


def _cartesian_layout(dim: int, point_step: int, key_fields: tuple) -> _CartesianLayout:
    fields = cloud_fields(key_fields)
    wanted = list(_AXES[:dim]) + ["id"]
    cov_names = _COV_FIELDS[dim]
    full = all(n in fields for n in cov_names)
    if full:
        wanted += cov_names
    elif "sigma" in fields:
        wanted.append("sigma")
    else:
        missing = [n for n in cov_names if n not in fields]
        raise MessageError("missing_field", f"{', '.join(missing)} (or sigma)")
    allowed = {"id": (UINT32,), "sigma": (FLOAT64, FLOAT32)}

    def datatypes(name: str) -> tuple:
        return allowed.get(name, (FLOAT64, FLOAT32) if name in _AXES else (FLOAT64,))

    return _CartesianLayout(records_dtype(fields, wanted, point_step, datatypes), full)


def _decode_cloud(msg: Any, dim: int, max_points: int) -> LandmarkReading:
    stamp, frame, rec, layout = cloud_records(msg, dim, max_points, _cartesian_layout, _LAYOUTS)
    k = len(rec)
    points = np.empty((k, dim))
    for i, axis in enumerate(_AXES[:dim]):
        points[:, i] = rec[axis]
    if not math.isfinite(points.sum()):
        raise MessageError("nonfinite_point")
    ids = rec["id"].astype(np.uint32)
    if layout.full:
        C = np.empty((k, dim, dim))
        for name, (r, c) in zip(_COV_FIELDS[dim], _COV_INDEX[dim]):
            C[:, r, c] = C[:, c, r] = rec[name]
        if k:
            _check_definite(C)
    else:
        sigma = rec["sigma"].astype(np.float64)
        if not (np.isfinite(sigma) & (sigma > 0.0)).all():
            raise MessageError("bad_variance", "sigma must be finite and positive")
        C = (sigma * sigma)[:, None, None] * np.eye(dim)
    return LandmarkReading(stamp, frame, ids, points, C)


def landmark_cloud(
    ids: Any,
    points: Any,
    covariances: Any = None,
    *,
    sigma: Any = None,
    stamp_ns: int,
    frame_id: str = BASE_FRAME,
    types: Any = None,
    point_datatype: str = "float64",
    validate: bool = True,
) -> Any:
    """Build a landmark sensor_msgs/PointCloud2 (one row, little-endian, dense).

    ``points`` (k, 2) or (k, 3) (z = 0 for 2D), ``ids`` (k,), and either ``covariances`` (k, dim, dim), written as
    the upper-triangle ``cov_*`` fields, or ``sigma`` (scalar or (k,)), written as the ``sigma`` field.
    ``point_datatype`` 'float32' writes x, y, z as FLOAT32 (sigma too). ``validate=False`` skips the value
    checks so tests can build malformed clouds; shapes are always checked.
    """
    t = as_types(types)
    pts, ids = encoder_arrays(points, ids, "points", (2, 3))
    k, dim = pts.shape
    if validate and ((ids < 0).any() or (ids > np.iinfo(np.uint32).max).any()):
        raise ValueError("ids must fit uint32")
    if (covariances is None) == (sigma is None):
        raise ValueError("give exactly one of covariances and sigma")
    if point_datatype not in ("float64", "float32"):
        raise ValueError(f"point_datatype must be 'float64' or 'float32', got {point_datatype!r}")
    fsize, fcode, ffmt = (8, FLOAT64, "<f8") if point_datatype == "float64" else (4, FLOAT32, "<f4")

    names, formats, offsets, codes = [], [], [], []

    def add(name: str, fmt: str, code: int, size: int, at: int) -> int:
        names.append(name)
        formats.append(fmt)
        offsets.append(at)
        codes.append(code)
        return at + size

    off = 0
    for axis in _AXES:
        off = add(axis, ffmt, fcode, fsize, off)
    off = (off + 7) // 8 * 8
    if covariances is not None:
        C = np.asarray(covariances, dtype=np.float64)
        if C.shape != (k, dim, dim):
            raise ValueError(f"covariances must have shape ({k}, {dim}, {dim}), got {C.shape}")
        if validate and k:
            _check_definite(C)
        for name in _COV_FIELDS[dim]:
            off = add(name, "<f8", FLOAT64, 8, off)
    else:
        s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (k,))
        if validate and not (np.isfinite(s) & (s > 0.0)).all():
            raise ValueError("sigma must be finite and positive")
        off = add("sigma", ffmt, fcode, fsize, off)
    off = add("id", "<u4", UINT32, 4, off)
    point_step = (off + 7) // 8 * 8
    if validate and not np.isfinite(pts).all():
        raise ValueError("points must be finite")

    rec = np.zeros(k, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}))
    for i in range(dim):
        rec[_AXES[i]] = pts[:, i]
    rec["id"] = ids
    if covariances is not None:
        for name, (r, c) in zip(_COV_FIELDS[dim], _COV_INDEX[dim]):
            rec[name] = C[:, r, c]
    else:
        rec["sigma"] = s
    return cloud_message(rec, names, offsets, codes, stamp_ns, frame_id, t)


MAP_CLOUD_FIELDS = (("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("id", 12, UINT32),
                    ("x64", 16, FLOAT64), ("y64", 24, FLOAT64), ("z64", 32, FLOAT64))
"""(name, offset, PointField datatype) of :func:`landmark_map_cloud`'s points (point_step 40)."""


def landmark_map_cloud(ids: Any, positions: Any, stamp_ns: int, frame_id: str = MAP_FRAME,
                       types: Any = None) -> Any:
    """The landmark map as a PointCloud2 that RViz2 draws: ``x y z`` FLOAT32, ``id`` UINT32, and the exact
    coordinates as ``x64 y64 z64`` FLOAT64 (z = 0 for a 2-D map).

    RViz2's XYZ position transformer accepts FLOAT32 x/y/z only (rviz_default_plugins ``XYZPCTransformer``
    checks the x field's datatype); float32 keeps ~7 significant digits (0.1 mm at 1 km), so consumers that need
    the map itself read the FLOAT64 fields.
    """
    t = as_types(types)
    pos = np.asarray(positions, dtype=np.float64)
    k = len(pos)
    if k and (pos.ndim != 2 or pos.shape[1] not in (2, 3)):
        raise ValueError(f"positions must have shape (k, 2) or (k, 3), got {pos.shape}")
    names = [n for n, _, _ in MAP_CLOUD_FIELDS]
    offsets = [o for _, o, _ in MAP_CLOUD_FIELDS]
    codes = [c for _, _, c in MAP_CLOUD_FIELDS]
    formats = ["<f4", "<f4", "<f4", "<u4", "<f8", "<f8", "<f8"]
    rec = np.zeros(k, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 40}))
    for i in range(pos.shape[1] if k else 0):
        rec[_AXES[i]] = pos[:, i]
        rec[_AXES[i] + "64"] = pos[:, i]
    rec["id"] = np.asarray(ids, dtype=np.uint32)
    return cloud_message(rec, names, offsets, codes, stamp_ns, frame_id, t)


def _cartesian_dimension(msg: Any) -> Optional[tuple[int, str]]:
    """3-D: the 3-D covariance fields (``cov_zz``...) or a ``sigma`` cloud with a nonzero ``z``; 2-D: the 2-D
    covariance fields only (a 2-D cloud carries ``z`` = 0 for RViz) or no ``z`` field. A ``sigma`` cloud whose z are
    all 0 could be either."""
    names = {str(f.name) for f in msg.fields}
    if "cov_zz" in names:
        return 3, "3D covariance fields cov_xz, cov_yz, cov_zz"
    if "cov_xx" in names:
        return 2, "2D covariance fields cov_xx, cov_xy, cov_yy only"
    if "z" not in names:
        return 2, "no z field"
    z = landmarks_from_cloud(msg, 3).points[:, 2]
    return (3, "nonzero z") if np.any(z != 0.0) else None


register_field_set("cartesian", landmarks_from_cloud, dimension=_cartesian_dimension)
