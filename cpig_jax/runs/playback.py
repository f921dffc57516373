"""Load a run directory's checkpoint and play evaluation episodes, keeping what a renderer draws.

`load_run(run_dir, step)` rebuilds the run's trainer from its config.json and restores the checkpoint (the
latest, or the one saved at env step `step`). `play_episodes` runs `n` evaluation episodes of one run in
one jitted scan, exactly as `Trainer.evaluate` does: the same key splits, the algorithm's own `act` with
`explore=False` (intention mask M = 1, no exploration noise, CPIG's critic-based choice among
`eval_candidates` samples), the same env stepping; so the mean return of the played episodes is the
evaluation return the trainer reports for that key (tests/viz/test_render.py checks it).

Besides the returns it keeps, per step, a small snapshot of the env state (MPE: the whole state; MJX: qpos
and qvel, and the task's other fields, instead of the whole mjx.Data), each agent's intention code (the
codebook index its execution-mode encoder picks from its history; -1 without an intention learner) and the
reward. The state an episode ends in is not the state `env.step` returns (it auto-resets), so the scan
steps with `env.step_with_final`, which also returns the reached state, and carries each episode's final
state from the step that ended it (one program holds one copy of the env step: an MJX step is most of its
compiling).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs
from cpig_jax.algos import make_algorithm
from cpig_jax.algos.base import Algorithm
from cpig_jax.algos.cpig import intention
from cpig_jax.core.config import Config, make_hparams
from cpig_jax.core.optim import Flat
from cpig_jax.core.trainer import (
    TrainState,
    make_trainer,
    push_history,
    reset_rollout,
    seed_keys,
    stack_hparams,
)
from cpig_jax.runs import checkpoint
from cpig_jax.runs import spec as run_spec
from cpig_jax.runs.checkpoint import CheckpointError
from cpig_jax.runs.spec import RunSpec, identity_of
from envs.core import MultiAgentEnv, tree_where


class RunDirError(Exception):
    """A run directory that cannot be played: missing files, or no checkpoint at the requested step."""


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    run_dir: Path
    spec: RunSpec
    env: MultiAgentEnv
    algo: Algorithm
    state: TrainState  # batched over the (sweep point, seed) runs, as checkpointed
    step: int  # env steps per seed the checkpoint was saved at

    def run_state(self, index: int) -> TrainState:
        return jax.tree.map(lambda x: x[index], self.state)

    def run_labels(self) -> list[str]:
        return [", ".join([f"seed={s}", *(f"{k}={v:g}" for k, v in p.items())]) for p, s in self.spec.runs]


def checkpoint_path(run_dir: Path, step: int | None) -> Path:
    ckpt_dir = run_dir / "checkpoints"
    found = sorted(
        (p for p in ckpt_dir.iterdir() if p.is_dir() and checkpoint._STEP_DIR.match(p.name))
        if ckpt_dir.is_dir()
        else [],
        key=checkpoint.step_of,
    )
    if not found:
        raise RunDirError(f"{run_dir}: no complete checkpoint in {ckpt_dir}")
    if step is None:
        return found[-1]
    for path in found:
        if checkpoint.step_of(path) == step:
            return path
    have = ", ".join(str(checkpoint.step_of(p)) for p in found)
    raise RunDirError(f"--step {step}: {run_dir} has no checkpoint at that env step; it has: {have}")


def load_run(run_dir: str | Path, step: int | None = None) -> LoadedRun:
    """The run's spec, env, algorithm and restored TrainState (see the module docstring)."""
    run_dir = Path(run_dir)
    try:
        saved = json.loads((run_dir / "config.json").read_text())
        spec = run_spec.spec_from_json(saved)
    except FileNotFoundError:
        raise RunDirError(f"{run_dir}: no config.json there (not a cpig_jax run directory)") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise RunDirError(f"{run_dir}: config.json is unreadable ({err})") from None
    path = checkpoint_path(run_dir, step)
    cfg = spec.config
    env = envs.make(cfg.env, cfg.reward, **cfg.env_kwargs)
    trainer = make_trainer(cfg, env)
    keys = seed_keys([seed for _, seed in spec.runs])
    hparams = stack_hparams([make_hparams(cfg, **point) for point, _ in spec.runs])
    template = jax.eval_shape(trainer.init_batch, keys, hparams)
    state, meta = checkpoint.restore(path, template, identity_of(spec))
    return LoadedRun(run_dir, spec, env, make_algorithm(cfg, env), state, int(meta["step"]))


@struct.dataclass
class MJXPose:
    """What an MJX frame is drawn from: the joint positions and velocities (the rest is recomputed)."""

    qpos: jax.Array
    qvel: jax.Array


def snapshot(state: Any) -> Any:
    """The part of an env state a frame is drawn from (module docstring)."""
    data = getattr(state, "data", None)
    if data is not None and hasattr(data, "qpos") and hasattr(data, "qvel"):
        return state.replace(data=MJXPose(data.qpos, data.qvel))
    return state


def intention_codes(config: Config, learner: Any, obs_history: jax.Array) -> jax.Array:
    """[n_agents] codebook index each agent's encoder picks from its history [n_agents, h, obs_dim] (eq. 8,
    execution mode); -1 for learners without an intention learner (w/o-IG, the baselines).

    The CPIG learner's `act` does not return its codes, so they are recomputed here from the same
    parameters with the same encoder module; they colour the agents only, acting stays `algo.act`.
    """
    encoder_params = getattr(learner, "encoder", None)
    codebook = getattr(learner, "codebook", None)
    if not encoder_params or codebook is None:
        return jnp.full(obs_history.shape[:1], -1, jnp.int32)
    if isinstance(encoder_params, Flat):  # CPIG stores its parameters as flat vectors
        encoder_params = encoder_params.tree
    encoder = intention.HistoryEncoder(code_dim=config.code_dim, hidden=config.encoder_hidden)
    z_e = jax.vmap(encoder.apply)(encoder_params, obs_history)
    return intention.nearest_code(z_e, codebook)[0]


@dataclasses.dataclass(frozen=True)
class Episodes:
    """Evaluation episodes on the host. Episode k has `lengths[k]` steps and `lengths[k] + 1` frames."""

    frames: Any  # snapshots [K, T, ...] of the state before each step (valid for t < lengths[k])
    final: Any  # snapshots [K, ...] of the state each episode ended in
    codes: np.ndarray  # [K, T + 1, n_agents] int: codes at frame t (index lengths[k]: the final state's)
    rewards: np.ndarray  # [K, T]: reward of step t (0 after the episode ended)
    lengths: np.ndarray  # [K] int
    returns: np.ndarray  # [K]

    @property
    def n(self) -> int:
        return len(self.lengths)

    def episode_frames(self, k: int) -> list[Any]:
        """The `lengths[k] + 1` state snapshots of episode k, its final state last."""
        steps = [jax.tree.map(lambda x, t=t: x[k, t], self.frames) for t in range(int(self.lengths[k]))]
        return [*steps, jax.tree.map(lambda x: x[k], self.final)]

    def episode_returns(self, k: int) -> np.ndarray:
        """Return accumulated up to each frame of episode k: [lengths[k] + 1], starting at 0."""
        length = int(self.lengths[k])
        return np.concatenate([[0.0], np.cumsum(self.rewards[k, :length])])


def make_player(config: Config, env: MultiAgentEnv, algo: Algorithm, n: int):
    """A jitted `play(state, key) -> dict of arrays` for `n` evaluation episodes of one run; see
    `play_episodes`. Mirrors `Trainer.evaluate` step for step, with the snapshots added."""
    h = config.history_len
    act = jax.vmap(algo.act, in_axes=(None, 0, 0, 0, None, None))
    codes_of = jax.vmap(lambda learner, hist: intention_codes(config, learner, hist), in_axes=(None, 0))

    def play(state: TrainState, key: jax.Array) -> dict:
        learner = state.learner
        reset_key, key = jax.random.split(key)
        env_state, ro = reset_rollout(env, reset_key, n, h)

        def step(carry, k):
            env_state, history, global_state, alive, last = carry
            act_key, step_key = jax.random.split(k)
            actions = act(learner, history, global_state, jax.random.split(act_key, n), state.hparams, False)
            keys = jax.random.split(step_key, n)
            next_state, ts, reached = jax.vmap(env.step_with_final)(env_state, actions, keys)
            ended = alive * ts.done
            reached_history = push_history(history, ts.final_obs, jnp.zeros_like(ts.done))
            last = jax.vmap(tree_where)(
                ended > 0, (jax.vmap(snapshot)(reached), codes_of(learner, reached_history)), last
            )
            out = {
                "frames": jax.vmap(snapshot)(env_state),
                "codes": codes_of(learner, history),
                "rewards": alive * ts.reward,
                "alive": alive,
            }
            alive = alive * (1.0 - ts.done)
            history = push_history(history, ts.obs, ts.done)
            return (next_state, history, ts.global_state, alive, last), out

        # each episode's final state as the step that ended it reached it (before the auto-reset)
        last = (jax.vmap(snapshot)(env_state), codes_of(learner, ro.obs_history))
        carry = (env_state, ro.obs_history, ro.global_state, jnp.ones((n,)), last)
        (_, _, _, _, last), out = jax.lax.scan(step, carry, jax.random.split(key, env.episode_length))
        final, final_codes = last
        out = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)  # [n, T, ...]
        return {**out, "final": final, "final_codes": final_codes}

    return jax.jit(play)


def play_episodes(loaded: LoadedRun, run: int, n: int, key: jax.Array) -> Episodes:
    """`n` evaluation episodes of run `run` (an index into `loaded.spec.runs`), played on the device."""
    play = make_player(loaded.spec.config, loaded.env, loaded.algo, n)
    return to_host(play(loaded.run_state(run), key))


def to_host(out: dict) -> Episodes:
    out = jax.device_get(out)
    lengths = np.sum(out["alive"] > 0, axis=1).astype(int)
    codes = np.concatenate([out["codes"], out["final_codes"][:, None]], axis=1)
    # Frame lengths[k] is the final state's: move its codes there from the end.
    for k, length in enumerate(lengths):
        codes[k, length] = out["final_codes"][k]
    rewards = np.asarray(out["rewards"], np.float64)
    return Episodes(
        frames=out["frames"],
        final=out["final"],
        codes=codes.astype(int),
        rewards=rewards,
        lengths=lengths,
        returns=rewards.sum(axis=1),
    )


def check_run_index(loaded: LoadedRun, run: int) -> None:
    n_runs = len(loaded.spec.runs)
    if not 0 <= run < n_runs:
        listing = "; ".join(f"{i}: {label}" for i, label in enumerate(loaded.run_labels()))
        raise RunDirError(f"--run {run}: the run directory has {n_runs} runs, 0..{n_runs - 1} ({listing})")


__all__ = [
    "CheckpointError",
    "Episodes",
    "LoadedRun",
    "RunDirError",
    "intention_codes",
    "load_run",
    "make_player",
    "play_episodes",
    "snapshot",
]
