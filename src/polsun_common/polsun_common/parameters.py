"""Parameters declared from one table per node, with descriptors and ranges."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.context import Context
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions


class ConfigError(ValueError):
    """A parameter the node cannot run with; the message names the parameter."""


@dataclass(frozen=True)
class ParameterSpec:
    """One parameter: name, type, default (None = must be given) and what it means."""

    name: str
    type: Parameter.Type
    description: str
    default: Any = None
    read_only: bool = False
    floating_range: tuple[float, float] | None = None
    integer_range: tuple[int, int] | None = None
    required: bool = True
    """Without a default: False lets it be absent (then it is not in `declare`'s values)."""

    def descriptor(self) -> ParameterDescriptor:
        descriptor = ParameterDescriptor(
            name=self.name, type=self.type.value, description=self.description,
            read_only=self.read_only)
        if self.floating_range is not None:
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(self.floating_range[0]), to_value=float(self.floating_range[1]),
                step=0.0)]
        if self.integer_range is not None:
            descriptor.integer_range = [IntegerRange(
                from_value=int(self.integer_range[0]), to_value=int(self.integer_range[1]), step=1)]
        return descriptor


# The head, shared by the driver and the estimator; both read it from config/polsun.yaml.
HEAD_PARAMETERS = (
    ParameterSpec("frame_id", Parameter.Type.STRING,
                  "Frame of the sensor head (the seed's turntable frame P).",
                  default="polsun_head", read_only=True),
    ParameterSpec("sensor_ids", Parameter.Type.INTEGER_ARRAY,
                  "Ids of the head's sensors, in mount order.", read_only=True),
    ParameterSpec("mount_azimuth_deg", Parameter.Type.DOUBLE_ARRAY,
                  "λ_i, deg: sensor view azimuth about the head's z axis (seed eq. 10).",
                  read_only=True),
    ParameterSpec("mount_elevation_deg", Parameter.Type.DOUBLE_ARRAY,
                  "θ_i, deg, in [-90, 90]: sensor view elevation, 90 = head zenith (seed eq. 10).",
                  read_only=True),
    ParameterSpec("unit_angle_deg", Parameter.Type.DOUBLE_ARRAY,
                  "α, deg, in (0, 90): polarizer angle of the second unit (seed eq. 2), one value "
                  "for all sensors or one per sensor (a calibration's).",
                  default=[45.0], read_only=True),
    ParameterSpec("voltage_noise_stddev", Parameter.Type.DOUBLE_ARRAY,
                  "V, 1σ of each log-amplifier channel, one value for all sensors or one per "
                  "sensor: the simulated head's noise and the estimator's noise model "
                  "(tunable in the estimator).", default=[0.005]),
)

# Where the head is, for the ephemeris: the simulated head and the sun compass.
SITE_PARAMETERS = (
    ParameterSpec("latitude_deg", Parameter.Type.DOUBLE,
                  "deg, WGS-84 latitude of the site.", read_only=True,
                  floating_range=(-90.0, 90.0)),
    ParameterSpec("longitude_deg", Parameter.Type.DOUBLE,
                  "deg, WGS-84 longitude of the site, east positive.", read_only=True,
                  floating_range=(-180.0, 180.0)),
    ParameterSpec("altitude_m", Parameter.Type.DOUBLE, "m, height of the site.", default=0.0,
                  read_only=True, floating_range=(-1000.0, 100000.0)),
)


def read_only(specs: tuple[ParameterSpec, ...]) -> tuple[ParameterSpec, ...]:
    """The same parameters, not changeable at run time (for a node that reads them once)."""
    return tuple(replace(spec, read_only=True) for spec in specs)


def declare(node: Node, specs: tuple[ParameterSpec, ...]) -> dict[str, Any]:
    """Declare every spec on the node and return the values in force.

    Raises ConfigError naming the parameter when one is missing or rclpy rejects it.
    """
    values: dict[str, Any] = {}
    for spec in specs:
        default = spec.type if spec.default is None else spec.default
        try:
            node.declare_parameter(spec.name, default, spec.descriptor())
            values[spec.name] = node.get_parameter(spec.name).value
        except ParameterUninitializedException:
            if not spec.required:
                continue
            raise ConfigError(f"parameter '{spec.name}' is not set ({spec.description})") from None
        except Exception as error:  # noqa: BLE001 - rclpy's type and range errors name no parameter
            raise ConfigError(f"parameter '{spec.name}': {error}") from None
    return values


def read_files(node_name: str, params_files: Sequence[str],
               tables: Sequence[tuple[ParameterSpec, ...]], args: list[str] | None) -> list[dict[str, Any]]:
    """Parameter values exactly as a node named `node_name` gets them from the same files.

    For offline tools: a throw-away node reads the files (the `/**` and the node's sections,
    any --ros-args -p overrides in `args`) and declares the tables, so types, ranges and
    defaults are rclpy's own. One dict per table; raises ConfigError naming a bad parameter.
    """
    context = Context()
    rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        cli_args = ["--ros-args"] + [a for f in params_files for a in ("--params-file", f)]
        node = Node(node_name, context=context, cli_args=cli_args, enable_rosout=False,
                    start_parameter_services=False)
        try:
            return [declare(node, table) for table in tables]
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
