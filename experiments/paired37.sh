#!/usr/bin/env bash
# Issue 37's paired experiment: ER against SPREAD in the faithful setting (`long`: LIBERO's
# first-windows memory for every method, rank 48, per-task curves at epochs 0, 2, 4, 5), one block
# per (suite, new seed), every run of a block from the block's one first stage. Pre-registered in
# docs/findings.md ("Pre-registration"); run from a frozen copy of the code (below), two runs side
# by side (one thread each), each finished run archived into ARCHIVE as it finishes.
#
# Usage: [PHASES="primary uniform m2distill"] [SEEDS_...=...] experiments/paired37.sh [OUT] [ARCHIVE]
#   OUT      run folders (default runs/paired37)
#   ARCHIVE  results.json of finished runs and the first stages, in the repository (default
#            docs/results/paired37)
#   PHASES   in the issue's priority order, the default all three:
#     primary    ER and SPREAD, first memory, seeds 10 11 12 on the three suites (9 blocks)
#     uniform    ER and SPREAD, uniform memory, seeds 10 11 (6 of the blocks)
#     m2distill  M2Distill, first memory, seed 10 (3 of the blocks)
# The blocks go seed by seed (10 on spatial, object, goal; then 11; ...), so a partial primary
# phase is balanced over the suites. Rerun the same command to resume, here or on a fresh machine
# (from the archive): finished runs are skipped, an interrupted one resumes from its checkpoint,
# and the archived first stages are loaded instead of trained again.
#
# Frozen copy: the first-stage key digests the training code, so every run of the experiment must
# run the same source, this script and its archive tool included. From the repository root:
#   git worktree add ../frozen37 <the commit named in docs/findings.md's pre-registration>
#   PATH=$PWD/.venv/bin:$PATH PYTHONPATH=../frozen37/src \
#     bash ../frozen37/experiments/paired37.sh runs/paired37 docs/results/paired37
set -euo pipefail

OUT="${1:-runs/paired37}"
ARCHIVE="${2:-docs/results/paired37}"
HERE="$(cd "$(dirname "$0")" && pwd)"
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
SUITES=(tabletop_spatial tabletop_object tabletop_goal)
UNIFORM="algo.memory_selection=uniform"

PLAN=()   # NAME ALGO VARIANT SEED, four entries a worker; two workers a step
for phase in ${PHASES:-primary uniform m2distill}; do
  case "$phase" in
    primary) for seed in 10 11 12; do PLAN+=(spread spread default "$seed" er er default "$seed"); done ;;
    uniform) for seed in 10 11; do
               PLAN+=(spread_uniform spread "$UNIFORM" "$seed" er_uniform er "$UNIFORM" "$seed")
             done ;;
    m2distill) PLAN+=(m2distill m2distill default 10) ;;
    *) echo "paired37.sh: unknown phase '$phase' (primary, uniform, m2distill)" >&2; exit 2 ;;
  esac
done

mkdir -p "$OUT" "$ARCHIVE"
python "$HERE/archive_runs.py" --restore "$OUT" "$ARCHIVE"   # a fresh machine: skip what is archived

# shellcheck source=experiments/sweep_workers.sh
source "$HERE/sweep_workers.sh"
worker() {  # NAME ALGO VARIANT SEED: the three suites at one seed, in the background
  spread sweep --benchmarks "${SUITES[@]}" --seeds "$4" --preset long --out "$OUT" --algos "$2" \
    --variant "$3" --override device.num_threads=1 --backend sequential --no-report \
    >> "$OUT/worker_$1_seed$4.log" 2>&1 &
}

set -- "${PLAN[@]}"
while [ $# -gt 0 ]; do
  worker "$1" "$2" "$3" "$4"; a=$!; b=$!
  shift 4
  if [ $# -gt 0 ]; then worker "$1" "$2" "$3" "$4"; b=$!; shift 4; fi
  wait_pair $a $b || exit 1
done
spread report "$ARCHIVE" --out "$OUT/report"
