# diagnostic_aggregator configuration for the OptCar stack (docs/deployment.md, "Diagnostics"):
#   ros2 run diagnostic_aggregator aggregator_node --ros-args \
#     --params-file $(ros2 pkg prefix optcar_ros)/share/optcar_ros/config/diagnostic_aggregator.yaml
# It reads /diagnostics and publishes the tree on /diagnostics_agg (rqt_robot_monitor, Foxglove):
#   /OptCar/State estimation/odom_ingest, .../history_buffer, /OptCar/Control/mppi_controller,
#   /OptCar/Actuation/pwm_output, /OptCar/Teleoperation/teleop, /OptCar/Simulation/mock_vehicle.
# Each node publishes one status named "optcar/<node>" (optcar_ros.common.status_name) with the car's
# hardware_id. A node listed under "expected" that stops publishing for "timeout" seconds shows as
# stale; teleop and the mock vehicle are matched but not expected, so the car's tree does not go stale
# without them.
# This is not an OptCar parameters file: keep it out of the --params-file list of OptCar processes.
analyzers:
  ros__parameters:
    path: OptCar
    pub_rate: 1.0
    state:
      type: diagnostic_aggregator/GenericAnalyzer
      path: State estimation
      startswith: ["optcar/odom_ingest", "optcar/history_buffer"]
      expected: ["optcar/odom_ingest", "optcar/history_buffer"]
      remove_prefix: ["optcar/"]
      timeout: 5.0
    control:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Control
      startswith: ["optcar/mppi_controller"]
      expected: ["optcar/mppi_controller"]
      remove_prefix: ["optcar/"]
      timeout: 5.0
    actuation:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Actuation
      startswith: ["optcar/pwm_output"]
      expected: ["optcar/pwm_output"]
      remove_prefix: ["optcar/"]
      timeout: 5.0
    teleoperation:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Teleoperation
      startswith: ["optcar/teleop"]
      remove_prefix: ["optcar/"]
      timeout: 5.0
    simulation:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Simulation
      startswith: ["optcar/mock_vehicle"]
      remove_prefix: ["optcar/"]
      timeout: 5.0
