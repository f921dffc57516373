"""State coverage during training: how much of the state space each off-policy method visits, one task,
one env-step budget, the same hash for every method.

The paper's claim is that CPIG explores better; CMAE exists to widen what is visited. This measures it
directly: every state a method's rollouts visited is in its replay buffer (sized here to hold the whole run),
and after every chunk the states so far are hashed with CMAE's default SimHash (`cpig_jax.algos.cmae.simhash`:
CMAE's restricted spaces, every single state entry and every consecutive pair, k = 8 bits each, the same hash
seed for every method), counting the cells visited at least once per restricted space. Reported per
method: the mean over the pair spaces (in MPE the pairs are 2-D positions and velocities) and over the
single entries, mean +- std over seeds, with the final evaluation return beside them. Warm-up (uniform
random actions, the same number of steps for every method at a given scale) counts too: it is part of
what each method visited.

Usage (CPU scale: reproduce.py's `--scale cpu` networks and loop, shortened to --steps):
  python experiments/coverage.py --env navigation --reward sparse --steps 30000 --seeds 3 \\
      --out experiments/results/coverage/navigation-sparse
writes <out>.md (table), <out>.csv (per chunk, per seed) and <out>.png (coverage curves).
On-policy methods (MAPPO, MAT) keep no replay buffer and are refused.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: import this checkout's packages
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402
from cpig_jax.algos import registry
from cpig_jax.algos.cmae import learner as cmae  # noqa: E402
from cpig_jax.algos.cmae import simhash  # noqa: E402
from cpig_jax.core.config import ConfigError, make_hparams, paper_config  # noqa: E402
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams  # noqa: E402
from cpig_jax.runs.spec import resolve  # noqa: E402
from experiments.reproduce import SCALES  # noqa: E402

DEFAULT_ALGOS = ("cpig", "hatd3", "hasac", "cmae", "cmaven")


def cells_visited(hasher: simhash.SimHash, states: jax.Array, size: jax.Array) -> jax.Array:
    """Distinct cells per projection among the first `size` rows of one seed's buffer states [C, E, S]
    (rows at or past `size` are unwritten) -> [P] int32."""
    codes = simhash.codes(hasher, states)  # [C, E, P]
    written = (jnp.arange(states.shape[0]) < size)[:, None, None]
    weights = jnp.broadcast_to(written, codes.shape).astype(jnp.int32)
    rows = jnp.broadcast_to(jnp.arange(codes.shape[-1]), codes.shape)
    counts = simhash.init_counts(hasher).at[rows, codes].add(weights)
    return simhash.distinct_cells(counts)


def config_for(algo: str, env: str, reward: str, steps: int, seeds: int, scale: str, sets: list[str]):
    """The method's config at the scale's protocol, its buffer holding the whole run."""
    if registry.get(algo).on_policy:
        raise ConfigError(f"{algo}: on-policy (no replay buffer to read the visited states from)")
    flags, scale_sets = SCALES[scale].settings(env, algo)
    if algo == "cmae" and scale == "cpu":  # exploration decays over the first half, as reproduce.py's cells
        scale_sets["cmae_explore_decay_steps"] = str(steps // 2)
    given = {s.split("=", 1)[0] for s in sets}
    items = [f"{k}={v}" for k, v in scale_sets.items() if k not in given and k != "buffer_size"] + sets
    flag_values = {k.lstrip("-").replace("-", "_"): int(v) for k, v in flags.items()}  # all integer flags
    base = dict(env=env, reward=reward, algo=algo, steps=steps, seeds=seeds, **flag_values)
    config = resolve(base, items, [], None).config
    return config.replace(buffer_size=max(config.buffer_size, config.total_steps))


def run_method(config, hasher, on_chunk) -> None:
    env = envs.make(config.env, config.reward, **config.env_kwargs)
    trainer = make_trainer(config, env)
    seeds = list(range(config.seed, config.seed + config.n_seeds))
    state = trainer.init_batch(seed_keys(seeds), stack_hparams([make_hparams(config)] * len(seeds)))
    visited = jax.jit(jax.vmap(lambda s, n: cells_visited(hasher, s, n)))
    for chunk in range(config.n_chunks):
        state, metrics = trainer.train_chunk_batch(state, chunk >= config.warmup_chunks)
        cells = np.asarray(visited(state.buffer.global_state, state.buffer.size))  # [seeds, P]
        on_chunk(int(np.asarray(state.env_steps)[0]), seeds, cells, np.asarray(metrics["eval_return"]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="navigation", choices=envs.registered())
    p.add_argument("--reward", default="sparse", choices=["sparse", "dense"])
    p.add_argument("--algos", default=",".join(DEFAULT_ALGOS), help="comma list of off-policy methods")
    p.add_argument("--steps", type=int, default=30_000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--scale", default="cpu", choices=sorted(SCALES))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="for every method")
    p.add_argument("--out", type=Path, required=True, help="path prefix of the .md, .csv and .png")
    args = p.parse_args(argv)
    algos = [a for a in args.algos.split(",") if a]
    try:  # every config first: a bad name or value stops the run before anything compiles
        configs = {a: config_for(a, args.env, args.reward, args.steps, args.seeds, args.scale, args.set)
                   for a in algos}  # fmt: skip
    except ConfigError as err:
        raise SystemExit(f"coverage: {err}") from None
    env = envs.make(args.env, args.reward)
    hasher = cmae.make_hasher(paper_config(args.env, algo="cmae"), env)  # CMAE's defaults and hash seed
    single = np.array([len(q) == 1 for q in simhash.default_projections(env.state_dim)])
    rows, finals = [], {}
    for algo, config in configs.items():
        start = time.time()

        def on_chunk(step, seeds, cells, evals, algo=algo, start=start):
            pair, one = cells[:, ~single].mean(axis=1), cells[:, single].mean(axis=1)
            for i, seed in enumerate(seeds):
                values = dict(pair_cells=float(pair[i]), single_cells=float(one[i]))
                rows.append(dict(algo=algo, step=step, seed=seed, **values, eval_return=float(evals[i])))
            wall = time.time() - start
            finals[algo] = (step, cells, evals, wall)
            print(f"{algo} step {step:,}: pair cells {pair.round(1).tolist()} eval {evals.round(3).tolist()} "
                  f"({wall:.0f} s)", flush=True)  # fmt: skip

        run_method(config, hasher, on_chunk)
    write_outputs(args, rows, finals, single, hasher)
    return 0


def write_outputs(args, rows: list[dict], finals: dict, single: np.ndarray, hasher) -> None:
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.with_suffix(".csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    device = jax.devices()[0]
    lines = [
        f"### State coverage: {args.env}, {args.reward} rewards, {args.steps:,} env steps per seed",
        "",
        f"- date {datetime.date.today()}; device {device.device_kind} ({device.platform}); "
        f"jax {jax.__version__}",
        f"- command: `python experiments/coverage.py {' '.join(sys.argv[1:])}`",
        f"- cells: CMAE's default SimHash ({hasher.n_bits} bits per restricted space), visited at least once "
        "by the states in the method's replay buffer (the whole run, warm-up included); mean over the "
        f"{int((~single).sum())} pair spaces and the {int(single.sum())} single entries; mean +- std over "
        "seeds",
        "",
        "| method | seeds | steps | pair cells visited | single-entry cells visited | final eval return "
        "| wall (s) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for algo, (step, cells, evals, wall) in finals.items():
        pair, one = cells[:, ~single].mean(axis=1), cells[:, single].mean(axis=1)
        lines.append(
            f"| {algo} | {len(evals)} | {step:,} | {pair.mean():.1f} +- {pair.std():.1f} | "
            f"{one.mean():.2f} +- {one.std():.2f} | {evals.mean():.3f} +- {evals.std():.3f} | {wall:.0f} |"
        )
    text = "\n".join(lines) + "\n"
    args.out.with_suffix(".md").write_text(text)
    print(text)
    plot(rows, args.out.with_suffix(".png"), f"{args.env} ({args.reward}): pair-space cells visited")


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for algo in dict.fromkeys(r["algo"] for r in rows):
        mine = [r for r in rows if r["algo"] == algo]
        steps = sorted({r["step"] for r in mine})
        values = np.array([[r["pair_cells"] for r in mine if r["step"] == s] for s in steps])
        mean, std = values.mean(axis=1), values.std(axis=1)
        ax.plot(steps, mean, label=algo)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel("cells visited (mean over pair spaces)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
