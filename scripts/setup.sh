#!/usr/bin/env bash
# One-time (and idempotent) setup of a fresh Debian/Ubuntu machine or a developer checkout:
#   1. Mesa's CPU renderers (EGL + OSMesa) so MuJoCo renders offscreen without a GPU,
#   2. a virtual environment in .venv with the CPU build of PyTorch,
#   3. this package with the extras named in SPREAD_EXTRAS (default: dev,libero,lerobot).
# Re-running is cheap: each step is skipped when its stamp matches.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${SPREAD_EXTRAS:-dev,libero,lerobot}"
PY="${PYTHON:-python3}"

need_apt=()
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libopengl0 libosmesa6; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "[setup] installing Debian packages: ${need_apt[*]}"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}") >/dev/null
  else
    echo "[setup] missing Debian packages for offscreen rendering: ${need_apt[*]}" >&2
    echo "[setup] run: sudo apt-get install ${need_apt[*]}" >&2
    exit 1
  fi
fi

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$PY" -m venv .venv
  .venv/bin/pip install -q --upgrade pip
fi

# The CPU build of torch first: a later unpinned 'torch' requirement is then already satisfied
# and pip does not pull a multi-GB CUDA build.
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  echo "[setup] installing torch (CPU build)"
  # Override with e.g. SPREAD_TORCH_SPEC="torch==2.5.1" PIP_INDEX_URL=<your CPU/CUDA wheel index>.
  .venv/bin/pip install -q "${SPREAD_TORCH_SPEC:-torch==2.13.0}"
fi

stamp=".venv/.spread-installed"
want="$(cat pyproject.toml | sha1sum | cut -d' ' -f1) $EXTRAS"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing spread[$EXTRAS]"
  .venv/bin/pip install -q -e ".[$EXTRAS]"
  # LIBERO's env code without its metadata's dependencies (robomimic, wandb, transformers, thop,
  # mujoco<3.4): the `libero` extra lists what the env code really imports.
  case ",$EXTRAS," in *,libero,*) .venv/bin/pip install -q --no-deps "hf-libero==0.1.6" ;; esac
  echo "$want" > "$stamp"
fi
echo "[setup] ready: $(.venv/bin/python -c 'import spread, torch, mujoco; print("spread", spread.__version__, "| torch", torch.__version__, "| mujoco", mujoco.__version__)')"
