#!/usr/bin/env bash
# Issue 22, after the grid (experiments/long_grid.sh): on tabletop_spatial with the `long` preset,
#   1. the distillation scale between the two measured: Eq. 2 summed at lambda 1e-4 (where the
#      image term's gradient on the trunks is about BC's, docs/findings.md section 2.1), beside
#      SPREAD with no feature terms at all (= ER + the confidence-guided policy KL), seed 0;
#   2. a second seed of ER and of the grid's SPREAD (per element, lambda 0.005), seed 1;
#   3. the paper's ablations of the grid's SPREAD, seed 0 (one seed: issue 22's budget, said in
#      docs/findings.md): each loss part off (image, text, extra, policy), the paper's ranks 16,
#      32 and 48 of the 64-wide tokens (the grid's is 24), and the top fraction 0.5 and 1.0 (the
#      grid's 0.9): 9 runs.
# Two `spread sweep` workers side by side (one thread each), archived every 5 minutes into ARCHIVE;
# rerun the same command to resume (finished runs here or in ARCHIVE are skipped). Cost: a pair of
# runs is 45-90 min on the 2 cores, so phases 1-2 take ~1.5-3 h and phase 3 ~3.5-7 h (PHASES="3"
# runs phase 3 alone).
#
# Usage: experiments/long_ablations.sh [OUT] [ARCHIVE]   (defaults: runs/grid22 docs/results/grid22)
set -euo pipefail

OUT="${1:-runs/grid22}"
ARCHIVE="${2:-docs/results/grid22}"
HERE="$(cd "$(dirname "$0")" && pwd)"
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
REPLAY="algo.distill_on=replay"
MEAN="$REPLAY algo.feature_reduction=mean"
GRID_SPREAD="$MEAN algo.lambda_image=0.005 algo.lambda_text=0.005 algo.lambda_extra=0.005"
SUM_1E4="$REPLAY algo.lambda_image=0.0001 algo.lambda_text=0.0001 algo.lambda_extra=0.0001"
NO_FEATURES="$REPLAY algo.lambda_image=0 algo.lambda_text=0 algo.lambda_extra=0"

mkdir -p "$OUT" "$ARCHIVE"
python "$HERE/archive_runs.py" --restore "$OUT" "$ARCHIVE"   # a fresh machine: skip what is archived, resume what was running

# shellcheck source=experiments/sweep_workers.sh
source "$HERE/sweep_workers.sh"
# run NAME SEED ALGO VARIANT: one sweep worker in the background, its log OUT/worker_NAME.log
run() {
  spread sweep --benchmarks tabletop_spatial --seeds "$2" --preset long --out "$OUT" --algos "$3" \
    --variant "$4" --override device.num_threads=1 --backend sequential --no-report \
    > "$OUT/worker_$1.log" 2>&1 &
}
# seed0_runs NAME VARIANT [NAME VARIANT ...]: seed-0 SPREAD variants, two at a time
seed0_runs() {
  while [ $# -gt 0 ]; do
    run "$1" 0 spread "$2"; local a=$! b=$!
    shift 2
    if [ $# -gt 0 ]; then run "$1" 0 spread "$2"; b=$!; shift 2; fi
    wait_pair $a $b || return 1
  done
}
PHASES="${PHASES:-1 2 3}"
if [[ " $PHASES " == *" 1 "* ]]; then
  seed0_runs ablation_sum1e-4 "$SUM_1E4" ablation_no_features "$NO_FEATURES" || exit 1
fi
if [[ " $PHASES " == *" 2 "* ]]; then
  run seed1_spread 1 spread "$GRID_SPREAD"; a=$!
  run seed1_er 1 er default; b=$!
  wait_pair $a $b || exit 1
fi
if [[ " $PHASES " == *" 3 "* ]]; then
  # the grid's SPREAD with one setting changed (its lambdas of 0.005 are the preset's)
  seed0_runs no_image "$MEAN algo.lambda_image=0" no_text "$MEAN algo.lambda_text=0" \
    no_extra "$MEAN algo.lambda_extra=0" no_policy "$MEAN algo.lambda_policy=0" \
    rank16 "$MEAN algo.rank=16" rank32 "$MEAN algo.rank=32" rank48 "$MEAN algo.rank=48" \
    top0.5 "$MEAN algo.top_fraction=0.5" top1.0 "$MEAN algo.top_fraction=1.0" || exit 1
fi
spread report "$ARCHIVE" --out "$OUT/report"
