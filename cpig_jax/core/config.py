"""Run configuration: one frozen, typed dataclass, validated eagerly (before anything is compiled).

`Config` holds the settings every algorithm shares (env, loop, replay, the common learner rates) as
fields (declared in `cpig_jax.core.settings.SharedFields`), and the selected algorithm's own settings in
`algo_settings`; those are declared by the algorithm's module (its `AlgorithmSpec` in
`cpig_jax.algos.registry`) and read as attributes like the fields (`config.code_dim`), their declared
default when not given; a setting of another algorithm is no attribute. `HParams` holds the algorithm's
traced settings as arrays, so a sweep over them is one more vmap. `paper_config(env, reward)` gives the
paper's settings for an env family.

This module imports the registry (and with it the registered algorithms, which read `Config` and `HParams`
as types only) and `cpig_jax.core.settings`; nothing it imports imports it back (`tests/test_imports.py`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cpig_jax.algos import registry
from cpig_jax.core.settings import MATMUL_PRECISIONS, SHARED_TRACED, UPDATE_METRICS, ConfigError, SharedFields

MPE_ENVS = ("navigation", "reference")


@dataclasses.dataclass(frozen=True, init=False)
class Config(SharedFields):
    # --- the shared fields: `SharedFields` (cpig_jax/core/settings.py) ---
    # --- the algorithm's own settings (declared by its module), as sorted (key, value) pairs ---
    algo_settings: tuple[tuple[str, Any], ...] = ()

    def __init__(self, **kwargs: Any) -> None:
        """Fields by name; any other key must be a setting some registered algorithm declares (it goes to
        `algo_settings` unless it equals the declared default, so equal settings give equal configs;
        `validate` then refuses one that is not the selected algorithm's)."""
        names = {f.name for f in dataclasses.fields(self)}
        settings = dict(kwargs.pop("algo_settings", ()))
        for key in [k for k in kwargs if k not in names]:
            settings[key] = kwargs.pop(key)
        for key in list(settings):
            declared = registry.setting(key)
            if declared is None:
                raise TypeError(f"Config: unknown key {key!r} (neither a field nor an algorithm's setting)")
            if _same(settings[key], declared.default):
                del settings[key]
        for f in dataclasses.fields(self):
            if f.name != "algo_settings":
                object.__setattr__(self, f.name, kwargs.get(f.name, f.default))
        object.__setattr__(self, "algo_settings", tuple(sorted(settings.items())))

    def __getattr__(self, name: str) -> Any:
        """A setting of the selected algorithm: its value in `algo_settings`, else its declared default.
        AttributeError for any other name, a setting of another algorithm included (naming its owners)."""
        if name.startswith("__") or name == "algo_settings":
            raise AttributeError(name)
        algo = object.__getattribute__(self, "algo")
        if algo not in registry.names():
            raise AttributeError(f"Config has no field {name!r} (and algo={algo!r} is not registered)")
        spec = registry.get(algo)
        if name in spec.setting_names:
            for key, value in object.__getattribute__(self, "algo_settings"):
                if key == name:
                    return value
            return spec.setting(name).default
        owners = registry.owners(name)
        whose = f"a setting of {', '.join(owners)}, not of algo={algo}" if owners else "no field or setting"
        raise AttributeError(
            f"Config: {name!r} is {whose}; algo={algo}'s settings: {', '.join(spec.setting_names) or 'none'}"
        )

    @property
    def spec(self) -> registry.AlgorithmSpec:
        """The registry's `AlgorithmSpec` of `algo`."""
        return registry.get(self.algo)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return dict(self.env_options)

    @property
    def on_policy(self) -> bool:
        """On-policy algorithms collect a rollout per iteration and use no replay buffer or warm-up."""
        return self.spec.on_policy

    @property
    def rollout_length(self) -> int:
        """Env steps per env in one on-policy iteration (0 = off-policy)."""
        return self.spec.rollout_length(self) if self.on_policy else 0

    @property
    def steps_per_iteration(self) -> int:
        """Env steps per seed in one trainer iteration: n_envs (off-policy), n_envs x rollout (on-policy)."""
        return self.n_envs * (self.rollout_length if self.on_policy else 1)

    @property
    def iters_per_chunk(self) -> int:
        return self.eval_every // self.steps_per_iteration

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.total_steps / self.eval_every)

    @property
    def warmup_chunks(self) -> int:
        return 0 if self.on_policy else math.ceil(self.warmup_steps / self.eval_every)

    def replay_capacity(self, episode_length: int) -> int:
        """Replay slots per env that a run of this config gets: never more than it can fill.

        buffer_size // n_envs, capped at the steps per env the run takes (n_chunks x iters_per_chunk; one
        slot per env per iteration) plus one, and never below 2 episodes or n_step + 1 slots (validate's
        minimum). The spare slot keeps a capped buffer from ever filling, so it samples exactly the slots
        the uncapped buffer would (see `buffer.sample_slots`): the cap changes memory, not results. The
        config keeps the user's buffer_size; this is derived from it when the trainer is built
        (`cpig_jax.run`), and a resumed run with more --steps gets the larger buffer (`buffer.resize`)."""
        per_env = self.buffer_size // self.n_envs
        steps_per_env = self.n_chunks * self.iters_per_chunk
        return min(per_env, max(steps_per_env + 1, 2 * episode_length, self.n_step + 1))

    def replay_buffer_size(self, episode_length: int) -> int:
        """Transitions per seed the run's replay buffer holds: `replay_capacity` x n_envs (<= buffer_size)."""
        return self.replay_capacity(episode_length) * self.n_envs

    def replace(self, **changes: Any) -> Config:
        """A copy with `changes` (fields or algorithm settings) applied."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        settings = dict(values.pop("algo_settings"))
        settings.update(changes.pop("algo_settings", ()))
        return Config(**{**values, **settings, **changes})

    def settings(self) -> dict[str, Any]:
        """Every setting of the selected algorithm, with its value (given or default)."""
        return {name: getattr(self, name) for name in self.spec.setting_names}


def _same(a: Any, b: Any) -> bool:
    return type(a) is type(b) and a == b


@struct.dataclass
class HParams:
    """The algorithm's traced settings as arrays (scalars per seed; a sweep stacks them on a leading axis),
    read as attributes (`hp.gamma`, `hp.actor_lr`); which ones there are is the algorithm's
    `AlgorithmSpec.hparam_names`."""

    values: dict[str, jax.Array]

    def __getattr__(self, name: str) -> jax.Array:
        if name.startswith("__") or name == "values":
            raise AttributeError(name)
        values = object.__getattribute__(self, "values")
        if name not in values:
            raise AttributeError(f"HParams has no traced setting {name!r}; it has: {', '.join(values)}")
        return values[name]


def sweepable(config: Config) -> tuple[str, ...]:
    """The traced (sweepable) settings of `config.algo`."""
    return config.spec.hparam_names


def make_hparams(config: Config, **overrides: float) -> HParams:
    """HParams of `config.algo` from the config's values, with `overrides` (name -> float) applied."""
    names = sweepable(config)
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise ConfigError(
            f"not sweepable for algo={config.algo}: {', '.join(unknown)}; "
            f"its sweepable keys: {', '.join(names)}"
        )
    values = {name: overrides.get(name, getattr(config, name)) for name in names}
    for name, value in values.items():
        check_hparam(config, name, value)
    return HParams({k: jnp.asarray(v, jnp.float32) for k, v in values.items()})


def check_hparam(config: Config, name: str, value: Any) -> None:
    """A traced value: a finite number within the range its declaration allows."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{name}={value!r}: must be a finite number")
    check = config.spec.setting(name).check  # an own setting or a shared traced one
    problem = check(value) if check else None
    if problem:
        raise ConfigError(f"{name}={value!r}: {problem}")


def _int_at_least(config: Config, low: int, *names: str, note: str = "") -> None:
    """Each named field an integer (not a bool) >= `low`; ConfigError naming the first that is not."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ConfigError(f"{name}={value!r}: must be an integer >= {low}{note}")


def validate_settings(config: Config) -> None:
    """The algorithm's own settings: none of another algorithm's, each within its declared check."""
    spec = config.spec
    own = set(spec.setting_names)
    for key, _ in config.algo_settings:
        if key not in own:
            holders = ", ".join(registry.owners(key))
            raise ConfigError(f"{key}: a setting of {holders}, not of algo={config.algo}")
    for s in spec.settings:
        value = getattr(config, s.name)
        problem = s.check(value) if s.check else None
        if problem:
            raise ConfigError(f"{s.name}={value!r}: {problem}")
    if spec.validate is not None:
        spec.validate(config)


def validate(config: Config) -> Config:
    """Raise ConfigError naming the first bad field; return the config unchanged when it is valid."""
    import envs  # local: keep config importable without the env packages loaded

    if config.env not in envs.registered():
        raise ConfigError(f"env={config.env!r}: unknown; allowed: {', '.join(envs.registered())}")
    if config.reward not in envs.REWARD_TYPES:
        raise ConfigError(f"reward={config.reward!r}: allowed: {', '.join(envs.REWARD_TYPES)}")
    spec = config.spec  # ConfigError naming the registered algorithms when unknown
    _int_at_least(
        config,
        1,
        "n_seeds",
        "total_steps",
        "n_envs",
        "updates_per_step",
        "eval_every",
        "eval_episodes",
        "buffer_size",
        "batch_size",
        "history_len",
        "n_step",
    )
    _int_at_least(config, 0, "seed", "warmup_steps")
    _int_at_least(config, 0, "update_unroll", note=" (0: all updates on a GPU)")
    unroll = config.update_unroll
    if unroll and config.updates_per_step % unroll:
        divisors = [d for d in range(1, config.updates_per_step + 1) if config.updates_per_step % d == 0]
        raise ConfigError(
            f"update_unroll={unroll}: must divide updates_per_step={config.updates_per_step} "
            f"(allowed: 0, {', '.join(map(str, divisors))}; 0: all of them on a GPU, 1 elsewhere)"
        )
    if config.eval_every % config.n_envs:
        raise ConfigError(
            f"eval_every={config.eval_every}: must be a multiple of n_envs={config.n_envs} "
            "(one chunk = eval_every / n_envs iterations)"
        )
    if config.update_metrics not in UPDATE_METRICS:
        raise ConfigError(f"update_metrics={config.update_metrics!r}: allowed: {', '.join(UPDATE_METRICS)}")
    if config.matmul_precision not in MATMUL_PRECISIONS:
        raise ConfigError(
            f"matmul_precision={config.matmul_precision!r}: allowed: {', '.join(MATMUL_PRECISIONS)}"
        )
    for name in SHARED_TRACED:
        check_hparam(config, name, getattr(config, name))
    validate_settings(config)
    if config.n_step > 1 and not spec.n_step:
        n_step_algos = [n for n in registry.names() if registry.get(n).n_step]
        raise ConfigError(
            f"n_step={config.n_step}: only {', '.join(n_step_algos)} use n-step; algo={config.algo} needs 1"
        )
    try:
        env = envs.make(config.env, config.reward, **config.env_kwargs)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"env_options={dict(config.env_options)!r}: {err}") from None
    if config.on_policy:  # no replay buffer and no warm-up: the buffer checks do not apply
        _validate_rollout(config)
        return config
    per_env = config.buffer_size // config.n_envs
    if config.n_step >= per_env:
        raise ConfigError(
            f"n_step={config.n_step}: must be < the buffer's steps per env, buffer_size // n_envs = {per_env}"
        )
    if per_env < 2 * env.episode_length:
        raise ConfigError(
            f"buffer_size={config.buffer_size}: must hold at least 2 episodes "
            f"({2 * env.episode_length} steps) "
            f"per env, i.e. >= {2 * env.episode_length * config.n_envs} with n_envs={config.n_envs}"
        )
    if config.warmup_steps < config.batch_size and config.warmup_steps < config.total_steps:
        raise ConfigError(
            f"warmup_steps={config.warmup_steps}: must be >= batch_size={config.batch_size} so the first "
            "update samples a filled buffer"
        )
    return config


def _validate_rollout(config: Config) -> None:
    if config.eval_every % config.steps_per_iteration:
        raise ConfigError(
            f"eval_every={config.eval_every}: must be a multiple of n_envs x rollout length = "
            f"{config.steps_per_iteration} (one on-policy iteration = one rollout of every env)"
        )


def env_family(env: str) -> str:
    """ "mpe" or "mujoco": the key of an algorithm's per-family defaults."""
    return "mpe" if env in MPE_ENVS else "mujoco"


def paper_config(env: str, reward: str = "dense", **changes: Any) -> Config:
    """The paper's settings for `env` (MPE: 2M steps, eval every 1000 steps x 20 episodes;
    MuJoCo: 5M steps, eval every 10000 steps x 40 episodes), then the algorithm's own defaults for the env
    (`AlgorithmSpec.defaults`: by env family, then by env name) when `changes["algo"]` names one, then
    `changes`."""
    if env in MPE_ENVS:
        base = Config(env=env, reward=reward, total_steps=2_000_000, eval_every=1_000, eval_episodes=20)
    else:
        base = Config(env=env, reward=reward, total_steps=5_000_000, eval_every=10_000, eval_episodes=40)
    algo = changes.get("algo", base.algo)
    defaults = registry.get(algo).defaults if algo in registry.names() else {}
    base = base.replace(algo=algo)
    for key in (env_family(env), env):  # the family's settings, then the task's own
        base = base.replace(**defaults.get(key, {}))
    return base.replace(**changes)
