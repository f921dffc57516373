"""Algorithms behind the `Algorithm` interface, collected by `registry`: one module per algorithm
(`mappo`, `mat`), or one folder where an algorithm has parts of its own (`cpig/`, `harl/` for HATD3 and
HASAC, `cmaven/`, `cmae/`), each with its learner in `learner.py` (HARL's in `hatd3.py` / `hasac.py`).

Importing this package registers the built-in algorithms (each learner module calls `registry.register`
for the names it provides: `cpig/learner.py` for CPIG and its variants, which share one learner;
`harl/hatd3.py`, `harl/hasac.py`, `mappo.py`, `mat.py`, `cmaven/learner.py`, `cmae/learner.py` for the
baselines).
`make_algorithm(config, env)` builds `config.algo`, its functions traced under `config.matmul_precision`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

# the import order is the registration order, which orders the registry's names
# isort: off
from cpig_jax.algos.cpig import learner as cpig  # noqa: F401
from cpig_jax.algos.harl import hasac, hatd3  # noqa: F401
from cpig_jax.algos import mappo, mat, registry  # noqa: F401

# isort: on
from cpig_jax.algos.base import Algorithm, with_matmul_precision
from envs.core import MultiAgentEnv

if TYPE_CHECKING:  # a type only: cpig_jax.core.config imports the registry, which imports this package
    from cpig_jax.core.config import Config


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
    if spec.on_policy and algo.behaviour_metrics is not None:
        raise ValueError(
            f"algo {config.algo!r}: on-policy but built with `behaviour_metrics` (a replay-buffer hook)"
        )
    return with_matmul_precision(algo, config.matmul_precision)


# registered after the learners they build on, so the order of the first names stays as it was
from cpig_jax.algos.cmae import learner as cmae  # noqa: E402, F401, I001
from cpig_jax.algos.cmaven import learner as cmaven  # noqa: E402, F401

__all__ = ["Algorithm", "make_algorithm", "registry"]
