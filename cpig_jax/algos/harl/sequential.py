"""HARL's sequential (heterogeneous-agent) actor update, as one `lax.scan` over an agent order.

HATD3 and HASAC (Zhong et al., "Heterogeneous-Agent Reinforcement Learning", JMLR 2024) update the agents
one after another in a fresh random order; agent i_m's objective is evaluated at the joint action in which
the agents i_1..i_{m-1} already act with their UPDATED policies (the multi-agent advantage decomposition
behind their monotonic-improvement guarantee). Per-agent state is stacked on a leading agent axis, so the
scan picks agent i's slice, updates it and writes it back.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

from cpig_jax.core.settings import Setting, widths

# Settings of HARL's learners, declared by both HATD3 and HASAC (docs/reference.md §2; HARL MAMuJoCo
# defaults).
HARL_SETTINGS = (
    Setting(
        "harl_hidden", (256, 256), tuple[int, ...], "actor and twin-critic MLP widths (ReLU) [HARL]", widths
    ),
    Setting("harl_fixed_order", False, bool, "agents in order 0..n-1, not a fresh random order [HARL]"),
)
# HARL's tuned configs (tuned_configs/{mamujoco,pettingzoo_mpe}/<task>/<algo>/config.json) all have batch
# 1000, buffer 1e6, polyak 0.005, gamma 0.99 and 1 update per vector step (train_interval 50 x
# update_per_train 1).
HARL_COMMON = dict(batch_size=1000, updates_per_step=1, tau=0.005, harl_hidden=(256, 256))


def random_order(key: jax.Array, n_agents: int, fixed: bool) -> jax.Array:
    """[n_agents] int32: a fresh random permutation, or 0..n-1 when `fixed` (HARL's fixed_order)."""
    if fixed:
        return jax.numpy.arange(n_agents, dtype=jax.numpy.int32)
    return jax.random.permutation(key, n_agents).astype(jax.numpy.int32)


def take_agent(tree: Any, i: jax.Array) -> Any:
    """Agent i's slice of a pytree stacked on a leading agent axis (i may be traced)."""
    return jax.tree.map(lambda x: x[i], tree)


def put_agent(tree: Any, i: jax.Array, agent_tree: Any) -> Any:
    """Write agent i's slice back into a stacked pytree."""
    return jax.tree.map(lambda x, y: x.at[i].set(y), tree, agent_tree)


def sequential_update(
    order: jax.Array,
    agent_states: Any,
    joint_actions: jax.Array,
    agent_step: Callable[[jax.Array, Any, jax.Array, jax.Array], tuple[Any, jax.Array, dict]],
    keys: jax.Array,
) -> tuple[Any, jax.Array, dict]:
    """Update the agents one after another in `order` (HARL's sequential scheme).

    agent_states: pytree stacked on the agent axis (params, optimiser states, temperatures, ...).
    joint_actions: [B, n_agents, act_dim], every agent's current-policy actions before any update.
    agent_step(i, state_i, joint_actions, key) -> (new state_i, agent i's action under its NEW policy
    [B, act_dim], metrics): one agent's update; `joint_actions` there already holds the new actions of the
    agents updated before i. keys: [n_agents] keys, one per position in the order.
    Returns (agent_states, final joint actions, metrics stacked in update order).
    """

    def body(carry, inputs):
        states, joint = carry
        i, key = inputs
        new_state, new_action, metrics = agent_step(i, take_agent(states, i), joint, key)
        return (put_agent(states, i, new_state), joint.at[:, i].set(new_action)), metrics

    (agent_states, joint_actions), metrics = jax.lax.scan(body, (agent_states, joint_actions), (order, keys))
    return agent_states, joint_actions, metrics
