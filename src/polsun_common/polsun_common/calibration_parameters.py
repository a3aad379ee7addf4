"""A head's calibration file as node parameters (polsun_core.calibration_parameters).

`calibrate` writes them; every node that reads the head declares them too, without defaults: a
head run without a calibration file has none of them, and then there is no calibration. The
calibrated mounts and α_i are the head's own parameters (`mount_azimuth_deg`, ...).
"""
from __future__ import annotations

from typing import Any

from rclpy.parameter import Parameter

from polsun_common.parameters import ConfigError, ParameterSpec
from polsun_core import calibration_parameters as cp

_MEANING = {
    "mount_azimuth_deg": "λ_i", "mount_elevation_deg": "θ_i", "unit_angle_deg": "α_i",
    "sensor_roll_deg": "deg, each sensor's roll about its view axis",
    "polarizer_offset_deg": "deg, each sensor's first polarizer pair's offset",
    "channel_gain_u1": "gain factor of each sensor's U1 channel (1 = ideal)",
    "channel_gain_u2": "gain factor of each sensor's U2 channel (1 = ideal)",
    "channel_offset_u1_v": "V, offset of each sensor's U1 channel",
    "channel_offset_u2_v": "V, offset of each sensor's U2 channel",
}
_HEAD_OWN = {"mount_azimuth_deg", "mount_elevation_deg", "unit_angle_deg"}


def _spec(name: str, kind: Parameter.Type, description: str) -> ParameterSpec:
    return ParameterSpec(name, kind, f"Calibration: {description}.", read_only=True, required=False)


CALIBRATION_PARAMETERS = (
    _spec(cp.SENSOR_IDS, Parameter.Type.INTEGER_ARRAY, "the sensor ids it is of (must be sensor_ids)"),
    *(_spec(name, Parameter.Type.DOUBLE_ARRAY, _MEANING[name])
      for name, *_ in cp.TABLE if name not in _HEAD_OWN),
    *(_spec(name + cp.STDDEV_SUFFIX, Parameter.Type.DOUBLE_ARRAY, f"1σ of {name}")
      for name, *_ in cp.TABLE),
    _spec(cp.NAMES, Parameter.Type.STRING_ARRAY, "the kinds of parameter of each sensor, in "
          "the covariance's order"),
    _spec(cp.COVARIANCE, Parameter.Type.DOUBLE_ARRAY, "row-major joint covariance of every sensor's "
          "parameters (SI: rad, relative gain, V)"),
)


def calibration(head: dict[str, Any], values: dict[str, Any]) -> cp.Calibration | None:
    """The calibration in the declared values (None without one), checked against the head.

    Raises ConfigError with one line naming the mismatch or the missing parameter.
    """
    if not values:
        return None
    missing = [spec.name for spec in CALIBRATION_PARAMETERS if spec.name not in values]
    if missing:
        raise ConfigError(f"parameter '{missing[0]}' is not set, but other calibration parameters "
                          "are: a calibration file sets them all")
    try:
        # the head's mount_azimuth_deg, ... are the calibrated ones when its file came second
        return cp.from_parameters({**head, **values}, head["sensor_ids"])
    except ValueError as error:
        raise ConfigError(f"calibration: {error}") from None
