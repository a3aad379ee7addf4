"""The attitude source's parameters, shared by the sun compass (its `imu`) and the estimator (its
`head_orientation`), and the core's `AttitudeConfig` from them (polsun_core.attitude)."""
from __future__ import annotations

import math
from typing import Any

from rclpy.parameter import Parameter

from polsun_common.parameters import ConfigError, ParameterSpec
from polsun_core.attitude import AttitudeConfig

ATTITUDE_PARAMETERS = (
    ParameterSpec("attitude_mounting", Parameter.Type.DOUBLE_ARRAY,
                  "The head frame's orientation in the attitude source's frame, quaternion x, y, z, "
                  "w (x_source = R x_head: the transform tf2 gives from the head frame to the "
                  "source's); identity when the source's frame is the head frame.",
                  default=[0.0, 0.0, 0.0, 1.0], read_only=True),
    ParameterSpec("attitude_time_offset_s", Parameter.Type.DOUBLE,
                  "s, the head's clock minus the attitude source's at one instant: the attitude of "
                  "head stamp t is the source's at t minus this (`time_offset` measures it from a "
                  "recording).", default=0.0, read_only=True, floating_range=(-10.0, 10.0)),
    ParameterSpec("attitude_wait_s", Parameter.Type.DOUBLE,
                  "s of wall-clock time a cycle waits for the attitude sample after its stamp "
                  "(the two topics arrive in no fixed order); then the attitude is extrapolated.",
                  default=0.2, read_only=True, floating_range=(0.0, 10.0)),
    ParameterSpec("attitude_max_gap_s", Parameter.Type.DOUBLE,
                  "s: two attitude samples further apart bracket nothing (the source stopped); "
                  "no attitude between them.", default=0.1, read_only=True,
                  floating_range=(0.001, 10.0)),
    ParameterSpec("attitude_max_extrapolation_s", Parameter.Type.DOUBLE,
                  "s: farthest past the newest attitude sample the attitude is extrapolated with "
                  "its rate; beyond it no attitude (stale).", default=0.05, read_only=True,
                  floating_range=(0.0, 1.0)),
    ParameterSpec("attitude_drift_rate_deg_s", Parameter.Type.DOUBLE,
                  "deg/s, 1σ of the rate at which the source's attitude error drifts (an AHRS's "
                  "leftover gyro bias): in extrapolations and in the rotations between the "
                  "window's epochs. 0: the source is exact between its samples, as a turntable's "
                  "encoder and the simulated head are; set it (and the random walk) for an IMU.",
                  default=0.0, read_only=True, floating_range=(0.0, 10.0)),
    ParameterSpec("attitude_random_walk_deg_sqrt_s", Parameter.Type.DOUBLE,
                  "deg/√s, the source's attitude error's random walk (an AHRS's angle random walk "
                  "and filter corrections): in the rotations between the window's epochs.",
                  default=0.0, read_only=True, floating_range=(0.0, 10.0)),
)


def attitude_config(values: dict[str, Any], unknown_tilt_stddev: float = math.radians(1.0)) -> AttitudeConfig:
    """The core's settings from the parameter values; unknown_tilt_stddev (rad) is the 1σ of roll
    and pitch of a sample whose covariance is all zeros (unknown). Raises ConfigError naming the
    parameter."""
    mounting = tuple(float(v) for v in values["attitude_mounting"])
    if len(mounting) != 4 or not all(map(math.isfinite, mounting)) \
            or abs(math.sqrt(sum(v * v for v in mounting)) - 1.0) > 1e-6:
        raise ConfigError(f"parameter 'attitude_mounting': expected a unit quaternion x, y, z, w, "
                          f"got {list(mounting)}")
    return AttitudeConfig(
        max_gap=values["attitude_max_gap_s"], max_extrapolation=values["attitude_max_extrapolation_s"],
        time_offset=values["attitude_time_offset_s"], mounting=mounting,
        unknown_orientation_stddev=(unknown_tilt_stddev, unknown_tilt_stddev, math.pi),
        drift_rate=math.radians(values["attitude_drift_rate_deg_s"]),
        random_walk=math.radians(values["attitude_random_walk_deg_sqrt_s"]))
