#!/usr/bin/env bash
# On the GPU machine: build the CUDA extension once per machine (skipped when the installed
# build already has CUDA kernels). Usage: source scripts/gpu_build.sh
export PYTHONUNBUFFERED=1
# A CUDA build an earlier call brought back (carry .carry/_C.so): use it, skip the 61 s build.
if [ -f .carry/_C.so ] && ! python -c "import unpwc_svdlo" 2>/dev/null; then
  cp .carry/_C.so src/unpwc_svdlo/_C.so && export PYTHONPATH=$PWD/src
fi
if ! python -c "import unpwc_svdlo,sys; sys.exit(0 if unpwc_svdlo.build_info()['cuda'] else 1)" \
    2>/dev/null; then
  t0=$(date +%s)
  python -m pip install -q --no-build-isolation --no-deps . > "${OUT:-/tmp}/build.log" 2>&1 \
    || { tail -40 "${OUT:-/tmp}/build.log"; exit 1; }
  echo "built in $(( $(date +%s) - t0 )) s"; BUILT_NOW=1
fi
python -c "import unpwc_svdlo; print(unpwc_svdlo.build_info())"
