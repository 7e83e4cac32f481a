#!/usr/bin/env bash
# Creates .venv with safehop and everything it needs, from scratch. The Dockerfile runs
# this same script, so the image and a checkout cannot drift.
#   SAFEHOP_INSTALL=dev    (default) editable install with the test tools, for a checkout
#   SAFEHOP_INSTALL=image  `pip install .`, no test tools (SAFEHOP_EXTRAS=video adds video)
#   SAFEHOP_INSTALL=pins   only the pinned torch, mujoco and numpy (the image's first layer)
#   SAFEHOP_TORCH_INDEX    the index with the CPU build of torch (default PyTorch's own)
#   SAFEHOP_ALLOW_CUDA_TORCH=1  accept a CUDA build of torch==2.13.0 in place of +cpu
set -euo pipefail
cd "$(dirname "$0")"
PYTHON=${PYTHON:-python3}
INSTALL=${SAFEHOP_INSTALL:-dev}
TORCH_INDEX=${SAFEHOP_TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
case "$INSTALL" in
  dev | image | pins) ;;
  *) echo "SAFEHOP_INSTALL must be dev, image or pins, got '$INSTALL'" >&2; exit 2 ;;
esac
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || { echo "safehop needs Python >= 3.11 (set PYTHON=...)" >&2; exit 1; }
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/pip install -q --upgrade pip

# torch alone from its index, so that nothing else waits on an index that may not answer
torch_pin=$(grep -E '^torch==' requirements/torch-cpu.txt)
if [ "${SAFEHOP_ALLOW_CUDA_TORCH:-0}" = 1 ]; then torch_pin=${torch_pin%+cpu}; fi
.venv/bin/pip install -q --extra-index-url "$TORCH_INDEX" "$torch_pin" || {
  echo "error: could not install $torch_pin. The CPU build comes from $TORCH_INDEX or a" \
    "wheel folder that pip's own configuration names; make one reachable, name another" \
    "index with SAFEHOP_TORCH_INDEX (docker build --build-arg TORCH_INDEX=...), or accept" \
    "PyPI's CUDA build with SAFEHOP_ALLOW_CUDA_TORCH=1" >&2
  exit 3
}
cuda=$(.venv/bin/python -c 'import torch; print(torch.version.cuda or "")')
if [ -n "$cuda" ] && [ "${SAFEHOP_ALLOW_CUDA_TORCH:-0}" != 1 ]; then
  echo "error: .venv has a CUDA $cuda build of torch, not the CPU build $torch_pin:" \
    "remove .venv and run again, or keep it with SAFEHOP_ALLOW_CUDA_TORCH=1" >&2
  exit 3
fi
.venv/bin/pip install -q -r requirements/pins.txt

case "$INSTALL" in
  dev) .venv/bin/pip install -q -e ".[dev]" ;;
  image) .venv/bin/pip install -q ".${SAFEHOP_EXTRAS:+[$SAFEHOP_EXTRAS]}" ;;
  pins) ;;
esac
echo "safehop installed in .venv ($INSTALL)"
