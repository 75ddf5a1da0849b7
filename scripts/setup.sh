#!/usr/bin/env bash
# One-command setup of iabc_ros on a Debian/Ubuntu machine (as root, or a user with sudo):
#   bash scripts/setup.sh && .venv/bin/iabc demo
# 1. system libraries Open3D / the ROS wheels need (apt, only if missing),
# 2. .venv (python >= 3.10; PYTHON=/path/to/python3 to choose one),
# 3. the pinned requirements.txt (ROS 2 Jazzy from the ros-jazzy-* PyPI wheels),
# 4. iabc_ros itself, editable, so .venv/bin/iabc follows the source tree,
# 5. its kernels compiled ahead of time (iabc build-kernels, ~1 min; optional).
# Idempotent: re-running only redoes what is missing. Full pip output: .venv/setup.log.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv"
PYTHON="${PYTHON:-python3}"
APT_PACKAGES=(libgl1 libusb-1.0-0 libgomp1)
export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_PROGRESS_BAR=off PIP_NO_INPUT=1
START=$SECONDS

log() { printf '[setup] %s\n' "$*"; }
die() { printf '[setup] error: %s\n' "$*" >&2; exit 1; }

# run_logged "what" cmd...: one progress line; the full output goes to $LOG, its tail to
# stderr when the command fails.
LOG="$(mktemp "${TMPDIR:-/tmp}/iabc_setup.XXXXXX")"
trap 'rm -f "$LOG"' EXIT
run_logged() {
    local what="$1"; shift
    local t0=$SECONDS
    log "$what ..."
    if ! "$@" >>"$LOG" 2>&1; then
        tail -n 40 "$LOG" >&2
        die "$what failed (command: $*)"
    fi
    log "$what: done ($((SECONDS - t0)) s)"
}

version_ok='import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)'
die_old_python() {
    die "Python >= 3.10 required, $PYTHON is $("$PYTHON" -c 'import platform; print(platform.python_version())' 2>&1 || echo unknown); set PYTHON=/path/to/python3.10+"
}

# --- 1. system packages -------------------------------------------------------------
is_installed() {
    [ "$(dpkg-query -W -f='${db:Status-Status}' "$1" 2>/dev/null)" = "installed" ]
}
if command -v dpkg-query >/dev/null 2>&1; then
    missing=()
    for pkg in "${APT_PACKAGES[@]}"; do is_installed "$pkg" || missing+=("$pkg"); done
    # A bare Debian/Ubuntu python3 cannot create venvs without python3-venv (ensurepip).
    if ! command -v "$PYTHON" >/dev/null 2>&1; then
        [ "$PYTHON" = python3 ] || die "PYTHON=$PYTHON not found"
        missing+=(python3 python3-venv)
    elif ! "$PYTHON" -c "$version_ok" >/dev/null 2>&1; then
        die_old_python
    elif ! "$PYTHON" -c 'import ensurepip, venv' >/dev/null 2>&1; then
        case "$(command -v "$PYTHON")" in
            /usr/bin/*) missing+=("python3-venv");;
            *) die "$PYTHON has no ensurepip/venv module; install it, or choose another interpreter with PYTHON=...";;
        esac
    fi
    if [ "${#missing[@]}" -gt 0 ]; then
        if [ "$(id -u)" -eq 0 ]; then SUDO=();
        elif command -v sudo >/dev/null 2>&1; then SUDO=(sudo);
        else die "missing system packages (${missing[*]}) and not root and no sudo; install them first"; fi
        export DEBIAN_FRONTEND=noninteractive
        run_logged "apt-get update" "${SUDO[@]}" apt-get update -q
        run_logged "apt-get install ${missing[*]}" \
            "${SUDO[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}"
    else
        log "system packages present: ${APT_PACKAGES[*]}"
    fi
else
    log "warning: no dpkg (not Debian/Ubuntu?); make sure ${APT_PACKAGES[*]} or their equivalents are installed"
fi

# --- 2. virtual environment ---------------------------------------------------------
command -v "$PYTHON" >/dev/null 2>&1 || die "$PYTHON not found: install Python >= 3.10"
"$PYTHON" -c "$version_ok" 2>/dev/null || die_old_python
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "$version_ok" 2>/dev/null \
        && "$VENV/bin/python" -m pip --version >/dev/null 2>&1; then
    log "reusing $VENV ($("$VENV/bin/python" -c 'import platform; print(platform.python_version())'))"
else
    if [ -e "$VENV" ]; then log "$VENV is broken or too old; recreating it"; rm -rf "$VENV"; fi
    run_logged "creating $VENV with $("$PYTHON" -c 'import sys; print(sys.executable, sys.version.split()[0])')" \
        "$PYTHON" -m venv "$VENV"
fi
VPY="$VENV/bin/python"
PIP=("$VPY" -m pip --no-input)

# --- 3. pinned dependencies ---------------------------------------------------------
run_logged "upgrading pip" "${PIP[@]}" install --upgrade pip
run_logged "installing requirements.txt (first run: several minutes)" \
    "${PIP[@]}" install -r "$ROOT/requirements.txt"

# --- 4. the package itself (editable) -----------------------------------------------
run_logged "installing iabc_ros (editable)" "${PIP[@]}" install --no-deps -e "$ROOT"

# --- check ---------------------------------------------------------------------------
[ -x "$VENV/bin/iabc" ] || die "$VENV/bin/iabc was not created"
run_logged "checking imports (numpy, scipy, sklearn, open3d, rosbags, skops, numba, rclpy, iabc_ros)" \
    "$VPY" -c 'import numpy, scipy, sklearn, open3d, rosbags, skops, yaml, numba, rclpy, sensor_msgs.msg, std_srvs.srv, diagnostic_msgs.msg, geometry_msgs.msg, iabc_ros'
# --- 5. the kernels compiled ahead of time (optional: Numba's JIT serves without them) ---
if "$VENV/bin/iabc" -q build-kernels --check >/dev/null 2>&1; then
    log "kernels compiled ahead of time: up to date"
elif ! "$VENV/bin/iabc" -q build-kernels >>"$LOG" 2>&1; then
    log "warning: the kernels could not be compiled ahead of time (.venv/setup.log); Numba's JIT serves instead (~1 s more CPU at every start-up)"
else
    log "kernels compiled ahead of time (iabc build-kernels): done"
fi
cp "$LOG" "$VENV/setup.log" 2>/dev/null || true
log "ready in $((SECONDS - START)) s: .venv/bin/iabc demo   |   tests: .venv/bin/python -m pytest -q"
"$VPY" -c 'import tf2_msgs.msg' >/dev/null 2>&1 \
    || log "optional: bash scripts/build_tf2_msgs.sh (tf2_msgs for /tf_static; cmake and a C++ compiler)"
