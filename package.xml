<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>localisation</name>
  <version>0.1.0</version>
  <description>
    On-manifold state estimation for ROS 2: a numpy-only Lie group library
    (SO2, SE2, SO3, SE3, Rn and bundles, with analytic Jacobians) and rclpy
    nodes built on it.
  </description>
  <maintainer email="maintainers@localisation.example.org">localisation maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS 2 Jazzy runtime interfaces used by the nodes in nodes/. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <!-- TF map->odom: the Python module tf2_ros comes from tf2_ros_py in Jazzy (tf2_ros is the C++ package and
       does not pull it in). Without it the node warns and reports it in /diagnostics (or stops: require_tf). -->
  <exec_depend>tf2_ros_py</exec_depend>
  <!-- launch/localisation.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- The offline tools (replay, simulate, smooth, metrics, plots). rosbags and mcap-ros2-support (which brings
       mcap, and with it lz4 and zstandard) are pip rosdep keys; mpmath (simulate), qdldl, fsspec and dask (optional)
       have none: pip install them (README). -->
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>mcap-ros2-support</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
