cmake_minimum_required(VERSION 3.16)
project(itrs_msgs C CXX)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/VoxelGrid.msg"
  "msg/Features.msg"
  "msg/Decision.msg"
  "msg/Outcome.msg"
  "srv/Simulate.srv"
  "srv/TrainStep.srv"
  "srv/Reset.srv"
  "srv/ManageNodes.srv"
  "action/Train.action"
  "action/Unload.action"
  DEPENDENCIES std_msgs geometry_msgs
)

# ROS 2 Jazzy from PyPI wheels: the wheels were built under /opt/python/cp311-cp311 and
# their exported *__rosidl_generator_py targets still name that interpreter's include
# directories, which do not exist here, so CMake refuses to generate. Replace those
# paths with this interpreter's own. On a regular ROS install no such path exists and
# this block changes nothing.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
get_directory_property(_itrs_imported_targets IMPORTED_TARGETS)
foreach(_target IN LISTS _itrs_imported_targets)
  get_target_property(_includes ${_target} INTERFACE_INCLUDE_DIRECTORIES)
  if(NOT _includes)
    continue()
  endif()
  set(_kept "")
  set(_had_foreign FALSE)
  foreach(_dir IN LISTS _includes)
    if(_dir MATCHES "^/opt/python/")
      set(_had_foreign TRUE)
    else()
      list(APPEND _kept "${_dir}")
    endif()
  endforeach()
  if(_had_foreign)
    list(APPEND _kept ${Python3_INCLUDE_DIRS} ${Python3_NumPy_INCLUDE_DIRS})
    list(REMOVE_DUPLICATES _kept)
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
