#!/usr/bin/env bash
# Issue 22's 10-task grid: Sequential, ER, M2Distill and SPREAD on the three tabletop suites with
# the `long` preset, as two `spread sweep` workers side by side (one thread each), each finished
# run archived into ARCHIVE as it finishes, resumable on a fresh machine from that archive.
#
# Usage: [SEEDS="0 1 2"] [SUITES="..."] [PAIRS="1 2"] [DISTILL="k=v ..."] experiments/long_grid.sh [OUT] [ARCHIVE]
#   OUT      run folders (default runs/grid22)
#   ARCHIVE  results.json of finished runs, kept in the repository (default docs/results/grid22)
#   SEEDS    default 0: the issue's budget (12 CPU-hours) fits one seed of the 12 runs
#   SUITES   default the three tabletop suites
#   PAIRS    1 = SPREAD and ER, 2 = M2Distill and Sequential (default both); the second seed of
#            docs/findings.md is SEEDS=1 SUITES=tabletop_spatial PAIRS=1
# DISTILL: the distillation settings M2Distill and SPREAD share (the same rule for both, so the
# comparison is fair): distillation on the replayed windows (docs/results/diag23) with the feature
# terms per element, which the 10-task calibration on tabletop_spatial chose (docs/findings.md §2.3).
# The `long` preset now defaults to the same; the keys stay explicit so the run folders keep their names.
# Cost, measured in docs/training.md ("The 10-task grid"). Rerun the same command to resume:
# finished runs (here or in ARCHIVE) are skipped, an interrupted one resumes from its checkpoint.
set -euo pipefail

OUT="${1:-runs/grid22}"
ARCHIVE="${2:-docs/results/grid22}"
read -r -a SEEDS <<< "${SEEDS:-0}"
DISTILL="${DISTILL:-algo.distill_on=replay algo.feature_reduction=mean algo.lambda_image=0.005 algo.lambda_text=0.005 algo.lambda_extra=0.005}"
HERE="$(cd "$(dirname "$0")" && pwd)"
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
read -r -a SUITES <<< "${SUITES:-tabletop_spatial tabletop_object tabletop_goal}"
PAIRS="${PAIRS:-1 2}"
for pair_number in $PAIRS; do   # a typo would otherwise run nothing and only print the report
  case "$pair_number" in
    1 | 2) ;;
    *) echo "long_grid.sh: unknown pair '$pair_number' (1 = SPREAD and ER, 2 = M2Distill and Sequential)" >&2; exit 2 ;;
  esac
done

mkdir -p "$OUT" "$ARCHIVE"
python "$HERE/archive_runs.py" --restore "$OUT" "$ARCHIVE"   # a fresh machine: skip what is archived, resume what was running

common=(--benchmarks "${SUITES[@]}" --seeds "${SEEDS[@]}" --preset long --out "$OUT"
        --override device.num_threads=1 --backend sequential --no-report)
# shellcheck source=experiments/sweep_workers.sh
source "$HERE/sweep_workers.sh"
# pair ALGO_A VARIANT_A ALGO_B VARIANT_B: two sweep workers side by side (sweep_workers.sh)
pair() {
  spread sweep "${common[@]}" --algos "$1" --variant "$2" > "$OUT/worker_$1.log" 2>&1 &
  local a=$!
  spread sweep "${common[@]}" --algos "$3" --variant "$4" > "$OUT/worker_$3.log" 2>&1 &
  wait_pair $a $!
}
if [[ " $PAIRS " == *" 1 "* ]]; then pair spread "$DISTILL" er default || exit 1; fi
if [[ " $PAIRS " == *" 2 "* ]]; then pair m2distill "$DISTILL" sequential default || exit 1; fi
spread report "$ARCHIVE" --out "$OUT/report"
