<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>piezo_stage_driver</name>
  <version>0.1.0</version>
  <description>Lifecycle driver for a piezo amplifier DAC and strain-gauge ADC (Linux IIO backend), with calibrated conversions, slew limits and a command watchdog.</description>
  <maintainer email="maintainers@piezo-stage.org">Piezo stage maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>piezo_interfaces</exec_depend>
  <exec_depend>piezo_common</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
