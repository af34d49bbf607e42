"""Estimated landmark maps: the map YAML with each landmark's marginal covariance and number of readings.

A map built by ``localisation map`` (or by live mapping) is a valid map file of the block schema
(``docs/bag_schema.md``, "Landmark map YAML") with two optional keys per landmark::

    frame_id: map
    landmarks:
    - id: 3
      position: [1.25, -0.5]
      covariance: [0.0004, 1.0e-05, 1.0e-05, 0.0003]   # dim x dim, row-major, in the map frame (m²)
      readings: 42                                        # the readings the estimate rests on

:class:`~lie_estimation.sensors.landmarks.LandmarkMap` reads such a file and ignores the two keys (the localiser
treats every landmark as known exactly); :func:`read_map_estimates` returns them, checked, for the tools that use
them (a partial map given to live mapping). A landmark fixed by a partial map has neither key (it was not
estimated). The text is written by :func:`estimated_map_text` (floats in shortest round-trip form, so that reading
the file back gives the same numbers).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from .map_files import yaml_float

__all__ = ["estimated_map_text", "read_map_estimates", "COVARIANCE_KEY", "READINGS_KEY"]

COVARIANCE_KEY = "covariance"
READINGS_KEY = "readings"


def _numbers(values: Any) -> str:
    return ", ".join(map(yaml_float, np.asarray(values, dtype=np.float64).reshape(-1).tolist()))


def estimated_map_text(frame_id: str, ids: Any, positions: Any, covariances: Optional[dict] = None,
                       readings: Optional[dict] = None, header: str = "") -> str:
    """The YAML text of a map: ``ids`` (n,), ``positions`` (n, dim); ``covariances`` {id: (dim, dim)} and
    ``readings`` {id: int} for the landmarks that have them (the others are written with id and position only).
    ``header`` (comment lines, each starting with ``#``) goes first. An empty map (no ids; ``positions`` of shape
    (0, dim)) is written with the key ``dim`` (``docs/bag_schema.md``), so that it reads back."""
    import yaml  # deferred: yaml (quoting the frame id)

    covariances = covariances or {}
    readings = readings or {}
    frame = yaml.safe_dump(frame_id, default_flow_style=True).splitlines()[0]
    lines = [header.rstrip("\n")] if header else []
    lines.append(f"frame_id: {frame}")
    if not len(ids):  # an empty map has no position to give its dimension: say it (LandmarkMap.from_dict reads it)
        shape = np.shape(positions)
        if len(shape) != 2 or shape[1] not in (2, 3):
            raise ValueError(f"an empty map's positions must be (0, 2) or (0, 3) to give its dimension, got {shape}")
        lines.append(f"dim: {shape[1]}")
    lines.append("landmarks:" if len(ids) else "landmarks: []")
    for lid, row in zip(np.asarray(ids).reshape(-1).tolist(), np.asarray(positions, dtype=np.float64).tolist()):
        lines.append(f"- id: {int(lid)}")
        lines.append(f"  position: [{_numbers(row)}]")
        if lid in covariances:
            C = np.asarray(covariances[lid], dtype=np.float64)
            lines.append(f"  {COVARIANCE_KEY}: [{_numbers(0.5 * (C + C.T))}]")
        if lid in readings:
            lines.append(f"  {READINGS_KEY}: {int(readings[lid])}")
    return "\n".join(lines) + "\n"


def read_map_estimates(path: Union[str, Path]) -> tuple[dict, dict]:
    """({id: covariance (dim, dim)}, {id: readings}) of a map file's optional keys (empty for a map without them,
    or a columnar / ``.npz`` map). ValueError naming the file and the landmark for a covariance that is not
    dim x dim numbers, symmetric and positive definite, or a count that is not a non-negative integer."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        return {}, {}
    from .yamlio import load_yaml  # deferred: yaml

    data, _ = load_yaml(path, "landmark map")
    entries = data.get("landmarks") if isinstance(data, dict) else None
    covs: dict = {}
    counts: dict = {}
    for k, e in enumerate(entries if isinstance(entries, list) else []):
        if not isinstance(e, dict):
            continue
        where = f"landmark map {path}: entry {k} (id {e.get('id')!r})"
        lid = e.get("id")
        dim = len(e.get("position") or ())
        if COVARIANCE_KEY in e:
            covs[lid] = _covariance(e[COVARIANCE_KEY], dim, where)
        if READINGS_KEY in e:
            n = e[READINGS_KEY]
            if isinstance(n, bool) or not isinstance(n, int) or n < 0:
                raise ValueError(f"{where}: {READINGS_KEY} must be a non-negative integer, got {n!r}")
            counts[lid] = n
    return covs, counts


def _covariance(value: Any, dim: int, where: str) -> np.ndarray:
    ok = isinstance(value, list) and len(value) == dim * dim and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    if not ok:
        raise ValueError(f"{where}: {COVARIANCE_KEY} must be {dim * dim} numbers ({dim}x{dim}, row-major)")
    C = np.array(value, dtype=np.float64).reshape(dim, dim)
    if not np.all(np.isfinite(C)) or not np.allclose(C, C.T, rtol=1e-9, atol=1e-15):
        raise ValueError(f"{where}: {COVARIANCE_KEY} must be finite and symmetric")
    if np.linalg.eigvalsh(C)[0] <= 0:
        raise ValueError(f"{where}: {COVARIANCE_KEY} must be positive definite")
    return C
