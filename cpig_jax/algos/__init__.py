"""Algorithms behind the `Algorithm` interface, one module each, collected by `registry`.

Importing this package registers the built-in algorithms (each module calls `registry.register` for
the names it provides: `cpig.py` for CPIG and its variants, which share one learner; `hatd3.py`,
`hasac.py`, `mappo.py`, `mat.py`, `cmaven.py`, `cmae.py` for the baselines).
`make_algorithm(config, env)` builds `config.algo`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from cpig_jax.algos import cpig, hasac, hatd3, mappo, mat, registry  # noqa: E402, F401, I001  (registration)
from cpig_jax.algos.base import Algorithm
from envs.core import MultiAgentEnv

if TYPE_CHECKING:  # a type only: cpig_jax.config imports the registry, which imports this package
    from cpig_jax.config import Config


def make_algorithm(config: Config, env: MultiAgentEnv) -> Algorithm:
    """The registered builder of `config.algo`, checked against what its spec declares."""
    spec = registry.get(config.algo)
    algo = spec.build(config, env)
    rollout = config.rollout_length
    if algo.rollout_length != rollout or (algo.update_rollout is None) == spec.on_policy:
        raise ValueError(
            f"algo {config.algo!r}: built with rollout_length={algo.rollout_length} and update_rollout "
            f"{'set' if algo.update_rollout is not None else 'unset'}; its spec declares "
            f"rollout_length={rollout}"
        )
    if not spec.on_policy and algo.update is None:
        raise ValueError(f"algo {config.algo!r}: off-policy but built without `update`")
    return algo


# registered after the learners they build on, so the order of the first names stays as it was
from cpig_jax.algos import cmae, cmaven  # noqa: E402, F401

__all__ = ["Algorithm", "make_algorithm", "registry"]
