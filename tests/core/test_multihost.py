"""Runs sharded over 2 processes x 2 CPU devices (jax.distributed) give the numbers of the same runs in one.

Each worker is a child process (`python -m tests.core.test_multihost PID PORT OUT`) that joins a 2-process
cluster on localhost, shards 4 seeds over the 4 global devices (one run per device, 2 per process), trains
a warm-up chunk and a learning chunk, and gathers the learner and the metrics back whole; process 0 saves
them. The parent trains the same 4 seeds in one process on one device and compares (float32 rounding, as
tests/core/test_sharding.py allows for a different per-device batch).
"""

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = [
    pytest.mark.children_compile_fast,  # tests/conftest.py: their children at LLVM level 0
    pytest.mark.compile_fast,  # and this process's programs with most XLA optimisations off
]

ROOT = Path(__file__).resolve().parents[2]
SEEDS = [0, 1, 2, 3]


def build():
    from cpig_jax.core.config import Config, make_hparams
    from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
    from tests.core.test_trainer import TINY
    from tests.toy_env import ToyEnv

    trainer = make_trainer(Config(**TINY), ToyEnv(episode_length=5))
    return trainer, seed_keys(SEEDS), stack_hparams([make_hparams(trainer.config)] * len(SEEDS))


def train(trainer, state):
    metrics = []
    for learn in (False, True):
        state, m = trainer.train_chunk_batch(state, learn)
        metrics.append(m)
    return state, metrics


def flat(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one_process(tmp_path):
    port = free_port()
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
    }
    cmd = lambda pid: [sys.executable, "-m", "tests.core.test_multihost", str(pid), str(port), str(tmp_path)]
    pipes = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    workers = [subprocess.Popen(cmd(pid), cwd=ROOT, env=env, **pipes) for pid in (0, 1)]
    # The reference, in this process on one device, while the workers compile.
    from cpig_jax.core.sharding import gather_runs

    trainer, keys, hparams = build()
    state, metrics = train(trainer, trainer.init_batch(keys, hparams))
    reference = flat(gather_runs((state.learner, metrics)))
    outs = [w.communicate(timeout=600) for w in workers]
    for w, (out, err) in zip(workers, outs, strict=True):
        assert w.returncode == 0, err[-4000:]
        assert "multihost worker done" in out, out
    assert "4 global devices, 2 local, 2 runs local" in outs[0][0]
    got = np.load(tmp_path / "gathered.npz")
    leaves = [got[f"leaf{i}"] for i in range(len(got.files))]
    assert len(leaves) == len(reference)
    for i, (x, y) in enumerate(zip(leaves, reference, strict=True)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5, err_msg=f"leaf {i}")


def worker_main(pid: int, port: int, out: Path) -> None:
    from cpig_jax.core import sharding

    sharding.initialize_multihost(f"127.0.0.1:{port}", 2, pid)
    import jax

    mesh = sharding.run_mesh(devices=jax.devices())
    assert sharding.spans_processes(mesh)
    trainer, keys, hparams = build()
    sharded = sharding.sharded_trainer(trainer, mesh)
    keys, hparams = sharding.shard_runs((keys, hparams), mesh)
    state, metrics = train(sharded, sharded.init_batch(keys, hparams))
    local = {s.device for leaf in jax.tree.leaves(state.learner) for s in leaf.addressable_shards}
    print(f"{jax.device_count()} global devices, {jax.local_device_count()} local, {len(local)} runs local")
    gathered = flat(sharding.gather_runs((state.learner, metrics)))
    if pid == 0:
        np.savez(out / "gathered.npz", **{f"leaf{i}": x for i, x in enumerate(gathered)})
    print("multihost worker done", flush=True)


if __name__ == "__main__":
    worker_main(int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3]))
