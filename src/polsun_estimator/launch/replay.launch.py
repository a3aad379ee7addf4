"""A recorded bag into the estimator: `play_bag` (with /clock) and `estimator` on sim time.

    ros2 launch polsun_estimator replay.launch.py bag:=BAG [rate:=2.0] [loop:=true]
        [topics:="voltages head_orientation"] [params_file:=FILE] [calibration_file:=FILE]

The bag's topics are played under their recorded (absolute) names, so there is no namespace
argument here. Playing starts once the estimator subscribes, so no early cycle is lost.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch_ros.actions import Node

from polsun_estimator import launch_setup as setup

ARGUMENTS = ("params_file", "calibration_file", "use_sim_time", "log_level")


def _nodes(context, *_):
    options = setup.node_options(context, namespaced=False)
    topics = setup.value(context, "topics").split()
    player = [setup.value(context, "bag"), "--rate", setup.value(context, "rate"),
              "--topics", *topics, "--wait-for-subscribers", "1"]
    if setup.flag(context, "loop"):
        player.append("--loop")
    return [Node(package="polsun_estimator", executable="estimator", **options),
            Node(package="polsun_driver", executable="play_bag", arguments=player,
                 ros_arguments=options["ros_arguments"], output="screen")]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("bag", description="The bag to replay (directory, .mcap, .db3)."),
        DeclareLaunchArgument("rate", default_value="1.0",
                              description="Playback speed relative to the recording."),
        DeclareLaunchArgument("loop", default_value="false", choices=list(setup.BOOLEAN),
                              description="Play the bag again and again."),
        DeclareLaunchArgument("topics", default_value="voltages",
                              description="The bag's topics to play, separated by spaces."),
        *setup.arguments(*ARGUMENTS, use_sim_time="true"),
        OpaqueFunction(function=_nodes)])
