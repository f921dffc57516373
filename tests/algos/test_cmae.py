"""CMAE's distinctive parts with numbers worked out by hand: SimHash cells and counts over restricted
spaces, the normalised-entropy goal choice, the intrinsic goal reward, the exploration schedule; its
settings and hooks in the trainer; and the mechanism: the exploration policy, trained on the goal reward,
reaches its goal cell where the task policy does not."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from cpig_jax.algos.cmae import goals, simhash
from cpig_jax.algos.cmae import learner as cmae
from cpig_jax.algos.cmae.learner import CMAELatent, make_cmae, make_hasher
from cpig_jax.algos.harl import hatd3
from cpig_jax.core.config import Config, ConfigError, make_hparams, paper_config, validate
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
from cpig_jax.core.types import Batch
from envs.core import MultiAgentEnv

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off


def hand_hash() -> simhash.SimHash:
    """Two restricted spaces of a 3-D state, 2 bits each, with hand-chosen hyperplanes:
    projection 0 = dim 0: bit0 = [x0 > 0.5], bit1 = [-x0 - 0.5 > 0] -> cell 1 (x0 > .5), 2 (x0 < -.5), else 0;
    projection 1 = dims (1, 2): bit0 = [x1 > 0], bit1 = [x2 > 0] -> cell [x1 > 0] + 2 [x2 > 0]."""
    return simhash.SimHash(
        dims=jnp.array([[0, 0], [1, 2]], jnp.int32),
        matrix=jnp.array([[[1.0, 0.0], [-1.0, 0.0]], [[1.0, 0.0], [0.0, 1.0]]]),
        offset=jnp.array([[-0.5, -0.5], [0.0, 0.0]]),
        n_cells=jnp.array([simhash.reachable_cells(2, 1), simhash.reachable_cells(2, 2)], jnp.float32),
    )


S1, S2, S3 = (
    [0.7, 1.0, 1.0],
    [0.7, -1.0, 1.0],
    [0.0, 1.0, 1.0],
)  # S2 differs from S1 only in dim 1, S3 in dim 0


def test_reachable_cells_by_hand():
    # k affine hyperplanes cut a line into k + 1 pieces and the plane into 1 + k + k(k-1)/2.
    assert simhash.reachable_cells(8, 1) == 9
    assert simhash.reachable_cells(8, 2) == 37
    assert simhash.reachable_cells(2, 2) == 4  # = 2^2, the cap
    assert simhash.reachable_cells(3, 5) == 8  # capped at 2^k


def test_hand_hash_codes():
    codes = np.asarray(simhash.codes(hand_hash(), jnp.array([S1, S2, S3, [-0.9, -1.0, -1.0]])))
    # S1: x0 = .7 -> 1; (x1, x2) = (+, +) -> 3.  S2: 1; (-, +) -> 2.  S3: x0 = 0 -> 0; 3.  last: 2; 0.
    np.testing.assert_array_equal(codes, [[1, 3], [1, 2], [0, 3], [2, 0]])
    # One projection per state, as the intrinsic reward reads it.
    one = simhash.code_in(hand_hash(), jnp.array([S1, S2, S3]), jnp.array([1, 0, 1]))
    np.testing.assert_array_equal(np.asarray(one), [3, 1, 3])


def test_counts_of_a_known_multiset():
    hasher = hand_hash()
    states = jnp.array([S1, S1, S2, S3])
    counts = simhash.add_counts(simhash.init_counts(hasher), simhash.codes(hasher, states))
    # projection 0: S1, S1, S2 in cell 1, S3 in cell 0.  projection 1: S1, S1, S3 in cell 3, S2 in cell 2.
    np.testing.assert_array_equal(np.asarray(counts), [[1, 3, 0, 0], [0, 0, 1, 3]])
    np.testing.assert_array_equal(np.asarray(simhash.distinct_cells(counts)), [2, 2])
    # Adding again in two calls gives the sum.
    counts = simhash.add_counts(counts, simhash.codes(hasher, jnp.array([S3])))
    np.testing.assert_array_equal(np.asarray(counts), [[2, 3, 0, 0], [0, 0, 1, 4]])


def test_random_hash_ignores_the_dims_a_projection_leaves_out():
    state_dim = 6
    projections = simhash.default_projections(state_dim)
    assert projections == ((0,), (1,), (2,), (3,), (4,), (5,), (0, 1), (2, 3), (4, 5))
    hasher = simhash.make_simhash(projections, state_dim, n_bits=8, key=jax.random.key(0))
    base = jax.random.normal(jax.random.key(1), (200, state_dim))
    moved = base.at[:, 2:].set(jax.random.normal(jax.random.key(2), (200, 4)) * 3.0)  # only dims 2..5 move
    a, b = np.asarray(simhash.codes(hasher, base)), np.asarray(simhash.codes(hasher, moved))
    for p, dims in enumerate(projections):
        if set(dims) <= {0, 1}:
            np.testing.assert_array_equal(a[:, p], b[:, p])  # same cell: only ignored dims changed
        else:
            assert np.mean(a[:, p] != b[:, p]) > 0.3  # the hash does see its own dims
    assert a.min() >= 0 and a.max() < 2**8
    # A 1-D projection reaches at most k + 1 = 9 cells, however many states.
    wide = jax.random.normal(jax.random.key(3), (5000, state_dim)) * 5.0
    assert len(np.unique(np.asarray(simhash.codes(hasher, wide))[:, 0])) <= 9


def test_make_simhash_rejects_bad_input():
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"projection \(0, 3\).*\[0, 3\)"):
        simhash.make_simhash([(0, 3)], 3, 4, key)
    with pytest.raises(ValueError, match="n_bits=0"):
        simhash.make_simhash([(0,)], 3, 0, key)
    with pytest.raises(ValueError, match="distinct"):
        simhash.make_simhash([(1, 1)], 3, 4, key)


def test_normalised_entropy_and_goal_on_hand_counts():
    # From the multiset above: both spaces have the visit distribution (1/4, 3/4), H = .25 ln 4 + .75 ln 4/3.
    counts = jnp.array([[1, 3, 0, 0], [0, 0, 1, 3]])
    h = 0.25 * math.log(4) + 0.75 * math.log(4 / 3)
    eta = goals.normalised_entropy(counts, hand_hash().n_cells)
    np.testing.assert_allclose(np.asarray(eta), [h / math.log(3), h / math.log(4)], rtol=1e-6)
    # Projection 1 has 4 cells, so the same spread is the less explored there; its visited cell with the
    # fewest visits is 2 (count 1); cells 0 and 1, never visited, are not candidates.
    goal = goals.choose_goal(counts, hand_hash().n_cells)
    assert (int(goal.projection), int(goal.cell)) == (1, 2)


def test_goal_is_the_rarest_visited_cell_of_the_lowest_entropy_space():
    counts = jnp.array([[5, 1, 0, 0], [2, 2, 2, 0]])
    n_cells = jnp.array([3.0, 4.0])
    eta0 = (5 / 6 * math.log(6 / 5) + 1 / 6 * math.log(6)) / math.log(3)  # 0.410
    eta1 = math.log(3) / math.log(4)  # uniform over 3 of 4 cells: 0.792
    np.testing.assert_allclose(np.asarray(goals.normalised_entropy(counts, n_cells)), [eta0, eta1], rtol=1e-6)
    goal = goals.choose_goal(counts, n_cells)
    assert (int(goal.projection), int(goal.cell)) == (0, 1)
    # Ties: the lowest index, of the space and of the cell.
    tied = goals.choose_goal(jnp.array([[0, 3, 3, 0], [3, 0, 0, 3]]), jnp.array([4.0, 4.0]))
    assert (int(tied.projection), int(tied.cell)) == (0, 1)
    # A space with a single visited cell (a constant state entry) has entropy 0 but is no candidate.
    constant = goals.choose_goal(
        jnp.array([[6, 0, 0, 0], [5, 1, 0, 0], [2, 2, 2, 0]]), jnp.array([3.0, 3.0, 4.0])
    )
    assert (int(constant.projection), int(constant.cell)) == (1, 1)
    # An unvisited space counts as fully explored (eta 1); before any visit the goal is (0, 0).
    np.testing.assert_allclose(np.asarray(goals.normalised_entropy(jnp.zeros((2, 4)), n_cells)), [1.0, 1.0])
    empty = goals.choose_goal(jnp.zeros((2, 4), jnp.int32), n_cells)
    assert (int(empty.projection), int(empty.cell)) == (0, 0)


def test_goal_reward_by_hand():
    hasher = hand_hash()
    goal = goals.Goal(jnp.int32(1), jnp.int32(2))  # projection (x1, x2), cell: x1 <= 0, x2 > 0
    reached = jnp.array([[0.0, -1.0, 1.0], [0.0, 1.0, 1.0], [5.0, -3.0, 0.2], [0.0, -1.0, -1.0]])
    np.testing.assert_array_equal(np.asarray(goals.goal_reward(hasher, reached, goal)), [1, 0, 1, 0])
    # Per-sample goals, as a replay batch carries them: cell 1 of projection 0 is x0 > 0.5.
    batch_goal = goals.Goal(jnp.array([0, 0, 1]), jnp.array([1, 0, 3]))
    states = jnp.array([[0.7, 0.0, 0.0], [0.7, 0.0, 0.0], [0.0, 2.0, 2.0]])
    np.testing.assert_array_equal(np.asarray(goals.goal_reward(hasher, states, batch_goal)), [1, 0, 1])


def test_explore_probability_schedule():
    p = [float(goals.explore_probability(jnp.int32(t), 1.0, 0.1, 100)) for t in (0, 50, 100, 200)]
    np.testing.assert_allclose(p, [1.0, 0.55, 0.1, 0.1], rtol=1e-6)


def test_goal_features():
    feats = goals.goal_features(goals.Goal(jnp.int32(1), jnp.int32(2)), n_projections=2, n_bits=2)
    np.testing.assert_array_equal(np.asarray(feats), [0.0, 1.0, -1.0, 1.0])  # cell 2 = bits (0, 1)


def test_settings_and_their_checks():
    config = validate(paper_config("navigation", algo="cmae"))
    assert (config.n_step, config.n_envs, config.harl_hidden) == (1, 20, (128, 128))  # HATD3's MPE, 1-step
    assert (config.cmae_hash_bits, config.cmae_explore_start, config.cmae_explore_end) == (8, 1.0, 0.1)
    assert validate(paper_config("hopper_3x1", algo="cmae")).cmae_explore_decay_steps == 2_500_000
    with pytest.raises(ConfigError, match="n_step=5: cmae needs 1"):
        validate(paper_config("navigation", algo="cmae", n_step=5))
    with pytest.raises(ConfigError, match="cmae_hash_bits=21"):
        validate(paper_config("navigation", algo="cmae", cmae_hash_bits=21))


def test_trainer_counts_every_reached_state_and_stores_the_goal():
    """`observe` sees each env step of every env once (warm-up included): each restricted space's table sums
    to the env steps taken; the replay stores each step's latent; episodes start with the counts' goal."""
    env = PointEnv()
    config = Config(
        algo="cmae", n_envs=4, eval_every=40, eval_episodes=2, buffer_size=400, warmup_steps=40,
        total_steps=80, batch_size=16, updates_per_step=1, harl_hidden=(8,), cmae_hash_bits=3, history_len=1,
    )  # fmt: skip
    trainer = make_trainer(config, env)
    state = trainer.init_batch(seed_keys([0]), stack_hparams([make_hparams(config)]))
    state, _ = trainer.train_chunk_batch(state, False)
    counts = np.asarray(state.learner.counts[0])
    np.testing.assert_array_equal(counts.sum(axis=1), [40] * len(simhash.default_projections(2)))
    state, metrics = trainer.train_chunk_batch(state, True)
    assert np.asarray(state.learner.counts[0]).sum(axis=1)[0] == 80 and int(state.learner.observed[0]) == 80
    stored = state.buffer.latent.goal.projection[0]  # [C, E]: the goal each stored step was taken under
    assert stored.shape == (100, 4) and np.all(np.asarray(stored[:20]) >= 0)
    assert (
        np.isfinite(float(metrics["explore_critic_loss"][0])) and 0 <= float(metrics["goal_reward"][0]) <= 1
    )


@struct.dataclass
class PointState:
    pos: jax.Array  # [2]
    step: jax.Array


class PointEnv(MultiAgentEnv):
    """One agent moving a point in [-1, 1]^2 by 0.3 x its action; no reward: what is visited depends on
    how the agent explores only."""

    speed = 0.3

    def __init__(self):
        self.name, self.reward_type = "point", "sparse"
        self.n_agents, self.obs_sizes, self.act_sizes = 1, (2,), (2,)
        self.state_dim, self.episode_length = 2, 10
        self.obs_index = np.array([[0, 1]], np.int32)

    def reset_state(self, key):
        return PointState(jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0), jnp.zeros((), jnp.int32))

    def step_state(self, state, actions):
        return (
            PointState(self.move(state.pos, actions[0]), state.step + 1),
            jnp.zeros(()),
            jnp.zeros((), bool),
        )

    def move(self, pos, action):
        return jnp.clip(pos + self.speed * action, -1.0, 1.0)

    def agent_obs(self, state):
        return state.pos[None]

    def global_state(self, state):
        return state.pos


def point_batch(env, key, goal, batch_size):
    """Random transitions of the point env, every one stored under `goal`, as a replay batch gives them."""
    s_key, a_key = jax.random.split(key)
    s = jax.random.uniform(s_key, (batch_size, 2), minval=-1.0, maxval=1.0)
    a = jax.random.uniform(a_key, (batch_size, 1, 2), minval=-1.0, maxval=1.0)
    s2 = env.move(s, a[:, 0])
    hist = lambda x: env.obs_from_global(x)[:, :, None, :]  # [B, 1 agent, h = 1, obs_dim]
    zeros, false = jnp.zeros((batch_size,)), jnp.zeros((batch_size,), bool)
    latent = CMAELatent(
        jnp.ones((batch_size,), bool),
        goals.Goal(jnp.full((batch_size,), goal.projection), jnp.full((batch_size,), goal.cell)),
    )
    return Batch(
        obs_history=hist(s), next_obs_history=hist(s2), global_state=s, next_global_state=s2, actions=a,
        reward=zeros, terminal=false, truncated=false, returns_to_go=zeros, tail_obs_history=hist(s2),
        tail_global_state=s2, steps_to_tail=zeros + 1, tail_truncated=false, nstep_reward=zeros,
        nstep_discount=zeros + 0.9, nstep_global_state=s2, nstep_obs_history=hist(s2),
        t_in_episode=jnp.zeros((batch_size,), jnp.int32), latent=latent,
    )  # fmt: skip


def test_update_explore_trains_only_the_exploration_learner_on_the_goal_reward():
    """`update_explore` alone: its reward is the goal reward of each step's reached state (by
    `goals.goal_reward`, 1 in the goal cell), it changes the exploration learner's critic and leaves the task
    learner and the counts alone; `update` is HATD3's task step and `update_explore` from split keys."""
    env = PointEnv()
    config = Config(algo="cmae", harl_hidden=(16, 16), cmae_hash_bits=2, cmae_hash_scale=0.5, history_len=1)
    nets = cmae.make_nets(config, env)
    hp = make_hparams(config)
    learner = cmae.init(nets, jax.random.key(0), hp)
    pair = simhash.default_projections(2).index((0, 1))
    goal = goals.Goal(jnp.int32(pair), simhash.code_in(nets.hasher, jnp.array([0.3, 0.3]), jnp.int32(pair)))
    batch = point_batch(env, jax.random.key(3), goal, 64)
    explored, _, reward = cmae.update_explore(nets, learner, batch, jax.random.key(4), hp)
    np.testing.assert_array_equal(reward, goals.goal_reward(nets.hasher, batch.nstep_global_state, goal))
    assert 0.0 < float(jnp.mean(reward)) < 1.0  # with 2 bits (4 cells), some steps end in the goal cell

    def same(a, b):
        return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))

    assert same(explored.task, learner.task) and same(explored.counts, learner.counts)
    assert not same(explored.explore.critic, learner.explore.critic)
    both, metrics = cmae.update(nets, learner, batch, jax.random.key(5), hp)
    task_key, explore_key = jax.random.split(jax.random.key(5))
    assert same(both.task, hatd3.update(nets.task, learner.task, batch, task_key, hp)[0])
    assert same(both.explore, cmae.update_explore(nets, learner, batch, explore_key, hp)[0].explore)
    np.testing.assert_allclose(float(metrics["goal_reward"]), float(jnp.mean(reward)), rtol=1e-6)


@pytest.mark.slow
def test_exploration_policy_learns_to_reach_its_goal_cell():
    """Trained on the goal reward alone, the exploration actor steers into the goal cell from random starts
    far more often than the task actor (trained on the same batches with the env's zero reward)."""
    env = PointEnv()
    config = Config(algo="cmae", harl_hidden=(32, 32), cmae_hash_bits=4, cmae_hash_scale=0.5, history_len=1)
    parts, hasher = make_cmae(config, env), make_hasher(config, env)
    hp = make_hparams(config, actor_lr=1e-3, critic_lr=1e-3, gamma=0.9)
    pair = simhash.default_projections(2).index((0, 1))
    goal = goals.Goal(jnp.int32(pair), simhash.code_in(hasher, jnp.array([-0.23, -0.11]), jnp.int32(pair)))

    def train(learner, key):
        def one(learner, k):
            return parts.update(learner, point_batch(env, k, goal, 128), jax.random.fold_in(k, 1), hp)[
                0
            ], None

        return jax.lax.scan(one, learner, jax.random.split(key, 1500))[0]

    learner = jax.jit(train)(parts.init(jax.random.key(0), hp), jax.random.key(1))

    def hit_rate(explore: bool, key):
        starts = jax.random.uniform(key, (256, 2), minval=-1.0, maxval=1.0)
        latent = CMAELatent(jnp.asarray(explore), goal)

        def roll(pos, k):
            def step(pos, kk):
                obs = env.obs_from_global(pos)[:, None, :]
                a = parts.act(learner, obs, pos, kk, hp, True, latent=latent)
                return env.move(pos, a[0]), None

            return jax.lax.scan(step, pos, jax.random.split(k, 6))[0]

        ends = jax.vmap(roll)(starts, jax.random.split(key, 256))
        return float(jnp.mean(goals.goal_reward(hasher, ends, goal)))

    explore_hits, task_hits = hit_rate(True, jax.random.key(2)), hit_rate(False, jax.random.key(2))
    print(f"goal cell reached after 6 steps: exploration {explore_hits:.3f}, task {task_hits:.3f}")
    assert explore_hits > 0.6 and explore_hits > task_hits + 0.3


def test_experiment_scripts_take_cmae():
    """`reproduce.py table1` runs a cmae cell per task, and `bench.py time`'s iteration config takes it."""
    from experiments import reproduce
    from experiments.bench import iteration_config

    assert ("navigation", "cmae") in reproduce.cells("table1", ["navigation"], None)
    for env in ("navigation", "halfcheetah_2x3"):
        config = iteration_config(env, "cmae", "default", None, iters=50, smoke=True)
        assert config.algo == "cmae" and config.n_step == 1
    flags, sets = reproduce.SCALES["cpu"].settings("navigation", "cmae")
    assert sets["cmae_explore_decay_steps"] == str(reproduce.CPU_STEPS // 2)
