"""The stack on the car (full ROS 2 Jazzy install): ``ros2 launch optcar_ros vehicle_launch.py``.

``composed:=true`` (the default) runs the four nodes in one process (``optcar_compose``), lowest
latency; ``composed:=false`` runs them as separate processes. ``params:=FILE`` replaces
``config/vehicle.yaml``. Without ``ros2 launch``, ``launch_scripts/vehicle.sh`` does the same.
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
        # No name here: a node-name remap would rename every node of the composed process.
        Node(package="optcar_ros", executable="optcar_compose", parameters=[params], output="screen",
             condition=IfCondition(composed)),
    ]
    actions += [Node(package="optcar_ros", executable=n, name=n, parameters=[params], output="screen",
                     condition=UnlessCondition(composed)) for n in NODES]
    return LaunchDescription(actions)
