<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cvsd_ros</name>
  <version>0.1.0</version>
  <description>Global LiDAR relocalization against a prior map with CVSD-Reg (distilled PTv3 descriptors, 3-point RANSAC, local geometric refinement).</description>
  <maintainer email="maintainers@cvsd-ros.invalid">cvsd_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS 2 Jazzy packages (rosdep resolves each to ros-jazzy-<name>; all are released in
       rosdistro jazzy/distribution.yaml, checked by test/test_package_xml.py) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rmw_fastrtps_cpp</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <!-- tf2_ros_py is the package of the Python module tf2_ros (tf2_ros is the C++ one) -->
  <exec_depend>tf2_ros_py</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>

  <!-- Python libraries with rosdep keys (rosdistro rosdep/python.yaml). The versions this package
       is tested with are pinned in requirements.txt; torch, open3d, transformers, safetensors,
       rosbags, small_gicp and tensorboard have no usable rosdep key (none, pip keys that install
       unpinned with the system pip, or apt builds far from the pins) and come from
       `pip install -r requirements.txt` (README: Install on a ROS 2 Jazzy robot). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
