"""What a replay's inputs are: the dimension of a bag's landmark clouds, and the group that the parameters, the map
and the clouds agree on (or the mismatch, named, as :class:`~lie_estimation.pipelines.params.InputMismatchError`).

The replay and the smoother check their inputs with these before any filtering starts.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from ..io import bagio
from ..io.clouds import cloud_dimension
from ..io.messages import MessageError
from ..lie import GROUPS
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..sensors.landmarks import LandmarkMap
from .params import InputMismatchError, ReplayParams

__all__ = ["cloud_dimension", "bag_landmark_dimension", "choose_group"]


def bag_landmark_dimension(path: str | Path, params: ReplayParams) -> Optional[tuple[int, str]]:
    """The dimension of the bag's landmark clouds (:func:`cloud_dimension` of the first of its first 100 clouds that
    tells; None: no landmark topic, or none of them tells), with what tells it (for messages)."""
    with bagio.open_bag(path, quiet=True) as bag:
        if params.landmarks_topic not in bag.topics:
            return None
        for k, raw in enumerate(bag.raw([params.landmarks_topic])):
            if k >= 100:  # undecided (or malformed, which the replay's counts report) after this many
                break
            try:
                found = cloud_dimension(bag.deserialize(raw.data, raw.msgtype))
            except (MessageError, ValueError, AttributeError):
                continue
            if found is not None:
                return found
    return None


def choose_group(params: ReplayParams, landmark_map: Optional[LandmarkMap], map_name: Any,
                 cloud: Optional[tuple[int, str]], topic: str) -> type:
    """The filter's group from ``mode``, the map and the bag's landmark clouds, which must agree.

    ``cloud`` is :func:`bag_landmark_dimension`'s answer. A 2-D map with 3-D clouds (an SE3 bag) or a 3-D map with
    2-D clouds is an error naming both; the one exception is an explicit ``mode: se2`` with a 2-D map, which reads
    the x, y of 3-D Cartesian clouds (``messages.landmarks_from_cloud``). Without a map or clouds: ``mode``,
    else SE3 (planar motion stays planar in SE3).
    """
    mode_dim = GROUPS[params.mode].dim if params.mode else None
    if landmark_map is not None:
        if mode_dim is not None and landmark_map.dim != mode_dim:
            raise InputMismatchError(f"the map {map_name} is {landmark_map.dim}D but mode {params.mode} needs "
                             f"{mode_dim}D landmarks")
        cartesian = cloud is not None and "polar" not in cloud[1] and "stereo" not in cloud[1]
        if cloud is not None and cloud[0] != landmark_map.dim and not (mode_dim == 2 and cloud[0] == 3 and cartesian):
            raise InputMismatchError(
                f"the map {map_name} is {landmark_map.dim}D ({'SE2' if landmark_map.dim == 2 else 'SE3'}) but the "
                f"bag's {topic} clouds are {cloud[0]}D ({cloud[1]}): use the map the bag was recorded with")
        return SE2 if landmark_map.dim == 2 else SE3
    if mode_dim is not None:
        if cloud is not None and cloud[0] < mode_dim:
            raise InputMismatchError(f"mode {params.mode} needs 3D landmark clouds but the bag's {topic} clouds are "
                             f"{cloud[0]}D ({cloud[1]})")
        return GROUPS[params.mode]
    if cloud is not None:
        return SE2 if cloud[0] == 2 else SE3
    return SE3
