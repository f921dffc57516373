"""A tiny deterministic env for buffer and trainer tests, with values easy to work out by hand.

State x (3 floats) counts up by 1 each step from a random start; reward = step index + 1 (1, 2, 3, 4 over
an episode); an agent-0 action above 0.5 terminates. Agent 0 sees x[0:2], agent 1 sees x[2].
"""

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import MultiAgentEnv


@struct.dataclass
class ToyState:
    x: jax.Array
    step: jax.Array


class ToyEnv(MultiAgentEnv):
    def __init__(self, *, reward="dense", episode_length=4):
        self.name, self.reward_type = "toy", reward
        self.n_agents, self.obs_sizes, self.act_sizes = 2, (2, 1), (1, 2)
        self.state_dim, self.episode_length = 3, episode_length
        self.obs_index = np.array([[0, 1], [2, -1]], np.int32)

    def reset_state(self, key):
        return ToyState(jnp.round(jax.random.uniform(key, (3,), maxval=100.0)), jnp.zeros((), jnp.int32))

    def step_state(self, state, actions):
        reward = state.step.astype(jnp.float32) + 1.0
        return ToyState(state.x + 1.0, state.step + 1), reward, actions[0, 0] > 0.5

    def agent_obs(self, state):
        return jnp.stack([state.x[0:2], jnp.stack([state.x[2], 0.0])])

    def global_state(self, state):
        return state.x

    def info(self, state):
        return {"x0": state.x[0]}
