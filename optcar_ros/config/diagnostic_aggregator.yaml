# diagnostic_aggregator configuration for the OptCar stack (docs/visualisation.md, "Diagnostics"):
#   ros2 run diagnostic_aggregator aggregator_node --ros-args \
#     --params-file $(ros2 pkg prefix optcar_ros)/share/optcar_ros/config/diagnostic_aggregator.yaml
# Each node publishes one status named "<node>: <task>", diagnostic_updater's convention
# (optcar_ros.common.status_name and STATUS_TASKS), with the car's hardware_id. Each analyzer matches
# its nodes' statuses by the node name and its colon ("startswith": "<node>:") and keeps the full
# name (no remove_prefix), so the tree on /diagnostics_agg (rqt_robot_monitor, Foxglove) reads:
#   /OptCar/State estimation/odom_ingest: odometry, .../history_buffer: history,
#   /OptCar/Control/mppi_controller: control loop, /OptCar/Actuation/pwm_output: output,
#   /OptCar/Teleoperation/teleop: joystick, /OptCar/Simulation/mock_vehicle: simulation.
# A status listed under "expected" (the full name) that stops publishing for "timeout" seconds shows
# as stale; teleop and the mock vehicle are matched but not expected, so the car's tree does not go
# stale without them.
# This is not an OptCar parameters file: keep it out of the --params-file list of OptCar processes.
analyzers:
  ros__parameters:
    path: OptCar
    pub_rate: 1.0
    state:
      type: diagnostic_aggregator/GenericAnalyzer
      path: State estimation
      startswith: ["odom_ingest:", "history_buffer:"]
      expected: ["odom_ingest: odometry", "history_buffer: history"]
      timeout: 5.0
    control:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Control
      startswith: ["mppi_controller:"]
      expected: ["mppi_controller: control loop"]
      timeout: 5.0
    actuation:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Actuation
      startswith: ["pwm_output:"]
      expected: ["pwm_output: output"]
      timeout: 5.0
    teleoperation:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Teleoperation
      startswith: ["teleop:"]
      timeout: 5.0
    simulation:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Simulation
      startswith: ["mock_vehicle:"]
      timeout: 5.0
