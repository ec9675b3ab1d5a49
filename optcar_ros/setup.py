from glob import glob

from setuptools import find_packages, setup

package_name = "optcar_ros"

setup(
    name=package_name,
    version="0.1.0",
    description="OptCar ROS 2 nodes (thin rclpy wrappers around optcar_core)",
    license="Apache-2.0",
    python_requires=">=3.10",  # 3.10: the Jetson image (Ubuntu 22.04, L4T r36); development uses 3.11
    packages=find_packages(include=[package_name, f"{package_name}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/config", glob("config/*.yaml") + glob("config/*.rviz") + glob("config/*.json")),
        (f"share/{package_name}/launch", glob("launch/*_launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    entry_points={"console_scripts": [
        "odom_ingest = optcar_ros.odom_ingest:main",
        "history_buffer = optcar_ros.history_buffer:main",
        "mppi_controller = optcar_ros.mppi_controller:main",
        "pwm_output = optcar_ros.pwm_output:main",
        "teleop = optcar_ros.teleop:main",
        "mock_vehicle = optcar_ros.mock_vehicle:main",
        "optcar_compose = optcar_ros.compose:main",
        "bag_recorder = optcar_ros.recorder:main",
        "bag_player = optcar_ros.player:main",
        "optcar_healthcheck = optcar_ros.healthcheck:main",
    ]},
)
