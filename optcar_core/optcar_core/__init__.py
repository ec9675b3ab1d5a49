"""OptCar core: the ROS-free library behind the OptCar control stack.

Nothing in this package imports rclpy or ROS message modules; the ROS layer lives in
``optcar_ros`` and only converts messages before calling in here.
"""

__version__ = "0.1.0"
