"""Where one training chunk's time goes: a JAX profiler trace of one timed chunk, summarised per op.

Builds the same config as `experiments/bench.py time` section 1 (batch 256, the paper's sizes, one env step +
one update per iteration), compiles and warms the learning chunk, then traces one more chunk with
`jax.profiler.trace(..., create_perfetto_trace=True)` and reads the Perfetto JSON it writes (no TensorBoard
needed). Printed: wall time per iteration; per device (or host) process the busy time, the number of
events per iteration (kernel launches on a GPU) and the top ops by total time, with their share; and the
device-to-host copies per iteration (each is a sync the host waits for: MJX's solver `while_loop`s at
batch 1 show up here).

Usage: python experiments/profile_chunk.py [--env halfcheetah_2x3] [--algo cpig] [--solver default|4x4]
       [--seeds 1] [--iters 50] [--top 20] [--trace-dir DIR] [--smoke]
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import jax

if __package__ in (None, ""):  # run as a file: import this checkout's `envs`, `cpig_jax`, `experiments`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cpig_jax.core.config import validate  # noqa: E402
from experiments.bench import iteration_config, warmed_up  # noqa: E402


def summarise(trace_file: str, n_iters: int, top: int) -> list[str]:
    with gzip.open(trace_file) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    processes = {
        e["pid"]: e["args"].get("name", str(e["pid"]))
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    by_process: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for e in events:
        if e.get("ph") != "X":
            continue
        process = processes.get(e["pid"], str(e["pid"]))
        by_process[process][e["name"]] += e.get("dur", 0.0)
        counts[process][e["name"]] += 1
    lines = []
    for process in sorted(by_process, key=lambda p: ("device" not in p.lower(), p)):
        total = sum(by_process[process].values())
        n_events = sum(counts[process].values())
        lines.append(
            f"## {process}: busy {total / 1e3 / n_iters:.3f} ms per iteration (sum of event durations), "
            f"{n_events / n_iters:.1f} events per iteration"
        )
        lines.append("| op | ms / iteration | share | calls / iteration |")
        lines.append("|---|---:|---:|---:|")
        for name, dur in by_process[process].most_common(top):
            lines.append(
                f"| {name[:80]} | {dur / 1e3 / n_iters:.4f} | {100 * dur / max(total, 1e-9):.1f}% "
                f"| {counts[process][name] / n_iters:.1f} |"
            )
        d2h = sum(c for name, c in counts[process].items() if "DtoH" in name or "DeviceToHost" in name)
        if d2h:
            lines.append(f"device-to-host copies: {d2h / n_iters:.1f} per iteration")
        lines.append("")
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="halfcheetah_2x3")
    p.add_argument("--algo", default="cpig")
    p.add_argument("--solver", default="default")
    p.add_argument("--dm-steps", type=int, default=None)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--top", type=int, default=20)
    p.add_argument("--n-envs", type=int, default=1, help="envs per seed (e2e loop: 10)")
    p.add_argument(
        "--updates-per-step", type=int, default=1, help="gradient updates per iteration (e2e loop: 10)"
    )
    p.add_argument("--trace-dir", default=None, help="keep the raw trace here (default: a temp dir)")
    p.add_argument("--smoke", action="store_true", help="tiny networks (CPU test)")
    args = p.parse_args(argv)
    config = iteration_config(args.env, args.algo, args.solver, args.dm_steps, args.iters, args.smoke)
    if args.n_envs != 1 or args.updates_per_step != 1:
        # Algorithm 1's loop of section 3: n_envs env steps and updates_per_step updates per iteration.
        steps = args.iters * args.n_envs
        config = validate(
            config.replace(
                n_envs=args.n_envs,
                updates_per_step=args.updates_per_step,
                eval_every=steps,
                total_steps=10 * steps,
                warmup_steps=max(steps, config.batch_size),
                buffer_size=max(
                    config.buffer_size, 2 * args.n_envs * dict(config.env_options).get("episode_length", 25)
                ),
            )
        )
    trainer, state = warmed_up(config, args.seeds)
    for _ in range(2):  # compile, then one warm run
        state, m = trainer.train_chunk_batch(state, True)
        jax.block_until_ready(m)
    trace_dir = args.trace_dir or tempfile.mkdtemp(prefix="cpig_trace_")
    start = time.perf_counter()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        state, m = trainer.train_chunk_batch(state, True)
        jax.block_until_ready(m)
    wall = time.perf_counter() - start
    n_iters = config.iters_per_chunk
    files = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not files:
        raise SystemExit(f"no perfetto_trace.json.gz under {trace_dir}")
    dev = jax.devices()[0]
    lines = [
        f"# profile {args.env} {args.algo} solver={args.solver} seeds={args.seeds} n_envs={config.n_envs} "
        f"updates/iteration={config.updates_per_step} on {dev.device_kind} "
        f"(jax {jax.__version__})",
        f"traced chunk: {n_iters} iterations (+ its evaluation) in {wall:.3f} s wall "
        f"({1e3 * wall / n_iters:.3f} ms per iteration, profiler overhead included)",
        "",
        *summarise(files[-1], n_iters, args.top),
    ]
    print("\n".join(lines))
    return lines


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
