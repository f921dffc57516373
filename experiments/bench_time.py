"""Issue 7 in one program: the paper's Table II timings, seed scaling, env overhead, end to end, memory.

Sections (each prints its rows as it goes; one markdown table is printed last and written to --out):
1. ms per training iteration (one env step + one update of all agents, batch 256, the paper's network sizes,
   1 seed) for HATD3 / CPIG / CPIG-DM / CPIG-DPM on navigation, halfcheetah_2x3, humanoid_17x1, next to
   the paper's RTX A6000 numbers; CPIG with 5 vmapped seeds as well (targets: <= 1/20 of the paper,
   5 seeds <= 1.5x one seed, CPIG >= 6.6x faster than CPIG-DM, CPIG within 2x of HATD3).
2. MJX env throughput at batch 4096 against bare `mjx.step` with the same frame skip (target: < 15% overhead).
3. End to end: halfcheetah_6x1, 5 seeds, default loop (10 envs x 10 updates per iteration = one update per
   env step, Algorithm 1), eval every 10k steps x 40 episodes: one full 10k-step chunk is timed and the
   1M-step
   wall clock is projected from it (x100) unless --e2e-steps asks for more chunks to be run for real.
4. Memory: replay-buffer bytes (computed) and the device's peak bytes in use after allocating the full
   5 seeds x 1M transitions for halfcheetah_6x1 and humanoid_17x1.

Timing: warm-up (compilation) excluded, `block_until_ready`, median of --repeats calls
(experiments/bench_train).
Usage: python experiments/bench_time.py [--sections 1,2,3,4] [--envs ...] [--algos ...] [--iters 200]
       [--repeats 3] [--out FILE.md] [--smoke]
"""

from __future__ import annotations

import argparse
import datetime
import gc
import platform
import sys
import time
from pathlib import Path

import jax

import envs
from cpig_jax.config import make_hparams, paper_config, validate
from cpig_jax.trainer import make_trainer, seed_keys, stack_hparams
from experiments.bench_train import SMOKE, time_training

PAPER_MS = {  # Table II, RTX A6000: ms per training iteration
    "navigation": {"hatd3": 21, "cpig": 48, "cpig_dm": 316, "cpig_dpm": 166},
    "halfcheetah_2x3": {"hatd3": 12, "cpig": 37, "cpig_dm": 247, "cpig_dpm": 129},
    "humanoid_17x1": {"hatd3": 155, "cpig": 249, "cpig_dm": 2133, "cpig_dpm": 1645},
}


def human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def iteration_rows(env_names, algos, seeds, iters, repeats, smoke):
    rows = []
    for env in env_names:
        for algo in algos:
            # Issue 7 times every algorithm at batch 256 (HATD3's HARL default would be 1000).
            overrides = {
                "buffer_size": 100_000,
                "batch_size": 256,
                **(SMOKE if smoke else {}),
                "eval_episodes": 1,
            }
            if env not in ("navigation", "reference") and not smoke:
                # The subtracted evaluation runs whole episodes: 200-step episodes keep it short. The
                # per-iteration cost does not depend on the episode length (auto-reset runs every step).
                overrides["env_options"] = (("episode_length", 200),)
            config = validate(
                paper_config(
                    env,
                    algo=algo,
                    n_envs=1,
                    updates_per_step=1,
                    eval_every=iters,
                    warmup_steps=max(iters, overrides.get("batch_size", 256)),
                    total_steps=10 * iters,
                    **overrides,
                )
            )
            for n in seeds if algo == "cpig" else seeds[:1]:
                t = time_training(config, n, repeats)
                paper = PAPER_MS.get(env, {}).get(algo)
                rows.append(
                    {
                        "section": "iteration",
                        "env": env,
                        "algo": algo,
                        "seeds": n,
                        "ms": t.ms_per_iter,
                        "paper_ms": paper,
                        "speedup": paper / t.ms_per_iter if paper else None,
                    }
                )
                print(f"[iter] {env} {algo} seeds={n}: {t.ms_per_iter:.3f} ms (paper {paper})", flush=True)
                gc.collect()
    return rows


def env_rows(smoke):
    from experiments.bench_envs_mjx import mjx_rows

    rows = mjx_rows(
        batches=(2,) if smoke else (4096,), repeats=1 if smoke else 3, smoke=smoke, envs=["halfcheetah_2x3"]
    )
    return [{"section": "env", **r} for r in rows]


def e2e_rows(n_seeds, chunks, smoke):
    overrides = {"total_steps": 1_000_000}
    if smoke:
        overrides = dict(
            SMOKE,
            eval_every=20,
            total_steps=40,
            warmup_steps=20,
            n_envs=2,
            updates_per_step=2,
            buffer_size=4000,
            env_options=(("episode_length", 20),),
        )
    config = validate(paper_config("halfcheetah_6x1", **overrides))
    env = envs.make(config.env)
    trainer = make_trainer(config, env)
    state = trainer.init_batch(
        seed_keys(list(range(n_seeds))), stack_hparams([make_hparams(config)] * n_seeds)
    )
    state, m = trainer.train_chunk_batch(state, False)
    jax.block_until_ready(m)
    state, m = trainer.train_chunk_batch(state, True)  # compile the learning chunk
    jax.block_until_ready(m)
    start = time.perf_counter()
    for _ in range(chunks):
        state, m = trainer.train_chunk_batch(state, True)
    jax.block_until_ready(m)
    per_chunk = (time.perf_counter() - start) / chunks
    projected = per_chunk * config.n_chunks
    print(
        f"[e2e] {per_chunk:.2f} s per {config.eval_every}-step chunk -> {projected / 60:.1f} min for "
        f"{config.total_steps} steps x {n_seeds} seeds",
        flush=True,
    )
    return [
        {
            "section": "e2e",
            "env": config.env,
            "seeds": n_seeds,
            "chunk_s": per_chunk,
            "projected_min": projected / 60,
            "chunks_timed": chunks,
        }
    ]


def memory_rows(n_seeds, transitions, smoke):
    rows = []
    for env_name in ("halfcheetah_6x1", "humanoid_17x1"):
        over = {**(SMOKE if smoke else {}), "buffer_size": 2000 if smoke else transitions}
        if smoke:
            over.update(n_envs=1, updates_per_step=1)
        config = validate(paper_config(env_name, **over))
        env = envs.make(env_name)
        trainer = make_trainer(config, env)
        computed = trainer.buffer_bytes_per_seed * n_seeds
        dev = jax.devices()[0]
        state = trainer.init_batch(
            seed_keys(list(range(n_seeds))), stack_hparams([make_hparams(config)] * n_seeds)
        )
        jax.block_until_ready(state)
        stats = dev.memory_stats() or {}
        peak = stats.get("peak_bytes_in_use")
        limit = stats.get("bytes_limit")
        print(
            f"[mem] {env_name}: buffer {human_bytes(computed)} for {n_seeds} seeds; device peak "
            f"{human_bytes(peak) if peak else 'n/a'} of {human_bytes(limit) if limit else 'n/a'}",
            flush=True,
        )
        rows.append(
            {
                "section": "memory",
                "env": env_name,
                "seeds": n_seeds,
                "buffer_bytes": computed,
                "peak_bytes": peak,
                "limit_bytes": limit,
            }
        )
        del state
        gc.collect()
    return rows


def markdown(rows, command: str) -> str:
    dev = jax.devices()[0]
    out = [
        f"- date {datetime.date.today().isoformat()}; device {dev.device_kind} ({dev.platform}); "
        f"jax {jax.__version__}; python {platform.python_version()}",
        f"- command: `{command}`",
        "",
    ]
    it = [r for r in rows if r["section"] == "iteration"]
    if it:
        out += [
            "| env | algo | seeds | ms / iteration | paper (A6000) ms | speed-up |",
            "|---|---|---:|---:|---:|---:|",
        ]
        for r in it:
            paper = f"{r['paper_ms']}" if r["paper_ms"] else "-"
            speed = f"{r['speedup']:.1f}x" if r["speedup"] else "-"
            out.append(f"| {r['env']} | {r['algo']} | {r['seeds']} | {r['ms']:.3f} | {paper} | {speed} |")
        out.append("")
    for r in rows:
        if r["section"] == "env":
            out.append(
                f"- env {r['env']} batch {r['batch']}: {r['steps_per_s']:,.0f} env steps/s, bare mjx.step "
                f"{r['bare_mjx_steps_per_s']:,.0f}, overhead {r['overhead_pct']:.1f}%"
            )
        if r["section"] == "e2e":
            out.append(
                f"- end to end {r['env']} x {r['seeds']} seeds: {r['chunk_s']:.2f} s per 10k-step chunk "
                f"(median of {r['chunks_timed']}), projected {r['projected_min']:.1f} min for 1M steps"
            )
        if r["section"] == "memory":
            peak = human_bytes(r["peak_bytes"]) if r["peak_bytes"] else "n/a"
            out.append(
                f"- memory {r['env']} x {r['seeds']} seeds: replay buffer {human_bytes(r['buffer_bytes'])}, "
                f"device peak after init {peak}"
            )
    return "\n".join(out) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sections", default="1,2,3,4")
    p.add_argument("--envs", default="navigation,halfcheetah_2x3,humanoid_17x1")
    p.add_argument("--algos", default="hatd3,cpig,cpig_dm,cpig_dpm")
    p.add_argument("--seeds", default="1,5")
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--e2e-chunks", type=int, default=1, help="learning chunks of 10k steps timed for section 3"
    )
    p.add_argument("--mem-transitions", type=int, default=1_000_000)
    p.add_argument("--out", type=Path)
    p.add_argument("--smoke", action="store_true", help="tiny sizes on CPU (tested)")
    args = p.parse_args(argv)
    sections = set(args.sections.split(","))
    seeds = [int(s) for s in args.seeds.split(",")]
    env_names, algos = args.envs.split(","), args.algos.split(",")
    if args.smoke:
        env_names, seeds, args.iters, args.repeats = env_names[:1], [1, 2], 5, 1
    rows = []
    if "1" in sections:
        rows += iteration_rows(env_names, algos, seeds, args.iters, args.repeats, args.smoke)
    if "2" in sections:
        rows += env_rows(args.smoke)
    if "3" in sections:
        rows += e2e_rows(2 if args.smoke else 5, args.e2e_chunks, args.smoke)
    if "4" in sections:
        rows += memory_rows(2 if args.smoke else 5, args.mem_transitions, args.smoke)
    table = markdown(
        rows, "python experiments/bench_time.py " + " ".join(argv if argv is not None else sys.argv[1:])
    )
    print(table)
    if args.out:
        args.out.write_text(table)
    return rows


if __name__ == "__main__":
    main()
