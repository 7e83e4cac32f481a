#!/usr/bin/env bash
# Creates .venv with safehop and everything it needs, from scratch. The Dockerfile runs
# this same script (SAFEHOP_INSTALL=image), so the image and a checkout cannot drift.
#   SAFEHOP_INSTALL=dev    (default) editable install with the test tools, for a checkout
#   SAFEHOP_INSTALL=image  `pip install .`, no test tools
set -euo pipefail
cd "$(dirname "$0")"
PYTHON=${PYTHON:-python3}
INSTALL=${SAFEHOP_INSTALL:-dev}
case "$INSTALL" in
  dev | image) ;;
  *) echo "SAFEHOP_INSTALL must be dev or image, got '$INSTALL'" >&2; exit 2 ;;
esac
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || { echo "safehop needs Python >= 3.11 (set PYTHON=...)" >&2; exit 1; }
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -r requirements/torch-cpu.txt
case "$INSTALL" in
  dev) .venv/bin/pip install -q -e ".[dev]" ;;
  image) .venv/bin/pip install -q . ;;
esac
echo "safehop installed in .venv ($INSTALL)"
