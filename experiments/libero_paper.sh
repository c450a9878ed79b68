#!/usr/bin/env bash
# One cell of the paper on real LIBERO with one GPU: record (or point at) the demonstrations,
# train the methods with the `paper` preset (LIBERO's ResNet-T, 128 px, 50 epochs per task, the
# paper's per-suite distillation weights), then write the report (Table I row, figures).
#
# Usage: experiments/libero_paper.sh SUITE SEED OUT [METHOD ...]
#   SUITE   object | spatial | goal (the LIBERO suite, libero_<SUITE>)
#   SEED    e.g. 0
#   OUT     run folders, demonstrations and the report
#   METHOD  default: the seven (sequential ewc er packnet multitask m2distill spread)
# Environment:
#   DEMO_DIR  a folder of LIBERO's official <task>_demo.hdf5 files to train on (default: record
#             50 scripted demonstrations per task into OUT/demos, resumably)
#   PRESET    default paper; `smoke` checks the script end to end in minutes on a CPU
#   EXTRA     more `spread sweep` flags (e.g. "--backend ray --gpus-per-run 1")
# Expected wall time per run on one GPU: not measured yet (no GPU was lent to the sessions that
# wrote this; docs/libero.md says what was measured on the CPU). Rerun the same command to resume.
set -euo pipefail

SUITE="${1:?suite: object, spatial or goal}"
SEED="${2:?seed}"
OUT="${3:?output folder}"
shift 3
METHODS=("$@")
[ ${#METHODS[@]} -eq 0 ] && METHODS=(sequential ewc er packnet multitask m2distill spread)
PRESET="${PRESET:-paper}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
overrides=()
[ -n "${DEMO_DIR:-}" ] && overrides=(--override "data.demo_dir=$DEMO_DIR")

# shellcheck disable=SC2086  # EXTRA is a list of flags
spread sweep --benchmarks "libero_$SUITE" --algos "${METHODS[@]}" --seeds "$SEED" --preset "$PRESET" \
  --out "$OUT" --no-report "${overrides[@]}" ${EXTRA:-}
spread report "$OUT" --out "$OUT/report"
echo "report: $OUT/report/report.md"
