"""The sun compass's parameters, for the heading node and process_bag (which runs the same
compass offline), and the core's `Compass` from them."""
from __future__ import annotations

import math

import numpy as np
from rclpy.parameter import Parameter

from polsun_common.attitude_parameters import ATTITUDE_PARAMETERS, attitude_config
from polsun_common.parameters import HEAD_PARAMETERS, SITE_PARAMETERS, ConfigError, ParameterSpec
from polsun_core.attitude import AttitudeBuffer
from polsun_core.heading import HeadingConfig, Tilt
from polsun_core.moving_head import Compass

NODE_NAME = "polsun_heading"
FRAME_ID = HEAD_PARAMETERS[0]
"""The head's frame_id, the imu's frame unless imu_frame_id says otherwise."""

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
                  "Tilt from the `imu` topic's orientation at each estimate's stamp (its yaw is "
                  "ignored; the attitude_* parameters say how); no heading without one.",
                  default=False, read_only=True),
    ParameterSpec("imu_frame_id", Parameter.Type.STRING,
                  "The frame_id the imu's messages must carry (the IMU's body frame, whose "
                  "orientation in the head frame is attitude_mounting); empty = the head's "
                  "frame_id. An imu message of another frame is rejected.",
                  default="", read_only=True),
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

COMPASS_TABLES = ((FRAME_ID,), SITE_PARAMETERS, HEADING_PARAMETERS, ATTITUDE_PARAMETERS)
"""What the compass reads, live and in process_bag."""


def compass(values: dict) -> Compass:
    """The compass of the parameter values (the site's, the heading's and the attitude source's):
    the tilt from an attitude buffer with use_imu_tilt, else the parameters' with its 1σ."""
    config = heading_config(values)
    site = (values["latitude_deg"], values["longitude_deg"], values["altitude_m"])
    stddev = math.radians(values["tilt_stddev_deg"])
    if values["use_imu_tilt"]:
        # an imu reporting no covariance (all zeros) gets tilt_stddev_deg for roll and pitch
        return Compass(site, config, attitudes=AttitudeBuffer(attitude_config(values, stddev)))
    return Compass(site, config, tilt=Tilt(np.asarray(math.radians(values["roll_deg"])),
                                           np.asarray(math.radians(values["pitch_deg"])),
                                           np.diag([stddev * stddev] * 2)))
