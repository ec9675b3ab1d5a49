"""The stack against the mock vehicle in lockstep sim time (full ROS 2 install):
``ros2 launch optcar_ros sim_launch.py terrain:=road speed:=4.0 seconds:=15.0 [sysid:=FILE] [selection:=best]
[origin:=X,Y] [yaw:=RAD]``.

The same nodes, ``config/sim.yaml`` and run overrides as ``launch_scripts/sim_closed_loop.sh``, which
also records the bag and writes the summary; use that script for the contract run.
"""

import os
import tempfile

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from optcar_core.defaults import figure8_amplitude
from optcar_core.stack.builder import identified_delay


def _nodes(context):
    terrain = LaunchConfiguration("terrain").perform(context)
    speed = float(LaunchConfiguration("speed").perform(context))
    seconds = float(LaunchConfiguration("seconds").perform(context))
    sysid = LaunchConfiguration("sysid").perform(context) or f"plant:{terrain}"  # default: the plant's own, an oracle
    selection = LaunchConfiguration("selection").perform(context)
    amplitude = figure8_amplitude(terrain)  # the one rule, in optcar_core.defaults
    origin = [float(v) for v in LaunchConfiguration("origin").perform(context).split(",")]
    yaw = float(LaunchConfiguration("yaw").perform(context))
    centre = f"[{origin[0]}, {origin[1]}]"  # the reference's and the mock car's start: the same figure-8
    overrides = tempfile.NamedTemporaryFile("w", suffix=".yaml", prefix="optcar-sim-", delete=False)
    with overrides:  # per-node sections, as the shell launcher writes them
        # a sysid file's identified command delay replaces sim.yaml's delay_steps (-1: take it)
        delay = "    delay_steps: -1\n" if identified_delay(sysid) is not None else ""
        overrides.write(f"mppi_controller:\n  ros__parameters:\n    sysid: '{sysid}'\n{delay}"
                        f"    mppi: {{selection: {selection}}}\n"
                        f"    cost: {{v_ref: {speed}}}\n"
                        f"    reference: {{kind: figure8, amplitude: {amplitude}, origin: {centre}, yaw: {yaw}}}\n"
                        f"mock_vehicle:\n  ros__parameters:\n    terrain: '{terrain}'\n    seconds: {seconds}\n"
                        f"    amplitude: {amplitude}\n    origin: {centre}\n    yaw: {yaw}\n")
    sim = os.path.join(get_package_share_directory("optcar_ros"), "config", "sim.yaml")
    return [Node(package="optcar_ros", executable="optcar_compose", output="screen", parameters=[sim, overrides.name]),
            Node(package="optcar_ros", executable="mock_vehicle", output="screen", parameters=[sim, overrides.name])]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("terrain", default_value="road"),
        DeclareLaunchArgument("speed", default_value="4.0"),
        DeclareLaunchArgument("seconds", default_value="15.0"),
        DeclareLaunchArgument("sysid", default_value="",
                              description="DBM parameters: optcar sysid's params.yaml, a vehicle preset or "
                                          "plant:TERRAIN (default: plant:<terrain>, the plant's own, an oracle)"),
        DeclareLaunchArgument("selection", default_value="weighted", description="MPPI's new plan: weighted or best"),
        DeclareLaunchArgument("origin", default_value="0,0",
                              description="the figure-8's centre X,Y in the odom frame [m]"),
        DeclareLaunchArgument("yaw", default_value="0.0", description="the figure-8's turn [rad]"),
        OpaqueFunction(function=_nodes),
    ])
