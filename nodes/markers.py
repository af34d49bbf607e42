"""The landmark map as messages: the ``~/landmark_map`` cloud and the ``~/landmark_markers`` for RViz/Foxglove,
latched and republished every ``map_republish_period`` (with live mapping, also rebuilt as the map grows:
:mod:`localisation.mapping`)."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from lie_estimation.io.clouds import landmark_map_cloud
from lie_estimation.io.messages import MessageTypes, header_message, time_message

__all__ = ["landmark_markers", "MapPublishing"]


def landmark_markers(ids: Sequence[int], positions: np.ndarray, stamp_ns: int, frame_id: str, scale: float,
                     types: Optional[MessageTypes] = None) -> MarkerArray:
    """RViz/Foxglove markers: a DELETEALL (so a republished map replaces the old), one sphere list, one label
    per landmark."""
    types = types or MessageTypes.rclpy()
    header = header_message(stamp_ns, frame_id, types=types)
    pos = np.asarray(positions, dtype=np.float64)
    pts = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]) if len(p) > 2 else 0.0) for p in pos]
    clear = Marker(header=header, ns="landmarks", id=0, action=Marker.DELETEALL)
    spheres = Marker(header=header, ns="landmarks", id=0, type=Marker.SPHERE_LIST, action=Marker.ADD, points=pts,
                     color=ColorRGBA(r=1.0, g=0.55, b=0.0, a=1.0))
    spheres.pose.orientation.w = 1.0
    spheres.scale.x = spheres.scale.y = spheres.scale.z = float(scale)
    markers = [clear, spheres]
    for lid, p in zip(np.asarray(ids).tolist(), pts):
        label = Marker(header=header, ns="landmark_ids", id=int(lid) % 2**31, type=Marker.TEXT_VIEW_FACING,
                       action=Marker.ADD, text=str(lid), color=ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0))
        label.pose.position = Point(x=p.x, y=p.y, z=p.z + float(scale))
        label.pose.orientation.w = 1.0
        label.scale.z = float(scale)
        markers.append(label)
    return MarkerArray(markers=markers)


class MapPublishing:
    """A part of :class:`localisation.behaviour.Localisation`: sends the map (built once, restamped after; rebuilt
    when live mapping changes it)."""

    def _publish_map(self) -> None:
        cfg = self.config
        stamp = self.node.get_clock().now().nanoseconds
        if self._map_messages is None:  # the map now: with mapping, the mapped landmarks too (localisation.mapping)
            ids, positions = self._map_points()
            self._map_messages = (
                landmark_map_cloud(ids, positions, stamp, cfg.map_frame, self._types),
                landmark_markers(ids, positions, stamp, cfg.map_frame, cfg.marker_scale, self._types))
        cloud, markers = self._map_messages
        # built once (the markers take milliseconds); a republication only restamps them
        now = time_message(stamp, self._types)
        cloud.header.stamp = now
        for marker in markers.markers:
            marker.header.stamp = now
        self._pub_map.publish(cloud)
        self._pub_markers.publish(markers)

    def _on_map_timer(self) -> None:
        # Transient local serves late TRANSIENT_LOCAL subscribers only; RViz2's displays subscribe VOLATILE by
        # default and would never see a map published once.
        try:
            if self.active:
                self._publish_map()
        except Exception as err:  # pragma: no cover - defensive
            self._warn("map", f"error republishing the map: {type(err).__name__}: {err}")
