#!/usr/bin/env bash
# rosdep's view of package.xml, offline, against a local clone of ros/rosdistro:
#   ROSDISTRO=/path/to/rosdistro bash scripts/check_rosdep.sh
# Installs rosdep (pip, pinned) into a throw-away venv, points it at the clone's
# rosdep/base.yaml, rosdep/python.yaml and jazzy/distribution.yaml (no network), and prints
# `rosdep keys` and `rosdep install --simulate --os=ubuntu:noble` for this package, first
# plain, then with rosdep/iabc_ros.yaml registered and IABC_ROSDEP_PIP_KEYS=1. Exit status
# non-zero if a key does not resolve. test/test_package.py checks the same statically.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
RD="${ROSDISTRO:?set ROSDISTRO to a clone of https://github.com/ros/rosdistro}"
GIT=(git -C "$RD"); [ -d "$RD/.git" ] || GIT=(git --git-dir="$RD")
T="$(mktemp -d)"; trap 'rm -rf "$T"' EXIT
python3 -m venv "$T/venv"
"$T/venv/bin/pip" install -q --disable-pip-version-check rosdep==0.27.0 > "$T/pip.log" 2>&1 \
    || { tail "$T/pip.log" >&2; exit 1; }
mkdir -p "$T/rosdistro" "$T/home/sources.list.d"
"${GIT[@]}" archive HEAD index-v4.yaml rosdep jazzy | tar -x -C "$T/rosdistro"
echo "rosdistro $("${GIT[@]}" log -1 --format='%h %ad' --date=short)"
"$T/venv/bin/python" - "$T/rosdistro/index-v4.yaml" <<'PY'
import sys, yaml
p = sys.argv[1]; d = yaml.safe_load(open(p))
d["distributions"] = {"jazzy": {k: v for k, v in d["distributions"]["jazzy"].items()
                                if k != "distribution_cache"}}
yaml.safe_dump(d, open(p, "w"))
PY
printf 'yaml file://%s/rosdistro/rosdep/base.yaml\nyaml file://%s/rosdistro/rosdep/python.yaml\n' \
    "$T" "$T" > "$T/home/sources.list.d/20-default.list"
export HOME="$T/home" ROSDEP_SOURCE_PATH="$T/home/sources.list.d" ROS_DISTRO=jazzy \
    ROSDISTRO_INDEX_URL="file://$T/rosdistro/index-v4.yaml"
R="$T/venv/bin/rosdep"
for pipkeys in 0 1; do
    if [ "$pipkeys" = 1 ]; then
        printf 'yaml file://%s/rosdep/iabc_ros.yaml\n' "$ROOT" > "$T/home/sources.list.d/50-iabc_ros.list"
    fi
    "$R" update --rosdistro jazzy > /dev/null 2>&1
    echo "== IABC_ROSDEP_PIP_KEYS=$pipkeys: rosdep keys"
    IABC_ROSDEP_PIP_KEYS=$pipkeys "$R" keys --from-paths "$ROOT" --ignore-src | sort | tr '\n' ' '
    echo
    echo "== IABC_ROSDEP_PIP_KEYS=$pipkeys: rosdep install --simulate --os=ubuntu:noble"
    IABC_ROSDEP_PIP_KEYS=$pipkeys "$R" install --simulate --from-paths "$ROOT" --ignore-src \
        --os=ubuntu:noble --rosdistro=jazzy -y
done
