"""Navigation: mpe2 `simple_spread_v3` (continuous actions) in JAX, with dense (mpe2) and sparse rewards.

N agents (size 0.15, colliding, silent) must cover N fixed landmarks (size 0.05, not colliding).
Matches mpe2 1.1.1:

- action [5] in [-1, 1], read as mpe2's continuous action (a + 1) / 2 = [no-op, -x, +x, -y, +y];
- observation [4 + 2 N + 4 (N - 1)] (18 for N = 3) = own vel 2, own pos 2, landmark positions relative to
  the agent 2 N, other agents' relative positions 2 (N - 1) (increasing index), other agents' comm 2 (N - 1)
  (always zero: the agents are silent, mpe2 still reserves dim_c = 2 per other agent);
- dense reward of agent i (after the physics step): (1 - local_ratio) * G + local_ratio * L_i with
  G = -sum over landmarks of the nearest agent's distance, L_i = -#{j != i : |p_i - p_j| < 0.3};
  the team reward is the mean over agents;
- sparse reward (this project's; the paper states a success reward without its threshold): the success
  term minus 1 per colliding agent pair (|p_i - p_j| < 0.3, each pair once). `sparse_credit="all"`: +1 on a
  step where every landmark has an agent closer than `cover_radius` (the paper's "all targets" reading);
  `"landmark"`: +1 per covered landmark (per-target credit, as Roy et al. 2020's sparse spread). The
  defaults come from `experiments/calibrate_sparse.py` by a rule fixed before any learner ran on them
  (docs/environments.md, "Sparse MPE calibration"); `sparse_credit="all", cover_radius=0.1` is the original
  definition;
- reset: agent and landmark positions uniform in [-1, 1]^2, velocities and comm zero; 25 steps per episode.

Landmarks neither move nor collide here, so the physics runs on the agents only (landmarks receive and exert
no force in mpe2 either).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import MultiAgentEnv
from envs.mpe import world
from envs.options import COMMON_RULES, POSITIVE, Choice, Integer, Real

AGENT_SIZE = 0.15
SPARSE_CREDITS = ("all", "landmark")  # success when every landmark is covered | +1 per covered landmark
DIM_C = 2  # simple_spread's comm width; the agents are silent, so it only pads the observation with zeros


@struct.dataclass
class NavigationState:
    agent_pos: jax.Array  # [n_agents, 2]
    agent_vel: jax.Array  # [n_agents, 2]
    landmark_pos: jax.Array  # [n_landmarks, 2]
    comm: (
        jax.Array
    )  # [n_agents, DIM_C]: always zero (silent agents), kept so the obs is a function of the state
    step: jax.Array  # [] int32: steps taken in this episode


OPTION_RULES = {
    **COMMON_RULES,
    "n_agents": Integer(2),
    "cover_radius": POSITIVE,
    "sparse_credit": Choice(SPARSE_CREDITS),
    "local_ratio": Real(0.0, 1.0),
}


class Navigation(MultiAgentEnv):
    """Cooperative navigation (simple_spread). Options: see `__init__`."""

    name = "navigation"

    def __init__(
        self,
        *,
        reward: str = "dense",
        n_agents: int = 3,
        cover_radius: float = 0.3,
        sparse_credit: str = "all",
        local_ratio: float = 0.5,
        episode_length: int = 25,
    ):
        """
        Args:
            reward: "dense" (mpe2's reward) or "sparse" (coverage bonus minus collisions).
            n_agents: number of agents, and of landmarks (mpe2's N), >= 2.
            cover_radius: sparse reward: a landmark is covered by an agent closer than this, in (0, inf).
            sparse_credit: sparse reward's success term: "all" (+1 on a step with every landmark covered) or
                "landmark" (+1 per covered landmark).
            local_ratio: dense reward: weight of the local collision term, in [0, 1] (mpe2 default 0.5).
            episode_length: steps per episode (mpe2's max_cycles), >= 1.
        """
        self.set_options(OPTION_RULES, locals())
        n = self.n_landmarks = self.n_agents
        obs_size = 4 + 2 * self.n_landmarks + (2 + DIM_C) * (n - 1)
        self.obs_sizes = (obs_size,) * n
        self.act_sizes = (world.N_MOVE,) * n
        self.state_dim = obs_size * n
        self.obs_index = np.arange(self.state_dim, dtype=np.int32).reshape(n, obs_size)
        self._others = world.others_index(n)
        self._size = np.full(n, AGENT_SIZE, np.float32)
        self._collide = np.ones(n, bool)

    # ----- dynamics -----
    def reset_state(self, key: jax.Array) -> NavigationState:
        agent_key, landmark_key = jax.random.split(key)
        n = self.n_agents
        return NavigationState(
            agent_pos=jax.random.uniform(agent_key, (n, 2), minval=-1.0, maxval=1.0),
            agent_vel=jnp.zeros((n, 2), jnp.float32),
            landmark_pos=jax.random.uniform(landmark_key, (self.n_landmarks, 2), minval=-1.0, maxval=1.0),
            comm=jnp.zeros((n, DIM_C), jnp.float32),
            step=jnp.zeros((), jnp.int32),
        )

    def step_state(self, state: NavigationState, actions: jax.Array):
        pos, vel = world.physics_step(
            state.agent_pos, state.agent_vel, actions, size=self._size, collide=self._collide
        )
        next_state = state.replace(agent_pos=pos, agent_vel=vel, step=state.step + 1)
        return next_state, self.reward(next_state), jnp.zeros((), bool)

    # ----- rewards (functions of the reached state, as mpe2 computes them after the physics step) -----
    def _collisions(self, state: NavigationState) -> jax.Array:
        """[n, n] bool, True where distinct agents overlap (mpe2 `is_collision`: distance < sum of sizes)."""
        dist = world.norm(world.pairwise_delta(state.agent_pos, state.agent_pos))
        d_min = self._size[:, None] + self._size[None, :]
        return (dist < d_min) & ~np.eye(self.n_agents, dtype=bool)

    def _nearest_agent_dist(self, state: NavigationState) -> jax.Array:
        """[n_landmarks]: distance from each landmark to its nearest agent."""
        return jnp.min(world.norm(world.pairwise_delta(state.landmark_pos, state.agent_pos)), axis=-1)

    def dense_agent_rewards(self, state: NavigationState) -> jax.Array:
        """[n_agents] mpe2's per-agent reward."""
        global_reward = -jnp.sum(self._nearest_agent_dist(state))
        local_reward = -jnp.sum(self._collisions(state), axis=-1).astype(jnp.float32)
        return (1.0 - self.local_ratio) * global_reward + self.local_ratio * local_reward

    def covered_landmarks(self, state: NavigationState) -> jax.Array:
        """[] int32: landmarks with an agent closer than `cover_radius`."""
        return jnp.sum(self._nearest_agent_dist(state) < self.cover_radius).astype(jnp.int32)

    def colliding_pairs(self, state: NavigationState) -> jax.Array:
        """[] int32: unordered pairs of overlapping agents."""
        return (jnp.sum(self._collisions(state)) // 2).astype(jnp.int32)

    def sparse_success(self, state: NavigationState) -> jax.Array:
        """[] float32: the sparse reward's positive term (`sparse_credit`), collisions left out."""
        covered = self.covered_landmarks(state)
        if self.sparse_credit == "all":
            return (covered == self.n_landmarks).astype(jnp.float32)
        return covered.astype(jnp.float32)

    def sparse_reward(self, state: NavigationState) -> jax.Array:
        return self.sparse_success(state) - self.colliding_pairs(state).astype(jnp.float32)

    def agent_rewards(self, state: NavigationState) -> jax.Array:
        """[n_agents] rewards of the active type; the sparse reward is a team reward, given to every agent."""
        if self.reward_type == "dense":
            return self.dense_agent_rewards(state)
        return jnp.broadcast_to(self.sparse_reward(state), (self.n_agents,))

    def reward(self, state: NavigationState) -> jax.Array:
        """[] team reward of the transition that reached `state`: mean of the per-agent rewards."""
        return jnp.mean(self.agent_rewards(state))

    # ----- observations -----
    def agent_obs(self, state: NavigationState) -> jax.Array:
        pos = state.agent_pos
        landmark_rel = world.relative_to_self(pos, state.landmark_pos)  # [n, 2 n_l]
        other_rel = pos[self._others] - pos[:, None, :]  # [n, n - 1, 2]
        other_comm = state.comm[self._others]  # [n, n - 1, DIM_C]
        n = self.n_agents
        return jnp.concatenate(
            [state.agent_vel, pos, landmark_rel, other_rel.reshape(n, -1), other_comm.reshape(n, -1)], axis=-1
        )

    def global_state(self, state: NavigationState) -> jax.Array:
        return self.agent_obs(state).reshape(-1)

    def info(self, state: NavigationState) -> dict[str, jax.Array]:
        """Metrics of the reached state. At reset, agent_rewards is what that state would earn (not 0)."""
        return {
            "agent_rewards": self.agent_rewards(state),
            "dense_reward": jnp.mean(self.dense_agent_rewards(state)),
            "sparse_reward": self.sparse_reward(state),
            "covered_landmarks": self.covered_landmarks(state),
            "colliding_pairs": self.colliding_pairs(state),
        }
