#!/bin/bash
# The whole test suite N times in a row on a loaded machine, as issue 15 asks of it: two busy
# loops occupy both cores, and each run is started under nohup (SIGINT and SIGHUP inherited
# as ignored). Stops at the first failing run; ends only the busy loops it started.
#
#   bash test/loaded_suite.sh [N]      (from a checkout set up with `make setup`; default N=3)
#
# Each run's output is in loaded_run<i>.log in the checkout.
set -u
cd "$(dirname "$0")/.."
N=${1:-3}
python3 -c 'while 1: pass' & L1=$!
python3 -c 'while 1: pass' & L2=$!
trap 'kill $L1 $L2 2>/dev/null' EXIT
echo "busy loops $L1 $L2"
rc=0
for i in $(seq 1 "$N"); do
  echo "=== run $i start $(date +%T) load $(cut -d' ' -f1-3 /proc/loadavg)"
  bash -c 'trap "" INT HUP; exec nohup .venv/bin/python -m pytest -q -p no:cacheprovider' \
    > "loaded_run$i.log" 2>&1
  rc=$?
  echo "=== run $i rc=$rc end $(date +%T): $(tail -1 "loaded_run$i.log")"
  [ "$rc" -ne 0 ] && break
done
exit "$rc"
