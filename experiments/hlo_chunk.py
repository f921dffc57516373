"""Kernel census of one training iteration, by part: ops in the compiled HLO of each part of the chunk.

On a GPU a training iteration is bound by kernel launches (BENCHMARKS.md), so the fusions and matmuls XLA
leaves in each part's compiled program are a device-free proxy for its cost. The parts of one off-policy
iteration, each compiled alone at the run's shapes (`--seeds` vmapped, as the trainer does):

- `act`: the behaviour policy's actions in every training env (`Acting.act`, exploring);
- `env step`: stepping every env with auto-reset, histories and running returns (`Acting.step`);
- `buffer write`: storing the iteration's transitions (`ReplayBuffer.add`, returns-to-go included);
- `sample`: the `updates_per_step` batches drawn up front (`ReplayBuffer.sample`, vmapped);
- `update`: ONE gradient update (`algo.update`; an iteration runs `updates_per_step` of them in a scan);
- `iteration`: the whole iteration as the chunk's scan body runs it;
- `evaluate`: the evaluation at the end of each chunk (per chunk, not per iteration).

Counts come from `experiments/hlo_update.count_ops` (`fusion(` call sites, dots, custom calls, loops,
gathers), which counts a loop body once: the iteration's program holds ONE copy of the update (the body of
its scan over `updates_per_step` updates). So `outside update` = iteration - update is what an iteration
launches besides its updates (parts fused across their boundaries by XLA, so not the sum of the parts), and
`per iteration` = outside update + updates_per_step x update is the kernel count one iteration launches.

Usage: python experiments/hlo_chunk.py [--envs navigation] [--algos cpig,hatd3] [--seeds 5]
(each env's paper config for the algorithm, as `python -m cpig_jax.run --env ENV --algo ALGO` gives it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python experiments/hlo_chunk.py`: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402
from cpig_jax.config import make_hparams, paper_config  # noqa: E402
from cpig_jax.trainer import make_trainer  # noqa: E402
from cpig_jax.types import Transition  # noqa: E402
from experiments.hlo_update import count_ops  # noqa: E402


def compiled_ops(fn, *args) -> dict[str, int]:
    return count_ops(jax.jit(fn).lower(*args).compile().as_text())


def census(env_name: str, algo_name: str, n_seeds: int) -> tuple[dict[str, dict[str, int]], int]:
    """Op counts of every part of one iteration of `env_name` x `algo_name` (off-policy algorithms), and
    the iteration's number of updates."""
    config = paper_config(env_name, "sparse", algo=algo_name)
    env = envs.make(config.env, config.reward, **config.env_kwargs)
    trainer = make_trainer(config, env)
    algo, algo_acting, buffer, trainer_iteration = trainer.parts
    keys = jax.random.split(jax.random.key(0), n_seeds)
    hp = jax.vmap(lambda _: make_hparams(config))(keys)
    state = jax.eval_shape(jax.vmap(trainer.init), keys, hp)
    vm = jax.vmap
    key = jax.eval_shape(lambda: keys)
    act = lambda s, k: vm(lambda s, k: algo_acting.act(s.learner, s.rollout, k, s.hparams, True))(s, k)
    actions = jax.eval_shape(act, state, key)

    def env_step(s, a, k):
        return vm(lambda s, a, k: algo_acting.step(s.learner, s.rollout, a, k, s.hparams)[:2])(s, a, k)

    _, ts = jax.eval_shape(env_step, state, actions, key)

    def write(s, a, ts):
        def one(s, a, ts):
            ro = s.rollout
            tr = Transition(ro.global_state, ro.obs_history[:, :, -1], ro.env_state.step, a, ts, ro.latent)
            return buffer.add(s.buffer, tr, s.hparams.gamma)

        return vm(one)(s, a, ts)

    def sample(s, k):
        def one(s, k):
            draw = lambda k: buffer.sample(s.buffer, k, config.batch_size, s.hparams.gamma)
            return vm(draw)(jax.random.split(k, config.updates_per_step))

        return vm(one)(s, k)

    batch = jax.eval_shape(
        lambda s, k: vm(lambda s, k: buffer.sample(s.buffer, k, config.batch_size, s.hparams.gamma))(s, k),
        state,
        key,
    )
    update = lambda s, b, k: vm(lambda s, b, k: algo.update(s.learner, b, k, s.hparams))(s, b, k)
    iteration = lambda s: vm(lambda s: trainer_iteration(s, True))(s)
    evaluate = lambda s, k: vm(trainer.evaluate)(s, k)
    counts = {
        "act": compiled_ops(act, state, key),
        "env step": compiled_ops(env_step, state, actions, key),
        "buffer write": compiled_ops(write, state, actions, ts),
        "sample": compiled_ops(sample, state, key),
        "update": compiled_ops(update, state, batch, key),
        "iteration": compiled_ops(iteration, state),
        "evaluate": compiled_ops(evaluate, state, key),
    }
    return counts, config.updates_per_step


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="navigation")
    p.add_argument("--algos", default="cpig,hatd3")
    p.add_argument("--seeds", type=int, default=5)
    args = p.parse_args(argv)
    print(f"backend: {jax.default_backend()}, jax {jax.__version__}, {args.seeds} seeds vmapped")
    print("| env | algo | part | fusions | dots | custom calls | loops | gathers |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for env_name in args.envs.split(","):
        for algo_name in args.algos.split(","):
            counts, n = census(env_name, algo_name, args.seeds)
            update = counts["update"]
            outside = {k: counts["iteration"][k] - update[k] for k in update}
            per_iteration = {k: outside[k] + n * update[k] for k in update}
            derived = [("outside update", outside), (f"per iteration ({n} updates)", per_iteration)]
            for part, c in [*counts.items(), *derived]:
                row = f"| {env_name} | {algo_name} | {part} | {c['fusion']} | {c['dot']} | {c['custom-call']}"
                print(f"{row} | {c['while']} | {c['gather']} |", flush=True)
    return 0


if __name__ == "__main__":
    jnp.zeros(())  # initialise the backend before printing it
    sys.exit(main())
