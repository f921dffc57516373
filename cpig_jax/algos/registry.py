"""The algorithm registry: each algorithm declares everything about itself once, in its own module.

An `AlgorithmSpec` names one algorithm and carries its settings (`cpig_jax.core.settings.Setting`: name,
default, type, check), which of the settings are traced (sweepable `HParams`), its per-env-family defaults,
whether it is on-policy (and its rollout length) and its builder. `register` collects the specs; the trainer,
`Config`, the CLI and the policies ask the registry and know no algorithm by name. The built-in algorithms
register themselves when `cpig_jax.algos` is imported (this module's package), so any import of the registry
sees them. This module imports `cpig_jax.core.settings` only: `cpig_jax.core.config` imports the registry,
never the other way round (the algorithms read `Config` as a type only), so there is no import cycle
(`tests/test_imports.py`).

Key namespace (docs/algorithms.md, "Config keys"): a key is either a shared `Config` field or a setting of one
or more algorithms. A key declared by several algorithms (CPIG's settings by its variants, `harl_*` by HATD3
and HASAC) must be declared identically; a key may never shadow a shared field. New algorithms prefix their
own keys with their name (`mappo_clip`, `hatd3_policy_delay`); CPIG's keep the paper's symbols.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from cpig_jax.core.settings import SHARED_FIELD_NAMES, SHARED_TRACED, ConfigError, Setting

if TYPE_CHECKING:  # the config looks algorithms up here; this module reads it as a type only
    from cpig_jax.core.config import Config

FAMILIES = ("mpe", "mujoco")  # env-family keys of `AlgorithmSpec.defaults` (an env name is also allowed)


@dataclasses.dataclass(frozen=True)
class AlgorithmSpec:
    """Everything the rest of the package knows about one algorithm name.

    build(config, env) -> `Algorithm` (cpig_jax.algos.base). `traced`: the settings that become `HParams`
    fields (its own, or the shared ones in `settings.SHARED_TRACED`); `gamma` is always traced (the
    trainer's returns-to-go need it). `defaults`: family ("mpe" | "mujoco") or env name -> settings of any
    key, applied by `config.paper_config` (family first, then the env's own). `rollout_length(config)`:
    env steps per env per iteration of an on-policy algorithm (None: off-policy, replay + `update`).
    `n_step`: its TD targets read the buffer's n-step fields (`Config.n_step` > 1 allowed).
    `validate(config)`: cross-setting checks, raising ConfigError.
    """

    name: str
    build: Callable[[Config, Any], Any]
    settings: tuple[Setting, ...] = ()
    traced: tuple[str, ...] = ()
    defaults: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    rollout_length: Callable[[Config], int] | None = None
    n_step: bool = False
    validate: Callable[[Config], None] | None = None
    doc: str = ""

    @property
    def on_policy(self) -> bool:
        return self.rollout_length is not None

    @property
    def setting_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.settings)

    @property
    def hparam_names(self) -> tuple[str, ...]:
        """The traced settings in HParams order: gamma, then the declared ones."""
        return ("gamma",) + tuple(n for n in self.traced if n != "gamma")

    def setting(self, key: str) -> Setting | None:
        """The declaration of `key`: one of its own settings or a shared traced one (None if neither)."""
        for s in self.settings:
            if s.name == key:
                return s
        return SHARED_TRACED.get(key)


_SPECS: dict[str, AlgorithmSpec] = {}


def register(spec: AlgorithmSpec) -> AlgorithmSpec:
    """Add `spec`; ValueError if its name is taken or a setting clashes with a shared field or with
    another algorithm's declaration of the same key."""
    if spec.name in _SPECS:
        raise ValueError(f"algorithm {spec.name!r} is already registered")
    shared = {*SHARED_FIELD_NAMES, "algo_settings"}  # Config's fields
    own = spec.setting_names
    if len(set(own)) != len(own):
        raise ValueError(f"algorithm {spec.name!r}: a setting is declared twice in {own}")
    for s in spec.settings:
        if s.name in shared:
            raise ValueError(f"algorithm {spec.name!r}: setting {s.name!r} shadows the shared Config field")
        other = setting(s.name)
        if other is not None and other != s:
            raise ValueError(f"algorithm {spec.name!r}: setting {s.name!r} differs from {owners(s.name)}'s")
    unknown = [n for n in spec.traced if n not in own and n not in SHARED_TRACED]
    if unknown:
        raise ValueError(f"algorithm {spec.name!r}: traced {unknown} are neither its settings nor shared")
    keys = set(own) | shared
    for where, values in spec.defaults.items():
        bad = sorted(set(values) - keys)
        if bad:
            raise ValueError(f"algorithm {spec.name!r}: defaults[{where!r}] sets unknown keys {bad}")
    _SPECS[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    """Remove a registered algorithm (tests that register a toy one clean up with this)."""
    _SPECS.pop(name, None)


def names() -> tuple[str, ...]:
    return tuple(_SPECS)


def get(name: str) -> AlgorithmSpec:
    """The spec of `name`; ConfigError naming the registered ones (closest first) when unknown."""
    if name in _SPECS:
        return _SPECS[name]
    close = difflib.get_close_matches(str(name), list(_SPECS), n=3, cutoff=0.6)
    hint = f"did you mean: {', '.join(close)}; " if close else ""
    raise ConfigError(f"algo={name!r}: unknown; {hint}allowed: {', '.join(_SPECS)}")


def setting(key: str) -> Setting | None:
    """The declaration of `key` by any registered algorithm (all declarations of a key are equal)."""
    for spec in _SPECS.values():
        for s in spec.settings:
            if s.name == key:
                return s
    return None


def owners(key: str) -> tuple[str, ...]:
    """The algorithms that declare `key`."""
    return tuple(n for n, spec in _SPECS.items() if key in spec.setting_names)
