#!/usr/bin/env bash
# Installs what torquewatch needs from Debian (12) when it is missing: Python's venv and headers,
# a C++ compiler and CMake (for the compiled kernels), and EGL/Mesa for MuJoCo's headless renderer
# (the demo's image of the arm). With --ros (or TORQUEWATCH_ROS=1) also ROS 1 from Debian's packages
# (ros-core, rospy, rosbag and the message packages) for the live node `torquewatch ros`; CI passes it.
# Called by the Makefile; safe to re-run.
set -euo pipefail
ros=${TORQUEWATCH_ROS:-0}
if [ "${1:-}" = "--ros" ]; then ros=1; shift; fi
python=${1:-python3.11}
missing=()
command -v "$python" >/dev/null 2>&1 || missing+=(python3 python3-venv python3-dev)
if command -v "$python" >/dev/null 2>&1; then
  "$python" -c "import venv, ensurepip" >/dev/null 2>&1 || missing+=(python3-venv)
  "$python" -c "import sysconfig, os, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h')))" \
    || missing+=(python3-dev)
fi
command -v g++ >/dev/null 2>&1 || missing+=(g++)
command -v cmake >/dev/null 2>&1 || missing+=(cmake)
command -v make >/dev/null 2>&1 || missing+=(make)
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libEGL.so.1 ' || missing+=(libegl1)
have_lib 'libEGL_mesa.so.0 ' || missing+=(libegl-mesa0)
have_lib 'libOpenGL.so.0 ' || missing+=(libopengl0)
have_lib 'libGL.so.1 ' || missing+=(libgl1)
[ -e /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so ] || [ -e /usr/lib/aarch64-linux-gnu/dri/swrast_dri.so ] \
  || missing+=(libgl1-mesa-dri)
if [ "$ros" = "1" ]; then
  command -v roscore >/dev/null 2>&1 || missing+=(ros-core)
  for module in rospy rosbag genpy sensor_msgs geometry_msgs std_msgs visualization_msgs diagnostic_msgs; do
    [ -d "/usr/lib/python3/dist-packages/$module" ] || missing+=("python3-${module//_/-}")
  done
fi
[ ${#missing[@]} -eq 0 ] && exit 0
echo "torquewatch: installing Debian packages: ${missing[*]}" >&2
if [ "$(id -u)" -eq 0 ]; then sudo=""; elif command -v sudo >/dev/null 2>&1; then sudo="sudo"; else
  echo "torquewatch: need root (or sudo) to run: apt-get install -y ${missing[*]}" >&2; exit 1
fi
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
