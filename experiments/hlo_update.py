"""Launch-count proxy of one learner update: ops in the compiled HLO of `jax.jit(algo.update)`.

On a GPU the CPIG update is bound by kernel count and launch latency, not arithmetic (BENCHMARKS.md), so
the number of fusions, matmuls (dot / cuBLAS custom calls) and loops XLA leaves in one update's compiled
program is a device-free proxy for its cost: fewer kernels per update, fewer launches. Built with the
paper's sizes (batch 256, bench_time's section-1 config) on whatever backend JAX has, CPU included.

Usage: python experiments/hlo_update.py [--envs navigation,halfcheetah_2x3] [--algos cpig,hatd3] [--seeds 1]
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python experiments/hlo_update.py`: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402
from cpig_jax.algos import make_algorithm  # noqa: E402
from cpig_jax.buffer import make_replay_buffer  # noqa: E402
from cpig_jax.config import make_hparams  # noqa: E402
from cpig_jax.trainer import latent_shapes  # noqa: E402
from experiments.bench_time import iteration_config  # noqa: E402

PATTERNS = {
    "fusion": r"= [^=]*\bfusion\(",
    "dot": r"= [^=]*\b(dot|convolution)\(",
    "custom-call": r"= [^=]*\bcustom-call\(",
    "while": r"= [^=]*\bwhile\(",
    "gather": r"= [^=]*\bgather\(",
}


def count_ops(hlo_text: str) -> dict[str, int]:
    """Op counts of a compiled HLO module's text (every computation: fused bodies are not counted apart,
    since `fusion(` call sites are what launch)."""
    lines = [ln for ln in hlo_text.splitlines() if not ln.lstrip().startswith("%fused") or "fusion(" in ln]
    text = "\n".join(lines)
    counts = {name: len(re.findall(pattern, text)) for name, pattern in PATTERNS.items()}
    counts["instructions"] = sum(1 for ln in hlo_text.splitlines() if " = " in ln)
    return counts


def update_hlo(env_name: str, algo_name: str, n_seeds: int = 1) -> str:
    """Compiled HLO text of one `algo.update` (vmapped over `n_seeds`) at bench_time's section-1 config."""
    config = iteration_config(env_name, algo_name, "default", None, 100, False)
    env = envs.make(config.env, config.reward, **config.env_kwargs)
    algo = make_algorithm(config, env)
    latent = latent_shapes(algo, env, config)  # the episode latent CMAVEN / CMAE store with each step
    buffer = make_replay_buffer(
        env, config.buffer_size, config.n_envs, config.history_len, config.n_step, latent
    )
    hp = make_hparams(config)
    batch = jax.eval_shape(
        lambda: buffer.sample(buffer.init(), jax.random.key(0), config.batch_size, hp.gamma)
    )
    learner = jax.eval_shape(lambda: algo.init(jax.random.key(0), hp))
    keys = jax.eval_shape(lambda: jax.random.split(jax.random.key(0), n_seeds))
    stack = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct((n_seeds, *x.shape), x.dtype), tree)
    update = jax.vmap(algo.update)
    lowered = jax.jit(update).lower(stack(learner), stack(batch), keys, stack(jax.eval_shape(lambda: hp)))
    return lowered.compile().as_text()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="navigation,halfcheetah_2x3")
    p.add_argument("--algos", default="cpig,hatd3")
    p.add_argument("--seeds", type=int, default=1)
    args = p.parse_args(argv)
    print(f"backend: {jax.default_backend()}, jax {jax.__version__}")
    header = None
    for env_name in args.envs.split(","):
        for algo_name in args.algos.split(","):
            counts = count_ops(update_hlo(env_name, algo_name, args.seeds))
            if header is None:
                header = list(counts)
                print("| env | algo | seeds | " + " | ".join(header) + " |")
                print("|---|---|---:|" + "---:|" * len(header))
            row = " | ".join(str(counts[k]) for k in header)
            print(f"| {env_name} | {algo_name} | {args.seeds} | {row} |", flush=True)
    return 0


if __name__ == "__main__":
    jnp.zeros(())  # initialise the backend before printing it
    sys.exit(main())
