"""experiments/bench_time.py --smoke runs end to end on CPU and prints its table."""

import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_bench_time_smoke():
    """Sections 1 (iterations), 4 (memory) and 5 (4 seeds sharded over 2 forced CPU devices) end to end."""
    cmd = [sys.executable, "experiments/bench_time.py", "--smoke", "--algos", "cpig", "--sections", "1,4,5"]
    cmd += ["--scale-devices", "2"]
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": REPO,
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
    }
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| navigation | cpig | - | 1 |" in proc.stdout  # several seeds: section 5 (4 seeds)
    assert "memory halfcheetah_6x1 x 2 seeds: replay buffer" in proc.stdout
    assert "memory humanoid_17x1 x 2 seeds" in proc.stdout
    assert "| navigation | 2 | 4 |" in proc.stdout, proc.stdout[-2000:]


def test_bench_time_rejects_a_bad_solver_setting_before_compiling():
    cmd = [sys.executable, "experiments/bench_time.py", "--smoke", "--solvers", "default,fast"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO}
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode != 0 and "solver 'fast'" in proc.stderr


def test_iteration_config_carries_the_solver_and_denoising_steps():
    sys.path.insert(0, REPO)
    from experiments.bench_time import iteration_config, parse_solver

    assert parse_solver("default") == ()
    assert parse_solver("4x2") == (("ls_iterations", 2), ("solver_iterations", 4))
    config = iteration_config("halfcheetah_2x3", "cpig_dm", "4x2", 20, iters=50, smoke=True)
    assert dict(config.env_options) == {"solver_iterations": 4, "ls_iterations": 2, "episode_length": 20}
    assert config.diffusion_steps == 20 and config.batch_size == 16 and config.eval_every == 50
    nav = iteration_config("navigation", "cpig", "default", None, iters=50, smoke=False)
    assert nav.env_options == () and nav.batch_size == 256 and nav.warmup_steps == 256
