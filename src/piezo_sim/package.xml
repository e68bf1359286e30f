<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>piezo_sim</name>
  <version>0.1.0</version>
  <description>Simulated piezo nanopositioning stage (DAC, amplifier, asymmetric hysteresis, creep, vibration, strain gauge, ADC) publishing the identified plant in lockstep on /clock.</description>
  <maintainer email="maintainers@piezo-stage.org">Piezo stage maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>piezo_interfaces</exec_depend>
  <exec_depend>piezo_common</exec_depend>
  <exec_depend>piezo_compensation</exec_depend>
  <exec_depend>piezo_stage_driver</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
