#!/bin/bash
# Session 6: Table I's sparse cells for the fast on-policy methods at the paper's protocol (2M steps, 5 seeds):
# MAPPO on Navigation again (its MPE default no longer bootstraps at time limits; the session-5 cell
# diverged), MAPPO and MAT on Reference, side by side on one card inside one 10-minute device command. On the
# device machine, from the repository root, wheels installed and the repo on PYTHONPATH:
#   BUDGET=520 bash experiments/gpu_session6_cells.sh
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"; BUDGET=${BUDGET:-520}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/device.txt"
python3 -c "import jax, mujoco; print('jax', jax.__version__, 'mujoco', mujoco.__version__, jax.devices())" \
  | tee -a "$OUT/device.txt"
rm -rf experiments/results/reproduce/table1/navigation-sparse-mappo  # made with the old default
R="python3 experiments/reproduce.py table1 --reward sparse --budget-s $BUDGET --no-results-md"
$R --envs navigation --algos mappo > "$OUT/nav.log" 2>&1 & P1=$!
$R --envs reference --algos mappo,mat --parallel 2 > "$OUT/ref.log" 2>&1 & P2=$!
( while sleep 30; do nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader >> "$OUT/util.txt"; done ) &
MON=$!; wait $P1 $P2; kill $MON
tar czf "$OUT/cells.tgz" --exclude='checkpoints' experiments/results/reproduce
for f in experiments/results/reproduce/table1/*/log.txt; do
  echo "$f: $(tail -c 300 "$f" | tr '\r' '\n' | grep -v '^$' | tail -1)"; done
grep -h "^|" "$OUT/nav.log" "$OUT/ref.log" | head -20
