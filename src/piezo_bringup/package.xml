<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>piezo_bringup</name>
  <version>0.1.0</version>
  <description>Launch files, parameter YAML, the in-process runner, the paper experiments and the bag recorder for the piezo stage graph.</description>
  <maintainer email="maintainers@piezo-stage.org">Piezo stage maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>piezo_interfaces</exec_depend>
  <exec_depend>piezo_common</exec_depend>
  <exec_depend>piezo_compensation</exec_depend>
  <exec_depend>piezo_sim</exec_depend>
  <exec_depend>piezo_stage_driver</exec_depend>
  <exec_depend>piezo_runtime</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
