#!/usr/bin/env bash
# Issue 22's ablations of the grid's SPREAD (per element, lambda 0.005, on the replayed windows) on
# tabletop_spatial, `long`, seed 0, in a folder of their own: every run here starts from one first
# stage (the first run trains it, the others load it), so a row differs from the reference by its
# setting alone. The grid's SPREAD and ER are run again here as the references: grid22's were
# trained from another machine's first stage. The phases (PHASES picks, in this order):
#   reference  the grid's SPREAD, and ER
#   scale      Eq. 2 summed at lambda 1e-4 (where the image term's gradient on the trunks is about
#              BC's, docs/findings.md section 2.1); no feature terms at all (= ER + the policy KL)
#   parts      each loss part off: image, text, extra, policy
#   rank       the paper's ranks 16, 32 and 48 of the 64-wide tokens (the grid's is 24)
#   top        the top fraction 0.5 and 1.0 (the grid's 0.9)
# 13 runs, two `spread sweep` workers side by side (one thread each), archived every ARCHIVE_EVERY
# seconds (5 minutes) into ARCHIVE with the first stage; rerun the same command to resume (finished
# runs here or in ARCHIVE are skipped). Cost: a pair of runs ~35 min on the 2 cores with nothing else
# running (docs/training.md), so ~4 h in all.
#
# Usage: [PHASES="reference scale"] experiments/long_ablations.sh [OUT] [ARCHIVE]
#   (defaults: runs/ablations22 docs/results/ablations22)
set -euo pipefail

OUT="${1:-runs/ablations22}"
ARCHIVE="${2:-docs/results/ablations22}"
HERE="$(cd "$(dirname "$0")" && pwd)"
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
# the keys stay explicit (the `long` preset's defaults now) so the run folders keep their names
REPLAY="algo.distill_on=replay"
MEAN="$REPLAY algo.feature_reduction=mean"
GRID_SPREAD="$MEAN algo.lambda_image=0.005 algo.lambda_text=0.005 algo.lambda_extra=0.005"
SUM_1E4="$REPLAY algo.lambda_image=0.0001 algo.lambda_text=0.0001 algo.lambda_extra=0.0001"
NO_FEATURES="$REPLAY algo.lambda_image=0 algo.lambda_text=0 algo.lambda_extra=0"

PLAN=()   # NAME ALGO VARIANT, three entries a run
for phase in ${PHASES:-reference scale parts rank top}; do
  case "$phase" in
    reference) PLAN+=(spread spread "$GRID_SPREAD" er er default) ;;
    scale) PLAN+=(sum1e-4 spread "$SUM_1E4" no_features spread "$NO_FEATURES") ;;
    parts) PLAN+=(no_image spread "$MEAN algo.lambda_image=0" no_text spread "$MEAN algo.lambda_text=0"
                  no_extra spread "$MEAN algo.lambda_extra=0" no_policy spread "$MEAN algo.lambda_policy=0") ;;
    rank) PLAN+=(rank16 spread "$MEAN algo.rank=16" rank32 spread "$MEAN algo.rank=32"
                 rank48 spread "$MEAN algo.rank=48") ;;
    top) PLAN+=(top0.5 spread "$MEAN algo.top_fraction=0.5" top1.0 spread "$MEAN algo.top_fraction=1.0") ;;
    *) echo "long_ablations.sh: unknown phase '$phase' (reference, scale, parts, rank, top)" >&2; exit 2 ;;
  esac
done

mkdir -p "$OUT" "$ARCHIVE"
python "$HERE/archive_runs.py" --restore "$OUT" "$ARCHIVE"   # a fresh machine: skip what is archived, resume what was running

# shellcheck source=experiments/sweep_workers.sh
source "$HERE/sweep_workers.sh"
# run NAME ALGO VARIANT: one seed-0 sweep worker in the background, its log OUT/worker_NAME.log
run() {
  spread sweep --benchmarks tabletop_spatial --seeds 0 --preset long --out "$OUT" --algos "$2" \
    --variant "$3" --override device.num_threads=1 --backend sequential --no-report \
    > "$OUT/worker_$1.log" 2>&1 &
}

# two at a time, in the plan's order; a worker stopped by a signal stops the script
set -- "${PLAN[@]}"
while [ $# -gt 0 ]; do
  run "$1" "$2" "$3"; a=$!; b=$!
  shift 3
  if [ $# -gt 0 ]; then run "$1" "$2" "$3"; b=$!; shift 3; fi
  wait_pair $a $b || exit 1
done
spread report "$ARCHIVE" --out "$OUT/report"
