#!/usr/bin/env bash
# Issue 22, after the grid (experiments/long_grid.sh): on tabletop_spatial with the `long` preset,
#   1. the distillation scale between the two measured: Eq. 2 summed at lambda 1e-4 (where the
#      image term's gradient on the trunks is about BC's, docs/findings.md section 2.1), beside
#      SPREAD with no feature terms at all (= ER + the confidence-guided policy KL), seed 0;
#   2. a second seed of ER and of the grid's SPREAD (per element, lambda 0.005), seed 1.
# Two `spread sweep` workers side by side (one thread each), archived every 5 minutes into ARCHIVE;
# rerun the same command to resume (finished runs here or in ARCHIVE are skipped).
#
# Usage: experiments/long_ablations.sh [OUT] [ARCHIVE]   (defaults: runs/grid22 docs/results/grid22)
set -euo pipefail

OUT="${1:-runs/grid22}"
ARCHIVE="${2:-docs/results/grid22}"
HERE="$(cd "$(dirname "$0")" && pwd)"
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
REPLAY="algo.distill_on=replay"
GRID_SPREAD="$REPLAY algo.feature_reduction=mean algo.lambda_image=0.005 algo.lambda_text=0.005 algo.lambda_extra=0.005"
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
run ablation_sum1e-4 0 spread "$SUM_1E4"; a=$!
run ablation_no_features 0 spread "$NO_FEATURES"; b=$!
wait_pair $a $b || exit 1
run seed1_spread 1 spread "$GRID_SPREAD"; a=$!
run seed1_er 1 er default; b=$!
wait_pair $a $b || exit 1
spread report "$ARCHIVE" --out "$OUT/report"
