#!/bin/bash
# Session 5, issue 16: bench_time section-1 rows (ms per training iteration) for MAT, CMAVEN and CMAE next to
# CPIG (the same-card reference) on one env, inside one 10-minute device command. On the device machine, from
# the repository root, wheels installed and the repo on PYTHONPATH:
#   ENV=navigation SEEDS=1,5 SOLVERS=default bash experiments/gpu_session5_bench.sh
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"; ENV=${ENV:-navigation}; SEEDS=${SEEDS:-1}; SOLVERS=${SOLVERS:-default}
ALGOS=${ALGOS:-cpig,mat,cmaven,cmae}
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/device.txt"
python3 -c "import jax, mujoco, flax, optax; print('jax', jax.__version__, 'mujoco', mujoco.__version__, \
'flax', flax.__version__, 'optax', optax.__version__, jax.devices())" | tee -a "$OUT/device.txt"
python3 experiments/bench_time.py --sections 1 --algos "$ALGOS" --envs "$ENV" --seeds "$SEEDS" \
  --solvers "$SOLVERS" --iters 100 --repeats 3 --out "$OUT/bench_$ENV.md" 2>&1 | grep -v -i warp \
  | tee "$OUT/bench_$ENV.log" | grep "^\[iter\]"
echo "== summary"; grep "^|" "$OUT/bench_$ENV.md"
