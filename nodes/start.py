"""How the node starts (``global_localisation``, ``initial_pose``, ``initial_pose_from_topic``): read with the
parameters, before anything of ROS is imported (a Ctrl-C during start-up must find no half-imported rclpy)."""

from __future__ import annotations

from typing import Any, Optional

from lie_estimation.filter.global_init import check_map_for_auto

__all__ = ["node_start"]


def node_start(values: dict, pose_given: bool, landmark_map: Any, dim: int,
               given: Any = ()) -> tuple[bool, Optional[str]]:
    """Whether the node starts with global localisation, and the warning when its default cannot (else None).

    It does when ``global_localisation`` is true (the default) and neither ``initial_pose`` (``pose_given``) nor
    ``initial_pose_from_topic`` is set. A map too small for a fix is then a ValueError if ``global_localisation``
    is in ``given`` (the user asked for it), otherwise the identity start with a warning (the old default)."""
    if not (values["global_localisation"] and not pose_given and not values["initial_pose_from_topic"]):
        return False, None
    try:
        check_map_for_auto(landmark_map, dim)
    except ValueError as err:
        if "global_localisation" in given:
            raise
        return False, (f"global localisation (the default start) is not possible: {err}; starting at the identity "
                       "(give initial_pose, or global_localisation: false)")
    return True, None
