#!/usr/bin/env bash
# Idempotent set-up of a fresh machine: apt packages, the .venv, the pinned Python set and
# this package (editable). Safe to run again; it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

# Open3D's CPU wheel links libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
stamp=.venv/.requirements.sha
want=$(cat requirements.txt requirements-dev.txt setup.py | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  .venv/bin/python -m pip install -q --disable-pip-version-check -r requirements-dev.txt 2>&1 | grep -v "^WARNING: Location" || true
  .venv/bin/python -m pip install -q --disable-pip-version-check --no-deps -e . 2>&1 | grep -v "^WARNING: Location" || true
  .venv/bin/python -c "import torch, open3d, rclpy, rosbags, cvsd_model" 
  echo "$want" > "$stamp"
fi

# --- ROS 2 Jazzy packages no wheel provides (tf2_ros, the `ros2` command, launch) ---
# Built from ../shared/ros into .ros/ (ignored), exactly per ../shared/ros/README.md. Skipped
# when the stamp below matches (a second run takes under a second); without
# ../shared/ros the node runs without TF features and tests that need tf2_ros skip.
ROS_SRC=${CVSD_ROS_SOURCES:-../shared/ros}   # the variable only to try the skip
ROS_RECIPE="merge-install rpath-origin v1"  # bump to force a rebuild
if [ ! -d "$ROS_SRC" ]; then
  echo "bootstrap: $ROS_SRC not found: tf2_ros, ros2 and launch not built (the node runs without TF features)"
else
  ros_stamp=.ros/install/.sources.sha
  # Keyed on what the build uses: the sources, the pins of the ROS wheels, build tools and numpy
  # (its include path), the Python version and this checkout's path (scripts' shebangs).
  ros_want=$( { (cd "$ROS_SRC" && find . -type f -print0 | LC_ALL=C sort -z | xargs -0 sha256sum);
               grep -hiE '^(ros-|colcon-|setuptools|osrf-pycommon|psutil|numpy|catkin|empy|lark)' requirements.txt requirements-dev.txt;
               .venv/bin/python -V; echo "$ROS_RECIPE $(pwd)"; } | sha256sum | cut -d' ' -f1)
  if [ "$(cat "$ros_stamp" 2>/dev/null)" != "$ros_want" ]; then
    venv=$(pwd)/.venv
    # The wheels' CMake exports name the include paths of the machine that built them
    # (/opt/python/cpXY-cpXY/...): point them at this venv's Python and numpy headers.
    py_inc=$(.venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['include'])")
    np_inc=$(.venv/bin/python -c "import numpy; print(numpy.get_include())")
    grep -rlZ --include='*.cmake' "/opt/python/" .venv/share 2>/dev/null | xargs -0 -r sed -i -E \
      -e "s#/opt/python/cp[0-9]+-cp[0-9]+/lib/python[0-9.]+/site-packages/numpy/_core/include#${np_inc}#g" \
      -e "s#/opt/python/cp[0-9]+-cp[0-9]+/include/python[0-9.]+#${py_inc}#g"
    rm -rf .ros/build .ros/install; mkdir -p .ros
    echo "bootstrap: building $ROS_SRC into .ros/install (about 3-5 min on 2 cores, once)"
    start=$(date +%s)
    # RPATH: libraries find each other inside the install from lib/ and lib/pythonX.Y/site-packages/PKG/,
    # so importing tf2_py needs no LD_LIBRARY_PATH set at process start.
    if ! ( export PATH="$venv/bin:$PATH" AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
           unset PYTHONPATH
           "$venv/bin/colcon" --log-base .ros/log build --merge-install --base-paths "$ROS_SRC" \
             --build-base .ros/build --install-base .ros/install \
             --cmake-args -DBUILD_TESTING=OFF "-DPython3_EXECUTABLE=$venv/bin/python" \
             '-DCMAKE_INSTALL_RPATH=$ORIGIN;$ORIGIN/../../..' ) > .ros/build.log 2>&1; then
      tail -40 .ros/build.log
      echo "bootstrap: building $ROS_SRC failed (full log: .ros/build.log, .ros/log)" >&2
      exit 1
    fi
    echo "$ros_want" > "$ros_stamp"
    echo "bootstrap: built $ROS_SRC in $(( $(date +%s) - start )) s"
  fi
  # Every .venv Python sees the install (scripts/venv_ros_overlay.py says how and why).
  site=$(.venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
  sed "s#@INSTALL@#$(pwd)/.ros/install#" scripts/venv_ros_overlay.py > .ros/cvsd_ros_overlay.py
  cmp -s .ros/cvsd_ros_overlay.py "$site/cvsd_ros_overlay.py" || cp .ros/cvsd_ros_overlay.py "$site/cvsd_ros_overlay.py"
  [ -f "$site/cvsd_ros_overlay.pth" ] || echo "import cvsd_ros_overlay" > "$site/cvsd_ros_overlay.pth"
fi
