"""The interface every algorithm presents to the trainer.

An `Algorithm` is a bundle of pure functions over an algorithm-specific learner pytree; the trainer owns
envs, replay, evaluation and the scan, and never looks inside the learner. Its name, settings and builder
are registered in `cpig_jax.algos.registry`.

Off-policy algorithms (`rollout_length == 0`) get `update(learner, Batch, key, hparams)` on replay samples,
`updates_per_step` times per env step. On-policy algorithms (`rollout_length > 0`) get
`update_rollout(learner, Trajectory, key, hparams)` once per iteration on the `rollout_length` steps the
trainer has just collected from every env with `act(..., explore=True)`; they have no replay buffer.

Three optional hooks cost nothing when left None:
- `episode_start(learner, obs [n_agents, obs_dim], global_state [state_dim], key, hparams) -> latent`
  (a pytree): called by the trainer for ONE env at every reset (the initial one and each auto-reset, in
  training and in evaluation). The latent is carried in the env's rollout state, passed to
  `act(..., latent=latent)` at every step of the episode, and stored once per step in the replay buffer
  (`Batch.latent`) and the rollout (`Trajectory.latent`).
- `observe(learner, global_state [n_envs, state_dim], hparams) -> learner`: called once per training env
  step (warm-up included, not in evaluation) with the states the step reached (before any auto-reset).
- `behaviour_metrics(learner, Batch, key, hparams) -> dict of scalars` (off-policy): called ONCE per
  learning chunk, after its iterations, on a small batch freshly drawn from the replay buffer (its first
  states are what it measures); metrics of how the behaviour policy acts (CPIG's and HASAC's action stds),
  kept out of `update`, whose every op a GPU launches `updates_per_step` times per iteration. Its metric
  names are in `metric_names` (warm-up chunks log zeros for them, like the update's).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from cpig_jax.core.types import Batch, Trajectory  # noqa: F401  (re-exported: the learners' input types)

# The trainer vmaps every learner function over the runs (seeds x sweep points) under this axis name (a vmap
# axis; `core.sharding.RUN_AXIS` names the device mesh's axis those runs are split over).
RUN_VMAP_AXIS = "run"


def run_vmap(fn: Callable, **kwargs) -> Callable:
    """`jax.vmap(fn, **kwargs)` over the runs, as the trainer (and whatever compiles its parts) does."""
    return jax.vmap(fn, axis_name=RUN_VMAP_AXIS, **kwargs)


def in_lockstep(predicate: jax.Array) -> jax.Array:
    """A boolean that is the same in every run (a function of the update count, which all runs share), as
    ONE value for all of them under `run_vmap`, so that a `lax.cond` on it stays a conditional: vmap turns
    a cond on a predicate batched over the runs into both branches for every run and a select (HATD3's
    delayed actor update computed at every critic step). It is the AND over the runs, so only for values
    equal in all of them. Where no run axis is bound (a learner called alone or under a plain vmap) the
    predicate is returned as it is. Over several devices the AND is a one-scalar all-reduce."""
    try:
        return jax.lax.pmin(predicate.astype(jnp.int32), RUN_VMAP_AXIS) > 0
    except NameError:  # RUN_VMAP_AXIS unbound
        return predicate


class Algorithm(NamedTuple):
    name: str
    # (key, hparams) -> learner state pytree
    init: Callable[[jax.Array, Any], Any]
    # (learner, obs_history [n_agents, h, obs_dim] of ONE env, global_state [state_dim] of that env, key,
    #  hparams, explore: static bool[, latent=... when episode_start is set]) -> actions [n_agents, act_dim]
    #  in [-1, 1]. Each agent acts on its own history; the global state is there only for CPIG's
    #  critic-based choice among candidate actions.
    act: Callable[..., jax.Array]
    # (learner, Batch, key, hparams) -> (learner, metrics dict of scalars); one gradient update (off-policy)
    update: Callable[..., tuple[Any, dict[str, jax.Array]]] | None
    metric_names: tuple[str, ...]
    # env steps per env collected per iteration for `update_rollout`; 0 = off-policy (replay + `update`)
    rollout_length: int = 0
    # (learner, Trajectory, key, hparams) -> (learner, metrics); on-policy algorithms only
    update_rollout: Callable[..., tuple[Any, dict[str, jax.Array]]] | None = None
    # optional hooks (module docstring)
    episode_start: Callable[..., Any] | None = None
    observe: Callable[..., Any] | None = None
    behaviour_metrics: Callable[..., dict[str, jax.Array]] | None = None


def bind_steps(
    nets: Any, name: str, metric_names: tuple[str, ...], rollout_length: int = 0, **steps: Callable | None
) -> Algorithm:
    """An `Algorithm` of module-level steps `f(nets, ...)`, each bound to `nets` (the learner's networks
    and static settings; CPIG's `CPIGNets`, HATD3's `HATD3Nets`, ...). `steps`: Algorithm's function
    fields (`init`, `act`, `update`, `update_rollout`, hooks); None stays None. `rollout_length`: the
    on-policy learners' env steps per env per rollout (0: off-policy)."""
    bound = {k: None if f is None else functools.partial(f, nets) for k, f in steps.items()}
    return Algorithm(name=name, metric_names=metric_names, rollout_length=rollout_length, **bound)


# `matmul_precision` (cpig_jax.core.settings.MATMUL_PRECISIONS) -> what `jax.default_matmul_precision` takes;
# "default" wraps nothing, so its programs are those without the setting.
DOT_PRECISION = {"float32": "float32", "bfloat16": "BF16_BF16_F32"}


def with_matmul_precision(algo: Algorithm, precision: str) -> Algorithm:
    """`algo` with every function traced under `jax.default_matmul_precision` of `precision`: JAX reads it
    when a matmul is traced (its transposes in the backward pass keep it), so every network pass of the
    learner's steps gets it, inside any program that calls them, and nothing else (the env's physics)."""
    if precision == "default":
        return algo
    dot_precision = DOT_PRECISION[precision]

    def wrap(f: Callable) -> Callable:
        @functools.wraps(f)
        def under_precision(*args: Any, **kwargs: Any) -> Any:
            with jax.default_matmul_precision(dot_precision):
                return f(*args, **kwargs)

        return under_precision

    fields = {k: wrap(v) for k, v in algo._asdict().items() if callable(v)}
    return algo._replace(**fields)


def env_sizes(env: Any) -> dict[str, Any]:
    """The env's sizes and action mask, as the learners' networks tuples hold them (`**env_sizes(env)`)."""
    return dict(
        action_mask=jnp.asarray(env.action_mask),
        n_agents=env.n_agents,
        obs_dim=env.obs_dim,
        act_dim=env.act_dim,
        state_dim=env.state_dim,
    )
