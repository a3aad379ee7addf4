"""`ros2 run polsun_estimator heading`: sun compass, sun_estimate in, heading (sensor_msgs/Imu) out.

A thin shell over polsun_core.heading: the estimate's sun (head frame), the ephemeris sun at
the estimate's stamp (the time of observation, so replay and use_sim_time stay right) and the
head's tilt give the yaw. The Imu carries the full attitude with roll and pitch from the tilt
source; a navigation stack fuses only its yaw (robot_localization: imu0_config yaw only).

Position: the `latitude_deg`, `longitude_deg`, `altitude_m` parameters until a NavSatFix with
status >= STATUS_FIX arrives on `fix`; from then on the latest such fix.
Tilt: the `roll_deg`, `pitch_deg`, `tilt_stddev_deg` parameters, or with `use_imu_tilt` the
roll and pitch of the `imu` orientation nearest in stamp (within `imu_max_age_s`). The choice
is explicit, not automatic: a navigation stack must not get a heading levelled by a silently
assumed level head when the IMU it was configured with stops.
"""
from __future__ import annotations

import math
from collections import Counter

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Quaternion
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Imu, NavSatFix
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

from polsun_common import diagnostics, inputs
from polsun_common.inputs import InputGuard
from polsun_common.listening import listened
from polsun_common.markers import MARKER_PARAMETERS, MarkerThrottle, heading_markers
from polsun_common.parameters import SITE_PARAMETERS, ConfigError, ParameterSpec, declare, listed_options
from polsun_common.runner import destroyed_on_failure, main_of
from polsun_common.stamps import NS_PER_S, StampBuffer
from polsun_core.ephemeris import sun_direction_enu
from polsun_core.geometry import matrix_from_quaternion, quaternion_from_matrix, rotation_from_ypr
from polsun_core.head import status_label
from polsun_core.heading import HeadingConfig, HeadingStatus, Tilt, solve_heading
from polsun_msgs.msg import SunEstimate

NODE_NAME = "polsun_heading"
IMU_BUFFER = 256
# REP-145: a first covariance element of -1 marks a field the message does not report.
NOT_REPORTED = [-1.0] + [0.0] * 8

HEADING_PARAMETERS = (
    ParameterSpec("roll_deg", Parameter.Type.DOUBLE,
                  "deg, roll of the head (R = Rz Ry Rx) when use_imu_tilt is false.",
                  default=0.0, read_only=True, floating_range=(-90.0, 90.0)),
    ParameterSpec("pitch_deg", Parameter.Type.DOUBLE,
                  "deg, pitch of the head when use_imu_tilt is false.",
                  default=0.0, read_only=True, floating_range=(-90.0, 90.0)),
    ParameterSpec("tilt_stddev_deg", Parameter.Type.DOUBLE,
                  "deg, 1σ of roll_deg and pitch_deg, and of an imu tilt reporting no "
                  "covariance (all zeros).", default=1.0, read_only=True,
                  floating_range=(0.0, 45.0)),
    ParameterSpec("use_imu_tilt", Parameter.Type.BOOL,
                  "Tilt from the `imu` topic's orientation (its yaw is ignored); no heading "
                  "without a recent one.", default=False, read_only=True),
    ParameterSpec("imu_max_age_s", Parameter.Type.DOUBLE,
                  "s, largest stamp difference between a sun estimate and the imu tilt used.",
                  default=0.5, read_only=True, floating_range=(0.001, 60.0)),
    ParameterSpec("max_sun_elevation_deg", Parameter.Type.DOUBLE,
                  "deg: with the sun higher its azimuth, hence the yaw, is ill-defined.",
                  default=80.0, read_only=True, floating_range=(1.0, 89.9)),
    ParameterSpec("min_sun_elevation_deg", Parameter.Type.DOUBLE,
                  "deg: with the sun lower (near or below the horizon) no heading.",
                  default=5.0, read_only=True, floating_range=(-90.0, 89.0)),
    ParameterSpec("consistency_significance", Parameter.Type.DOUBLE,
                  "False-alarm probability of the test of measured vs ephemeris sun "
                  "elevation (0 = off).", default=1e-3, read_only=True,
                  floating_range=(0.0, 0.5)),
    ParameterSpec("ephemeris_stddev_deg", Parameter.Type.DOUBLE,
                  "deg, 1σ of the ephemeris sun; add 0.0042 per second of clock error.",
                  default=0.004, read_only=True, floating_range=(1e-6, 10.0)),
    ParameterSpec("diagnostics_period_s", Parameter.Type.DOUBLE,
                  "s, period of the /diagnostics status.", default=1.0, read_only=True,
                  floating_range=(0.05, 60.0)),
)


def heading_config(values: dict) -> HeadingConfig:
    """The core's config from parameter values; raises ConfigError or ValueError naming it."""
    # The one cross-parameter rule, checked here to name it in the degrees the user gave.
    if not values["min_sun_elevation_deg"] < values["max_sun_elevation_deg"]:
        raise ConfigError(f"parameter 'min_sun_elevation_deg': must be below "
                          f"max_sun_elevation_deg ({values['max_sun_elevation_deg']}), "
                          f"got {values['min_sun_elevation_deg']}")
    return HeadingConfig(
        max_sun_elevation=math.radians(values["max_sun_elevation_deg"]),
        min_sun_elevation=math.radians(values["min_sun_elevation_deg"]),
        consistency_significance=values["consistency_significance"],
        ephemeris_stddev=math.radians(values["ephemeris_stddev_deg"]),
    )


class HeadingNode(Node):
    @destroyed_on_failure
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **listed_options(kwargs))
        self._values = {**declare(self, SITE_PARAMETERS), **declare(self, HEADING_PARAMETERS),
                        **declare(self, MARKER_PARAMETERS)}
        self._config = heading_config(self._values)
        v = self._values
        self._position = (v["latitude_deg"], v["longitude_deg"], v["altitude_m"])
        self._position_source = "parameters"
        self._frame_id = ""
        tilt_variance = math.radians(v["tilt_stddev_deg"]) ** 2
        self._default_tilt_covariance = np.diag([tilt_variance, tilt_variance])
        self._parameter_tilt = Tilt(np.asarray(math.radians(v["roll_deg"])),
                                    np.asarray(math.radians(v["pitch_deg"])),
                                    self._default_tilt_covariance)

        self._heading_pub = self.create_publisher(Imu, "heading", 10)
        self._markers_pub, self._markers_listeners = listened(self.create_publisher, MarkerArray,
                                                              "heading_markers", 10)
        self._markers_throttle = MarkerThrottle(self._values["markers_period_s"])
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # Every input checked where it enters, every callback guarded (polsun_common.inputs).
        self._inputs = InputGuard(self)
        self._inputs.subscribe(SunEstimate, "sun_estimate", self._on_sun_estimate,
                               qos_profile_sensor_data)
        self._inputs.subscribe(NavSatFix, "fix", self._on_fix, qos_profile_sensor_data)
        # Imu tilts by stamp (ns), for matching to the sun estimate of the same instant.
        self._imu_tilts: StampBuffer[Tilt] = StampBuffer(IMU_BUFFER)
        if v["use_imu_tilt"]:
            self._inputs.subscribe(Imu, "imu", self._on_imu, qos_profile_sensor_data)

        self._received = 0
        self._published = 0
        self._received_at_last_report = 0
        self._published_at_last_report = 0
        self._rejected: Counter[str] = Counter()
        """Sun estimates that gave no heading, by reason."""
        self._last_reason = ""
        self._last: tuple[float, float, float] | None = None
        self._inputs.timer(v["diagnostics_period_s"], self._publish_diagnostics, "diagnostics")
        self.get_logger().info(
            f"sun compass at {self._position[0]:.5f}°, {self._position[1]:.5f}° (until a fix), "
            f"tilt from {'imu' if v['use_imu_tilt'] else 'parameters'}")

    # -- inputs -------------------------------------------------------------------------------
    def _on_fix(self, msg: NavSatFix) -> None:
        """A fix that passes its check is the site from then on; a rejected one keeps the last."""
        latitude, longitude, altitude = inputs.fix(msg)
        # NavSatFix leaves the altitude NaN for a 2-D fix; the sun barely depends on it.
        if math.isnan(altitude):
            altitude = self._position[2]
        if self._position_source != "fix":
            self.get_logger().info(f"position from fix: {latitude:.5f}°, {longitude:.5f}°")
        self._position = (latitude, longitude, altitude)
        self._position_source = "fix"

    def _on_imu(self, msg: Imu) -> None:
        stamp = inputs.stamp(msg.header.stamp, self.get_clock().now().nanoseconds)
        cov = inputs.covariance(msg.orientation_covariance, "orientation_covariance")
        if cov is None:
            raise inputs.Rejected("no_orientation", "the imu reports no orientation "
                                  "(orientation_covariance[0] = -1)")
        rotation = matrix_from_quaternion(inputs.quaternion(msg.orientation, "orientation"))
        # All zeros = covariance unknown (sensor_msgs/Imu): fall back to tilt_stddev_deg.
        tilt_cov = cov[:2, :2] if np.any(cov) else self._default_tilt_covariance
        self._imu_tilts.add(stamp, Tilt.from_rotation(rotation, tilt_cov))

    def _tilt_at(self, stamp: int) -> Tilt | None:
        """The tilt in force at the stamp; None when the imu has none close enough."""
        if not self._values["use_imu_tilt"]:
            return self._parameter_tilt
        return self._imu_tilts.nearest(stamp, round(self._values["imu_max_age_s"] * NS_PER_S))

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
        tilt = self._tilt_at(stamp)
        if tilt is None:
            self._reject("no_imu_tilt")
            return
        sun_enu = sun_direction_enu(stamp / NS_PER_S, *self._position)
        heading = solve_heading(direction, covariance, sun_enu, tilt, self._config)
        if heading.status != HeadingStatus.OK:
            self._reject(HeadingStatus(int(heading.status)).label)
            return
        yaw, roll, pitch = float(heading.yaw), float(tilt.roll), float(tilt.pitch)
        rotation = rotation_from_ypr(yaw, pitch, roll)
        q = [float(c) for c in quaternion_from_matrix(rotation)]
        covariance_out = [float(c) for c in heading.covariance.ravel()]
        yaw_variance = float(heading.yaw_variance)
        if not (inputs.finite(q) and inputs.finite(covariance_out) and yaw_variance >= 0.0):
            self._inputs.drop("heading", "not_finite")
            return
        header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id)
        self._heading_pub.publish(Imu(
            header=header, orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
            orientation_covariance=covariance_out,
            angular_velocity_covariance=NOT_REPORTED,
            linear_acceleration_covariance=NOT_REPORTED))
        self._published += 1
        self._last = (yaw, math.sqrt(yaw_variance), float(heading.sun_elevation))
        if self._markers_listeners and self._markers_throttle.due(stamp):
            self._markers_pub.publish(heading_markers(rotation, yaw, self._last[1], header))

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
        values: dict[str, object] = {
            "received": self._received, "published": self._published,
            "position_source": self._position_source,
            "latitude_deg": f"{self._position[0]:.6f}", "longitude_deg": f"{self._position[1]:.6f}",
            "tilt_source": "imu" if self._values["use_imu_tilt"] else "parameters"}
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
