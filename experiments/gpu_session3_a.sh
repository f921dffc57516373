#!/bin/bash
# Session 3, call A (issue 13 rows + how many training commands one card should run side by side).
# On the device machine, from the repository root, wheels installed and the repo on PYTHONPATH:
#   BUDGET=540 bash experiments/gpu_session3_a.sh
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"; BUDGET=${BUDGET:-540}; START=$(date +%s)
left() { echo $((BUDGET - ($(date +%s) - START))); }
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/device.txt"
python3 -c "import jax, mujoco; print('jax', jax.__version__, 'mujoco', mujoco.__version__, jax.devices())" | tee -a "$OUT/device.txt"
# 1. Concurrency: K copies of one Table I cell (navigation sparse CPIG, 5 seeds, 30k steps), each with 1/K of memory.
conc() {
  local k=$1; local t0=$(date +%s.%N)
  for i in $(seq 1 "$k"); do
    XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(0.9/$k)") timeout 200 python3 -m cpig_jax.run \
      --env navigation --reward sparse --seeds 5 --steps 30000 --out "/tmp/conc$k-$i" \
      > "$OUT/conc$k-$i.log" 2>&1 &
  done
  wait; local t1=$(date +%s.%N)
  echo "[conc] K=$k wall $(python3 -c "print(round($t1-$t0,1))") s; last progress lines:"
  for i in $(seq 1 "$k"); do tail -c 300 "$OUT/conc$k-$i.log" | tr '\r' '\n' | grep steps | tail -1; done
}
for k in 1 2 4; do [ "$(left)" -gt 150 ] && conc $k; done 2>&1 | tee "$OUT/conc.txt"
# 2. Table II rows (issue 13 targets), navigation + halfcheetah_2x3 with the 4x4 solver.
[ "$(left)" -gt 90 ] && timeout $(( $(left) - 60 )) python3 experiments/bench_time.py --sections 1 \
  --envs navigation,halfcheetah_2x3 --algos hatd3,cpig --solvers 4x4 --iters 100 --repeats 3 \
  --out "$OUT/bench.md" 2>&1 | grep -v warp | tee "$OUT/bench.log"
# 3. Where the time goes (profile of one navigation CPIG chunk, 5 seeds).
[ "$(left)" -gt 50 ] && timeout $(( $(left) - 10 )) python3 experiments/profile_chunk.py --env navigation \
  --seeds 5 --iters 50 --top 25 2>&1 | grep -v warp | tee "$OUT/profile.log"
echo "== summary"; cat "$OUT/conc.txt" | grep "\[conc\]\|steps/s"; grep "^|" "$OUT/bench.md" 2>/dev/null | head -20
