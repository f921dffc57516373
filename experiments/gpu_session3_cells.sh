#!/bin/bash
# Session 3: Table I sparse MPE cells and the navigation ablation cells side by side on one card, inside one
# 10-minute device command. On the device machine, from the repository root, the repo on PYTHONPATH:
#   STEPS=120000 BUDGET=500 bash experiments/gpu_session3_cells.sh
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"; STEPS=${STEPS:-120000}; BUDGET=${BUDGET:-500}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/device.txt"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee -a "$OUT/device.txt"
R="python3 experiments/reproduce.py"
$R table1 --envs navigation,reference --steps "$STEPS" --parallel 3 --budget-s "$BUDGET" --no-results-md \
  > "$OUT/table1.log" 2>&1 &
$R ablation --envs navigation --algos cpig_mask_sweep,cpig_train_select --steps "$STEPS" --parallel 2 \
  --budget-s "$BUDGET" --no-results-md > "$OUT/ablation.log" 2>&1 &
wait
tar czf "$OUT/cells.tgz" experiments/results/reproduce
nvidia-smi --query-gpu=memory.used --format=csv,noheader >> "$OUT/device.txt"
for f in experiments/results/reproduce/*/*/log.txt; do echo "$f: $(tail -c 200 "$f" | tr '\r' '\n' | tail -1)"; done
grep -h "^|" "$OUT/table1.log" | head -14
