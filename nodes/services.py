"""The node's controls: setting the pose (``~/set_pose``, ``initialpose_topic``, ``initial_pose_from_topic``) and
the services ``~/reset`` and ``~/enable``."""

from __future__ import annotations

import collections
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped

from lie_estimation.filter.eskf import ESKF
from lie_estimation.io.messages import MessageError, pose_from_message

from .inputs import deserialize

__all__ = ["Control"]


class Control:
    """A part of :class:`localisation.behaviour.Localisation`: poses set from outside, reset and enable."""

    def _on_set_pose(self, data: bytes) -> None:
        cfg = self.config
        r = pose_from_message(deserialize(data, PoseWithCovarianceStamped), cfg.group)
        if r.frame_id and r.frame_id != cfg.map_frame:
            raise MessageError("wrong_frame", f"pose in frame {r.frame_id!r}, expected {cfg.map_frame!r}")
        P = cfg.P0 if r.covariance is None else np.asarray(r.covariance)
        try:
            ESKF(r.pose, P)  # the filter's own check: finite, symmetric, positive semi-definite
        except ValueError as err:
            raise MessageError("bad_covariance", str(err)) from None
        self._build_filter(r.pose, P)
        self._waiting = False
        self._held.clear()
        self._drop_initial_pose_subscription()
        self.node.get_logger().info(f"pose set: {self._describe(r.pose)}")
        if self.enabled:
            stamp = r.stamp_ns if r.stamp_ns > 0 else self.node.get_clock().now().nanoseconds
            self._publish(stamp, self.timeline.eskf.X, self.timeline.eskf.P)  # the pose, or the IMU state

    def _on_initial_pose(self, data: bytes) -> None:
        if not self._waiting:
            return
        r = pose_from_message(deserialize(data, PoseStamped), self.config.group)
        if r.frame_id and r.frame_id != self.config.map_frame:
            raise MessageError("wrong_frame", f"pose in frame {r.frame_id!r}, expected {self.config.map_frame!r}")
        self._build_filter(r.pose, self.config.P0)
        self._waiting = False
        self._drop_initial_pose_subscription()
        held, self._held = self._held, collections.deque()
        self.node.get_logger().info(
            f"initial pose from {self.config.initial_pose_from_topic}: {self._describe(r.pose)}; "
            f"processing {len(held)} held message(s)")
        for event in held:
            try:
                self._process(event)
            except Exception as err:  # pragma: no cover - events were validated when received
                self.rejections["exception"] += 1
                self._warn("held", f"error applying a held message: {err}")

    def _drop_initial_pose_subscription(self) -> None:
        # a ground-truth topic keeps coming at the odometry rate: stop taking it once it has served
        sub, self._initial_pose_sub = self._initial_pose_sub, None
        if sub is not None:
            self._entities = [(d, e) for d, e in self._entities if e is not sub]
            self.node.destroy_subscription(sub)

    @staticmethod
    def _describe(X: Any) -> str:
        return "[" + ", ".join(f"{v:.4g}" for v in X.params.tolist()) + "]"

    # --- services ------------------------------------------------------------------------------------------------
    def reset(self, reason: str = "requested") -> None:
        """Back to the configured initial state (or waiting again for ``initial_pose_from_topic``)."""
        cfg = self.config
        self._build_filter(cfg.X0, cfg.P0, start_auto=True)  # global_localisation: initialising again
        self.received["reset"] += 1
        self._last_twist = None
        self._last_twist_stamp = None
        self._odom_poses.clear()
        self._odom_pose_stamps.clear()
        self._held.clear()
        self._waiting = bool(cfg.initial_pose_from_topic)
        if self._waiting and self._initial_pose_sub is None:
            self._initial_pose_sub = self._subscribe_initial_pose()
        self.node.get_logger().warning(f"filter reset: {reason}")

    def _on_reset(self, request: Any, response: Any) -> Any:
        try:
            if self.config is None:
                response.success, response.message = False, "not configured"
                return response
            self.reset("~/reset service")
            response.success = True
            response.message = ("global localisation restarted (initialising)" if self._auto else
                                "filter reset to the initial state") + (
                f"; waiting for {self.config.initial_pose_from_topic}" if self._waiting else "")
        except Exception as err:  # pragma: no cover - defensive
            response.success, response.message = False, f"{type(err).__name__}: {err}"
        return response

    def set_enabled(self, enabled: bool) -> str:
        """Enable or disable processing; re-enabling restarts the clock from the current estimate (the odometry
        missed while disabled is not integrated)."""
        enabled = bool(enabled)
        if enabled == self.enabled:
            return f"already {'enabled' if enabled else 'disabled'}"
        if enabled and self.timeline is not None and not self._waiting:
            eskf = self.timeline.eskf
            searching = self._auto and self.auto_status != "tracking"  # no pose to restart from: search again
            self._build_filter(eskf.X, eskf.P, start_auto=searching)
            self._last_twist_stamp = None
        self.enabled = enabled
        self.node.get_logger().info("enabled" if enabled else "disabled: inputs are ignored until ~/enable")
        return "enabled" if enabled else "disabled"

    def _on_enable(self, request: Any, response: Any) -> Any:
        try:
            response.message = self.set_enabled(request.data)
            response.success = True
        except Exception as err:  # pragma: no cover - defensive
            response.success, response.message = False, f"{type(err).__name__}: {err}"
        return response
