#!/usr/bin/env bash
# Run `make test` N times in a row while another process keeps every core busy (issue 16, item 5).
#
#     bash tools/test_under_load.sh [N]        # N defaults to 10
#
# The load is one busy-looping python process per core (nproc), at normal priority, started
# before the first run and stopped after the last. Each run's pytest summary line and its pass or
# fail go to stdout; the full output of run k to $LOG_DIR/run-k.log (default /tmp/hicdev-under-load).
# Exit status 0 only if every run passed.
set -u
N="${1:-10}"
LOG_DIR="${LOG_DIR:-/tmp/hicdev-under-load}"
mkdir -p "$LOG_DIR"
cd "$(dirname "$0")/.."

CORES="$(nproc)"
LOADERS=()
for _ in $(seq "$CORES"); do
  python3 -c 'while True: pass' &
  LOADERS+=("$!")
done
stop_load() { kill "${LOADERS[@]}" 2>/dev/null; wait "${LOADERS[@]}" 2>/dev/null; }
trap stop_load EXIT
echo "load: ${#LOADERS[@]} busy processes on $CORES cores (pids ${LOADERS[*]})"

passed=0
for k in $(seq "$N"); do
  t0=$(date +%s)
  if make test > "$LOG_DIR/run-$k.log" 2>&1; then
    verdict=PASS
    passed=$((passed + 1))
  else
    verdict=FAIL
  fi
  summary="$(grep -E '^(=+ )?[0-9]+ (passed|failed)|^FAILED|^ERROR' "$LOG_DIR/run-$k.log" | tr '\n' ' ')"
  echo "run $k/$N: $verdict in $(( $(date +%s) - t0 )) s: $summary"
done
echo "$passed of $N runs passed under load (logs in $LOG_DIR)"
[ "$passed" -eq "$N" ]
