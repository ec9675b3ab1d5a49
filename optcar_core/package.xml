<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>optcar_core</name>
  <version>0.1.0</version>
  <description>OptCar core library: vehicle state and geometry, dynamics models, references, metrics,
    learned FKD models and MPPI. Pure Python; it imports no ROS module.</description>
  <maintainer email="maintainers@optcar.dev">OptCar maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key is a rosdep key of ros/rosdistro (rosdep/python.yaml). Each import of the package maps
       to one of them in tests/core/test_packaging.py, which fails on an import that is not declared.
       docs/deployment.md ("rosdep") says which keys install from pip and which to skip on the Jetson. -->
  <build_depend>python3-setuptools</build_depend>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- Ubuntu's CPU build. On the Jetson, skip it (rosdep install ... skip-keys python3-torch): NVIDIA's
       wheel is the one with Jetson CUDA. -->
  <exec_depend>python3-torch</exec_depend>
  <!-- pip keys: no apt package on Ubuntu. mcap-ros2-support brings the mcap reader (and zstandard, lz4). -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>mcap-ros2-support</exec_depend>
  <!-- the PCA9685 PWM backend (I2C) -->
  <exec_depend>python3-smbus2</exec_depend>
  <!-- optcar experiments context (PCA and LDA of the context token) -->
  <exec_depend>python3-sklearn</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
