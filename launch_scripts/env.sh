# Source me: puts the ROS venv and the built gated_vla_msgs on the paths rclpy needs.
#   ROS_VENV=.venv-ros . launch_scripts/env.sh
_gv_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
_gv_venv=$(realpath "${ROS_VENV:-$_gv_root/.venv-ros}")
_gv_msgs=${GATED_VLA_MSGS_DIR:-$_gv_root/build/gated_vla_msgs}/install
# shellcheck disable=SC1091
. "$_gv_venv/bin/activate"
_gv_site=$(echo "$_gv_msgs"/lib/python3*/site-packages)
export PYTHONPATH=$_gv_site${PYTHONPATH:+:$PYTHONPATH}
export LD_LIBRARY_PATH=$_gv_msgs/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
export AMENT_PREFIX_PATH=$_gv_msgs:$_gv_venv
unset _gv_root _gv_venv _gv_msgs _gv_site
