#!/usr/bin/env bash
# Build and test drift_observer the ROS way, with colcon from PyPI (the venv's `dev` extra),
# in a throw-away workspace: colcon build, colcon test (a fast ROS-free subset), test-result.
# Usage: bash test/colcon_check.sh   (from anywhere; `make colcon` runs it). Exit != 0 on failure.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${VENV:-$repo/.venv}"
export PATH="$venv/bin:$PATH"
# Loopback-only DDS and a domain of this run's own, should anything start a participant.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# The first id in 101..200 whose lock file (drift_observer/io/domain_lock.py) this shell can
# flock; the lock is held on fd 9 until the script exits.
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
    lockdir="${TMPDIR:-/tmp}/drift_observer-ros-domains"
    mkdir -p "$lockdir"
    for id in $(seq 101 200); do
        exec 9>"$lockdir/$id.lock"
        if flock -n 9; then export ROS_DOMAIN_ID=$id; break; fi
        exec 9>&-
    done
    [ -n "${ROS_DOMAIN_ID:-}" ] || { echo "no free ROS_DOMAIN_ID in 101..200" >&2; exit 1; }
fi

command -v colcon >/dev/null || { echo "colcon not found: pip install -e '.[dev]'" >&2; exit 2; }

ws="$(mktemp -d "${TMPDIR:-/tmp}/drift_observer_colcon.XXXXXX")"
trap 'rm -rf "$ws"' EXIT
mkdir -p "$ws/src/drift_observer"
# A copy of the package as a user would have it in src/ (no venv, no build products).
(cd "$repo" && tar --exclude=./.venv --exclude=./.git --exclude=./build --exclude=./install \
    --exclude=./log --exclude='*.egg-info' --exclude=__pycache__ --exclude=.pytest_cache \
    --exclude=.mypy_cache --exclude=.ruff_cache -cf - .) | tar -xf - -C "$ws/src/drift_observer"

cd "$ws"
export COLCON_LOG_PATH="$ws/log"
echo "== colcon build ($ws)"
colcon build --event-handlers console_direct- --packages-select drift_observer

# The installed package must be importable from the install space, with its entry points.
set +u  # the generated setup scripts use unset variables
# shellcheck disable=SC1091
source install/setup.bash
set -u
prefix=install/drift_observer
share=$prefix/share/drift_observer
test -x $prefix/lib/drift_observer/drift_observer_node
test -f $share/config/drift_observer.yaml
test -f $prefix/share/ament_index/resource_index/packages/drift_observer
for f in drift_observer.launch.py drift_observer.launch.xml two_benches.launch.py; do
    cmp "$share/launch/$f" "src/drift_observer/launch/$f"
done
# colcon's own console script, not the wheel-only wrapper (setup.py) that would exec bin/.
if cmp -s $prefix/lib/drift_observer/drift_observer_node \
        src/drift_observer/resource/wheel/drift_observer_node; then
    echo "lib/drift_observer/drift_observer_node is the wheel wrapper, not the entry point" >&2
    exit 1
fi
# What ros2 pkg/run/launch use: the ament index finds the package through AMENT_PREFIX_PATH.
python - <<'PY'
import os
from ament_index_python.packages import get_package_prefix, get_package_share_directory

prefix = os.path.realpath(get_package_prefix("drift_observer"))
assert prefix == os.path.realpath("install/drift_observer"), prefix
share = get_package_share_directory("drift_observer")
assert os.path.isfile(os.path.join(share, "launch", "drift_observer.launch.py")), share
PY
# The installed executable runs the node: a bad parameter is one error line and exit 1.
set +e
out="$($prefix/lib/drift_observer/drift_observer_node --ros-args -p a:=5.0 2>&1)"
rc=$?
set -e
if [ "$rc" -ne 1 ] || ! grep -q "^drift_observer_node: error: invalid parameter" <<<"$out"; then
    echo "installed drift_observer_node: expected exit 1 and one error line, got $rc:" >&2
    echo "$out" >&2
    exit 1
fi

echo "== colcon test"
colcon test --packages-select drift_observer --event-handlers console_direct- \
    --pytest-args test/test_estimator.py test/test_persistence.py test/test_live.py test/test_layers.py \
    test/test_param_client.py -q -p no:cacheprovider
echo "== colcon test-result"
colcon test-result --verbose
