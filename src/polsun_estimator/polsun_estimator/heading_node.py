"""`ros2 run polsun_estimator heading`: sun compass, sun_estimate in, heading (sensor_msgs/Imu) out.

A thin shell over polsun_core.moving_head.Compass: the estimate's sun (head frame), the
ephemeris sun at the estimate's stamp (the time of observation, so replay and use_sim_time stay
right) and the head's tilt at that stamp give the yaw. The Imu carries the full attitude with
roll and pitch from the tilt source; a navigation stack fuses only its yaw (robot_localization:
imu0_config yaw only).

Position: the `latitude_deg`, `longitude_deg`, `altitude_m` parameters until a NavSatFix with
status >= STATUS_FIX arrives on `fix`; from then on the latest such fix.
Tilt: the `roll_deg`, `pitch_deg`, `tilt_stddev_deg` parameters, or with `use_imu_tilt` the
`imu`'s attitude at the estimate's stamp (polsun_core.attitude: interpolated between the
samples around it, its error in the covariance; an estimate waits up to `attitude_wait_s` for
the sample after its stamp). The choice is explicit, not automatic: a navigation stack must not
get a heading levelled by a silently assumed level head when the IMU it was configured with
stops.
"""
from __future__ import annotations

import math
import time
from collections import Counter
from typing import NamedTuple

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Imu, NavSatFix
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

from polsun_common import diagnostics, inputs
from polsun_common.inputs import InputGuard
from polsun_common.listening import listened
from polsun_common.markers import MARKER_PARAMETERS, MarkerThrottle, heading_markers
from polsun_common.messages import heading_message
from polsun_common.parameters import declare, listed_options
from polsun_common.runner import destroyed_on_failure, main_of
from polsun_core.attitude import AttitudeBuffer, AttitudeStatus
from polsun_core.geometry import matrix_from_quaternion
from polsun_core.head import status_label
from polsun_core.heading import HeadingStatus
from polsun_core.moving_head import CycleHeading, Waiting
from polsun_estimator.heading_parameters import COMPASS_TABLES, NODE_NAME, compass
from polsun_msgs.msg import SunEstimate


class Pending(NamedTuple):
    """An OK sun estimate, checked, waiting for the tilt at its stamp."""

    header: Header
    stamp: int
    direction: np.ndarray
    covariance: np.ndarray


class HeadingNode(Node):
    @destroyed_on_failure
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **listed_options(kwargs))
        self._values = {key: value for table in (*COMPASS_TABLES, MARKER_PARAMETERS)
                        for key, value in declare(self, table).items()}
        v = self._values
        self._compass = compass(v)
        self._position_source = "parameters"
        self._frame_id = ""
        self._imu_frame_id = v["imu_frame_id"] or v["frame_id"]
        self._waiting: Waiting[Pending] = Waiting(v["attitude_wait_s"])

        self._heading_pub = self.create_publisher(Imu, "heading", 10)
        self._markers_pub, self._markers_listeners = listened(self.create_publisher, MarkerArray,
                                                              "heading_markers", 10)
        self._markers_throttle = MarkerThrottle(v["markers_period_s"])
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # Every input checked where it enters, every callback guarded (polsun_common.inputs).
        self._inputs = InputGuard(self)
        self._inputs.subscribe(SunEstimate, "sun_estimate", self._on_sun_estimate,
                               qos_profile_sensor_data)
        self._inputs.subscribe(NavSatFix, "fix", self._on_fix, qos_profile_sensor_data)
        if v["use_imu_tilt"]:
            self._inputs.subscribe(Imu, "imu", self._on_imu, qos_profile_sensor_data)
            # Releases estimates whose imu sample after the stamp never came (attitude_wait_s).
            self._inputs.timer(0.05, self._release, "attitude_wait")

        self._received = 0
        self._published = 0
        self._received_at_last_report = 0
        self._published_at_last_report = 0
        self._rejected: Counter[str] = Counter()
        """Sun estimates that gave no heading, by reason."""
        self._last_reason = ""
        self._last: tuple[float, float, float] | None = None
        self._inputs.timer(v["diagnostics_period_s"], self._publish_diagnostics, "diagnostics")
        site = self._compass.site
        self.get_logger().info(
            f"sun compass at {site[0]:.5f}°, {site[1]:.5f}° (until a fix), tilt from "
            f"{'imu (' + self._imu_frame_id + ')' if v['use_imu_tilt'] else 'parameters'}")

    # -- inputs -------------------------------------------------------------------------------
    def _on_fix(self, msg: NavSatFix) -> None:
        """A fix that passes its check is the site from then on; a rejected one keeps the last."""
        latitude, longitude, altitude = inputs.fix(msg)
        # NavSatFix leaves the altitude NaN for a 2-D fix; the sun barely depends on it.
        if math.isnan(altitude):
            altitude = self._compass.site[2]
        if self._position_source != "fix":
            self.get_logger().info(f"position from fix: {latitude:.5f}°, {longitude:.5f}°")
        self._compass.move_to(latitude, longitude, altitude)
        self._position_source = "fix"

    def _on_imu(self, msg: Imu) -> None:
        if msg.header.frame_id != self._imu_frame_id:
            raise inputs.Rejected("frame_id", f"frame_id '{msg.header.frame_id}', not the imu's "
                                  f"'{self._imu_frame_id}' (imu_frame_id, attitude_mounting)")
        stamp = inputs.stamp(msg.header.stamp, self.get_clock().now().nanoseconds)
        cov = inputs.covariance(msg.orientation_covariance, "orientation_covariance")
        if cov is None:
            raise inputs.Rejected("no_orientation", "the imu reports no orientation "
                                  "(orientation_covariance[0] = -1)")
        orientation = inputs.quaternion(msg.orientation, "orientation")
        rate, rate_cov = None, inputs.covariance(msg.angular_velocity_covariance,
                                                 "angular_velocity_covariance")
        if rate_cov is not None:
            w = msg.angular_velocity
            rate = (float(w.x), float(w.y), float(w.z))
            if not inputs.finite(rate):
                raise inputs.Rejected("angular_velocity_not_finite", "the angular velocity is not finite")
        buffer = self._compass.attitudes
        assert isinstance(buffer, AttitudeBuffer)
        buffer.add(stamp, orientation, cov.ravel().tolist(), rate,
                   None if rate_cov is None else rate_cov.ravel().tolist())
        self._release()

    def _reject(self, reason: str) -> None:
        self._rejected[reason] += 1
        self._last_reason = reason

    def _on_sun_estimate(self, msg: SunEstimate) -> None:
        self._received += 1
        self._frame_id = msg.header.frame_id
        if msg.status != SunEstimate.STATUS_OK:
            self._reject(f"estimate_{status_label(msg.status)}")
            return
        # The time of observation is the stamp: without one the ephemeris would be 1970's.
        stamp = inputs.stamp(msg.header.stamp, self.get_clock().now().nanoseconds)
        direction, covariance = inputs.sun_estimate(msg)
        header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id)
        self._waiting.add(Pending(header, stamp, direction, covariance), time.monotonic())
        self._release()

    def _release(self) -> None:
        """The estimates whose tilt is in (or never will be), in order."""
        for pending, found in self._waiting.release(time.monotonic(), self._tilted):
            with self._inputs.handling("sun_estimate", pending):
                self._publish(pending, found)

    def _tilted(self, pending: Pending, waited: bool) -> CycleHeading | AttitudeStatus:
        return self._compass.heading(pending.direction, pending.covariance, pending.stamp, waited)

    def _publish(self, pending: Pending, found: CycleHeading | AttitudeStatus) -> None:
        if isinstance(found, AttitudeStatus):
            self._reject(f"no_imu_tilt.{found.label}")
            return
        heading, tilt = found
        if heading.status != HeadingStatus.OK:
            self._reject(HeadingStatus(int(heading.status)).label)
            return
        msg = heading_message(pending.header, heading, tilt)
        if msg is None:
            self._inputs.drop("heading", "not_finite")
            return
        self._heading_pub.publish(msg)
        self._published += 1
        yaw = float(heading.yaw)
        self._last = (yaw, math.sqrt(float(heading.yaw_variance)), float(heading.sun_elevation))
        if self._markers_listeners and self._markers_throttle.due(pending.stamp):
            o = msg.orientation
            self._markers_pub.publish(heading_markers(matrix_from_quaternion((o.x, o.y, o.z, o.w)),
                                                      yaw, self._last[1], pending.header))

    # -- diagnostics --------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        now = self.get_clock().now()
        received = self._received - self._received_at_last_report
        published = self._published - self._published_at_last_report
        self._received_at_last_report, self._published_at_last_report = \
            self._received, self._published
        if received == 0:
            level, message = diagnostics.STALE, "no sun estimates"
        elif published == 0:
            level, message = diagnostics.WARN, f"no heading: {self._last_reason}"
        else:
            level, message = diagnostics.OK, "ok"
        site = self._compass.site
        values: dict[str, object] = {
            "received": self._received, "published": self._published,
            "position_source": self._position_source,
            "latitude_deg": f"{site[0]:.6f}", "longitude_deg": f"{site[1]:.6f}",
            "tilt_source": "imu" if self._values["use_imu_tilt"] else "parameters",
            "waiting_for_tilt": len(self._waiting)}
        buffer = self._compass.attitudes
        if isinstance(buffer, AttitudeBuffer):
            values.update({f"imu_samples.{k}": n for k, n in sorted(buffer.counts.items())})
            values["imu_restarts"] = buffer.restarts
        if self._last is not None:
            values.update({"last_yaw_deg": f"{math.degrees(self._last[0]):.3f}",
                           "last_yaw_stddev_deg": f"{math.degrees(self._last[1]):.4f}",
                           "last_sun_elevation_deg": f"{math.degrees(self._last[2]):.2f}"})
        values.update({f"rejected.{key}": n for key, n in sorted(self._rejected.items())})
        values.update(self._inputs.values())
        self._diagnostics_pub.publish(diagnostics.array(
            Header(stamp=now.to_msg()),
            [diagnostics.status(f"{self.get_name()}: sun compass", self._frame_id, level,
                                message, values)]))


main = main_of(NODE_NAME, HeadingNode)
