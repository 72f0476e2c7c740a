#!/usr/bin/env bash
# On the GPU machine: build the CUDA extension once per machine (skipped when the installed
# build already has CUDA kernels). Usage: source scripts/gpu_build.sh
export PYTHONUNBUFFERED=1
if ! python -c "import unpwc_svdlo,sys; sys.exit(0 if unpwc_svdlo.build_info()['cuda'] else 1)" \
    2>/dev/null; then
  t0=$(date +%s)
  python -m pip install -q --no-build-isolation --no-deps . > "${OUT:-/tmp}/build.log" 2>&1 \
    || { tail -40 "${OUT:-/tmp}/build.log"; exit 1; }
  echo "built in $(( $(date +%s) - t0 )) s"
fi
python -c "import unpwc_svdlo; print(unpwc_svdlo.build_info())"
