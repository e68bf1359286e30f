cmake_minimum_required(VERSION 3.16)
project(piezo_interfaces C CXX)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Setpoint.msg"
  "msg/CommandVoltage.msg"
  "msg/Displacement.msg"
  "msg/ControllerState.msg"
  "msg/LearningPeriod.msg"
  "msg/DisplacementBatch.msg"
  "msg/CommandVoltageBatch.msg"
  "msg/ControllerStateBatch.msg"
  "msg/StageSetpoint.msg"
  "msg/StageStateBatch.msg"
  "srv/StartTrajectory.srv"
  "srv/StopTrajectory.srv"
  "srv/LearningTables.srv"
  "srv/StartScan.srv"
  DEPENDENCIES std_msgs
)

# The PyPI Jazzy wheels export *__rosidl_generator_py targets whose include
# directories name the wheel builder's Python (/opt/python/...). CMake refuses
# non-existent include paths on imported targets, so replace the missing entries
# with this machine's Python and numpy headers. On a real ROS install every path
# exists and this loop changes nothing.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
get_property(_imported DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(_target ${_imported})
  if(_target MATCHES "__rosidl_generator_py$")
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(_dirs)
      set(_fixed "")
      set(_replaced FALSE)
      foreach(_dir ${_dirs})
        if(EXISTS "${_dir}")
          list(APPEND _fixed "${_dir}")
        else()
          set(_replaced TRUE)
        endif()
      endforeach()
      if(_replaced)
        list(APPEND _fixed ${Python3_INCLUDE_DIRS} ${Python3_NumPy_INCLUDE_DIRS})
        set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
      endif()
    endif()
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
