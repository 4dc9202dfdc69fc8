# Sourced from the repository root: makes the LIBERO venv ($LIBERO_VENV, default
# .venv-libero) ready for the LIBERO bridge and its test: LIBERO, rclpy and the message
# tooling (launch_scripts/libero_venv.sh), and gated_vla_msgs built for that venv in
# $GATED_VLA_LIBERO_MSGS_DIR (default build/gated_vla_msgs-libero), again when msg/ changes.
# Idempotent: seconds when everything is there; from scratch 2 min 23 s (pip cache warm).
export LIBERO_VENV=${LIBERO_VENV:-$(pwd)/.venv-libero}
export GATED_VLA_LIBERO_MSGS_DIR=${GATED_VLA_LIBERO_MSGS_DIR:-$(pwd)/build/gated_vla_msgs-libero}
# LIBERO, rclpy and the message tooling, reinstalled when their lists change.
. launch_scripts/libero_venv.sh
_lb_stale=1
if [ -f "$GATED_VLA_LIBERO_MSGS_DIR/.built" ]; then
    _lb_stale=0
    for _lb_f in msg/*.msg msg/action/* msg/CMakeLists.txt msg/package.xml; do
        [ "$_lb_f" -nt "$GATED_VLA_LIBERO_MSGS_DIR/.built" ] && _lb_stale=1
    done
fi
if ((_lb_stale)); then
    ROS_VENV=$LIBERO_VENV launch_scripts/build_msgs.sh "$GATED_VLA_LIBERO_MSGS_DIR" >&2
    touch "$GATED_VLA_LIBERO_MSGS_DIR/.built"
fi
unset _lb_stale _lb_f
