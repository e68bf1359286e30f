<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>piezo_runtime</name>
  <version>0.1.0</version>
  <description>The fast loop of a piezo stage: read the ADC, step the controller, write the DAC at a fixed rate in one real-time thread or process (the driver's core and the compensation's control loop composed), its sample ring, batch publishing and loop-process boundary.</description>
  <maintainer email="maintainers@piezo-stage.org">Piezo stage maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>piezo_interfaces</exec_depend>
  <exec_depend>piezo_common</exec_depend>
  <exec_depend>piezo_compensation</exec_depend>
  <exec_depend>piezo_stage_driver</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
