#!/usr/bin/env bash
# On a GPU machine: build the CUDA extension once per machine (skipped when the installed
# build already has CUDA kernels), writing the build log to LOG_DIR/build.log.
# Usage (from the repository root): source scripts/gpu_build.sh LOG_DIR
# Sets BUILT_NOW=1 when it built. A CUDA build saved from an earlier machine as
# .carry/_C.so (for the same torch and CUDA) is used instead of building.
LOG_DIR=${1:-/tmp}; mkdir -p "$LOG_DIR"
export PYTHONUNBUFFERED=1
if [ -f .carry/_C.so ] && ! python -c "import unpwc_svdlo" 2>/dev/null; then
  cp .carry/_C.so src/unpwc_svdlo/_C.so && export PYTHONPATH=$PWD/src
fi
if ! python -c "import unpwc_svdlo,sys; sys.exit(0 if unpwc_svdlo.build_info()['cuda'] else 1)" \
    2>/dev/null; then
  t0=$(date +%s)
  python -m pip install -q --no-build-isolation --no-deps . > "$LOG_DIR/build.log" 2>&1 \
    || { tail -40 "$LOG_DIR/build.log"; exit 1; }
  echo "built in $(( $(date +%s) - t0 )) s"; BUILT_NOW=1
fi
python -c "import unpwc_svdlo; print(unpwc_svdlo.build_info())"
