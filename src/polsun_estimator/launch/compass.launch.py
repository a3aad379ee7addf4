"""The sensor head (head.launch.py, with all its arguments) and the sun compass on top:
`heading` (sensor_msgs/Imu) from `sun_estimate`.

    ros2 launch polsun_estimator compass.launch.py [composed:=true] [namespace:=NS] ...
"""
from pathlib import Path

from launch import LaunchDescription
from launch.actions import IncludeLaunchDescription, OpaqueFunction
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch_ros.actions import Node

from polsun_estimator import launch_setup as setup


def _compass(context, *_):
    return [Node(package="polsun_estimator", executable="heading",
                 **setup.node_options(context))]


def generate_launch_description():
    head = PythonLaunchDescriptionSource(str(Path(__file__).with_name("head.launch.py")))
    return LaunchDescription([IncludeLaunchDescription(head), OpaqueFunction(function=_compass)])
