"""The node's landmark map and live-mapping parameters (``landmark_map_file``, ``landmarks.*``, ``mapping``,
``map_output_file``), checked with the other parameters (:func:`localisation.params.validate`), before anything of
ROS is imported.

With ``mapping`` true the node runs the library's live-mapping filter (the one ``localisation replay`` runs with
``mapping: true``: :class:`lie_estimation.filter.mapping.MappingFilter`), so the map may be empty (no map file and
no inline landmarks, or a map file with ``landmarks: []`` and ``dim``) or partial. The start is then never global
localisation (there is no map to register the readings on, as in replay): ``initial_pose``, the topic, or the
identity. Errors are :class:`~lie_estimation.filter.params.ParameterValueError` naming the parameter (the node
turns them into its ParameterError).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np

from lie_estimation.filter.params import ParameterValueError
from lie_estimation.sensors.landmarks import LandmarkMap

from .paths import PackagePathError, resolve_file

__all__ = ["MAPPING_KEYS", "landmark_map", "mapping_start", "map_output_path"]

MAPPING_KEYS = ("mapping", "max_landmarks", "mapping_min_separation")
"""The FilterParams fields of live mapping, node parameters with the library's rules."""


def landmark_map(values: dict, group: type) -> LandmarkMap:
    """The map of ``landmark_map_file`` or ``landmarks.ids``/``landmarks.positions``; empty (in ``map_frame``)
    when neither is given and ``mapping`` is true; an empty map without ``mapping`` is refused."""
    path, ids, positions = values["landmark_map_file"], values["landmarks.ids"], values["landmarks.positions"]
    mapping = bool(values.get("mapping"))
    if path and (ids or positions):
        raise ParameterValueError("landmark_map_file", "give either a map file or landmarks.ids/positions, not both")
    if path:
        try:
            p = resolve_file(path)  # package://, absolute, or relative to the cwd, then to share/localisation
        except PackagePathError as err:
            raise ParameterValueError("landmark_map_file", str(err)) from None
        try:
            m = LandmarkMap.from_yaml(p)
        except (OSError, ValueError) as err:
            raise ParameterValueError("landmark_map_file", " ".join(str(err).split())) from None
        where = "landmark_map_file"
        if not len(m) and not mapping:
            raise ParameterValueError(where, f"{path} is an empty map: set mapping: true to build one, or give a "
                                             "map with landmarks")
    else:
        if not ids:
            if mapping:  # live mapping from nothing: every landmark is new (as `localisation replay` without --map)
                return LandmarkMap([], frame_id=values["map_frame"], dim=group.dim)
            raise ParameterValueError(
                "landmark_map_file", "no landmark map: set it, or landmarks.ids and landmarks.positions (or "
                                     "mapping: true to build one from nothing)")
        dim = group.dim
        if len(positions) != dim * len(ids):
            raise ParameterValueError(
                "landmarks.positions",
                f"must hold {dim} numbers per id ({dim * len(ids)} for {len(ids)} ids in mode "
                f"{values['mode']}), got {len(positions)}",
            )
        try:
            m = LandmarkMap(zip(ids, np.reshape(positions, (len(ids), dim))), frame_id=values["map_frame"], dim=dim)
        except ValueError as err:
            raise ParameterValueError("landmarks.ids", str(err).removeprefix("landmark map: ")) from None
        where = "landmarks.positions"
    if m.dim != group.dim:
        raise ParameterValueError(where, f"the map is {m.dim}D but mode {values['mode']} needs {group.dim}D landmarks")
    if m.frame_id != values["map_frame"]:
        raise ParameterValueError(
            where, f"the map is in frame {m.frame_id!r} but map_frame is {values['map_frame']!r}"
        )
    return m


def mapping_start(values: dict, pose_given: bool, given: Any = ()) -> Optional[tuple[bool, Optional[str]]]:
    """With ``mapping``: (False, the note why the default global localisation is not used, or None); None without
    ``mapping`` (:func:`localisation.start.node_start` decides). ``global_localisation: true`` given explicitly
    with nothing else to start from is an error (the map is being built: nothing to localise on)."""
    if not values.get("mapping"):
        return None
    if not (values["global_localisation"] and not pose_given and not values["initial_pose_from_topic"]):
        return False, None
    if "global_localisation" in given:
        raise ParameterValueError("global_localisation", "mapping: true builds the map during the run, there is no "
                                                         "map to register the readings on; give initial_pose or "
                                                         "initial_pose_from_topic, or global_localisation: false")
    return False, ("global localisation (the default start) is not possible with mapping: true (the map is being "
                   "built): starting at the identity, the map frame is the first pose (give initial_pose, or "
                   "global_localisation: false)")


def map_output_path(values: dict) -> Optional[Path]:
    """``map_output_file`` as a path (None when empty): absolute, or relative to the working directory; not a
    ``package://`` URL (an installed package is no place to write) nor an existing directory."""
    value = values["map_output_file"]
    if not value:
        return None
    if value.startswith("package://"):
        raise ParameterValueError("map_output_file", f"must be a file path (absolute or relative to the working "
                                                     f"directory), not a package:// URL: {value!r}")
    path = Path(value).expanduser()
    if path.is_dir():
        raise ParameterValueError("map_output_file", f"{value!r} is a directory: name the map file to write")
    return path
