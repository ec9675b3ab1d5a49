"""OptCar ROS 2 layer: rclpy nodes that convert messages at the boundary and call optcar_core.

The nodes themselves (odometry ingest, history buffer, MPPI controller, PWM output, mock vehicle)
arrive with the ROS-stack work; this package is the installable skeleton they go into.
"""
