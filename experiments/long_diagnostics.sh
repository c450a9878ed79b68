#!/usr/bin/env bash
# Issue 22's diagnostics on 3-task streams (the `quick` preset), which choose the 10-task grid's
# calibration: (b) the gradient audit on every run, (c) the teacher mode and the feature weight of
# SPREAD against ER, on tabletop_spatial seeds 0 and 1; (e) the subspace rank; (f) ER's memory,
# plus Multitask as the upper bound. (a), the teacher floor, is
# `python experiments/probe_policy.py RUN 0 --teacher-floor 20` on any run's stage-0 policy;
# (d) distillation on the replayed windows only (`algo.distill_on=replay`) against the whole batch.
# Done so far (seed 0; docs/findings.md): default, train_stats, lambda_image=0.0001 (diag21-22),
# lambda_text=0 and distill_on=replay (diag23, to task 1).
#
# Usage: experiments/long_diagnostics.sh [OUT] [extra `spread sweep` flags, e.g. --backend ray]
# Idempotent: rerun the same command to resume. Record the demos first (two recorders of one
# file wait for each other, but recording once is cheaper):
#   spread record --benchmark tabletop_spatial --out OUT/demos --num-demos 50 --image-size 32 --tasks 0,1,2
# Cost, measured in docs/results/diag21 (two runs side by side, one thread each): ER ~38 min,
# SPREAD ~45 min per run; 2 seeds x (4 SPREAD variants + 3 ranks) + 2 x 4 ER/Multitask runs.
# Two workers therefore need about 8 hours.
set -euo pipefail

OUT="${1:-runs/diag22}"
shift || true
export MUJOCO_GL="${MUJOCO_GL:-egl}"
common=(--benchmarks tabletop_spatial --seeds 0 1 --preset quick --override train.audit_every=25
        --override "data.demo_dir=$OUT/demos" --out "$OUT")

# (c) teacher mode x feature weight (the same lambda rule for every group: image, text, extra)
spread sweep "${common[@]}" --algos spread --no-report \
  --variant default \
  --variant 'algo.teacher_mode=train_stats' \
  --variant 'algo.lambda_image=0.001 algo.lambda_text=0.001 algo.lambda_extra=0.001' \
  --variant 'algo.teacher_mode=train_stats algo.lambda_image=0.001 algo.lambda_text=0.001 algo.lambda_extra=0.001' \
  --variant 'algo.distill_on=replay' --variant 'algo.lambda_text=0' \
  "$@"
# (e) rank at one lambda (quick's features are 64-d: 16 / 48 / full beside quick's 24)
spread sweep "${common[@]}" --algos spread --no-report \
  --variant 'algo.rank=16' --variant 'algo.rank=48' --variant 'algo.rank=0' "$@"
# (f) ER's memory per old task (quick: 200 uniform) and the upper bound
spread sweep "${common[@]}" --algos er --no-report \
  --variant default --variant 'algo.n_memories=50' --variant 'algo.memory_selection=first' "$@"
spread sweep "${common[@]}" --algos multitask --no-report --variant default "$@"

spread report "$OUT" --out "$OUT/report"
