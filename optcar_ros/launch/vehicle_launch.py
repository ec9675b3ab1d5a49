"""The stack on the car (full ROS 2 Jazzy install): ``ros2 launch optcar_ros vehicle_launch.py``.

``composed:=true`` (the default) runs odom_ingest, history_buffer and mppi_controller in one process
(``optcar_compose``), lowest latency, and pwm_output in its own, so that its watchdog is independent
of the controller's process; ``composed:=false`` runs every node as a separate process. The teleop node
(``/joy`` -> ``/optcar/teleop/cmd``) runs as a process of its own either way (``teleop:=false`` leaves it
out). The car starts disengaged until pwm_output's ``~/engage`` service is called with the deadman
held. ``params:=FILE`` replaces ``config/vehicle.yaml``. Without ``ros2 launch``,
``launch_scripts/vehicle.sh`` does the same.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

NODES = ("odom_ingest", "history_buffer", "mppi_controller", "pwm_output")


def generate_launch_description():
    default = os.path.join(get_package_share_directory("optcar_ros"), "config", "vehicle.yaml")
    params = LaunchConfiguration("params")
    composed = LaunchConfiguration("composed")
    actions = [
        DeclareLaunchArgument("params", default_value=default, description="parameters file"),
        DeclareLaunchArgument("composed", default_value="true", description="all nodes in one process"),
        DeclareLaunchArgument("teleop", default_value="true", description="start the teleop node (/joy)"),
        # No name here: a node-name remap would rename every node of the composed process.
        Node(package="optcar_ros", executable="optcar_compose", parameters=[params], output="screen",
             arguments=["--nodes", ",".join(NODES[:3])], condition=IfCondition(composed)),
        Node(package="optcar_ros", executable="pwm_output", name="pwm_output", parameters=[params],
             output="screen"),
        Node(package="optcar_ros", executable="teleop", name="teleop", parameters=[params], output="screen",
             condition=IfCondition(LaunchConfiguration("teleop"))),
    ]
    actions += [Node(package="optcar_ros", executable=n, name=n, parameters=[params], output="screen",
                     condition=UnlessCondition(composed)) for n in NODES[:3]]
    return LaunchDescription(actions)
