#!/usr/bin/env bash
# Issue 24's lifelong run on real LIBERO on a 2-core CPU: the first 3 tasks of LIBERO-OBJECT with
# the `libero-cpu` preset (64 px, docs/training.md), Sequential and SPREAD, seed 0; then each run's
# final policy through `spread eval` on 20 held-out init states per task (ones neither its tests
# nor its model selection used) and on LIBERO's first 20 official ones. Every finished run and
# evaluation is archived into ARCHIVE; rerun the same command to resume (on a fresh machine too:
# archived runs are skipped, an interrupted one resumes from its checkpoint).
#
# Usage: [METHODS="sequential spread er"] [SEEDS="0"] [BENCH=libero_object] [PRESET=libero-cpu]
#        [EPISODES=20] experiments/libero_cpu.sh [OUT] [ARCHIVE]
#   issue 37's LIBERO arm (docs/findings.md section 0): METHODS="er spread" SEEDS="10 11"
#   experiments/libero_cpu.sh runs/libero37 docs/results/libero37 (ER trains each seed's first
#   stage, SPREAD loads it)
#   OUT      run folders and the demonstration cache (default runs/libero24)
#   ARCHIVE  results.json and eval_*.json of finished runs, kept in the repository
#            (default docs/results/libero24)
# Cost, measured: docs/libero.md ("A lifelong run on LIBERO-OBJECT on a CPU").
set -euo pipefail

OUT="${1:-runs/libero24}"
ARCHIVE="${2:-docs/results/libero24}"
read -r -a METHODS <<< "${METHODS:-sequential spread}"
read -r -a SEEDS <<< "${SEEDS:-0}"
BENCH="${BENCH:-libero_object}"
PRESET="${PRESET:-libero-cpu}"
EPISODES="${EPISODES:-20}"
HERE="$(cd "$(dirname "$0")" && pwd)"
export MUJOCO_GL="${MUJOCO_GL:-egl}"

mkdir -p "$OUT" "$ARCHIVE"
python "$HERE/archive_runs.py" --restore "$OUT" "$ARCHIVE"   # a fresh machine: skip what is archived, resume what was running

# one run at a time with the whole machine, Sequential first: it trains the first stage that SPREAD
# then loads (spread/training/first_stage.py); each run is archived as soon as it finishes, and all
# runs are trained before any is evaluated, so a cut-off session still has every success matrix
for method in "${METHODS[@]}"; do
  spread sweep --benchmarks "$BENCH" --algos "$method" --seeds "${SEEDS[@]}" --preset "$PRESET" --out "$OUT" \
    --backend sequential --no-report
  python "$HERE/archive_runs.py" "$OUT" "$ARCHIVE" --policies --first-stages > /dev/null  # eval anywhere, one first stage
done

# held-out states first for every run (what the success matrix cannot show), then the official ones;
# an evaluation cut off by the end of a session resumes at its next task when this runs again
for mode in heldout official; do
  # <method>/seed<k>, or <method>/<variant>/seed<k> for a run with a variant
  for run in "$OUT/$BENCH"/*/seed* "$OUT/$BENCH"/*/*/seed*; do
    [ -d "$run" ] || continue   # a glob that matched nothing
    rel="${run#"$OUT"/}"
    dest="$ARCHIVE/$rel/eval_$mode.json"
    [ -f "$dest" ] && continue
    if [ ! -d "$run/policies" ]; then
      echo "skip $rel ($mode): its policies are not on this machine (archived results only)"
      continue
    fi
    spread eval "$run" --init-states "$mode" --episodes "$EPISODES" --out "$run/eval/$mode" --no-progress
    python "$HERE/archive_runs.py" "$OUT" "$ARCHIVE" > /dev/null   # with its eval_<mode>.json
  done
done
spread report "$ARCHIVE" --out "$OUT/report"
echo "report: $OUT/report/report.md"
