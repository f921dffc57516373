"""Reference: mpe2 `simple_reference_v3` (continuous actions) in JAX, with dense (mpe2) and sparse rewards.

Two agents (size 0.05, not colliding, speaking dim_c = 10) and three landmarks with fixed colours red, green,
blue. Matches mpe2 1.1.1:

- goals: agent i holds mpe2's `goal_b`, a landmark drawn uniformly (independently per agent), and
  `goal_a` = the other agent. Agent i sees the colour of its `goal_b` and is rewarded for the *other* agent's
  distance to it, so each agent's own target is the landmark that only the other agent sees
  (`goal_landmark[other]`) and the agents must tell each other where to go;
- action [15] in [-1, 1], read as mpe2's continuous action (a + 1) / 2: 5 movement entries
  [no-op, -x, +x, -y, +y], then 10 comm entries; the comm (in [0, 1]) is written during the step, after the
  physics, so the other agent sees it in the next observation (zeros after reset);
- observation [21] = own vel 2, landmark positions relative to the agent 6 (no own position, as mpe2),
  colour of the own `goal_b` 3, the other agent's comm 10;
- dense reward of agent i: (1 - local_ratio) * mean_j L_j + local_ratio * L_i, with
  L_i = -|p_other(i) - p_landmark(goal_landmark[i])|; the team reward is the mean over agents (= mean_j L_j);
- sparse reward (this project's; the paper states a success reward without its threshold):
  `sparse_credit="all"`: +1 on a step where every agent is closer than `goal_radius` to its own target
  (equivalently: every L_i > -goal_radius); `"agent"`: +1 per agent at its target (per-target credit). The
  defaults come from `experiments/calibrate_sparse.py` (docs/environments.md, "Sparse MPE calibration");
  `sparse_credit="all", goal_radius=0.1` is the original definition;
- reset: goals uniform over the 3 landmarks, positions uniform in [-1, 1]^2, velocities and comm zero;
  25 steps per episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import MultiAgentEnv
from envs.mpe import world
from envs.options import COMMON_RULES, POSITIVE, Choice, Real

N_AGENTS = 2
N_LANDMARKS = 3
DIM_C = 10
AGENT_SIZE = 0.05
LANDMARK_COLOURS = np.array([[0.75, 0.25, 0.25], [0.25, 0.75, 0.25], [0.25, 0.25, 0.75]], np.float32)
OTHER = np.array([1, 0], np.int32)  # the other agent of agent i
# the success term: both agents at their targets | +1 per agent at its target
SPARSE_CREDITS = ("all", "agent")
OPTION_RULES = {
    **COMMON_RULES,
    "goal_radius": POSITIVE,
    "sparse_credit": Choice(SPARSE_CREDITS),
    "local_ratio": Real(0.0, 1.0),
}


@struct.dataclass
class ReferenceState:
    agent_pos: jax.Array  # [2, 2]
    agent_vel: jax.Array  # [2, 2]
    landmark_pos: jax.Array  # [3, 2]
    comm: jax.Array  # [2, DIM_C] in [0, 1]: each agent's utterance from the last step
    # [2] int32: mpe2's agents[i].goal_b, the landmark agent i sees the colour of and wants the OTHER agent at
    goal_landmark: jax.Array
    step: jax.Array  # [] int32: steps taken in this episode


class Reference(MultiAgentEnv):
    """Cooperative communication (simple_reference). Options: see `__init__`."""

    name = "reference"

    def __init__(
        self,
        *,
        reward: str = "dense",
        goal_radius: float = 0.3,
        sparse_credit: str = "all",
        local_ratio: float = 0.5,
        episode_length: int = 25,
    ):
        """
        Args:
            reward: "dense" (mpe2's reward) or "sparse" (both agents at their targets).
            goal_radius: sparse reward: an agent is at its target when closer than this, in (0, inf).
            sparse_credit: sparse reward: "all" (+1 on a step with both agents at their targets) or "agent"
                (+1 per agent at its target).
            local_ratio: dense reward: weight of the agent's own term, in [0, 1] (mpe2 default 0.5).
            episode_length: steps per episode (mpe2's max_cycles), >= 1.
        """
        self.set_options(OPTION_RULES, locals())
        self.n_agents = N_AGENTS
        obs_size = 2 + 2 * N_LANDMARKS + 3 + DIM_C
        self.obs_sizes = (obs_size,) * N_AGENTS
        self.act_sizes = (world.N_MOVE + DIM_C,) * N_AGENTS
        self.state_dim = obs_size * N_AGENTS
        self.obs_index = np.arange(self.state_dim, dtype=np.int32).reshape(N_AGENTS, obs_size)
        self._size = np.full(N_AGENTS, AGENT_SIZE, np.float32)
        self._collide = np.zeros(N_AGENTS, bool)

    # ----- dynamics -----
    def reset_state(self, key: jax.Array) -> ReferenceState:
        goal_key, agent_key, landmark_key = jax.random.split(key, 3)
        return ReferenceState(
            agent_pos=jax.random.uniform(agent_key, (N_AGENTS, 2), minval=-1.0, maxval=1.0),
            agent_vel=jnp.zeros((N_AGENTS, 2), jnp.float32),
            landmark_pos=jax.random.uniform(landmark_key, (N_LANDMARKS, 2), minval=-1.0, maxval=1.0),
            comm=jnp.zeros((N_AGENTS, DIM_C), jnp.float32),
            goal_landmark=jax.random.randint(goal_key, (N_AGENTS,), 0, N_LANDMARKS, dtype=jnp.int32),
            step=jnp.zeros((), jnp.int32),
        )

    def step_state(self, state: ReferenceState, actions: jax.Array):
        pos, vel = world.physics_step(
            state.agent_pos, state.agent_vel, actions, size=self._size, collide=self._collide
        )
        comm = world.to_unit_interval(actions[:, world.N_MOVE :])
        next_state = state.replace(agent_pos=pos, agent_vel=vel, comm=comm, step=state.step + 1)
        return next_state, self.reward(next_state), jnp.zeros((), bool)

    # ----- rewards (functions of the reached state) -----
    def goal_distance(self, state: ReferenceState) -> jax.Array:
        """[2]: distance of the other agent to agent i's goal landmark (-L_i, mpe2's `reward(agent_i)`)."""
        return world.norm(state.agent_pos[OTHER] - state.landmark_pos[state.goal_landmark])

    def dense_agent_rewards(self, state: ReferenceState) -> jax.Array:
        """[2] mpe2's per-agent reward."""
        local_reward = -self.goal_distance(state)
        return (1.0 - self.local_ratio) * jnp.mean(local_reward) + self.local_ratio * local_reward

    def agents_at_goal(self, state: ReferenceState) -> jax.Array:
        """[] int32: agents closer than `goal_radius` to their own target."""
        return jnp.sum(self.goal_distance(state) < self.goal_radius).astype(jnp.int32)

    def sparse_reward(self, state: ReferenceState) -> jax.Array:
        at_goal = self.agents_at_goal(state)
        if self.sparse_credit == "all":
            return (at_goal == N_AGENTS).astype(jnp.float32)
        return at_goal.astype(jnp.float32)

    def agent_rewards(self, state: ReferenceState) -> jax.Array:
        """[2] rewards of the active type; the sparse reward is a team reward, given to every agent."""
        if self.reward_type == "dense":
            return self.dense_agent_rewards(state)
        return jnp.broadcast_to(self.sparse_reward(state), (N_AGENTS,))

    def reward(self, state: ReferenceState) -> jax.Array:
        """[] team reward of the transition that reached `state`: mean of the per-agent rewards."""
        return jnp.mean(self.agent_rewards(state))

    # ----- observations -----
    def agent_obs(self, state: ReferenceState) -> jax.Array:
        landmark_rel = world.relative_to_self(state.agent_pos, state.landmark_pos)  # [2, 6]
        goal_colour = jnp.asarray(LANDMARK_COLOURS)[state.goal_landmark]  # [2, 3]
        return jnp.concatenate([state.agent_vel, landmark_rel, goal_colour, state.comm[OTHER]], axis=-1)

    def global_state(self, state: ReferenceState) -> jax.Array:
        return self.agent_obs(state).reshape(-1)

    def info(self, state: ReferenceState) -> dict[str, jax.Array]:
        """Metrics of the reached state. At reset, agent_rewards is what that state would earn (not 0)."""
        return {
            "agent_rewards": self.agent_rewards(state),
            "dense_reward": jnp.mean(self.dense_agent_rewards(state)),
            "sparse_reward": self.sparse_reward(state),
            "agents_at_goal": self.agents_at_goal(state),
        }
