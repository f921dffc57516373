"""Compile and run time of the on-policy init program (`trainer.init_batch`) with either orthogonal init.

MAPPO and MAT initialise their layers orthogonally. flax's initializer runs a batched LAPACK QR per layer,
which on a 2-core CPU can deadlock XLA's intra-op thread pool (docs/running.md, "Fixed problem");
`cpig_jax.nn.orthogonal`, which they use now, orthonormalises by Gram-Schmidt instead. Each measurement
runs in its own child process with a time limit, so a hung init is reported as such instead of stopping
the benchmark. Settings: `paper_config(env, algo)`, all seeds vmapped in one init.

Usage: python experiments/bench_init.py [--algos mappo,mat] [--envs navigation,halfcheetah_2x3]
           [--inits ours,flax] [--seeds 5] [--repeats 20] [--timeout-s 120]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
INITS = ("ours", "flax")
ON_POLICY = ("mappo", "mat")


def child(algo: str, env_name: str, init: str, seeds: int, repeats: int) -> None:
    """Time one init program in this process and print one table row."""
    sys.path.insert(0, str(ROOT))
    import jax

    import envs
    from cpig_jax.algos import mappo, mat
    from cpig_jax.config import make_hparams, paper_config
    from cpig_jax.trainer import make_trainer, seed_keys, stack_hparams

    if init == "flax":  # both modules look the initializer up at module level when a net is built
        mat.orthogonal = mappo.orthogonal = jax.nn.initializers.orthogonal
    trainer = make_trainer(paper_config(env_name, algo=algo), envs.make(env_name))
    hparams = stack_hparams([make_hparams(trainer.config)] * seeds)
    start = time.perf_counter()
    keys = seed_keys(list(range(seeds)))
    compiled = trainer.init_batch.lower(keys, hparams).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(keys, hparams))
    start = time.perf_counter()
    for i in range(repeats):
        jax.block_until_ready(compiled(seed_keys(list(range(i, i + seeds))), hparams))
    run_ms = (time.perf_counter() - start) / repeats * 1e3
    print(f"| {algo} | {env_name} | {init} | {seeds} | {compile_s:.2f} | {run_ms:.1f} |", flush=True)


def measure(algo: str, env_name: str, init: str, args: argparse.Namespace) -> str:
    """One table row, from a child process that is killed (SIGKILL) once it outlives --timeout-s."""
    cmd = [sys.executable, __file__, "--child", algo, env_name, init]
    cmd += ["--seeds", str(args.seeds), "--repeats", str(args.repeats)]
    head = f"| {algo} | {env_name} | {init} | {args.seeds} |"
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout_s)
    except subprocess.TimeoutExpired:
        return f"{head} hung: killed after {args.timeout_s:.0f} s | - |"
    rows = [line for line in proc.stdout.splitlines() if line.startswith("|")]
    if proc.returncode == 0 and rows:
        return rows[-1]
    err = proc.stderr.strip().splitlines()
    return f"{head} failed: {err[-1] if err else proc.returncode} | - |"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--algos", default="mappo,mat")
    parser.add_argument("--envs", default="navigation,halfcheetah_2x3")
    parser.add_argument("--inits", default="ours,flax")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--timeout-s", type=float, default=120.0)
    parser.add_argument("--child", nargs=3, metavar=("ALGO", "ENV", "INIT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(*args.child, args.seeds, args.repeats)
        return 0
    algos, env_names, inits = (s.split(",") for s in (args.algos, args.envs, args.inits))
    bad = [a for a in algos if a not in ON_POLICY] + [i for i in inits if i not in INITS]
    if bad or args.seeds < 1 or args.repeats < 1 or args.timeout_s <= 0:
        parser.error(f"allowed: --algos from {ON_POLICY}, --inits from {INITS}, positive numbers; got {bad}")
    print("| algo | env | init | seeds | compile (s) | ms per init |")
    print("|---|---|---|---:|---:|---:|", flush=True)
    for algo in algos:
        for env_name in env_names:
            for init in inits:
                print(measure(algo, env_name, init, args), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
