# Sourced from the repository root: the venv with rclpy and the message tooling from PyPI
# ($ROS_VENV, default .venv-ros), installed from tests/ros/requirements.txt when it changed.
export ROS_VENV=${ROS_VENV:-$(pwd)/.venv-ros}
if [ ! -x "$ROS_VENV/bin/python" ]; then
    python3 -m venv "$ROS_VENV"
fi
if ! cmp -s tests/ros/requirements.txt "$ROS_VENV/.gated_vla_requirements"; then
    "$ROS_VENV/bin/pip" install --quiet --disable-pip-version-check -r tests/ros/requirements.txt
    cp tests/ros/requirements.txt "$ROS_VENV/.gated_vla_requirements"
fi
