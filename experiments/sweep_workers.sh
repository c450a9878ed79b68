# Sourced by the grid scripts (long_grid.sh, long_ablations.sh): two `spread sweep` workers side by
# side, the finished runs archived every 5 minutes. Needs OUT, ARCHIVE and HERE set by the caller.

archive() { python "$HERE/archive_runs.py" "$OUT" "$ARCHIVE" --first-stages > /dev/null || true; }

# wait_pair PID_A PID_B: archive every ARCHIVE_EVERY seconds (5 minutes) until both workers end,
# then once more; looks every 5 seconds, so the next pair starts when this one ends; fails when a
# worker was stopped by a signal (exit >= 128), so a stopped grid does not go on
wait_pair() {
  local a=$1 b=$2 archived=$SECONDS
  while kill -0 "$a" 2>/dev/null || kill -0 "$b" 2>/dev/null; do
    sleep 5
    if (( SECONDS - archived >= ${ARCHIVE_EVERY:-300} )); then archive; archived=$SECONDS; fi
  done
  local ra=0 rb=0
  wait "$a" || ra=$?
  wait "$b" || rb=$?
  archive
  [ $ra -lt 128 ] && [ $rb -lt 128 ]
}
