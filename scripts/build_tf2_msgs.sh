#!/usr/bin/env bash
# tf2_msgs/msg/TFMessage for a venv of ros-jazzy-* PyPI wheels (they have no tf2 packages), so
# that the compensation node can publish /tf_static there:
#   bash scripts/build_tf2_msgs.sh            (after scripts/setup.sh; .venv, or VENV=/path)
# Builds scripts/tf2_msgs (TFMessage only, the real type name and hash) with colcon, ament_cmake
# and the PyPI rosidl generators (requirements-dev.txt + requirements-build.txt) straight into
# the venv prefix, where the wheels' own messages live: no environment variables afterwards.
# Needs cmake >= 3.21 and a C/C++ compiler (installed with apt when missing and allowed).
# Does nothing when tf2_msgs is already importable (a ROS 2 install: never build it there).
# .ci/run runs it before the tests, so that /tf_static is tested over DDS. Output: its log.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$(cd "${VENV:-$ROOT/.venv}" && pwd)"
VPY="$VENV/bin/python"
export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INPUT=1 PIP_PROGRESS_BAR=off
export HOME="${HOME:-/tmp}"
START=$SECONDS
log() { printf '[tf2_msgs] %s\n' "$*"; }
die() { printf '[tf2_msgs] error: %s\n' "$*" >&2; exit 1; }

[ -x "$VPY" ] || die "$VPY not found: run scripts/setup.sh first"
# the type support libraries must load, not only the Python module (without them,
# create_publisher fails with UnsupportedTypeSupport)
check='from rclpy.type_support import check_for_type_support; from tf2_msgs.msg import TFMessage; check_for_type_support(TFMessage)'
if "$VPY" -c "$check" >/dev/null 2>&1; then
    log "tf2_msgs is importable in $VENV: nothing to build"
    exit 0
fi

# --- compilers and cmake ---------------------------------------------------------------
cmake_ok() {
    command -v cmake >/dev/null 2>&1 && [ "$(printf '%s\n3.21\n' \
        "$(cmake --version | awk 'NR==1 {print $3}')" | sort -V | head -n1)" = 3.21 ]
}
missing=()
cmake_ok || missing+=(cmake)
command -v cc >/dev/null 2>&1 || missing+=(gcc)
command -v c++ >/dev/null 2>&1 || missing+=(g++)
if [ "${#missing[@]}" -gt 0 ]; then
    if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
        log "installing ${missing[*]} (apt)"
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
            "${missing[@]}" > /dev/null || die "apt-get install ${missing[*]} failed"
    else
        die "needs ${missing[*]} (cmake >= 3.21, a C and a C++ compiler)"
    fi
    cmake_ok || die "cmake >= 3.21 needed, found $(cmake --version | head -n1)"
fi

# --- build tools (pinned) ----------------------------------------------------------------
WS="$(mktemp -d "${TMPDIR:-/tmp}/iabc_tf2_msgs.XXXXXX")"
trap 'rm -rf "$WS"' EXIT
log "installing requirements-dev.txt + requirements-build.txt into $VENV"
if ! "$VPY" -m pip install --no-input -r "$ROOT/requirements-dev.txt" \
        -r "$ROOT/requirements-build.txt" > "$WS/pip.log" 2>&1; then
    tail -n 30 "$WS/pip.log" >&2
    die "pip install of the build tools failed"
fi
[ -x "$VENV/bin/colcon" ] || die "colcon was not installed into $VENV"

# --- build into the venv prefix --------------------------------------------------------
mkdir -p "$WS/src"
cp -r "$ROOT/scripts/tf2_msgs" "$WS/src/tf2_msgs"
cd "$WS"
# the wheels form an ament prefix at the venv root (share/, lib/, include/)
export PATH="$VENV/bin:$PATH" AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV"
export MAKEFLAGS="-j${JOBS:-2}"
log "colcon build (cmake, the rosidl generators; about 10-30 s)"
if ! "$VENV/bin/colcon" build --merge-install --install-base "$VENV" \
        --event-handlers console_direct- console_cohesion- \
        --cmake-args -DBUILD_TESTING=OFF -DPython3_EXECUTABLE="$VPY" \
        -DCMAKE_BUILD_TYPE=Release > "$WS/build.log" 2>&1; then
    tail -n 40 "$WS/build.log" >&2
    die "colcon build of tf2_msgs failed"
fi
# a fresh interpreter: the wheels' bootstrapper puts $VENV/lib on the library path
"$VPY" -c "$check" || die "tf2_msgs was built but its type support does not load"
log "tf2_msgs/msg/TFMessage ready in $VENV ($((SECONDS - START)) s)"
