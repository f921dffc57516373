"""The trainer: one jitted `lax.scan` chunk of iterations, then a jitted evaluation; vmapped over seeds.

`make_trainer(config, env)` returns a `Trainer` of pure functions:
- `init(key, hparams) -> TrainState` for ONE seed / sweep point,
- `train_chunk(state, learn) -> (state, metrics)`: `config.iters_per_chunk` iterations followed by an
  evaluation of `eval_episodes` episodes (mask on, no noise). An off-policy iteration steps the `n_envs`
  training envs once, stores the transitions and (when `learn`) runs `updates_per_step` gradient updates;
  an on-policy iteration (`algo.rollout_length > 0`) collects `rollout_length` steps of every env in an
  inner scan and (when `learn`) runs `algo.update_rollout` on them, with no replay buffer. Either way a
  chunk covers `eval_every` env steps per seed (`config.steps_per_iteration` per iteration).
and batched, jitted versions over a leading seed/sweep axis (`init_batch`, `train_chunk_batch`), with the
TrainState donated so the replay buffer is updated in place.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from cpig_jax.algos import make_algorithm
from cpig_jax.algos.base import Algorithm, run_vmap
from cpig_jax.core.buffer import BufferState, make_replay_buffer
from cpig_jax.core.config import Config, HParams, make_hparams
from cpig_jax.core.types import Trajectory, Transition
from cpig_jax.rl.stochasticity import STD_STATES
from envs.core import MultiAgentEnv


@struct.dataclass
class RolloutState:
    env_state: Any  # batched over n_envs
    obs_history: jax.Array  # [n_envs, n_agents, h, obs_dim]: zeros before the episode start
    global_state: jax.Array  # [n_envs, state_dim]: state the next actions are taken in
    episode_return: jax.Array  # [n_envs]
    latent: Any = None  # pytree of [n_envs, ...]: the episode latents (None without `episode_start`)


@struct.dataclass
class TrainState:
    learner: Any
    buffer: BufferState | None  # None for on-policy algorithms
    rollout: RolloutState
    key: jax.Array
    env_steps: jax.Array  # [] int32, env steps taken per seed so far
    hparams: HParams


BEHAVIOUR_KEY = 0x5D  # folded into the chunk's key for `behaviour_metrics`
BEHAVIOUR_STATES = STD_STATES  # buffer states `behaviour_metrics` is given once per chunk


class TrainerParts(NamedTuple):
    """The pieces a chunk is built from, for tools that look inside one (`bench.py census-chunk`)."""

    algo: Algorithm
    acting: Acting
    buffer: Any  # ReplayBuffer, None for on-policy algorithms
    iteration: Callable[[TrainState, bool], tuple[TrainState, dict]]


class Trainer(NamedTuple):
    config: Config
    env: MultiAgentEnv
    init: Callable[[jax.Array, HParams], TrainState]
    train_chunk: Callable[[TrainState, bool], tuple[TrainState, dict]]
    evaluate: Callable[[TrainState, jax.Array], dict]
    init_batch: Callable
    train_chunk_batch: Callable
    buffer_bytes_per_seed: int
    parts: TrainerParts


def push_history(history: jax.Array, obs: jax.Array, done: jax.Array) -> jax.Array:
    """Shift in the newest observation; on a new episode the history restarts from zeros."""
    shifted = jnp.concatenate([history[..., 1:, :], obs[..., None, :]], axis=-2)
    fresh = jnp.zeros_like(history).at[..., -1, :].set(obs)
    return jnp.where(done[..., None, None, None], fresh, shifted)


def reset_rollout(env: MultiAgentEnv, key: jax.Array, n: int, history_len: int) -> tuple[Any, RolloutState]:
    env_state, ts = jax.vmap(env.reset)(jax.random.split(key, n))
    history = jnp.zeros((n, env.n_agents, history_len, env.obs_dim)).at[:, :, -1].set(ts.obs)
    return env_state, RolloutState(env_state, history, ts.global_state, jnp.zeros((n,)))


class Acting(NamedTuple):
    """Acting in and stepping a batch of envs, shared by training and evaluation (`make_acting`)."""

    reset: Callable[..., RolloutState]  # (learner, key, n, hparams) -> fresh rollout of n envs
    act: Callable[..., jax.Array]  # (learner, rollout, key, hparams, explore) -> actions [n, n_agents, A]
    step: Callable[..., tuple]  # (learner, rollout, actions, key, hparams) -> (rollout, ts, episode return)


def make_acting(algo: Algorithm, env: MultiAgentEnv, history_len: int) -> Acting:
    """The policy's actions in every env, env steps with auto-reset, histories, running returns, and the
    episode latents of an algorithm with `episode_start` (drawn at every reset; no keys are split for them
    otherwise, so an algorithm without the hook sees the same random stream as before it existed)."""
    hook = algo.episode_start

    def start_latents(learner, obs, global_state, key, hp):
        keys = jax.random.split(key, obs.shape[0])
        return jax.vmap(hook, in_axes=(None, 0, 0, 0, None))(learner, obs, global_state, keys, hp)

    def reset(learner, key: jax.Array, n: int, hp: HParams) -> RolloutState:
        if hook is None:
            return reset_rollout(env, key, n, history_len)[1]
        key, latent_key = jax.random.split(key)
        ro = reset_rollout(env, key, n, history_len)[1]
        return ro.replace(
            latent=start_latents(learner, ro.obs_history[:, :, -1], ro.global_state, latent_key, hp)
        )

    def act(learner, ro: RolloutState, key: jax.Array, hp: HParams, explore: bool) -> jax.Array:
        keys = jax.random.split(key, ro.global_state.shape[0])
        if hook is None:
            return jax.vmap(algo.act, in_axes=(None, 0, 0, 0, None, None))(
                learner, ro.obs_history, ro.global_state, keys, hp, explore
            )
        return jax.vmap(lambda hist, s, k, z: algo.act(learner, hist, s, k, hp, explore, latent=z))(
            ro.obs_history, ro.global_state, keys, ro.latent
        )

    def step(learner, ro: RolloutState, actions: jax.Array, key: jax.Array, hp: HParams):
        """Step every env once; returns the new rollout, the TimeStep and each env's running episode return
        including this step (before an ended episode's is zeroed)."""
        n = actions.shape[0]
        if hook is not None:
            key, latent_key = jax.random.split(key)
        env_state, ts = jax.vmap(env.step)(ro.env_state, actions, jax.random.split(key, n))
        ep_return = ro.episode_return + ts.reward
        latent = ro.latent
        if hook is not None:
            fresh = start_latents(learner, ts.obs, ts.global_state, latent_key, hp)
            at_reset = lambda new, old: jnp.where(ts.done.reshape((n,) + (1,) * (new.ndim - 1)), new, old)
            latent = jax.tree.map(at_reset, fresh, latent)
        rollout = RolloutState(
            env_state=env_state,
            obs_history=push_history(ro.obs_history, ts.obs, ts.done),
            global_state=ts.global_state,
            episode_return=ep_return * (1.0 - ts.done.astype(jnp.float32)),
            latent=latent,
        )
        return rollout, ts, ep_return

    return Acting(reset, act, step)


def learn_is_static(config: Config) -> bool:
    """Whether `train_chunk`'s `learn` is a static argument: for on-policy algorithms, which have no warm-up
    chunk (one program anyway) and keep their update outside any conditional; off-policy ones trace it, so
    their warm-up and learning chunks are one compiled program. `make_trainer` and `sharding` jit by it."""
    return config.on_policy


def update_unroll(config: Config, backend: str | None = None) -> int:
    """Updates per trip of an iteration's update loop on `backend` (default: JAX's): `config.update_unroll`,
    or where that is 0 (the default) all `updates_per_step` of them on a GPU, where the iteration's updates
    become one CUDA graph whose concurrent schedule overlaps them where they are independent (5 seeds of
    CPIG on Navigation: 7.14 -> 6.07 ms per iteration on an H100, BENCHMARKS.md), and 1 elsewhere (XLA:CPU
    runs one kernel at a time, and would compile the update that many times over)."""
    if config.update_unroll:
        return config.update_unroll
    return config.updates_per_step if (backend or jax.default_backend()) == "gpu" else 1


def run_updates(update: Callable, learner: Any, xs: Any, unroll: int, metrics: str) -> tuple[Any, dict]:
    """An iteration's updates, `update(learner, x) -> (learner, metrics)` for each x of `xs` (leading axis:
    the updates) in order, `unroll` of them per trip of the loop (the same updates), and their metrics by
    `metrics` (UPDATE_METRICS): "mean" the mean over the updates; "last" the last update's, where the loop
    runs all but the last without returning metrics, so XLA drops the code that computes only them (CPIG's
    update: 30 of its 285 launches, BENCHMARKS.md)."""
    n = jax.tree.leaves(xs)[0].shape[0]
    if metrics == "mean" or n == 1:
        learner, per_update = jax.lax.scan(update, learner, xs, unroll=unroll)
        return learner, jax.tree.map(jnp.mean, per_update)
    head, last = jax.tree.map(lambda x: x[:-1], xs), jax.tree.map(lambda x: x[-1], xs)
    quiet = lambda carry, x: (update(carry, x)[0], None)  # noqa: E731
    learner, _ = jax.lax.scan(quiet, learner, head, unroll=True if unroll >= n else unroll)
    return update(learner, last)


def make_trainer(config: Config, env: MultiAgentEnv) -> Trainer:
    """The training program of one run (`Trainer`: init, train_chunk, evaluate, batched jitted versions).

    Long because it is a factory: short closures over the algorithm, the buffer and the static loop sizes
    (warm-up, off- vs on-policy iteration, evaluation), none long itself, bound once per program."""
    algo = make_algorithm(config, env)
    on_policy, unroll = config.on_policy, update_unroll(config)
    n_envs, h = config.n_envs, config.history_len
    acting = make_acting(algo, env, h)
    buffer = None
    if not on_policy:
        buffer = make_replay_buffer(
            env, config.buffer_size, config.n_envs, h, config.n_step, latent_shapes(algo, env, config)
        )
    scalar_info = sorted(
        k for k, v in jax.eval_shape(env.reset, jax.random.key(0))[1].info.items() if v.shape == ()
    )

    def init(key: jax.Array, hparams: HParams) -> TrainState:
        learner_key, env_key, key = jax.random.split(key, 3)
        learner = algo.init(learner_key, hparams)
        return TrainState(
            learner=learner,
            buffer=None if buffer is None else buffer.init(),
            rollout=acting.reset(learner, env_key, n_envs, hparams),
            key=key,
            env_steps=jnp.zeros((), jnp.int32),
            hparams=hparams,
        )

    def behaviour_actions(state: TrainState, key: jax.Array, learn: jax.Array | bool) -> jax.Array:
        """Exploring policy actions of every training env, or uniform random ones in warm-up chunks. With a
        traced `learn` (off-policy) both are computed from the same key and one is selected (no
        conditional: a few kernels of random actions per learning iteration, the policy's acting per
        warm-up one), so the warm-up and the learning chunks are one program (`train_chunk`)."""
        uniform = lambda: jax.vmap(env.random_actions)(jax.random.split(key, n_envs))  # noqa: E731
        if isinstance(learn, bool) and not learn:
            return uniform()
        policy = acting.act(state.learner, state.rollout, key, state.hparams, True)
        return policy if isinstance(learn, bool) else jnp.where(learn, policy, uniform())

    def train_step(state: TrainState, key: jax.Array, learn: jax.Array | bool):
        """Act in every training env once and step it; -> (state, rollout before, actions, ts, stats)."""
        act_key, step_key = jax.random.split(key)
        ro = state.rollout
        actions = behaviour_actions(state, act_key, learn)
        rollout, ts, ep_return = acting.step(state.learner, ro, actions, step_key, state.hparams)
        done = ts.done.astype(jnp.float32)
        stats = {"episodes": jnp.sum(done), "return_sum": jnp.sum(done * ep_return)}
        for k in scalar_info:
            stats[f"info_{k}_sum"] = jnp.sum(done * ts.info[k])
        learner = state.learner
        if algo.observe is not None:
            learner = algo.observe(learner, ts.final_global_state, state.hparams)
        state = state.replace(learner=learner, rollout=rollout, env_steps=state.env_steps + n_envs)
        return state, ro, actions, ts, stats

    def env_step(state: TrainState, key: jax.Array, learn: jax.Array | bool) -> tuple[TrainState, dict]:
        """Act in every training env once and store the transitions (off-policy)."""
        state, ro, actions, ts, stats = train_step(state, key, learn)
        transition = Transition(
            global_state=ro.global_state,
            obs=ro.obs_history[:, :, -1],
            t_in_episode=ro.env_state.step,
            actions=actions,
            timestep=ts,
            latent=ro.latent,
        )
        return state.replace(buffer=buffer.add(state.buffer, transition, state.hparams.gamma)), stats

    def collect_step(state: TrainState, key: jax.Array, learn: jax.Array | bool) -> tuple[TrainState, tuple]:
        """Act in every training env once and return the transition (on-policy)."""
        state, ro, actions, ts, stats = train_step(state, key, learn)
        transition = Trajectory(
            obs_history=ro.obs_history,
            global_state=ro.global_state,
            actions=actions,
            reward=ts.reward,
            terminal=ts.terminal,
            truncated=ts.truncated,
            next_global_state=ts.final_global_state,
            next_obs=ts.final_obs,
            latent=ro.latent,
        )
        return state, (transition, stats)

    def learn_step(learner: Any, buf: BufferState, hp: HParams, key: jax.Array) -> tuple[Any, dict]:
        # The buffer does not change during an iteration's updates, so every update's batch is drawn up front
        # in one vmapped sample (one set of gathers instead of updates_per_step sequential ones); the keys are
        # those the update loop would have split, so the batches are the same.
        sample_keys, update_keys = jnp.moveaxis(
            jax.vmap(jax.random.split)(jax.random.split(key, config.updates_per_step)), 1, 0
        )
        batches = jax.vmap(lambda k: buffer.sample(buf, k, config.batch_size, hp.gamma))(sample_keys)

        def one_update(learner, xs):
            batch, update_key = xs
            return algo.update(learner, batch, update_key, hp)

        xs, which = (batches, update_keys), config.update_metrics
        learner, metrics = run_updates(one_update, learner, xs, unroll, which)
        return learner, {**no_metrics(), **metrics}

    def no_metrics() -> dict:
        """Zeros for every metric the algorithm names (the behaviour metrics too: a chunk's own
        `behaviour_metrics` replace them), so both branches of an iteration's update give the same keys."""
        return {k: jnp.zeros(()) for k in algo.metric_names}

    def no_update(learner: Any, *_) -> tuple[Any, dict]:
        """A warm-up iteration's learner and metrics: unchanged, zeros."""
        return learner, no_metrics()

    def off_policy_iteration(state: TrainState, learn: jax.Array) -> tuple[TrainState, dict]:
        key, env_key, learn_key = jax.random.split(state.key, 3)
        state, stats = env_step(state.replace(key=key), env_key, learn)
        # A conditional, not a static switch, so that warm-up and learning chunks are one compiled program;
        # its operands are the learner and the (read-only) buffer, and only the learner comes back, so the
        # buffer is never copied. `learn` is one value for every seed (not vmapped): a real conditional.
        learner, metrics = jax.lax.cond(
            learn, learn_step, no_update, state.learner, state.buffer, state.hparams, learn_key
        )
        return state.replace(learner=learner), {**stats, **metrics}

    def on_policy_iteration(state: TrainState, learn: bool) -> tuple[TrainState, dict]:
        key, env_key, learn_key = jax.random.split(state.key, 3)
        step_keys = jax.random.split(env_key, algo.rollout_length)
        state, (trajectory, stats) = jax.lax.scan(
            lambda s, k: collect_step(s, k, learn), state.replace(key=key), step_keys
        )
        stats = jax.tree.map(jnp.sum, stats)  # episode counts and sums over the whole rollout
        if learn:  # static here: an on-policy run has no warm-up chunk, so it compiles one program anyway
            learner, metrics = algo.update_rollout(state.learner, trajectory, learn_key, state.hparams)
            state = state.replace(learner=learner)
        else:
            metrics = no_metrics()
        return state, {**stats, **metrics}

    iteration = on_policy_iteration if on_policy else off_policy_iteration

    def evaluate(state: TrainState, key: jax.Array) -> dict:
        """`eval_episodes` episodes in parallel, deterministic mask M = 1, no exploration noise; CPIG's
        consistency and diffusion policies choose among `eval_candidates` samples with the critic. Each
        env's first episode counts (the scan runs one episode length)."""
        n, learner, hp = config.eval_episodes, state.learner, state.hparams
        reset_key, key = jax.random.split(key)

        def step(carry, k):
            ro, alive, returns, infos = carry
            act_key, step_key = jax.random.split(k)
            actions = acting.act(learner, ro, act_key, hp, False)
            ro, ts, _ = acting.step(learner, ro, actions, step_key, hp)
            returns = returns + alive * ts.reward
            ended = alive * ts.done
            infos = {k: v + ended * ts.info[k] for k, v in infos.items()}
            return (ro, alive * (1.0 - ts.done), returns, infos), None

        infos = {k: jnp.zeros((n,)) for k in scalar_info}
        carry = (acting.reset(learner, reset_key, n, hp), jnp.ones((n,)), jnp.zeros((n,)), infos)
        (_, _, returns, infos), _ = jax.lax.scan(step, carry, jax.random.split(key, env.episode_length))
        out = {"eval_return": jnp.mean(returns), "eval_return_std": jnp.std(returns)}
        out.update({f"eval_{k}": jnp.mean(v) for k, v in infos.items()})
        return out

    def behaviour_metrics(state: TrainState) -> dict:
        """The algorithm's behaviour-policy metrics on BEHAVIOUR_STATES freshly sampled buffer states, with
        keys folded from the state's key (no key of training or evaluation changes)."""
        sample_key, metric_key = jax.random.split(jax.random.fold_in(state.key, BEHAVIOUR_KEY))
        batch = buffer.sample(state.buffer, sample_key, BEHAVIOUR_STATES, state.hparams.gamma)
        return algo.behaviour_metrics(state.learner, batch, metric_key, state.hparams)

    def train_chunk(state: TrainState, learn: jax.Array | bool = True) -> tuple[TrainState, dict]:
        """`learn` False: a warm-up chunk (uniform random actions, no update). Off-policy it is traced, one
        program for both kinds of chunk: one compile per run instead of two (the warm-up program was most
        of a learning program's: the env step, the buffer write, the evaluation)."""
        if not learn_is_static(config):
            learn = jnp.asarray(learn, bool)
        state, per_iter = jax.lax.scan(
            lambda s, _: iteration(s, learn), state, None, length=config.iters_per_chunk
        )
        episodes = jnp.sum(per_iter.pop("episodes"))
        denom = jnp.maximum(episodes, 1.0)
        metrics = {
            "train_return": jnp.where(episodes > 0, jnp.sum(per_iter.pop("return_sum")) / denom, jnp.nan),
            "train_episodes": episodes,
        }
        for k in scalar_info:
            metrics[f"train_{k}"] = jnp.where(
                episodes > 0, jnp.sum(per_iter.pop(f"info_{k}_sum")) / denom, jnp.nan
            )
        metrics.update({k: jnp.mean(v) for k, v in per_iter.items()})
        if algo.behaviour_metrics is not None:  # off-policy only (make_algorithm): `learn` is traced here
            shapes = jax.eval_shape(behaviour_metrics, state)
            zeros = lambda _: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)  # noqa: E731
            metrics.update(jax.lax.cond(learn, behaviour_metrics, zeros, state))
        key, eval_key = jax.random.split(state.key)
        metrics.update(evaluate(state, eval_key))
        metrics["env_steps"] = state.env_steps
        return state.replace(key=key), metrics

    init_batch = jax.jit(run_vmap(init))
    train_chunk_batch = jax.jit(
        run_vmap(train_chunk, in_axes=(0, None)),
        static_argnums=(1,) if learn_is_static(config) else (),
        donate_argnums=0,
    )
    return Trainer(
        config,
        env,
        init,
        train_chunk,
        evaluate,
        init_batch,
        train_chunk_batch,
        0 if buffer is None else buffer.bytes_per_seed,
        TrainerParts(algo, acting, buffer, iteration),
    )


def latent_shapes(algo: Algorithm, env: MultiAgentEnv, config: Config) -> Any:
    """Shapes of ONE env's episode latent (None when the algorithm has no `episode_start`)."""
    if algo.episode_start is None:
        return None
    hp = make_hparams(config)
    learner = jax.eval_shape(algo.init, jax.random.key(0), hp)
    obs = jax.ShapeDtypeStruct((env.n_agents, env.obs_dim), jnp.float32)
    state = jax.ShapeDtypeStruct((env.state_dim,), jnp.float32)
    return jax.eval_shape(algo.episode_start, learner, obs, state, jax.random.key(0), hp)


def stack_hparams(hparams: list[HParams]) -> HParams:
    """Stack per-seed/sweep-point HParams on a leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *hparams)


def seed_keys(seeds: list[int]) -> jax.Array:
    """One root key per seed, independent of how many seeds run together."""
    return jnp.stack([jax.random.key(s) for s in seeds])


__all__ = [
    "TrainState",
    "RolloutState",
    "Acting",
    "make_acting",
    "Trainer",
    "make_trainer",
    "push_history",
    "stack_hparams",
    "seed_keys",
]
