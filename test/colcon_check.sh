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
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( 101 + $$ % 100 ))}"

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
test -x install/drift_observer/lib/drift_observer/drift_observer_node
test -f install/drift_observer/share/drift_observer/config/drift_observer.yaml
test -f install/drift_observer/share/ament_index/resource_index/packages/drift_observer

echo "== colcon test"
colcon test --packages-select drift_observer --event-handlers console_direct- \
    --pytest-args test/test_estimator.py test/test_persistence.py test/test_node_core.py \
    test/test_param_client.py -q -p no:cacheprovider
echo "== colcon test-result"
colcon test-result --verbose
