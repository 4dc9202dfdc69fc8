# The ROS 2 package gated_vla_msgs. Its package.xml and this file live in msg/ beside the
# .msg files, so colcon finds it there; launch_scripts/build_msgs.sh builds it with
# pip-installed tooling only.
cmake_minimum_required(VERSION 3.8)
project(gated_vla_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(action_msgs REQUIRED)

# Interface paths are "base:relative" tuples: rosidl wants them under a msg/ directory
# of the base, and the base here is the repository root.
get_filename_component(_base "${CMAKE_CURRENT_SOURCE_DIR}/.." ABSOLUTE)
rosidl_generate_interfaces(${PROJECT_NAME}
  "${_base}:msg/Action.msg"
  "${_base}:msg/ActionChunk.msg"
  "${_base}:msg/CacheDiagnostics.msg"
  # rosidl wants an action under a directory named action/: msg/action/ here.
  "${CMAKE_CURRENT_SOURCE_DIR}:action/RunPolicy.action"
  DEPENDENCIES std_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
