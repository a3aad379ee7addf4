"""What the polsun launch files (share/polsun_estimator/launch/) share: their arguments, and the
options every node gets from them. Imported by launch files only, never by a node."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.launch_context import LaunchContext
from launch.substitutions import LaunchConfiguration

PACKAGE = "polsun_estimator"
LOG_LEVELS = ("debug", "info", "warn", "error", "fatal")
BOOLEAN = ("true", "false")


def installed_params() -> str:
    return str(Path(get_package_share_directory(PACKAGE)) / "config" / "polsun.yaml")


# name → (default, choices, description); defaults are strings, as launch arguments are, and
# params_file's is the installed config/polsun.yaml.
ARGUMENTS: dict[str, tuple[str, tuple[str, ...] | None, str]] = {
    "params_file": ("", None, "The head and the nodes' parameters."),
    "calibration_file": ("", None, "A second parameters file read after params_file, whose "
                                   "values win (the head's calibration); empty = none."),
    "namespace": ("", None, "Namespace of every node; their relative topics move with it."),
    "use_sim_time": ("false", BOOLEAN, "Run the nodes on /clock."),
    "composed": ("false", BOOLEAN, "Driver and estimator in one process (the `head` executable) "
                                   "instead of two."),
    "log_level": ("info", LOG_LEVELS, "Logging level of every node."),
    "autostart": ("true", BOOLEAN, "The managed driver configures and activates itself; false "
                                   "= it waits, unconfigured, for `ros2 lifecycle set`."),
}


def arguments(*names: str, **defaults: str) -> list[DeclareLaunchArgument]:
    """The declarations of the named arguments, with `defaults` overriding the usual ones."""
    defaults = {"params_file": installed_params(), **defaults}
    declared = []
    for name in names:
        default, choices, description = ARGUMENTS[name]
        extra = {"choices": list(choices)} if choices else {}
        declared.append(DeclareLaunchArgument(name, default_value=defaults.get(name, default),
                                              description=description, **extra))
    return declared


def value(context: LaunchContext, name: str) -> str:
    return LaunchConfiguration(name).perform(context)


def flag(context: LaunchContext, name: str) -> bool:
    return value(context, name) == "true"


def parameter_files(context: LaunchContext) -> list[str]:
    """params_file, then calibration_file when given; RuntimeError names a missing one."""
    files = [value(context, "params_file")]
    calibration = value(context, "calibration_file")
    if calibration:
        files.append(calibration)
    for name, path in zip(("params_file", "calibration_file"), files):
        if not Path(path).is_file():
            raise RuntimeError(f"launch argument {name}: no such file {path}")
    return files


def node_options(context: LaunchContext, namespaced: bool = True,
                 **parameters: Any) -> dict[str, Any]:
    """Keyword arguments of launch_ros' Node for a polsun node under these arguments, with
    `parameters` set on top of the files."""
    options: dict[str, Any] = {
        "parameters": [*parameter_files(context),
                       {"use_sim_time": flag(context, "use_sim_time"), **parameters}],
        "ros_arguments": ["--log-level", value(context, "log_level")],
        "output": "screen",
    }
    if namespaced:
        options["namespace"] = value(context, "namespace")
    return options
