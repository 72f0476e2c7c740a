#!/usr/bin/env bash
# The simulator's workers with T BLAS/OpenMP threads each: two processes (40 frames each)
# at once, wall time. `bash benchmarks/sim_threads.sh 1` against `... 2` on a 2-core machine
# is the oversubscribed case make_sim_data.py's workers were in (docs/benchmarks.md).
t=$1; s=$(date +%s.%N)
for seed in 1019 1020; do OMP_NUM_THREADS=$t ${PYTHON:-python} -c "
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence
simulate_sequence(SimConfig(frames=40, seed=$seed, scene='legacy-street'))" & done; wait
echo "2 processes x $t threads: $(python3 -c "print(round($(date +%s.%N) - $s, 2))") s"
