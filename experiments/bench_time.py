"""In one program: the paper's Table II timings, seed scaling, env overhead, end to end, memory.

Sections (each prints its rows as it goes; one markdown table is printed last and written to --out):
1. ms per training iteration (one env step + one update of all agents, batch 256, the paper's network sizes,
   1 seed) for HATD3 / CPIG / CPIG-DM / CPIG-DPM / MAT on navigation, halfcheetah_2x3, humanoid_17x1, next
   to the paper's RTX A6000 numbers (on-policy MAPPO / MAT: their own envs and rollouts, ms per vector env
   step with the rollout's update amortised); CPIG with 5 vmapped seeds as well (targets: <= 1/20 of the
   paper, 5 seeds <= 1.5x one seed, CPIG >= 6.6x faster than CPIG-DM, CPIG within 2x of HATD3).
2. MJX env throughput at batch 4096 against bare `mjx.step` with the same frame skip (target: < 15% overhead).
3. End to end: halfcheetah_6x1, 5 seeds, default loop (10 envs x 10 updates per iteration = one update per
   env step, Algorithm 1), eval every 10k steps x 40 episodes: one full 10k-step chunk is timed and the
   1M-step
   wall clock is projected from it (x100) unless --e2e-steps asks for more chunks to be run for real.
4. Memory: replay-buffer bytes (computed) and the device's peak bytes in use after allocating the full
   5 seeds x 1M transitions for halfcheetah_6x1 and humanoid_17x1.
5. Scaling over devices: seed-iterations/s of CPIG for each device count in --scale-devices
   (default 1, 2, 4, ... up to the local device count) and each seed count in --scale-seeds, the seeds
   sharded over the devices (cpig_jax.sharding, as `run.py --devices N`).

MuJoCo rows can be repeated per MJX solver setting (--solvers default,asset,4x4: ITERATIONSxLS_ITERATIONS, the
envs' solver_iterations / ls_iterations options; "default" keeps each env's default caps, "asset" the
asset's own solver, the envs' default before 2026-12-15), CPIG-DM rows per denoising
step count (--dm-steps 10,20).

Timing: warm-up (compilation) excluded, `block_until_ready`, median of --repeats calls
(experiments/bench_train).
Usage: python experiments/bench_time.py [--sections 1,2,3,4,5] [--envs ...] [--algos ...] [--iters 200]
       [--repeats 3] [--solvers default,4x4] [--dm-steps 10] [--env-batches 4096] [--e2e-solver 4x4]
       [--scale-seeds 5,10,20,40] [--scale-devices 1,2,4] [--out FILE.md] [--smoke]
"""

from __future__ import annotations

import argparse
import datetime
import gc
import math
import platform
import sys
import time
from pathlib import Path

import jax

if __package__ in (None, ""):  # run as a file: import this checkout's `envs`, `cpig_jax`, `experiments`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from cpig_jax.algos import registry  # noqa: E402
from cpig_jax.cli_config import own_keys  # noqa: E402
from cpig_jax.config import make_hparams, paper_config, validate  # noqa: E402
from cpig_jax.trainer import make_trainer, seed_keys, stack_hparams  # noqa: E402
from experiments.bench_train import SMOKE, time_training, warmed_up  # noqa: E402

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


MPE = ("navigation", "reference")


def parse_solver(text: str) -> tuple[tuple[str, int], ...]:
    """ "default" -> () (the env's default caps); "asset" -> both 0 (the asset's solver); "4x4" ->
    solver_iterations 4, ls_iterations 4 (env options, sorted by name as Config.env_options keeps them)."""
    if text == "default":
        return ()
    if text == "asset":
        return (("ls_iterations", 0), ("solver_iterations", 0))
    try:
        iterations, ls = (int(v) for v in text.split("x"))
    except ValueError:
        raise SystemExit(
            f"solver {text!r}: expected 'default', 'asset' or ITERATIONSxLS_ITERATIONS, e.g. 4x4"
        ) from None
    return (("ls_iterations", ls), ("solver_iterations", iterations))


def iteration_config(env, algo, solver, n_dm, iters, smoke):
    # Section 1 times every algorithm at batch 256 (HATD3's HARL default would be 1000).
    smoke_sizes = own_keys(algo, SMOKE) if smoke else {}
    overrides = {"buffer_size": 100_000, "batch_size": 256, **smoke_sizes, "eval_episodes": 1}
    env_options = parse_solver(solver)
    if env not in MPE:
        # The subtracted evaluation runs whole episodes: 200-step episodes keep it short (20 in the smoke
        # test, whose buffer holds 400 steps). The per-iteration cost does not depend on the episode length
        # (auto-reset runs every step).
        env_options = (("episode_length", 20 if smoke else 200), *env_options)
    if env_options:
        overrides["env_options"] = tuple(sorted(env_options))
    if n_dm is not None:
        overrides["diffusion_steps"] = n_dm
    loop = dict(
        n_envs=1, updates_per_step=1, eval_every=iters, warmup_steps=max(iters, overrides["batch_size"])
    )
    if registry.get(algo).on_policy:
        # On-policy (MAPPO, MAT): the algorithm's own envs, rollout and minibatches (its paper settings), a
        # chunk of whole rollouts covering at least `iters` vector env steps; bench_train reports ms per
        # vector env step, the rollout's update amortised over the rollout's steps.
        paper = paper_config(env, algo=algo)
        loop = dict(eval_every=math.ceil(iters / paper.rollout_length) * paper.steps_per_iteration)
    return validate(paper_config(env, algo=algo, **loop, total_steps=10 * loop["eval_every"], **overrides))


def iteration_rows(env_names, algos, seeds, iters, repeats, smoke, solvers=("default",), dm_steps=(10,)):
    rows = []
    variants = [
        (env, algo, solver, n_dm)
        for env in env_names
        for solver in (("default",) if env in MPE else solvers)
        for algo in algos
        for n_dm in (dm_steps if algo == "cpig_dm" else (None,))
    ]
    for env, algo, solver, n_dm in variants:
        config = iteration_config(env, algo, solver, n_dm, iters, smoke)
        for n in seeds if algo == "cpig" else seeds[:1]:
            t = time_training(config, n, repeats)
            paper = PAPER_MS.get(env, {}).get(algo)
            rows.append(
                {
                    "section": "iteration",
                    "env": env,
                    "algo": algo if n_dm is None else f"{algo} (N={n_dm})",
                    "solver": "-" if env in MPE else solver,
                    "seeds": n,
                    "ms": t.ms_per_iter,
                    "paper_ms": paper,
                    "speedup": paper / t.ms_per_iter if paper else None,
                }
            )
            print(
                f"[iter] {env} {algo} solver={solver} dm={n_dm} seeds={n}: {t.ms_per_iter:.3f} ms "
                f"(paper {paper}; compile + first chunk {t.compile_s:.0f} s)",
                flush=True,
            )
            gc.collect()
    return rows


def scaling_rows(env, seed_counts, device_counts, iters, repeats, smoke, solver="default"):
    """Section 5: CPIG seed-iterations/s with the seeds sharded over 1, 2, 4, ... devices."""
    rows = []
    config = iteration_config(env, "cpig", solver, None, iters, smoke)
    for n_dev in device_counts:
        for n in seed_counts:
            if n % n_dev:
                print(f"[scale] skip {n} seeds on {n_dev} devices (not divisible)", flush=True)
                continue
            t = time_training(config, n, repeats, devices=n_dev)
            rate = n / (t.ms_per_iter / 1e3)
            rows.append(
                {
                    "section": "scale",
                    "env": env,
                    "devices": n_dev,
                    "seeds": n,
                    "ms": t.ms_per_iter,
                    "rate": rate,
                }
            )
            print(
                f"[scale] {env} devices={n_dev} seeds={n}: {t.ms_per_iter:.3f} ms, {rate:,.0f} seed-it/s",
                flush=True,
            )
            gc.collect()
    return rows


def env_rows(smoke, batches=(4096,)):
    from experiments.bench_envs_mjx import mjx_rows

    rows = mjx_rows(
        batches=(2,) if smoke else tuple(batches),
        repeats=1 if smoke else 3,
        smoke=smoke,
        envs=["halfcheetah_2x3"],
    )
    return [{"section": "env", **r} for r in rows]


def e2e_rows(n_seeds, chunks, smoke, solver="default"):
    solver_options = parse_solver(solver)
    overrides = {"total_steps": 1_000_000}
    if solver_options:
        overrides["env_options"] = solver_options
    if smoke:
        overrides = dict(
            own_keys("cpig", SMOKE),
            eval_every=20,
            total_steps=40,
            warmup_steps=20,
            n_envs=2,
            updates_per_step=2,
            buffer_size=4000,
            env_options=tuple(sorted((("episode_length", 20), *solver_options))),
        )
    config = validate(paper_config("halfcheetah_6x1", **overrides))
    trainer, state = warmed_up(config, n_seeds)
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
            "solver": solver,
            "chunk_s": per_chunk,
            "projected_min": projected / 60,
            "chunks_timed": chunks,
        }
    ]


def memory_rows(n_seeds, transitions, smoke):
    rows = []
    for env_name in ("halfcheetah_6x1", "humanoid_17x1"):
        over = {**(own_keys("cpig", SMOKE) if smoke else {}), "buffer_size": 2000 if smoke else transitions}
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
            "| env | algo | MJX solver | seeds | ms / iteration | paper (A6000) ms | speed-up |",
            "|---|---|---|---:|---:|---:|---:|",
        ]
        for r in it:
            paper = f"{r['paper_ms']}" if r["paper_ms"] else "-"
            speed = f"{r['speedup']:.1f}x" if r["speedup"] else "-"
            name = f"| {r['env']} | {r['algo']} | {r['solver']} | {r['seeds']} |"
            out.append(f"{name} {r['ms']:.3f} | {paper} | {speed} |")
        out.append("")
    scale = [r for r in rows if r["section"] == "scale"]
    if scale:
        out += [
            "| env | devices | seeds | ms / iteration | seed-iterations / s |",
            "|---|---:|---:|---:|---:|",
        ]
        out += [
            f"| {r['env']} | {r['devices']} | {r['seeds']} | {r['ms']:.3f} | {r['rate']:,.0f} |"
            for r in scale
        ]
        out.append("")
    for r in rows:
        if r["section"] == "env":
            out.append(
                f"- env {r['env']} batch {r['batch']}: {r['steps_per_s']:,.0f} env steps/s, bare mjx.step "
                f"{r['bare_mjx_steps_per_s']:,.0f}, overhead {r['overhead_pct']:.1f}%"
            )
        if r["section"] == "e2e":
            out.append(
                f"- end to end {r['env']} x {r['seeds']} seeds, MJX solver {r['solver']}: "
                f"{r['chunk_s']:.2f} s per 10k-step chunk "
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
    p.add_argument("--algos", default="hatd3,cpig,cpig_dm,cpig_dpm,mat")
    p.add_argument("--seeds", default="1,5")
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--e2e-chunks", type=int, default=1, help="learning chunks of 10k steps timed for section 3"
    )
    p.add_argument("--mem-transitions", type=int, default=1_000_000)
    p.add_argument("--solvers", default="default", help="MJX solver settings of section 1: default,4x4,...")
    p.add_argument("--dm-steps", default="10", help="CPIG-DM denoising step counts of section 1")
    p.add_argument("--env-batches", default="4096", help="batch sizes of section 2")
    p.add_argument("--e2e-solver", default="default", help="MJX solver setting of section 3")
    p.add_argument("--e2e-seeds", type=int, default=5)
    p.add_argument("--scale-env", default="navigation")
    p.add_argument("--scale-seeds", default="5,10,20,40")
    p.add_argument("--scale-devices", default=None, help="default: 1, 2, 4, ... up to the local device count")
    p.add_argument("--out", type=Path)
    p.add_argument("--smoke", action="store_true", help="tiny sizes on CPU (tested)")
    args = p.parse_args(argv)
    sections = set(args.sections.split(","))
    seeds = [int(s) for s in args.seeds.split(",")]
    env_names, algos = args.envs.split(","), args.algos.split(",")
    solvers = args.solvers.split(",")
    for solver in [*solvers, args.e2e_solver]:
        parse_solver(solver)  # bad settings fail before anything is compiled
    dm_steps = [int(n) for n in args.dm_steps.split(",")]
    n_local = jax.local_device_count()
    if args.scale_devices:
        scale_devices = [int(n) for n in args.scale_devices.split(",")]
    else:
        scale_devices = [1 << k for k in range(n_local.bit_length()) if 1 << k <= n_local]
    if max(scale_devices) > n_local:
        raise SystemExit(f"--scale-devices {args.scale_devices}: only {n_local} local device(s)")
    scale_seeds = [int(n) for n in args.scale_seeds.split(",")]
    if args.smoke:
        env_names, seeds, args.iters, args.repeats = env_names[:1], [1], 5, 1
        scale_seeds = [4]
    rows = []
    if "1" in sections:
        rows += iteration_rows(
            env_names, algos, seeds, args.iters, args.repeats, args.smoke, solvers=solvers, dm_steps=dm_steps
        )
    if "2" in sections:
        rows += env_rows(args.smoke, [int(b) for b in args.env_batches.split(",")])
    if "3" in sections:
        rows += e2e_rows(2 if args.smoke else args.e2e_seeds, args.e2e_chunks, args.smoke, args.e2e_solver)
    if "4" in sections:
        rows += memory_rows(2 if args.smoke else 5, args.mem_transitions, args.smoke)
    if "5" in sections:
        rows += scaling_rows(
            args.scale_env, scale_seeds, scale_devices, args.iters, args.repeats, args.smoke, args.e2e_solver
        )
    table = markdown(
        rows, "python experiments/bench_time.py " + " ".join(argv if argv is not None else sys.argv[1:])
    )
    print(table)
    if args.out:
        args.out.write_text(table)
    return rows


if __name__ == "__main__":
    main()
