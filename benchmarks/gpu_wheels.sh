#!/usr/bin/env bash
# The wheels benchmarks/gpu_check.sh needs on an offline GPU machine, downloaded here (a machine with
# internet) into one folder to carry along:
#   bash benchmarks/gpu_wheels.sh [DIR] [--python 3.12] [--platform manylinux_2_28_x86_64]
# The GPU machine is assumed to have a CUDA (or ROCm) build of torch, which brings Triton, and numpy,
# pyarrow, scipy, typer, rich, protobuf and matplotlib. This fetches the rest of conquer's
# dependencies (crc32c, isal, array-api-compat, tomli-w), the sparse backend spconv-triton, and pytest
# with its own (the CUDA tests), binary wheels only, for that Python and platform, without their
# dependencies (each is listed here). Prints every file and the total size.
set -euo pipefail
DIR=gpu-wheels
PYVER=3.12
PLATFORM=manylinux_2_28_x86_64
while [ $# -gt 0 ]; do
  case $1 in
    --python) PYVER=$2; shift 2 ;;
    --platform) PLATFORM=$2; shift 2 ;;
    -h|--help) sed -n 2,10p "$0"; exit 0 ;;
    -*) echo "gpu_wheels.sh: unknown option $1" >&2; exit 2 ;;
    *) DIR=$1; shift ;;
  esac
done
PY=${PY:-python3}
# conquer's dependencies beyond the image's, with pyproject.toml's lower bounds, the sparse backend
# (the `triton` extra) and pytest (of `dev`) with what it needs.
PACKAGES=("crc32c>=2.3" "isal>=1.0" "array-api-compat>=1.9" "tomli-w>=1.0" "spconv-triton>=1.0,<1.1"
          "pytest>=7" "pluggy>=1.5" "iniconfig>=1" "packaging>=20")
mkdir -p "$DIR"
# manylinux_2_28 wheels also cover older glibc tags' platforms; ask for both spellings.
"$PY" -m pip download --quiet --no-deps --only-binary=:all: --implementation cp --python-version "$PYVER" \
  --platform "$PLATFORM" --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
  --dest "$DIR" "${PACKAGES[@]}"
ls -l "$DIR"/*.whl | awk '{printf "%8.1f kB  %s\n", $5 / 1000, $NF}'
total=$(du -cb "$DIR"/*.whl | tail -1 | cut -f1)
echo "gpu wheels: $(ls "$DIR"/*.whl | wc -l) files, $(awk -v b="$total" 'BEGIN { printf "%.2f MB", b / 1e6 }') in $DIR (Python $PYVER, $PLATFORM)"
echo "on the GPU machine: bash benchmarks/gpu_check.sh --wheels $DIR"
