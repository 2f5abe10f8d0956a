<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tensegrity_mpc</name>
  <version>0.1.0</version>
  <description>
    Model predictive position and stiffness control of a planar cable-driven tensegrity
    mechanism (Jurado Realpe, Abdelaziz, Poignet): model, MPC, inner tension loop,
    simulated plant, CANopen hardware interface, recording and offline analysis.
  </description>
  <maintainer email="maintainers@tensegrity-mpc.invalid">tensegrity_mpc maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-can</exec_depend>
  <exec_depend>python3-canopen</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <!-- Not (yet) in rosdep: install with pip (see requirements.txt): daqp, proxsuite, cantools, rosbags, mcap. -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-xdist</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
