"""Recorded driving into the stack (full ROS 2 install): ``ros2 launch optcar_ros replay_launch.py bag:=BAG``.

The project's ``bag_player`` republishes the bag's ``/odom`` and publishes ``/clock``, in lockstep with
the controller's ``/optcar/cmd`` (each state once the one before is answered, never faster than its
original timing times ``rate``; ``lockstep_topic:=''`` plays at that timing whatever the controller
does); ingest, history and the controller run on sim time against it with sim.yaml (``trigger:
history``: one command per replayed state; pwm_output is left out, so nothing reaches hardware), and
``bag_recorder`` records the controller's would-be commands into ``out`` (default ``<bag>_replay``).
``launch_scripts/replay.sh`` does the same without ``ros2 launch``.
"""

import os
import tempfile

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node


def generate_launch_description():
    params = os.path.join(get_package_share_directory("optcar_ros"), "config", "sim.yaml")
    overrides = tempfile.NamedTemporaryFile("w", suffix=".yaml", prefix="optcar-replay-", delete=False)
    with overrides:  # replay: no output stage to watch or to take the commands from (as replay.sh writes it)
        overrides.write("mppi_controller:\n  ros__parameters:\n    output_timeout: 0.0\n"
                        "history_buffer:\n  ros__parameters:\n    command_topic: /optcar/cmd\n")
    bag, rate = LaunchConfiguration("bag"), LaunchConfiguration("rate")
    player = Node(package="optcar_ros", executable="bag_player", name="bag_player", output="screen",
                  parameters=[{"bag": bag, "rate": rate, "topics": ["/odom"], "wait_for": ["/odom"],
                               "start_delay": 1.0, "lockstep_topic": LaunchConfiguration("lockstep_topic")}])
    return LaunchDescription([
        DeclareLaunchArgument("bag", description="rosbag2 directory to replay"),
        DeclareLaunchArgument("rate", default_value="1.0"),
        DeclareLaunchArgument("lockstep_topic", default_value="/optcar/cmd",
                              description="the controller's answers to wait for ('' : play at the bag's timing)"),
        DeclareLaunchArgument("out", default_value=PythonExpression(["'", bag, "' + '_replay'"]),
                              description="new bag directory for the would-be commands"),
        Node(package="optcar_ros", executable="bag_recorder", name="bag_recorder", output="screen",
             parameters=[{"output_dir": LaunchConfiguration("out"), "use_sim_time": True,
                          "topics": ["/optcar/cmd", "/diagnostics", "/mppi_controller/plan"]}]),
        # No name here: a node-name remap would rename every node of the composed process.
        Node(package="optcar_ros", executable="optcar_compose", output="screen",
             arguments=["--nodes", "odom_ingest,history_buffer,mppi_controller"],
             parameters=[params, overrides.name]),
        player,
        # the player exits at the end of the bag: stop everything (the recorder closes its bag on SIGINT)
        RegisterEventHandler(OnProcessExit(target_action=player, on_exit=[EmitEvent(event=Shutdown())])),
    ])
