#!/usr/bin/env bash
# Builds msgs/ (the ROS 2 interface package platoon_msgs) with rosidl and installs it into
# the venv VENV, whose ROS 2 wheels (tests/requirements.txt) provide the generators, so that
# rclpy can use platoon_msgs. Build files go to BUILD.
#   tests/ros2_peer/build_interfaces.sh VENV BUILD
set -euo pipefail
VENV=$(cd "$1" && pwd)
BUILD=$2
SRC=$(cd "$(dirname "$0")/../../msgs" && pwd)
PY=$VENV/bin/python
# The wheels' exported CMake files name the Python and NumPy headers of the machine that
# built them; point them at this venv's (none left to patch on a rebuild).
INC=$("$PY" -c "import sysconfig; print(sysconfig.get_paths()['include'])")
NP=$("$PY" -c "import numpy; print(numpy.get_include())")
{ grep -rl "/opt/python/cp311-cp311" --include=*.cmake "$VENV/share" || true; } | while read -r f; do
    sed -i "s#/opt/python/cp311-cp311/include/python3.11#$INC#g; s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$NP#g" "$f"
done
export AMENT_PREFIX_PATH=$VENV PATH=$VENV/bin:$PATH
mkdir -p "$BUILD"
LOG=$BUILD/build.log
if ! { cmake -S "$SRC" -B "$BUILD" -DCMAKE_PREFIX_PATH="$VENV" -DCMAKE_INSTALL_PREFIX="$VENV" \
        -DPython3_EXECUTABLE="$PY" -DBUILD_TESTING=OFF \
    && cmake --build "$BUILD" -j2 && cmake --install "$BUILD"; } >"$LOG" 2>&1; then
    tail -40 "$LOG" >&2
    echo "building the platoon_msgs interface package failed (whole log: $LOG)" >&2
    exit 1
fi
"$PY" -c "from platoon_msgs.msg import PlatoonState, PlatoonCommand"
