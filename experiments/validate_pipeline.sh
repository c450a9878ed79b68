#!/usr/bin/env bash
# The pipeline-validation experiment (issue 6): on the embedded benchmark, with the `quick` preset
# and 3 seeds, learn each tabletop suite with Sequential, ER, EWC, M2Distill and SPREAD, then
# write the report (Table I, figures) into OUT/report.
#
# What it must show for the numbers to be trusted (checked at the end by check_validation.py):
#   freshly learned tasks succeed (mean c_kk >= 0.8), Sequential forgets (NBT >= 0.3),
#   ER and SPREAD forget less than Sequential. SPREAD vs ER / M2Distill is reported as measured.
#
# Usage: experiments/validate_pipeline.sh [OUT] [extra `spread sweep` flags, e.g. --backend ray]
# It is idempotent: rerun the same command to resume after an interruption.
# Cost: 3 suites x 5 methods x 3 seeds = 45 quick runs; with two runs side by side on the 2-core
# reference machine (one thread each) a Sequential run takes ~17 min, ER ~21, EWC ~23, M2Distill
# ~29 and SPREAD ~32 min, so the grid is ~10 hours there: use --backend ray (one CPU per run) on a bigger machine
# or a cluster.
set -euo pipefail

OUT="${1:-runs/validation}"
shift || true
export MUJOCO_GL="${MUJOCO_GL:-egl}"

spread sweep \
  --benchmarks tabletop_object tabletop_spatial tabletop_goal \
  --algos sequential er ewc m2distill spread \
  --seeds 0 1 2 \
  --preset quick \
  --out "$OUT" \
  "$@"

spread report "$OUT" --out "$OUT/report"
python "$(dirname "$0")/check_validation.py" "$OUT"
