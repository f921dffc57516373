#!/bin/bash
# The runs issue 7 still needs on one GPU, in priority order, inside one device call (at most 10 minutes):
# each step has its own time limit and the whole stays under BUDGET seconds; logs go to $OUT (or ./gpu_out).
# Usage on the device machine, from the repository root, with mujoco / mujoco-mjx on PYTHONPATH:
#   BUDGET=560 bash experiments/gpu_issue7.sh [first_step]
# Steps: 1 halfcheetah_2x3 4x4 cpig/hatd3 | 2 profile halfcheetah_2x3 4x4 | 3 end to end 4x4 | 4 humanoid 1x4
#        5 navigation CPIG vs CPIG-DM N=10,20 | 6 XLA command buffers with while loops (halfcheetah 4x4 cpig)
set -u
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
BUDGET=${BUDGET:-560}
FIRST=${1:-1}
START=$(date +%s)
left() { echo $((BUDGET - ($(date +%s) - START))); }
step() { # step N LIMIT NAME command...
  local n=$1 limit=$2 name=$3
  shift 3
  [ "$n" -lt "$FIRST" ] && return
  local l
  l=$(left)
  [ "$l" -lt 30 ] && { echo "[skip] step $n $name: $l s left"; return; }
  [ "$limit" -gt "$l" ] && limit=$l
  echo "[step $n] $name (limit $limit s)"
  timeout "$limit" "$@" 2>&1 | grep -v "warp" | tee "$OUT/step$n.log"
  echo "[step $n] done after $(($(date +%s) - START)) s"
}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/device.txt"
B=experiments/bench_time.py
step 1 200 "halfcheetah 4x4" python3 $B --sections 1 --envs halfcheetah_2x3 --algos cpig,hatd3 --solvers 4x4 --seeds 1 --iters 100
step 2 120 "profile halfcheetah 4x4" python3 experiments/profile_chunk.py --env halfcheetah_2x3 --solver 4x4 --iters 50 --top 30
step 3 230 "end to end 4x4" python3 $B --sections 3 --e2e-solver 4x4
step 4 150 "humanoid 1x4" python3 $B --sections 1 --envs humanoid_17x1 --algos cpig --solvers 1x4 --seeds 1 --iters 50
step 5 150 "navigation DM ratio" python3 $B --sections 1 --envs navigation --algos cpig,cpig_dm --dm-steps 10,20 --seeds 1
CB="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
step 6 110 "command buffers" env XLA_FLAGS="$CB" python3 $B --sections 1 --envs halfcheetah_2x3 --algos cpig --solvers 4x4 --seeds 1 --iters 100
grep -h "^\[iter\]\|^\[e2e\]\|^traced\|^## " "$OUT"/step*.log
