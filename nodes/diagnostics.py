"""The node's state on ``/diagnostics``: counters, rates over the last period, and every problem (worst first)
in one diagnostic_msgs/DiagnosticStatus (the keys are documented in ``docs/node.md``)."""

from __future__ import annotations

import collections
import math
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from lie_estimation.filter.adaptation import noise_diagnostics
from lie_estimation.io.messages import header_message

__all__ = ["Diagnostics"]


class Diagnostics:
    """A part of :class:`localisation.behaviour.Localisation`: builds and publishes its DiagnosticStatus."""

    def diagnostics(self) -> DiagnosticStatus:
        """The node's state as one diagnostic_msgs/DiagnosticStatus (also sent on /diagnostics)."""
        now = self.node.get_clock().now().nanoseconds
        start, self._window_start = self._window_start, now
        span = (now - start) * 1e-9 if start is not None and now > start else None
        window, self._window = self._window, collections.Counter()

        def rate(key: str) -> float:
            return window[key] / span if span else 0.0

        c = self.counters
        values: list[tuple[str, Any]] = [
            ("enabled", self.enabled),
            ("active", self.active),
            ("waiting_for_initial_pose", self._waiting),
            ("odometry_rate_hz", rate("odometry")),
            ("landmarks_rate_hz", rate("landmarks")),
            ("publish_rate_hz", rate("published")),
            ("odometry_received", self.received["odometry"]),
            ("landmark_messages_received", self.received["landmarks"]),
            ("poses_published", self.published),
            ("landmarks_accepted", c.get("accepted", 0)),
            ("landmarks_gated", c.get("gated", 0)),
            ("landmarks_unknown_id", c.get("unknown_id", 0)),
            ("landmarks_invalid", c.get("invalid", 0)),
            ("late_reapplied", c.get("timeline_rewinds", 0)),
            ("dropped_too_late", c.get("timeline_too_late", 0)),
            ("odometry_coalesced", self.ignored["odometry_coalesced"]),
            ("odometry_lost", self.ignored["odometry_lost"]),
            ("landmark_messages_lost", self.ignored["landmarks_lost"]),
            ("extrapolated", c.get("timeline_extrapolated", 0)),
            ("invalid_odometry", c.get("timeline_invalid_odometry", 0)),
            ("invalid_predictions", c.get("invalid_predictions", 0)),
            ("time_jump_resets", c.get("timeline_resets", 0)),
            ("service_resets", self.received["reset"]),
            ("ignored_disabled", self.ignored["disabled"]),
            ("ignored_inactive", self.ignored["inactive"]),
            ("stale_not_published", self.ignored["stale_estimate"]),
            ("held_for_initial_pose", len(self._held)),
            ("waiting_for_odometry", len(self._early)),
            ("dropped_at_reset", self.ignored["dropped_at_reset"]),
            ("rejected_total", sum(v for k, v in self.rejections.items() if not k.endswith("_total"))),
        ]
        values += [(f"rejected.{k}", v) for k, v in sorted(self.rejections.items())]
        values += self._imu_diagnostics(rate("imu"))  # imu_model's counters and state (localisation.imu)
        problems: list[tuple[int, str]] = []  # (level, text), all of them in the message, worst first
        auto_values, auto_problems = self._auto_diagnostics()  # global_localisation (localisation.global_start)
        values += auto_values
        problems += auto_problems
        mapping_values, mapping_problems = self._mapping_diagnostics()  # live mapping (localisation.mapping)
        values += mapping_values
        problems += mapping_problems
        cfg = self.config
        if self.timeline is not None:
            X, P = self._imu_pose_part(self.timeline.eskf.X, self.timeline.eskf.P)  # an IMU state: the pose part
            finite = bool(np.isfinite(P).all() and np.isfinite(X.params).all())
            sigma = math.sqrt(max(0.0, float(np.trace(P[:X.dim, :X.dim])))) if finite else float("nan")
            values += [
                ("covariance_trace", float(np.trace(P))),
                ("position_sigma_m", sigma),
                ("filter_time_s", (self.timeline.time_ns or 0) * 1e-9),
                ("pending", self.timeline.pending),
                ("history", self.timeline.history),
            ]
            # noise scales in use and innovation whiteness (lie_estimation/filter/adaptation.py, issue 19)
            noise_values, noise_warnings = noise_diagnostics(self.timeline.eskf)
            values += noise_values
            problems += [(DiagnosticStatus.WARN, text) for text in noise_warnings]
            if not finite:
                problems.append((DiagnosticStatus.ERROR, "the filter state or covariance is not finite"))
            elif cfg.max_position_sigma > 0 and sigma > cfg.max_position_sigma:
                problems.append((DiagnosticStatus.WARN, f"position sigma {sigma:.3g} m > max_position_sigma "
                                                        f"{cfg.max_position_sigma:g} m"))
        n = self._nis[1]
        values += [
            ("mean_nis", self._nis[0] / n if n else float("nan")),
            ("mean_nis_per_dof", self._nis[0] / self._nis[2] if n else float("nan")),
            ("nis_samples", n),
            ("tf_broadcast", self.tf_broadcaster is not None),
        ]
        period = f"{span:.3g} s" if span else "period"
        # Rejections in this window, by input and reason, with their rates: an input that arrives and is all
        # rejected is an ERROR (nothing is estimated from it), some rejected a WARN.
        rejected: dict[str, collections.Counter] = {}
        for key, count in window.items():
            if isinstance(key, tuple) and key[0] == "rejected":
                rejected.setdefault(key[1], collections.Counter())[key[2]] += count
        for what in sorted(rejected):
            reasons = rejected[what]
            total = sum(reasons.values())
            arrived = window[what]
            values += [(f"rejected_rate_hz.{what}.{r}", c / span if span else float("nan"))
                       for r, c in sorted(reasons.items())]
            detail = ", ".join(f"{r} {c / span:.3g}/s" if span else f"{r} {c}" for r, c in reasons.most_common())
            hint = " (no twist covariance: set twist_covariance)" if "no_covariance" in reasons else ""
            everything = total >= arrived and what in ("odometry", "landmarks", "imu")
            problems.append((DiagnosticStatus.ERROR if everything else DiagnosticStatus.WARN,
                             f"{'all ' if everything else ''}{total} of {arrived} {what} messages rejected "
                             f"in the last {period}: {detail}{hint}"))
        # Filter-side refusals in this window: readings all gated, unknown ids, data too late, bad odometry.
        delta = {k: v - self._counters_at_window.get(k, 0) for k, v in c.items()}
        self._counters_at_window = dict(c)
        for key, text in (("unknown_id", "landmark ids not in the map"), ("timeline_too_late", "dropped too late"),
                          ("timeline_invalid_odometry", "invalid odometry"), ("invalid", "invalid landmark readings")):
            if delta.get(key, 0) > 0:
                problems.append((DiagnosticStatus.WARN, f"{delta[key]} {text} in the last {period}"))
        if delta.get("gated", 0) > 0 and delta.get("accepted", 0) <= 0:
            problems.append((DiagnosticStatus.WARN,
                             f"every landmark update gated ({delta['gated']}) in the last {period}"))
        if not self.active:
            problems.append((DiagnosticStatus.WARN, "inactive"))
        elif not self.enabled:
            problems.append((DiagnosticStatus.WARN, "disabled"))
        elif self._waiting:
            problems.append((DiagnosticStatus.WARN, "waiting for the initial pose"))
        else:
            if span and window["odometry"] == 0 and self._imu_model != "imu":  # imu: the IMU predicts
                problems.append((DiagnosticStatus.WARN, "no odometry received"))
            if span and self._imu_model is not None and window["imu"] == 0:
                problems.append((DiagnosticStatus.WARN, f"no IMU received (imu_model {self._imu_model})"))
            if window["odometry_coalesced"]:
                problems.append((DiagnosticStatus.WARN, f"behind the inputs: {window['odometry_coalesced']} "
                                                        f"odometry messages merged into others in the last {period}"))
            # The last publication is known to the diagnostics period; sim time may jump back (a looping bag).
            if window["published"]:
                self._last_pose_at = now
            since = self._last_pose_at if self._last_pose_at is not None else self._activated_at
            if since is not None and now < since:
                self._last_pose_at = since = now
            silent = (now - since) * 1e-9 if since is not None and now > 0 else 0.0
            if cfg is not None and cfg.pose_timeout > 0 and silent > cfg.pose_timeout:
                problems.append((DiagnosticStatus.WARN, f"no pose published for {silent:.3g} s (pose_timeout "
                                                        f"{cfg.pose_timeout:g} s)"))
        if self.tf_problem is not None:
            problems.append((DiagnosticStatus.WARN, f"no TF map->odom: {self.tf_problem}"))
        problems.sort(key=lambda p: -_rank(p[0]))
        level = problems[0][0] if problems else DiagnosticStatus.OK
        summary = "; ".join(text for _, text in problems) if problems else "localising"
        status = DiagnosticStatus(level=level, name=f"{self.node.get_name()}: filter", message=summary,
                                  hardware_id=self.node.get_fully_qualified_name())
        status.values = [KeyValue(key=k, value=_format(v)) for k, v in values]
        return status

    def _on_diagnostics(self) -> None:
        try:
            msg = DiagnosticArray()
            msg.header = header_message(self.node.get_clock().now().nanoseconds, "", types=self._types)
            msg.status = [self.diagnostics()]
            self._pub_diag.publish(msg)
        except Exception as err:  # pragma: no cover - defensive
            self._warn("diagnostics", f"error in the diagnostics timer: {type(err).__name__}: {err}")


def _rank(level: Any) -> int:
    """A DiagnosticStatus level (a one-byte ``bytes`` in rclpy) as a number, OK < WARN < ERROR."""
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


def _format(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)
