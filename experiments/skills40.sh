#!/usr/bin/env bash
# Issue 40's results: one `long` 10-task run of LOTUS and one of BUDS on tabletop_object, at the
# seed of one of the paired experiment's blocks (docs/results/paired37, tabletop_object seed 10), so
# the report sets them beside that block's ER and SPREAD on the same demonstrations, task order and
# evaluation seeds. They learn no shared first stage (their first stage is skill discovery, not
# plain behaviour cloning), so they pair with the block on its seed, not on a snapshot. Two runs
# side by side (one thread each), each archived into ARCHIVE as it finishes; run it from a frozen
# copy of the code, as paired37.sh is, and resume it the same way on a fresh machine.
#
# Usage: [SEED=10] experiments/skills40.sh [OUT] [ARCHIVE]
#   OUT      run folders (default runs/skills40)
#   ARCHIVE  results.json of finished runs, in the repository (default docs/results/skills40)
#
# Cost (counted in docs/training.md, "BUDS and LOTUS"): ~3-4x an ER `long` run's training,
# ~4-5 CPU-hours each beside other work on the 2-core machine.
set -euo pipefail

OUT="${1:-runs/skills40}"
ARCHIVE="${2:-docs/results/skills40}"
HERE="$(cd "$(dirname "$0")" && pwd)"
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
SEED="${SEED:-10}"

mkdir -p "$OUT" "$ARCHIVE"
python "$HERE/archive_runs.py" --restore "$OUT" "$ARCHIVE"   # a fresh machine: skip what is archived

source "$HERE/sweep_workers.sh"
worker() {  # ALGO: its run, in the background
  spread sweep --benchmarks tabletop_object --seeds "$SEED" --preset long --out "$OUT" --algos "$1" \
    --override device.num_threads=1 --backend sequential --no-report \
    >> "$OUT/worker_$1_seed$SEED.log" 2>&1 &
}

worker lotus; a=$!
worker buds; b=$!
wait_pair $a $b
spread report "$ARCHIVE" --out "$OUT/report"
