"""Parameters declared from one table per node, with descriptors and ranges; and the ROS
arguments that carry them, with the parameters that take one value or a list written alike."""
from __future__ import annotations

import array
import atexit
import dataclasses
import hashlib
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import rclpy
import yaml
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
    scalar_or_list: bool = False
    """An array parameter that also takes one number, as users write one value for every
    sensor (`unit_angle_deg: 45.0`, `-p unit_angle_deg:=45.0`): declared dynamically typed
    (rclpy would refuse a DOUBLE for a DOUBLE_ARRAY), read as a list (`value`), and written
    as a list wherever the node's arguments give it (`listed_arguments`)."""

    def __post_init__(self) -> None:
        if self.scalar_or_list:
            _LISTED[self.name] = int if self.type == Parameter.Type.INTEGER_ARRAY else float

    def descriptor(self) -> ParameterDescriptor:
        descriptor = ParameterDescriptor(
            name=self.name, description=self.description, read_only=self.read_only,
            dynamic_typing=self.scalar_or_list)
        if not self.scalar_or_list:
            descriptor.type = self.type.value
        if self.floating_range is not None:
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(self.floating_range[0]), to_value=float(self.floating_range[1]),
                step=0.0)]
        if self.integer_range is not None:
            descriptor.integer_range = [IntegerRange(
                from_value=int(self.integer_range[0]), to_value=int(self.integer_range[1]), step=1)]
        return descriptor

    def value(self, given: Any) -> Any:
        """The value as the node uses it: for `scalar_or_list`, a list of the array's element
        type (one number becomes a list of one); raises ConfigError for anything else."""
        if not self.scalar_or_list:
            return given
        element = int if self.type == Parameter.Type.INTEGER_ARRAY else float
        numbers = [given] if isinstance(given, int | float) else given
        if isinstance(numbers, str | bytes) or not isinstance(numbers, Sequence | array.array) \
                or any(isinstance(v, bool) or not isinstance(v, element | int) for v in numbers):
            kind = "an integer" if element is int else "a number"
            raise ConfigError(f"parameter '{self.name}': expected {kind} or a list of them, "
                              f"got {given!r}")
        return [element(v) for v in numbers]


_LISTED: dict[str, type] = {}
"""Element type of each `scalar_or_list` parameter declared anywhere in this process."""


def field_parameter(f: dataclasses.Field[Any], name: str | None = None, default: Any = None,
                    scalar_or_list: bool = False) -> ParameterSpec:
    """The read-only parameter of a core settings field made with polsun_core.validation.setting:
    the field's name (or `name`), description, range and default (or `default`, for one a
    parameter cannot carry: None, an empty tuple), typed from that default."""
    value: Any = f.default if default is None else default
    kind: Parameter.Type
    if isinstance(value, bool):
        kind = Parameter.Type.BOOL
    elif isinstance(value, int):
        kind = Parameter.Type.INTEGER
    elif isinstance(value, float):
        kind = Parameter.Type.DOUBLE
    elif isinstance(value, str):
        kind = Parameter.Type.STRING
    elif all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        kind, value = Parameter.Type.INTEGER_ARRAY, list(value)
    else:
        kind, value = Parameter.Type.DOUBLE_ARRAY, [float(v) for v in value]
    limits = f.metadata["range"]
    integer = kind == Parameter.Type.INTEGER
    return ParameterSpec(
        name or f.name, kind, f.metadata["description"], default=value, read_only=True,
        scalar_or_list=scalar_or_list,
        floating_range=None if limits is None or integer else limits,
        integer_range=(int(limits[0]), int(limits[1])) if limits is not None and integer else None)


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
                  default=45.0, read_only=True, scalar_or_list=True),
    ParameterSpec("voltage_noise_stddev", Parameter.Type.DOUBLE_ARRAY,
                  "V, 1σ of each log-amplifier channel, one value for all sensors or one per "
                  "sensor: the simulated head's noise and the estimator's noise model "
                  "(tunable in the estimator).", default=0.005, scalar_or_list=True),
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
            values[spec.name] = spec.value(node.get_parameter(spec.name).value)
        except ConfigError:
            raise
        except ParameterUninitializedException:
            if not spec.required:
                continue
            raise ConfigError(f"parameter '{spec.name}' is not set ({spec.description})") from None
        except Exception as error:  # noqa: BLE001 - rclpy's type and range errors name no parameter
            raise ConfigError(f"parameter '{spec.name}': {error}") from None
    return values


def listed_arguments(args: Sequence[str] | None) -> list[str] | None:
    """`args` with every `scalar_or_list` parameter written as a list of its element type, in
    the parameters files (`--params-file`, rewritten to a temporary copy) and in `-p` rules.

    rcl merges a parameter given twice with two types (a head file's `unit_angle_deg: 45.0`,
    then a calibration file's list of one per sensor) into one value that holds both, and
    rclpy then reads the scalar whichever came last: the calibration would be lost without a
    word. Written alike, the last one wins, as it should.
    """
    if args is None:
        return None
    out: list[str] = []
    ros = False
    flag = ""
    for arg in args:
        if flag == "file":
            out.append(_listed_file(arg))
        elif flag == "rule":
            out.append(_listed_rule(arg))
        else:
            out.append(arg)
            if arg == "--ros-args":
                ros = True
            elif arg == "--":
                ros = False
            flag = ("file" if arg == "--params-file" else "rule" if arg in ("-p", "--param")
                    else "") if ros else ""
            continue
        flag = ""
    return out


def listed_options(options: dict[str, Any]) -> dict[str, Any]:
    """A node's keyword options with its `cli_args` listed (`listed_arguments`)."""
    if options.get("cli_args") is None:
        return options
    return {**options, "cli_args": listed_arguments(options["cli_args"])}


def _listed(name: str, value: Any) -> Any:
    element = _LISTED.get(name)
    if element is None or isinstance(value, bool):
        return value
    if isinstance(value, int | float):
        return [element(value)]
    if isinstance(value, list) and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return [element(v) for v in value]
    return value  # not a number: the node's declaration says so in one line


def _listed_rule(rule: str) -> str:
    target, separator, text = rule.partition(":=")
    if not separator:
        return rule
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return rule
    listed = _listed(target.rpartition(":")[2], value)
    return rule if listed is value else f"{target}:={yaml.safe_dump(listed, default_flow_style=True).strip()}"


def _listed_sections(node: Any) -> bool:
    """Rewrite the `ros__parameters` dicts under `node` in place; True if anything changed."""
    if not isinstance(node, dict):
        return False
    changed = False
    for key, value in node.items():
        if key == "ros__parameters" and isinstance(value, dict):
            for name, given in value.items():
                listed = _listed(name, given)
                if listed is not given:
                    value[name] = listed
                    changed = True
        else:
            changed |= _listed_sections(value)
    return changed


def _listed_file(path: str) -> str:
    """`path`, or a copy with the parameters listed where the file needed it."""
    try:
        content = yaml.safe_load(Path(path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return path  # rcl reads it and says what is wrong
    if not _listed_sections(content):
        return path
    text = yaml.safe_dump(content, sort_keys=False)
    copy = _copies() / f"{hashlib.sha256(text.encode()).hexdigest()[:16]}-{Path(path).name}"
    if not copy.exists():
        copy.write_text(text)
    return str(copy)


_COPIES: list[Path] = []


def _copies() -> Path:
    """This process's directory of listed parameter files (rcl reads them when a context or
    node is made; they go when the process ends)."""
    if not _COPIES:
        _COPIES.append(Path(tempfile.mkdtemp(prefix="polsun-params-")))
        atexit.register(shutil.rmtree, _COPIES[0], ignore_errors=True)
    return _COPIES[0]


def read_files(node_name: str, params_files: Sequence[str],
               tables: Sequence[tuple[ParameterSpec, ...]], args: list[str] | None) -> list[dict[str, Any]]:
    """Parameter values exactly as a node named `node_name` gets them from the same files.

    For offline tools: a throw-away node reads the files (the `/**` and the node's sections,
    any --ros-args -p overrides in `args`) and declares the tables, so types, ranges and
    defaults are rclpy's own. One dict per table; raises ConfigError naming a bad parameter.
    """
    context = Context()
    rclpy.init(args=listed_arguments(args), context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        cli_args = listed_arguments(["--ros-args"] + [a for f in params_files for a in ("--params-file", f)])
        node = Node(node_name, context=context, cli_args=cli_args, enable_rosout=False,
                    start_parameter_services=False)
        try:
            return [declare(node, table) for table in tables]
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
