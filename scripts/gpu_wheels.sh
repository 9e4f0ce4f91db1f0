#!/usr/bin/env bash
# Download, here (with network), the wheels that scripts/gpu_setup.sh installs on a GPU machine with
# no network: the packages of scripts/gpu_wheels.txt (and with --plot those of
# scripts/gpu_wheels_plot.txt), built for CPython 3.12 on manylinux x86_64, into wheels/py312
# (git-ignored; carried to the GPU machine with the working tree). `make gpu-wheels`.
#
#   bash scripts/gpu_wheels.sh [--plot]
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=wheels/py312
PY=${PYTHON:-python3}
LISTS=(-r scripts/gpu_wheels.txt)
case "${1:-}" in
    "") ;;
    --plot) LISTS+=(-r scripts/gpu_wheels_plot.txt) ;;
    *) echo "gpu_wheels: unknown argument $1 (valid: --plot)" >&2; exit 2 ;;
esac
mkdir -p "$DEST"
# Newer wheels are tagged manylinux_2_27/2_28 rather than manylinux2014: allow all three.
"$PY" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux2014_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_28_x86_64 \
    "${LISTS[@]}" -d "$DEST"
echo "gpu_wheels: $(ls "$DEST"/*.whl | wc -l) wheels in $DEST, $(du -sm "$DEST" | cut -f1) MiB in all"
