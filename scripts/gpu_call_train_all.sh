#!/usr/bin/env bash
# The session's training call: the shipped default and lite models at the paper's batch 10,
# and the five ablation heads under one identical schedule, all at once on one GPU.
# Ablation batch: 10 where the card has the memory for seven runs (H200), else 5 (H100).
mem=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1)
if [ "${mem:-0}" -gt 120000 ]; then AB=10; else AB=5; fi
echo "GPU memory ${mem} MiB: ablation batch $AB"
H='model.head='
RUNS="default:configs/default.json lite:configs/lite.json"
[ "$AB" != 10 ] && RUNS="$RUNS abl_multi_svd_refine:configs/default.json:batch_size=$AB"
for h in multi_svd svd_po2pl svd_po2po mlp; do
  RUNS="$RUNS abl_$h:configs/default.json:batch_size=$AB;${H}\"$h\""
done
export RUNS EXPORT="default lite" EXPORT32="default" BUDGET=${BUDGET:-360}
scripts/gpu_train.sh
