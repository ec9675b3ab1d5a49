"""The vehicle runtime below the ROS nodes: odometry ingest, history, controller runtime, watchdog and
the mock vehicle. No ROS import here; ``optcar_ros`` nodes convert messages and call these classes."""
