"""CMAE (Liu et al., "Cooperative Exploration for Multi-Agent Deep RL", ICML 2021) on HATD3 learners.

Two off-policy learners share one replay buffer: the task learner (HATD3, `hatd3.py`, on the env's
reward) and the exploration learner (a second HATD3 whose actors and critics also see the episode's goal,
on the intrinsic goal reward). At every episode start (`episode_start`) a shared goal is chosen from the
visitation counts -- the least-visited visited SimHash cell of the restricted space with the lowest
normalised entropy (`cmae_goals.choose_goal`) -- and the episode is an exploration episode with a
probability annealed over training (`cmae_goals.explore_probability`). Every env step's states update the
counts (`observe`). The goal travels with each stored step (the episode latent), so the intrinsic reward
1[cell of the reached state = goal] is computed when a batch is sampled, for every stored step: both
learners train on all the data, each on its own reward.

The task learner is HATD3 (docs/algorithms.md): it is the deterministic off-policy actor-critic of this
project (CMAE's own continuous-action runs build on MADDPG / TD3-style learners), its exploration noise
is a fixed Gaussian that the exploration episodes replace rather than compete with (HASAC's entropy
term would add a second exploration drive), and its learner is reused whole, twice.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cpig_jax.algos.base import Algorithm, bind_steps
from cpig_jax.algos.cmae import goals, simhash
from cpig_jax.algos.harl import hatd3
from cpig_jax.algos.harl.hatd3 import METRICS as HATD3_METRICS
from cpig_jax.algos.harl.hatd3 import HATD3Learner
from cpig_jax.algos.registry import AlgorithmSpec, register
from cpig_jax.core.settings import ConfigError, Setting, positive, positive_int, unit_closed

# The exploration learner's critic loss and Q, the batch's mean goal reward, the current probability of an
# exploration episode, and the mean over restricted spaces of the cells visited so far.
EXPLORE_METRICS = (
    "explore_critic_loss",
    "explore_q_mean",
    "goal_reward",
    "explore_probability",
    "visited_cells",
)
METRICS = HATD3_METRICS + EXPLORE_METRICS


@struct.dataclass
class CMAELatent:
    """One env's episode latent: chosen at its reset, carried through the episode, stored with each step."""

    explore: jax.Array  # [] bool: the exploration policy acts in this episode
    goal: goals.Goal  # the shared goal of the episode (also stored in task episodes: both learners use it)


@struct.dataclass
class CMAELearner:
    task: HATD3Learner  # acts in task episodes and in evaluation; trained on the env's reward
    explore: HATD3Learner  # goal-conditioned; acts in exploration episodes; trained on the goal reward
    counts: jax.Array  # [P, 2^k] int32: SimHash visit counts of every restricted space
    observed: jax.Array  # [] int32: env steps per seed seen by `observe` (drives the exploration schedule)


@dataclasses.dataclass(frozen=True)
class GoalConditionedSpec:
    """The env shapes a HATD3 learner reads, with the goal features appended to every agent observation and
    to the global state: the exploration learner is an ordinary HATD3 on this widened spec."""

    n_agents: int
    obs_dim: int
    act_dim: int
    state_dim: int
    action_mask: np.ndarray

    @classmethod
    def widen(cls, env, goal_dim: int) -> GoalConditionedSpec:
        return cls(
            env.n_agents, env.obs_dim + goal_dim, env.act_dim, env.state_dim + goal_dim, env.action_mask
        )


def append_goal(x: jax.Array, features: jax.Array) -> jax.Array:
    """x [B, ..., F_x] with goal features [B, F_g] broadcast over the middle axes -> [B, ..., F_x + F_g]."""
    features = features.reshape(features.shape[:1] + (1,) * (x.ndim - 2) + features.shape[1:])
    return jnp.concatenate([x, jnp.broadcast_to(features, x.shape[:-1] + features.shape[-1:])], axis=-1)


def goal_batch(batch, features: jax.Array, goal_reward: jax.Array):
    """The exploration learner's view of a replay batch: goal features appended to every observation
    history and state, the goal reward in place of the env's (n_step = 1: `nstep_reward` is the one-step
    reward, `nstep_discount` = gamma (1 - terminal) is kept)."""
    histories = ("obs_history", "next_obs_history", "tail_obs_history", "nstep_obs_history")
    states = ("global_state", "next_global_state", "tail_global_state", "nstep_global_state")
    widened = {name: append_goal(getattr(batch, name), features) for name in histories + states}
    return batch.replace(**widened, reward=goal_reward, nstep_reward=goal_reward)


class CMAENets(NamedTuple):
    """CMAE's two HATD3 learners' networks (the task one on the env's spec, the exploration one on the
    goal-widened spec), its fixed hash and the exploration schedule: what its steps read besides the
    learner state."""

    task: hatd3.HATD3Nets
    explore: hatd3.HATD3Nets
    hasher: simhash.SimHash
    schedule: tuple[float, float, int]  # cmae_explore_start, cmae_explore_end, cmae_explore_decay_steps


def make_hasher(config, env) -> simhash.SimHash:
    """CMAE's SimHash of the env's global state over its restricted spaces (settings `cmae_hash_*`)."""
    projections = simhash.default_projections(env.state_dim)
    return simhash.make_simhash(
        projections, env.state_dim, config.cmae_hash_bits, jax.random.key(config.cmae_hash_seed),
        config.cmae_hash_scale,
    )  # fmt: skip


def make_nets(config, env) -> CMAENets:
    """CMAE's networks; settings `cmae_*` (docs/algorithms.md) plus HATD3's for both learners."""
    hasher = make_hasher(config, env)
    goal_dim = hasher.n_projections + hasher.n_bits
    return CMAENets(
        task=hatd3.make_nets(config, env),
        explore=hatd3.make_nets(config, GoalConditionedSpec.widen(env, goal_dim)),
        hasher=hasher,
        schedule=(config.cmae_explore_start, config.cmae_explore_end, config.cmae_explore_decay_steps),
    )


def make_cmae(config, env) -> Algorithm:
    """CMAE behind the `Algorithm` interface: this module's steps bound to the networks (`make_nets`)."""
    return bind_steps(
        make_nets(config, env), "cmae", METRICS, init=init, act=act, update=update,
        episode_start=episode_start, observe=observe,
    )  # fmt: skip


def goal_features(nets: CMAENets, goal: goals.Goal) -> jax.Array:
    return goals.goal_features(goal, nets.hasher.n_projections, nets.hasher.n_bits)


def init(nets: CMAENets, key: jax.Array, hp) -> CMAELearner:
    task_key, explore_key = jax.random.split(key)
    return CMAELearner(
        task=hatd3.init(nets.task, task_key, hp),
        explore=hatd3.init(nets.explore, explore_key, hp),
        counts=simhash.init_counts(nets.hasher),
        observed=jnp.zeros((), jnp.int32),
    )


def episode_start(nets: CMAENets, learner: CMAELearner, obs, global_state, key: jax.Array, hp) -> CMAELatent:
    """The episode's latent: explore with the scheduled probability; the goal from the current counts."""
    del obs, global_state, hp  # the goal is shared by all agents and envs: it depends on the counts only
    p = goals.explore_probability(learner.observed, *nets.schedule)
    return CMAELatent(jax.random.uniform(key) < p, goals.choose_goal(learner.counts, nets.hasher.n_cells))


def observe(nets: CMAENets, learner: CMAELearner, global_state: jax.Array, hp) -> CMAELearner:
    """Count the states of one env step of every env: global_state [n_envs, state_dim]."""
    del hp
    counts = simhash.add_counts(learner.counts, simhash.codes(nets.hasher, global_state))
    return learner.replace(counts=counts, observed=learner.observed + global_state.shape[0])


def act(
    nets: CMAENets,
    learner,
    obs_history,
    global_state,
    key,
    hp,
    explore: bool,
    latent: CMAELatent | None = None,
):
    """Task actions; in a training env whose episode explores, the goal-conditioned exploration ones."""
    task_key, explore_key = jax.random.split(key)
    actions = hatd3.act(nets.task, learner.task, obs_history, global_state, task_key, hp, explore)
    if not explore or latent is None:  # evaluation (and acting without a latent) uses the task policy
        return actions
    features = goal_features(nets, latent.goal)
    goal_history = append_goal(obs_history[None], features[None])[0]
    goal_state = jnp.concatenate([global_state, features])
    explore_actions = hatd3.act(
        nets.explore, learner.explore, goal_history, goal_state, explore_key, hp, True
    )
    return jnp.where(latent.explore, explore_actions, actions)


def update_explore(nets: CMAENets, learner: CMAELearner, batch, key: jax.Array, hp):
    """One HATD3 update of the exploration learner on the goal reward of the goal stored with each step
    (the reached, pre-reset state of the step scores it). Returns (learner, its metrics, the goal reward)."""
    goal = batch.latent.goal
    reward = goals.goal_reward(nets.hasher, batch.nstep_global_state, goal)
    explore, metrics = hatd3.update(
        nets.explore, learner.explore, goal_batch(batch, goal_features(nets, goal), reward), key, hp
    )
    return learner.replace(explore=explore), metrics, reward


def update(nets: CMAENets, learner: CMAELearner, batch, key: jax.Array, hp):
    """One HATD3 update of each learner on the same batch: the task one on the env's reward, the
    exploration one on the goal reward (`update_explore`)."""
    task_key, explore_key = jax.random.split(key)
    task, metrics = hatd3.update(nets.task, learner.task, batch, task_key, hp)
    explored, explore_metrics, reward = update_explore(nets, learner, batch, explore_key, hp)
    metrics = {
        **metrics,
        "explore_critic_loss": explore_metrics["critic_loss"],
        "explore_q_mean": explore_metrics["q_mean"],
        "goal_reward": jnp.mean(reward),
        "explore_probability": goals.explore_probability(learner.observed, *nets.schedule),
        "visited_cells": jnp.mean(simhash.distinct_cells(learner.counts).astype(jnp.float32)),
    }
    return explored.replace(task=task), metrics


def _check(config) -> None:
    """Cross-setting checks: the exploration learner's goal reward is a one-step reward."""
    if config.n_step != 1:
        raise ConfigError(
            f"n_step={config.n_step}: cmae needs 1 (the goal reward of an n-step window would need every "
            "state in it; the exploration learner uses one-step targets)"
        )
    if config.cmae_hash_bits > simhash.MAX_BITS:
        raise ConfigError(f"cmae_hash_bits={config.cmae_hash_bits}: must be <= {simhash.MAX_BITS}")


def _non_negative_int(v) -> str | None:
    ok = isinstance(v, int) and not isinstance(v, bool) and v >= 0
    return None if ok else "must be an integer >= 0"


# HATD3's published settings for both learners (hatd3.SPEC.defaults), one-step targets everywhere; the
# exploration schedule anneals over the first half of the paper's budget (MPE 2M, MuJoCo 5M env steps).
SETTINGS = hatd3.SPEC.settings + (
    Setting("cmae_hash_bits", 8, int, "k, SimHash bits per restricted space (2^k count cells)", positive_int),
    Setting("cmae_hash_scale", 1.0, float, "states are divided by it before hashing", positive),
    Setting(
        "cmae_hash_seed",
        0,
        int,
        "seed of the fixed Gaussian hash (the same for every run seed)",
        _non_negative_int,
    ),
    Setting("cmae_explore_start", 1.0, float, "P(exploration episode) at step 0", unit_closed),
    Setting("cmae_explore_end", 0.1, float, "P(exploration episode) after the decay", unit_closed),
    Setting("cmae_explore_decay_steps", 1_000_000, int, "env steps of the linear decay", positive_int),
)
SPEC = register(
    AlgorithmSpec(
        name="cmae",
        build=make_cmae,
        settings=SETTINGS,
        traced=hatd3.SPEC.traced,
        defaults={
            "mpe": dict(hatd3.SPEC.defaults["mpe"], n_step=1),
            "mujoco": dict(hatd3.SPEC.defaults["mujoco"], n_step=1, cmae_explore_decay_steps=2_500_000),
        },
        validate=_check,
        doc="CMAE: shared exploration goals from SimHash counts of restricted spaces, on HATD3 learners",
    )
)
