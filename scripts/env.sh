# Source this file (bash): the project's venv and, once built, the colcon workspace.
#   source scripts/env.sh
# With ROS 2 Jazzy from apt, source /opt/ros/jazzy/setup.bash first.
_polsun_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
_polsun_venv=${VENV:-$_polsun_root/.venv}
case "$_polsun_venv" in /*) ;; *) _polsun_venv=$_polsun_root/$_polsun_venv ;; esac
# shellcheck disable=SC1091
source "$_polsun_venv/bin/activate"
if [ "${ROS_DISTRO:-}" != jazzy ]; then
  # The wheels install an ament prefix into the venv itself.
  export AMENT_PREFIX_PATH="$_polsun_venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
  export CMAKE_PREFIX_PATH="$_polsun_venv${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
fi
# The real ros2 command line (ros2 launch, lifecycle, ...) for the pip path, once installed into
# the venv with ../shared/ros2-tools/install.sh (apt ROS has it already).
if [ -f "$_polsun_venv/ros2-tools/install/setup.bash" ]; then
  # shellcheck disable=SC1091
  source "$_polsun_venv/ros2-tools/install/setup.bash"
fi
if [ -f "$_polsun_root/install/setup.bash" ]; then
  # shellcheck disable=SC1091
  source "$_polsun_root/install/setup.bash"
fi
# Keep DDS discovery on this machine unless the user has chosen otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
unset _polsun_root _polsun_venv
