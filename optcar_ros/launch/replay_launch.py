"""Recorded driving into the stack (full ROS 2 install): ``ros2 launch optcar_ros replay_launch.py bag:=BAG``.

``ros2 bag play --clock`` republishes the bag's ``/odom`` with its original timing and publishes
``/clock``; ingest, history and the controller run on sim time against it (pwm_output is left out,
so nothing reaches hardware), and the controller's would-be commands can be recorded with
``ros2 bag record /optcar/cmd``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    params = os.path.join(get_package_share_directory("optcar_ros"), "config", "vehicle.yaml")
    sim_time = {"use_sim_time": True}
    return LaunchDescription([
        DeclareLaunchArgument("bag", description="rosbag2 directory to replay"),
        DeclareLaunchArgument("rate", default_value="1.0"),
        ExecuteProcess(cmd=["ros2", "bag", "play", LaunchConfiguration("bag"), "--clock", "--rate",
                            LaunchConfiguration("rate"), "--topics", "/odom"], output="screen"),
        *[Node(package="optcar_ros", executable=n, name=n, parameters=[params, sim_time], output="screen")
          for n in ("odom_ingest", "history_buffer", "mppi_controller")],
    ])
