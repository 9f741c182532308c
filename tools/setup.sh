#!/usr/bin/env bash
# make setup: build the whole environment in .venv from nothing, idempotently.
#   1. .venv with Python 3.11 (PYTHON=... to choose the interpreter)
#   2. torch==2.13.0 first (the CPU build on local disk; any other spec would fetch a CUDA build)
#   3. ROS 2 Kilted wheels, test tools and the project (editable), all versions from requirements/constraints.txt
#   4. Debian packages for some tests (chromium, opencv-data), when missing and root
#   5. evo's published trajectory files for the evaluation tests (tools/fetch_evo_testdata.sh, pinned sdist + sha256)
#   6. genie4d_msgs (msg_defs/) built with plain CMake into the venv prefix;
#      tf2_msgs (msg_compat/) likewise, only when no tf2_msgs is importable
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PYTHON=${PYTHON:-python3.11}
VENV=${VENV:-$ROOT/.venv}
PY=$VENV/bin/python
PIP=("$PY" -m pip --disable-pip-version-check --no-input -q)
export HOME=${HOME:-$ROOT/.home}

# pip warns about every optional local index folder this machine lacks; that noise hides real errors.
pip_() { "${PIP[@]}" "$@" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2); }

step() { printf '\n[genie4d setup] %s\n' "$*"; }

if [ ! -x "$PY" ]; then
  command -v "$PYTHON" >/dev/null || { echo "genie4d setup: $PYTHON not found; install Python 3.11 or set PYTHON=" >&2; exit 1; }
  step "creating $VENV with $($PYTHON --version)"
  "$PYTHON" -m venv "$VENV"
fi

if ! "$PY" -c 'import torch, sys; sys.exit(torch.__version__.split("+")[0] != "2.13.0")' 2>/dev/null; then
  step "installing torch==2.13.0 (CPU build)"
  pip_ install torch==2.13.0
fi

step "installing ROS 2 Kilted wheels, tools and genie4d (editable)"
pip_ install -c requirements/constraints.txt -r requirements/ros-pypi.txt -r requirements/dev.txt -e .

build_interfaces() {  # $1 = source folder, $2 = build folder name
  step "building $(basename "$1") into the venv"
  local log="$ROOT/build/$2.log"
  mkdir -p "$ROOT/build"
  if ! (export PATH="$VENV/bin:$PATH" CMAKE_PREFIX_PATH="$VENV" AMENT_PREFIX_PATH="$VENV"
        cmake -S "$1" -B "$ROOT/build/$2" -DCMAKE_BUILD_TYPE=Release -DCMAKE_INSTALL_PREFIX="$VENV" \
              -DPython3_EXECUTABLE="$PY" -DBUILD_TESTING=OFF &&
        cmake --build "$ROOT/build/$2" -j"$(nproc)" &&
        cmake --install "$ROOT/build/$2") >"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "genie4d setup: building $1 failed; full log in $log" >&2
    exit 1
  fi
}

# Import checks run with a clean AMENT_PREFIX_PATH so that a sourced ROS install does not hide the venv's state.
if ! "$PY" -c 'import tf2_msgs.msg' 2>/dev/null || [ -f "$VENV/share/tf2_msgs/genie4d_compat" ]; then
  build_interfaces msg_compat/tf2_msgs tf2_msgs
  touch "$VENV/share/tf2_msgs/genie4d_compat"   # marks our build so later runs keep it up to date
fi
build_interfaces msg_defs genie4d_msgs

# Debian packages some tests use: headless Chromium (the phone web client in a real browser) and opencv-data
# (OpenCV's Haar cascade for face blurring: opencv-python 5 ships none). Installed when missing and we are root;
# without them those tests skip with a reason. GENIE4D_SKIP_APT=1 skips this step.
APT_PKGS=(chromium opencv-data)
mkdir -p "$ROOT/build"
missing=()
for pkg in "${APT_PKGS[@]}"; do dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg"); done
if [ "${#missing[@]}" -gt 0 ] && [ "${GENIE4D_SKIP_APT:-0}" != 1 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    step "installing Debian packages: ${missing[*]}"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
       "${missing[@]}") >"$ROOT/build/apt.log" 2>&1 || echo "genie4d setup: apt-get failed (see build/apt.log); the browser and face-blur tests will skip" >&2
  else
    echo "genie4d setup: not root: install ${missing[*]} yourself for the browser and face-blur tests" >&2
  fi
fi

step "fetching evo's real trajectory files (test oracle data) into build/evo_testdata"
PIP="$PY -m pip" bash tools/fetch_evo_testdata.sh "$ROOT/build/evo_testdata"

"$PY" -c 'import genie4d_msgs.msg, tf2_msgs.msg, rclpy' || { echo "genie4d setup: message packages do not import" >&2; exit 1; }
step "done: $VENV ($("$PY" --version))"
