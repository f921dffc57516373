"""Runs sharded over 4 CPU devices give the numbers of the same runs on 1 device; bad device counts refused.

The device count of the CPU backend is fixed when JAX starts (XLA_FLAGS), so the 4-device checks run in a
child process: `python -m tests.core.test_sharding` runs `child_main` and exits non-zero on a failed check.
The host-side checks that need no second device run here directly. The child trains CPIG, not the
faster-compiling HATD3: HATD3's ReLU units flip on float rounding (a per-device batch of 1 run vs 4), and
after a few Adam steps whole columns of its parameters differ by ~2%, which no tight tolerance survives;
CPIG's Mish networks stay within float32 rounding.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpig_jax.cli.run import main
from cpig_jax.core.sharding import check_runs_divisible, run_mesh

pytestmark = pytest.mark.children_compile_fast  # tests/conftest.py: their children at LLVM level 0

ROOT = Path(__file__).resolve().parents[2]
N_DEVICES = 4


def test_uneven_split_names_the_numbers_and_what_would_fit():
    check_runs_divisible(8, 4)
    with pytest.raises(ValueError, match=r"6 runs .* 4 devices; use 3 or 2 or 1 devices, or 8 or 4 runs$"):
        check_runs_divisible(6, 4)
    with pytest.raises(ValueError, match=r"5 runs .* over 2 devices; use 1 device, or 6 or 4 runs$"):
        check_runs_divisible(5, 2)


def test_more_devices_than_there_are_is_refused():
    with pytest.raises(ValueError, match=r"n_devices=1000: only \d+ "):
        run_mesh(1000)
    with pytest.raises(ValueError, match="must be an integer >= 1"):
        run_mesh(0)


BAD_DEVICES = [("0", "--devices=0: must be an integer >= 1"), ("1000", "--devices 1000: n_devices=1000")]


@pytest.mark.parametrize(("devices", "words"), BAD_DEVICES)
def test_cli_refuses_a_bad_device_count_with_one_line(tmp_path, capsys, devices, words):
    rc = main(["--env", "navigation", "--devices", devices, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_four_devices_equal_one_device_in_a_child_process():
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={N_DEVICES}",
    }
    proc = subprocess.run(
        [sys.executable, "-m", "tests.core.test_sharding"], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "sharding checks passed" in proc.stdout


# ---- the child process: JAX sees N_DEVICES CPU devices ----


def assert_trees_equal(a, b, what, **tol):
    import jax

    paths_a, leaves_a = zip(*jax.tree_util.tree_flatten_with_path(a)[0], strict=True)
    for path, x, y in zip(paths_a, leaves_a, jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        np.testing.assert_allclose(x, y, err_msg=f"{what}{jax.tree_util.keystr(path)}", **tol)


def child_main() -> None:
    import jax

    from cpig_jax.core.config import Config, make_hparams
    from cpig_jax.core.sharding import run_sharding, shard_runs, sharded_trainer
    from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
    from tests.core.test_trainer import TINY
    from tests.toy_env import ToyEnv

    assert jax.local_device_count() == N_DEVICES, jax.devices()
    trainer = make_trainer(Config(**TINY), ToyEnv(episode_length=5))
    seeds = list(range(N_DEVICES))
    hparams = stack_hparams([make_hparams(trainer.config)] * len(seeds))

    def run(tr, state):
        metrics = []
        for learn in (False, True):  # a warm-up chunk, then a learning chunk
            state, m = tr.train_chunk_batch(state, learn)
            metrics.append(m)
        return state, metrics

    mesh = run_mesh(N_DEVICES)
    sharded = sharded_trainer(trainer, mesh)
    # One init, the sharded one, copied whole onto device 0 for the 1-device run: compiling make_trainer's
    # init_batch as well would add ~20 s, and init is per-run code with nothing batch-dependent in it.
    start = sharded.init_batch(seed_keys(seeds), hparams)
    single_start = jax.device_put(start, jax.devices()[0])  # a new buffer: the sharded one is donated below
    single_state, single_metrics = run(trainer, single_start)  # make_trainer's own chunk program
    sharded_state, sharded_metrics = run(sharded, start)

    # Every leaf, keys and replay buffer included, lives on all 4 devices with one run per device.
    for leaf in jax.tree.leaves(sharded_state) + jax.tree.leaves(sharded_metrics):
        assert leaf.sharding.is_equivalent_to(run_sharding(mesh), leaf.ndim), leaf.sharding
        shards = leaf.addressable_shards
        assert {s.device for s in shards} == set(jax.devices()), shards
        assert all(s.data.shape[0] == 1 for s in shards), [s.data.shape for s in shards]

    # Per device the batch is 1 run instead of 4, so XLA may round a matmul differently, and Adam's
    # normalised steps carry a rounding difference in a small gradient into the parameters. Tolerance: the
    # CI machine measured 2.3e-5 relative (6.3e-6 absolute) on one actor weight of 4,096 after the learning
    # chunk, so 1e-5 failed there; 1e-4 / 1e-5 keeps ~4x headroom and still catches a wrong shard (O(1)).
    keys = lambda s: jax.random.key_data(s.key)
    np.testing.assert_array_equal(keys(single_state), keys(sharded_state))
    assert_trees_equal(single_state.learner, sharded_state.learner, "learner", rtol=1e-4, atol=1e-5)
    assert_trees_equal(single_state.buffer, sharded_state.buffer, "buffer", rtol=1e-4, atol=1e-5)
    assert_trees_equal(single_metrics, sharded_metrics, "metrics", rtol=1e-4, atol=1e-5)
    pairs = zip(jax.tree.leaves(single_state.learner), jax.tree.leaves(sharded_state.learner), strict=True)
    exact = all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True) for x, y in pairs)
    print(f"learner params bit-identical on 1 and {N_DEVICES} devices: {exact}")

    three = seed_keys([0, 1, 2])
    try:
        shard_runs(three, mesh)
    except ValueError as err:
        assert "3 runs (seeds x sweep points) cannot be split evenly over 4 devices" in str(err), err
    else:
        raise AssertionError("3 runs on 4 devices must be refused")
    try:
        sharded_trainer(trainer, mesh).init_batch(three, stack_hparams([make_hparams(trainer.config)] * 3))
    except ValueError as err:
        assert "over 4 devices; use 3 or 1 devices" in str(err), err
    else:
        raise AssertionError("init_batch of 3 runs on 4 devices must be refused")
    check_cli_refuses_an_uneven_split()
    print("sharding checks passed")


def check_cli_refuses_an_uneven_split() -> None:
    import contextlib
    import io
    import tempfile

    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stderr(io.StringIO()) as err:
        rc = main(["--env", "navigation", "--seeds", "3", "--devices", "2", "--out", f"{tmp}/run"])
    words = "--devices 2: 3 runs (seeds x sweep points) cannot be split evenly over 2 devices; use 1 device,"
    assert rc == 2 and words in err.getvalue(), err.getvalue()


if __name__ == "__main__":
    child_main()
