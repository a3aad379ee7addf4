"""The sensor head: `driver` and `estimator`, or both in one process (`composed:=true`).

    ros2 launch polsun_estimator head.launch.py [composed:=true] [namespace:=NS]
        [params_file:=FILE] [calibration_file:=FILE] [use_sim_time:=true] [log_level:=debug]
        [autostart:=false]

The driver is a managed node: with autostart:=false it waits, unconfigured, for
`ros2 lifecycle set /polsun_driver configure` and `... activate`.
"""
from launch import LaunchDescription
from launch.actions import OpaqueFunction
from launch_ros.actions import Node

from polsun_estimator import launch_setup as setup

ARGUMENTS = ("params_file", "calibration_file", "namespace", "use_sim_time", "composed",
             "log_level", "autostart")


def _nodes(context, *_):
    driver = setup.node_options(context, autostart=setup.flag(context, "autostart"))
    if setup.flag(context, "composed"):
        # No `name`: it would rename both nodes of the process to one name.
        return [Node(package="polsun_estimator", executable="head", **driver)]
    return [Node(package="polsun_driver", executable="driver", **driver),
            Node(package="polsun_estimator", executable="estimator",
                 **setup.node_options(context))]


def generate_launch_description():
    return LaunchDescription([*setup.arguments(*ARGUMENTS), OpaqueFunction(function=_nodes)])
