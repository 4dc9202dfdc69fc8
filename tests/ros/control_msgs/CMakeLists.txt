# control_msgs' GripperCommand (message and action), the part of ros-controls/control_msgs
# the node's gripper_action client speaks, built for the rclpy tests: control_msgs has no
# PyPI wheel. A robot's stack has the real package; this one is never installed there.
cmake_minimum_required(VERSION 3.8)
project(control_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/GripperCommand.msg"
  "action/GripperCommand.action"
  DEPENDENCIES action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
