#!/usr/bin/env bash
# Install ROS 1 (Noetic-era 1.15/1.16) from Debian's own packages, for lineslam's ROS node and
# its integration tests. Idempotent and non-interactive; returns at once when all is installed.
#
#   bash .ci/install-ros.sh            # the headless set the node and the tests need
#   bash .ci/install-ros.sh --rviz     # also rviz and a display stack (Xvfb, xwd, ImageMagick)
#                                      # for lineslam.rviz and its screenshot test
#
# Debian ships ROS 1 as ordinary packages (no /opt/ros, no setup.bash to source): roscore,
# rosbag, roslaunch in /usr/bin, Python modules in /usr/lib/python3/dist-packages, packages
# under /usr/share. A venv made with `/usr/bin/python3 -m venv --system-site-packages` imports
# them next to its own numpy.
set -euo pipefail

packages=(
  ros-core                   # roscore, rosmaster, rosout, rosbag, roslaunch, rostopic, rosnode
  rosbash                    # rosrun
  python3-rospy
  python3-rosbag
  python3-roslaunch
  python3-tf2-ros
  python3-tf2-msgs
  python3-std-msgs
  python3-geometry-msgs
  python3-sensor-msgs
  python3-nav-msgs
  python3-visualization-msgs
)
if [[ "${1:-}" == "--rviz" ]]; then
  packages+=(rviz xvfb xauth x11-apps imagemagick)
fi

missing=()
for pkg in "${packages[@]}"; do
  status=$(dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null || true)
  if [[ "$status" != "install ok installed" ]]; then
    missing+=("$pkg")
  fi
done

if [[ ${#missing[@]} -eq 0 ]]; then
  echo "install-ros: packages already installed"
  exit 0
fi

SUDO=()
if [[ $(id -u) -ne 0 ]]; then
  SUDO=(sudo)
fi

echo "install-ros: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
"${SUDO[@]}" apt-get update -q
"${SUDO[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}"
echo "install-ros: done"
