"""Key math of the baselines, with values worked out by hand: HATD3 (target smoothing, policy delay),
HASAC (squashed-Gaussian log-prob, temperature loss, soft target), MAPPO (GAE, clipped surrogate, value
clipping, value normalisation), HARL's sequential update order, and the trainer's on-policy path."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from cpig_jax.algos import mappo
from cpig_jax.algos.harl import hasac, hatd3
from cpig_jax.algos.harl.sequential import random_order, sequential_update, take_agent
from cpig_jax.core.buffer import make_replay_buffer
from cpig_jax.core.config import Config, ConfigError, make_hparams, paper_config, validate
from cpig_jax.core.optim import adam
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
from cpig_jax.core.types import Trajectory, Transition
from cpig_jax.nets.critics import TwinCritic
from cpig_jax.nets.mlp import MLP
from cpig_jax.rl import ppo, td
from tests import fast_compile
from tests.toy_env import ToyEnv

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

SMALL = dict(harl_hidden=(8, 8), mappo_hidden=(8,))


def replay_batch(env, batch_size=32, steps=12, n_envs=2, history_len=2, seed=0, n_step=1):
    """A Batch sampled from a replay buffer filled with random actions (jitted, so it stays cheap)."""
    buffer = make_replay_buffer(env, 200, n_envs, history_len, n_step)

    @jax.jit
    def fill(key):
        reset_key, loop_key, sample_key = jax.random.split(key, 3)
        env_state, ts = jax.vmap(env.reset)(jax.random.split(reset_key, n_envs))

        def body(carry, k):
            buf, env_state, ts = carry
            act_key, step_key = jax.random.split(k)
            actions = jax.vmap(env.random_actions)(jax.random.split(act_key, n_envs))
            new_state, new_ts = jax.vmap(env.step)(env_state, actions, jax.random.split(step_key, n_envs))
            buf = buffer.add(buf, Transition(ts.global_state, ts.obs, env_state.step, actions, new_ts), 0.99)
            return (buf, new_state, new_ts), None

        (buf, _, _), _ = jax.lax.scan(body, (buffer.init(), env_state, ts), jax.random.split(loop_key, steps))
        return buffer.sample(buf, sample_key, batch_size, 0.99)

    return fill(jax.random.key(seed))


def changed(a, b) -> bool:
    return any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


# ---------------------------------------------------------------- HATD3


def test_td3_target_smoothing_clips_noise_then_action():
    # policy_noise 0.2, noise_clip 0.5: noise 0.2 * [3, -0.5, -10, 1] = [0.6, -0.1, -2, 0.2]
    # -> clipped [0.5, -0.1, -0.5, 0.2]; + mu' = [0.9, -0.2, 0.0, -0.1] -> [1.4, -0.3, -0.5, 0.1]
    # -> clipped to the action box [-1, 1].
    target = jnp.array([0.9, -0.2, 0.0, -0.1])
    noise = jnp.array([3.0, -0.5, -10.0, 1.0])
    out = hatd3.smoothed_target_actions(target, noise, 0.2, 0.5)
    np.testing.assert_allclose(out, [1.0, -0.3, -0.5, 0.1], atol=1e-6)


@pytest.fixture(scope="module")
def hatd3_run():
    """Five HATD3 updates on one replay batch (fixed agent order 0, 1), learners before and after each."""
    env = ToyEnv()
    config = Config(algo="hatd3", harl_fixed_order=True, **SMALL)
    algo = hatd3.make_hatd3(config, env)
    hp = make_hparams(config, actor_lr=5e-2, critic_lr=1e-2)
    batch = replay_batch(env)
    scale = lambda x: x / 100.0  # ToyEnv's states count up from ~100; keep the tanh actors unsaturated
    batch = batch.replace(
        obs_history=scale(batch.obs_history),
        next_obs_history=scale(batch.next_obs_history),
        global_state=scale(batch.global_state),
        next_global_state=scale(batch.next_global_state),
        nstep_obs_history=scale(batch.nstep_obs_history),
        nstep_global_state=scale(batch.nstep_global_state),
    )
    update = jax.jit(algo.update)
    learners, metrics = [algo.init(jax.random.key(0), hp)], []
    for k in range(1, 6):
        learner, m = update(learners[-1], batch, jax.random.key(k), hp)
        learners.append(learner)
        metrics.append(m)
    return dict(env=env, config=config, hp=hp, batch=batch, learners=learners, metrics=metrics)


def test_td3_policy_delay_actor_and_targets_change_only_every_second_update(hatd3_run):
    learners, metrics = hatd3_run["learners"], hatd3_run["metrics"]
    for k in range(1, 6):
        old, new = learners[k - 1], learners[k]
        assert int(new.step) == k
        assert changed(new.critic, old.critic), "the critic learns at every update"
        due = k % 2 == 0
        assert changed(new.actor, old.actor) == due, f"update {k}: actors change only every 2nd update"
        assert changed(new.actor_target, old.actor_target) == due
        assert changed(new.critic_target, old.critic_target) == due
        assert float(metrics[k - 1]["actor_updated"]) == float(due)


def test_hatd3_under_the_run_vmap_skips_the_actor_update_instead_of_selecting_it(hatd3_run):
    """The runs' step counts are equal, so `in_lockstep` makes the delay's predicate one value for all runs:
    under the trainer's `run_vmap` the update keeps a real conditional (a plain vmap turns it into both
    branches and a select), with the same numbers as the plain vmap at an actor step and between two."""
    from cpig_jax.algos.base import RUN_VMAP_AXIS, in_lockstep, run_vmap

    env, config, hp, batch = (hatd3_run[k] for k in ("env", "config", "hp", "batch"))
    algo = hatd3.make_hatd3(config, env)
    two = lambda tree: jax.tree.map(lambda x: jnp.stack([x, x]), tree)
    keys = jax.random.split(jax.random.key(7), 2)
    for learner in hatd3_run["learners"][1:3]:  # step 1 (the next update is an actor step) and step 2
        args = (two(learner), two(batch), keys, two(hp))
        jaxpr_run = str(jax.make_jaxpr(run_vmap(algo.update))(*args))
        jaxpr_plain = str(jax.make_jaxpr(jax.vmap(algo.update))(*args))
        assert (jaxpr_run.count(" cond["), jaxpr_plain.count(" cond[")) == (1, 0)
        with fast_compile.suite_level():  # two programs compared bit for bit: equal at level 1, not at 0
            got, want = jax.jit(run_vmap(algo.update))(*args), jax.jit(jax.vmap(algo.update))(*args)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(a, b)
    # the AND over the runs, unbatched; unchanged where no run axis is bound
    out = run_vmap(lambda p: in_lockstep(p) + jnp.zeros((), bool))(jnp.array([True, False, True]))
    np.testing.assert_array_equal(out, [False, False, False])
    np.testing.assert_array_equal(jax.vmap(in_lockstep)(jnp.array([True, False])), [True, False])
    assert RUN_VMAP_AXIS == "run"


def test_hatd3_second_agent_sees_first_agents_updated_action(hatd3_run):
    """Fixed order (0, 1): agent 1's gradient step must use Q1(s, [mu_0^new(o_0), mu_1(o_1)]), i.e. agent 0's
    action AFTER its own update; we redo that step by hand and compare. Checked at the second actor update
    (update 4), where Adam's step depends on the gradient's value and not only on its sign."""
    env, config, hp, batch = (hatd3_run[k] for k in ("env", "config", "hp", "batch"))
    learner, out = hatd3_run["learners"][3], hatd3_run["learners"][4]

    _, policy = hatd3.make_tanh_actor(config.harl_hidden, env.act_dim, config.feature_norm)
    critic = TwinCritic(
        MLP(hidden=config.harl_hidden, out_dim=1, activation="relu", input_norm=config.feature_norm)
    )
    mask = jnp.asarray(env.action_mask)
    obs = jnp.swapaxes(batch.obs, 0, 1)
    take = lambda tree, i: jax.tree.map(lambda x: x[i], tree)

    @jax.jit
    def agent1_step(agent0_action):
        def loss(p):
            joint = jnp.stack([agent0_action, policy(p.tree, obs[1]) * mask[1]], axis=1)
            return -jnp.mean(critic.apply(out.critic.tree, batch.global_state, joint)[0])

        p1 = take(learner.actor, 1)
        updates, _ = adam(math.inf).update(jax.grad(loss)(p1), take(learner.actor_opt, 1), p1)
        return jax.tree.map(jnp.add, p1, updates)

    new_a0 = policy(take(out.actor, 0).tree, obs[0]) * mask[0]
    old_a0 = policy(take(learner.actor, 0).tree, obs[0]) * mask[0]
    assert changed(new_a0, old_a0)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6),
                 take(out.actor, 1), agent1_step(new_a0))  # fmt: skip
    assert changed(take(out.actor, 1), agent1_step(old_a0)), "with agent 0's old action the step differs"


def test_hatd3_steps_alone_touch_only_their_own_networks_and_average_the_targets_by_tau():
    """HATD3's module-level steps called one at a time: the critic step moves the critic and the step
    count only; the actor step raises Q1 at the batch's states, leaves the critic alone and moves each
    target by tau toward its network (polyak, HARL's soft update)."""
    env = ToyEnv()
    config = Config(algo="hatd3", **SMALL)
    nets, hp = hatd3.make_nets(config, env), make_hparams(config)
    batch = replay_batch(env)
    batch = batch.replace(**{
        f: getattr(batch, f) / 100.0
        for f in ("obs_history", "global_state", "nstep_obs_history", "nstep_global_state")
    })  # fmt: skip
    learner = hatd3.init(nets, jax.random.key(0), hp)
    next_obs = jnp.swapaxes(batch.nstep_obs_history[..., -1, :], 0, 1)
    critic_step = jax.jit(functools.partial(hatd3.update_critic, nets))
    after_critic, _ = critic_step(
        learner, batch, nets.all_policies(learner.actor_target, next_obs), jax.random.key(1), hp
    )
    assert int(after_critic.step) == 1 and changed(after_critic.critic, learner.critic)
    for field in ("actor", "actor_target", "critic_target", "actor_opt"):
        assert not changed(getattr(after_critic, field), getattr(learner, field)), field

    obs = jnp.swapaxes(batch.obs, 0, 1)
    joint_of = lambda actor: jnp.swapaxes(nets.all_policies(actor, obs) * nets.action_mask[:, None], 0, 1)
    q1 = lambda lr, actor: float(
        jnp.mean(nets.critic.apply_first(lr.critic.tree, batch.global_state, joint_of(actor)))
    )
    actor_step = jax.jit(functools.partial(hatd3.update_actors, nets))
    after = actor_step(after_critic, batch, joint_of(after_critic.actor), jax.random.key(2), hp)
    assert not changed(after.critic, after_critic.critic) and changed(after.actor, after_critic.actor)
    assert q1(after, after.actor) > q1(
        after, after_critic.actor
    )  # the deterministic policy gradient's ascent
    tau = float(hp.tau)
    close = functools.partial(np.testing.assert_allclose, rtol=1e-6, atol=1e-7)
    polyak = lambda target, new: jax.tree.map(lambda t, n: (1 - tau) * t + tau * n, target, new)
    jax.tree.map(close, after.actor_target, polyak(learner.actor_target, after.actor))
    jax.tree.map(close, after.critic_target, polyak(learner.critic_target, after.critic))


def test_sequential_update_passes_updated_actions_along_the_order():
    # Fake agents: the "update" adds 10 to an agent's parameter; its action is the parameter itself, and
    # each step records the joint action it saw. Order 2, 0, 1.
    params = jnp.array([1.0, 2.0, 3.0])

    def agent_step(i, p, joint, key):
        return p + 10.0, jnp.full((1, 1), p + 10.0), {"seen": joint[0, :, 0]}

    joint0 = params[None, :, None]  # [B=1, n_agents=3, A=1]
    order = jnp.array([2, 0, 1])
    new, joint, metrics = sequential_update(
        order, params, joint0, agent_step, jax.random.split(jax.random.key(0), 3)
    )
    np.testing.assert_array_equal(new, [11.0, 12.0, 13.0])
    np.testing.assert_array_equal(joint[0, :, 0], [11.0, 12.0, 13.0])
    # agent 2 first sees all old actions; agent 0 sees agent 2's new one; agent 1 sees agents 2 and 0 new.
    np.testing.assert_array_equal(metrics["seen"], [[1.0, 2.0, 3.0], [1.0, 2.0, 13.0], [11.0, 2.0, 13.0]])


def test_random_order_is_a_fresh_permutation():
    orders = {tuple(np.asarray(random_order(jax.random.key(k), 3, False))) for k in range(30)}
    assert all(sorted(o) == [0, 1, 2] for o in orders) and len(orders) == 6
    np.testing.assert_array_equal(random_order(jax.random.key(0), 3, True), [0, 1, 2])


# ---------------------------------------------------------------- HASAC


def test_squashed_gaussian_density_matches_numerical_derivative_of_cdf():
    # a = tanh(u), u ~ N(m, s^2): P(A <= a) = Phi((atanh(a) - m) / s); its central difference is the density.
    m, s = 0.4, 0.7
    a = np.linspace(-0.95, 0.95, 39)
    h = 1e-5
    cdf = lambda x: norm.cdf((np.arctanh(x) - m) / s)
    numerical = (cdf(a + h) - cdf(a - h)) / (2 * h)
    u = jnp.arctanh(jnp.asarray(a, jnp.float32))[:, None]
    log_prob = hasac.squashed_gaussian_log_prob(
        u, jnp.full_like(u, m), jnp.full_like(u, math.log(s)), jnp.ones(1)
    )
    np.testing.assert_allclose(np.exp(np.asarray(log_prob)), numerical, rtol=2e-4)


def test_squashed_gaussian_log_prob_sums_unmasked_dims_and_is_stable_in_the_tails():
    mean, log_std = jnp.array([0.1, -0.3, 5.0]), jnp.array([-0.5, 0.2, 1.0])
    u = jnp.array([0.3, -1.2, 25.0])
    both = hasac.squashed_gaussian_log_prob(u, mean, log_std, jnp.array([1.0, 1.0, 0.0]))
    naive = lambda i: norm.logpdf(float(u[i]), float(mean[i]), math.exp(float(log_std[i]))) - math.log(
        1.0 - math.tanh(float(u[i])) ** 2
    )  # fmt: skip
    np.testing.assert_allclose(float(both), naive(0) + naive(1), rtol=1e-5)
    # At u = 25, 1 - tanh^2 underflows in float32, the stable form does not: log(1 - tanh^2) ~ 2 log 2 - 2u.
    tail = hasac.squashed_gaussian_log_prob(u[2:], mean[2:], log_std[2:], jnp.ones(1))
    expected = norm.logpdf(25.0, 5.0, math.e) - (2 * math.log(2.0) - 50.0)
    np.testing.assert_allclose(float(tail), expected, rtol=1e-5)


def test_squashed_gaussian_sample_histogram_matches_density():
    m, s = -0.2, 0.5
    mean, log_std = jnp.full((200_000, 1), m), jnp.full((200_000, 1), math.log(s))
    noise = jax.random.normal(jax.random.key(0), mean.shape)
    actions, log_prob = hasac.squashed_gaussian_sample(mean, log_std, noise, jnp.ones(1))
    counts, edges = np.histogram(np.asarray(actions[:, 0]), bins=20, range=(-0.9, 0.9))
    # Expected bin counts: n * integral of exp(log pi) over each bin (Simpson, 21 points per bin).
    grid = np.linspace(edges[:-1], edges[1:], 21, axis=-1)  # [20, 21]
    u = jnp.arctanh(jnp.asarray(grid, jnp.float32))[..., None]
    density = np.exp(
        np.asarray(hasac.squashed_gaussian_log_prob(u, u * 0 + m, u * 0 + math.log(s), jnp.ones(1)))
    )
    weights = np.array([1] + [4, 2] * 9 + [4, 1]) * (edges[1] - edges[0]) / 60
    expected = 200_000 * density @ weights
    assert np.all(np.abs(counts - expected) < 4 * np.sqrt(expected)), (counts, expected)
    # The returned log-prob is that of the returned sample.
    pre = mean + s * noise
    np.testing.assert_allclose(
        log_prob[:5], hasac.squashed_gaussian_log_prob(pre[:5], mean[:5], log_std[:5], 1.0)
    )


def test_temperature_loss_hand_values_and_direction():
    log_alpha = jnp.asarray(math.log(0.2))
    # log pi = [-1, -3], target entropy -2: loss = -log(0.2) * mean([-3, -5]) = 4 log 0.2.
    loss = hasac.temperature_loss(log_alpha, jnp.array([-1.0, -3.0]), -2.0)
    np.testing.assert_allclose(float(loss), 4 * math.log(0.2), rtol=1e-6)
    # Entropy 2 above the target -2: d loss / d log_alpha = 4 > 0, so descent lowers alpha ...
    np.testing.assert_allclose(
        float(jax.grad(hasac.temperature_loss)(log_alpha, jnp.array([-1.0, -3.0]), -2.0)), 4.0
    )
    # ... entropy -3 below the target: gradient -(3 - 2) = -1 < 0, alpha rises.
    np.testing.assert_allclose(
        float(jax.grad(hasac.temperature_loss)(log_alpha, jnp.array([3.0, 3.0]), -2.0)), -1.0
    )
    # No gradient reaches the log-probs (they are held fixed).
    assert float(jax.grad(hasac.temperature_loss, argnums=1)(log_alpha, jnp.array([1.0]), -2.0)[0]) == 0.0


def test_soft_td_target_hand_values():
    # min Q = [2, 1]; y_0 = 1 + 0.9 (2 - 0.5 * 1) = 2.35; y_1 is terminal (discount 0): 1; y_2 is a 3-step
    # target R = 2.75 with discount 0.5^3: 2.75 + 0.125 (4 - 0.5 * 2) = 3.125.
    reward, discount = jnp.array([1.0, 1.0, 2.75]), jnp.array([0.9, 0.0, 0.125])
    next_q, next_log_prob = jnp.array([[2.0, 5.0, 4.0], [3.0, 1.0, 6.0]]), jnp.array([1.0, 1.0, 2.0])
    y = hasac.soft_td_target(reward, discount, next_q, next_log_prob, jnp.asarray(0.5))
    np.testing.assert_allclose(y, [2.35, 1.0, 3.125], rtol=1e-6)
    np.testing.assert_allclose(
        float(hasac.soft_actor_loss(jnp.array([2.0, 4.0]), jnp.array([-1.0, 1.0]), 0.5)), -3.0
    )


def test_hasac_temperatures_move_and_target_entropy_uses_true_action_size():
    env = ToyEnv()  # act_sizes (1, 2): target entropies -1 and -2
    config = Config(algo="hasac", **SMALL)
    algo = hasac.make_hasac(config, env)
    hp = make_hparams(config)
    learner = algo.init(jax.random.key(0), hp)
    np.testing.assert_allclose(np.exp(learner.log_alpha), [1.0, 1.0], rtol=1e-6)  # HARL: log alpha 0
    new, metrics = jax.jit(algo.update)(learner, replay_batch(env), jax.random.key(1), hp)
    assert changed(new.log_alpha, learner.log_alpha) and changed(
        new.critic_log_alpha, learner.critic_log_alpha
    )
    assert changed(new.actor, learner.actor) and changed(new.critic_target, learner.critic_target)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    # Adam's first step moves each log alpha by ~lr against the sign of its gradient -(log pi + target).
    np.testing.assert_allclose(np.abs(np.asarray(new.log_alpha - learner.log_alpha)), 3e-4, rtol=1e-2)


def test_hasac_steps_alone_touch_only_their_own_parts():
    """HASAC's module-level steps one at a time: the critic step moves the critic only (its target waits
    for `update`'s polyak step); the sequential actor step moves the actors and the temperatures, not the
    critics."""
    env = ToyEnv()
    config = Config(algo="hasac", **SMALL)
    nets, hp = hasac.make_nets(config, env), make_hparams(config)
    batch = replay_batch(env)
    learner = hasac.init(nets, jax.random.key(0), hp)
    next_obs = jnp.swapaxes(batch.nstep_obs_history[..., -1, :], 0, 1)
    next_actions, next_log_prob = nets.sample_all(learner.actor, next_obs, jax.random.key(1))
    after_critic, loss = jax.jit(functools.partial(hasac.update_critic, nets))(
        learner, batch, next_actions, next_log_prob, hp
    )
    assert np.isfinite(float(loss)) and changed(after_critic.critic, learner.critic)
    for field in ("actor", "critic_target", "log_alpha", "critic_log_alpha"):
        assert not changed(getattr(after_critic, field), getattr(learner, field)), field
    joint = jnp.swapaxes(
        nets.sample_all(learner.actor, jnp.swapaxes(batch.obs, 0, 1), jax.random.key(2))[0], 0, 1
    )
    step = jax.jit(functools.partial(hasac.update_actors, nets))
    after, metrics = step(after_critic, batch, joint, jax.random.key(3), jax.random.key(4), hp)
    for field in ("actor", "log_alpha", "critic_log_alpha"):
        assert changed(getattr(after, field), getattr(after_critic, field)), field
    for field in ("critic", "critic_target"):
        assert not changed(getattr(after, field), getattr(after_critic, field)), field
    assert set(metrics) == {"actor_loss", "q_mean", "entropy"}


# ---------------------------------------------------------------- MAPPO


def test_gae_hand_example_with_truncation_and_termination():
    # gamma = lam = 0.5. Step 2 hits the time limit (bootstrap V(s'_2) = 0.6, stop the recursion), step 3 is
    # terminal. delta = [1 + .5*.4 - .5, 0 + .5*.3 - .4, 2 + .5*.6 - .3, 1 - .2] = [0.7, -0.25, 2.0, 0.8];
    # A_3 = 0.8, A_2 = 2.0, A_1 = -0.25 + 0.25 * 2.0 = 0.25, A_0 = 0.7 + 0.25 * 0.25 = 0.7625.
    reward = jnp.array([1.0, 0.0, 2.0, 1.0])
    value = jnp.array([0.5, 0.4, 0.3, 0.2])
    next_value = jnp.array([0.4, 0.3, 0.6, 0.1])
    terminal = jnp.array([False, False, False, True])
    done = jnp.array([False, False, True, True])
    adv = ppo.gae_advantages(reward, value, next_value, terminal, done, jnp.asarray(0.5), 0.5)
    np.testing.assert_allclose(adv, [0.7625, 0.25, 2.0, 0.8], rtol=1e-6)


def test_gae_with_lambda_one_is_discounted_return_minus_value():
    reward, value = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.5, 0.5, 0.5])
    no = jnp.zeros(3, bool)
    next_value = jnp.array([0.5, 0.5, 0.0])  # V(s_1), V(s_2), and 0 after the last step
    adv = ppo.gae_advantages(reward, value, next_value, no, no, jnp.asarray(0.9), 1.0)
    returns = [1 + 0.9 * 2 + 0.81 * 3, 2 + 0.9 * 3, 3.0]
    np.testing.assert_allclose(adv, np.array(returns) - 0.5, rtol=1e-6)


def test_ppo_clipped_objective_hand_values_and_gradient():
    # eps 0.2: min(r A, clip(r) A) = [0.5, 1, 1.2, -1.5, -0.8], mean 0.08; the gradient in r vanishes where
    # the clipped branch is the minimum (r = 1.5, A = 1 and r = 0.5, A = -1).
    ratio = jnp.array([0.5, 1.0, 1.5, 1.5, 0.5])
    adv = jnp.array([1.0, 1.0, 1.0, -1.0, -1.0])
    np.testing.assert_allclose(float(ppo.ppo_clipped_objective(ratio, adv, 0.2)), 0.08, rtol=1e-6)
    grad = jax.grad(ppo.ppo_clipped_objective)(ratio, adv, 0.2)
    np.testing.assert_allclose(grad, np.array([1.0, 1.0, 0.0, -1.0, 0.0]) / 5, atol=1e-7)


def test_clipped_value_loss_and_huber_hand_values():
    # V = 1 from V_old = 0, target 2, clip 0.2: huber(1) = 0.5, huber(2 - 0.2) = 1.62 -> max 1.62.
    loss = ppo.clipped_value_loss(jnp.array([1.0]), jnp.array([0.0]), jnp.array([2.0]), 0.2, 10.0)
    np.testing.assert_allclose(float(loss), 1.62, rtol=1e-6)
    np.testing.assert_allclose(ppo.huber(jnp.array([3.0, -12.0]), 10.0), [4.5, 70.0])


def test_value_norm_debiased_moments():
    # One EMA step from zero, debiased: mean 2, E[x^2] = 5, std = sqrt(5 - 4) = 1.
    state = ppo.value_norm_update(ppo.init_value_norm(), jnp.array([1.0, 3.0]))
    mean, std = ppo.value_norm_stats(state)
    np.testing.assert_allclose([float(mean), float(std)], [2.0, 1.0], rtol=1e-4)
    # Two steps with beta close to 1 weigh the batches equally: mean of [1, 3, 5, 7] = 4, var = 5.
    state = ppo.value_norm_update(state, jnp.array([5.0, 7.0]))
    mean, std = ppo.value_norm_stats(state)
    np.testing.assert_allclose([float(mean), float(std)], [4.0, math.sqrt(5.0)], rtol=1e-3)


def test_gaussian_log_prob_and_entropy_against_scipy():
    actions, mean, std = jnp.array([0.3, -1.0]), jnp.array([0.1, 0.5]), jnp.array([0.25, 0.5])
    lp = ppo.gaussian_log_prob(actions, mean, std, jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(float(lp), norm.logpdf(0.3, 0.1, 0.25), rtol=1e-6)
    ent = ppo.gaussian_entropy(std, jnp.ones(2))
    np.testing.assert_allclose(float(ent), norm.entropy(0, 0.25) + norm.entropy(0, 0.5), rtol=1e-6)


# ---------------------------------------------------------------- on-policy trainer path

TINY_ON_POLICY = dict(
    algo="mappo", n_envs=2, mappo_rollout_length=5, eval_every=20, eval_episodes=2, total_steps=40,
    mappo_epochs=2, mappo_minibatches=2, history_len=2, mappo_hidden=(8,),
)  # fmt: skip


def ppo_minibatch(nets, n, key, sign):
    """A hand-made minibatch for MAPPO's steps: random observations, states and (masked) actions, every
    advantage `sign`, old log-probs of the current policy, old values at 0 and value targets at 2."""
    k_obs, k_state, k_act = jax.random.split(key, 3)
    obs = jax.random.normal(k_obs, (n, nets.n_agents, nets.obs_dim))
    actions = 0.3 * jax.random.normal(k_act, (n, nets.n_agents, nets.act_dim)) * nets.action_mask
    return obs, jax.random.normal(k_state, (n, nets.state_dim)), actions, jnp.full((n,), sign)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_mappo_minibatch_step_moves_log_probs_along_the_advantage_and_values_toward_the_target(sign):
    """One `minibatch_update` alone: at ratio 1 the surrogate is the mean advantage (policy_loss = -sign,
    approx_kl = clip_fraction = 0), the value loss is MAPPO's Huber by hand, the log-probs of the taken
    actions rise where the advantage is positive and fall where it is negative (entropy bonus off), and the
    value-norm statistics are left alone; 30 steps bring the values most of the way to their target."""
    env = ToyEnv()
    config = Config(algo="mappo", mappo_entropy_coef=0.0, **SMALL)
    nets = mappo.make_nets(config, env)
    hp = make_hparams(config, actor_lr=1e-3, critic_lr=1e-2)
    learner = mappo.init(nets, jax.random.key(0), hp)
    obs, state, actions, advantage = ppo_minibatch(nets, 64, jax.random.key(1), sign)
    values = nets.critic.apply(learner.critic, state)
    mb = mappo.Samples(
        obs=obs, global_state=state, actions=actions, advantage=advantage,
        old_log_prob=mappo.log_probs(nets, learner.actor, obs, actions), old_value=values,
        target=jnp.full((64,), 2.0),
    )  # fmt: skip
    step = jax.jit(lambda lr, b: mappo.minibatch_update(nets, lr, b, hp))
    new, m = step(learner, mb)
    np.testing.assert_allclose(float(m["policy_loss"]), -sign, rtol=1e-6)
    assert float(m["approx_kl"]) == pytest.approx(0.0, abs=1e-7) and float(m["clip_fraction"]) == 0.0
    np.testing.assert_allclose(float(m["value_loss"]), float(jnp.mean(0.5 * (values - 2.0) ** 2)), rtol=1e-5)
    moved = mappo.log_probs(nets, new.actor, obs, actions) - mb.old_log_prob  # [N, n_agents]
    assert float(sign * jnp.mean(moved)) > 0.0
    assert all(float(sign * jnp.mean(moved[:, a])) > 0.0 for a in range(nets.n_agents))
    assert not changed(new.value_norm, learner.value_norm)
    gap0 = float(jnp.mean(jnp.abs(values - 2.0)))
    for _ in range(30):  # values stay within the clip range of old_value as it is moved along
        new, m = step(new, mb.replace(old_value=nets.critic.apply(new.critic, state)))
    assert float(jnp.mean(jnp.abs(nets.critic.apply(new.critic, state) - 2.0))) < 0.5 * gap0


def test_minibatch_epochs_visit_every_sample_once_per_epoch_in_fresh_orders():
    """PPO's loop (`ppo.minibatch_epochs`): 2 epochs x 3 minibatches of 12 samples; the step sees each
    sample exactly once per epoch, in minibatches of 4, and the two epochs' orders differ."""
    samples = {"i": jnp.arange(12)}
    step = lambda count, mb: (count + 1, mb["i"])  # noqa: E731
    count, seen = ppo.minibatch_epochs(step, jnp.zeros((), jnp.int32), samples, jax.random.key(0), 2, 3)
    assert int(count) == 6 and seen.shape == (2, 3, 4)
    for epoch in seen:
        assert sorted(np.asarray(epoch).ravel().tolist()) == list(range(12))
    assert not np.array_equal(seen[0], seen[1])


def test_on_policy_config_counts_and_validation():
    config = validate(Config(**TINY_ON_POLICY))
    assert config.on_policy and config.steps_per_iteration == 10 and config.iters_per_chunk == 2
    assert config.warmup_chunks == 0
    with pytest.raises(ConfigError, match="eval_every=14: must be a multiple of n_envs x rollout length"):
        validate(Config(**{**TINY_ON_POLICY, "eval_every": 14}))
    with pytest.raises(ConfigError, match="mappo_minibatches=3"):
        validate(Config(**{**TINY_ON_POLICY, "mappo_minibatches": 3}))
    assert Config(algo="hatd3", n_envs=10, eval_every=1000).iters_per_chunk == 100


def test_on_policy_chunk_collects_rollouts_without_buffer_and_vmaps_over_seeds():
    config = Config(**TINY_ON_POLICY)
    trainer = make_trainer(config, ToyEnv(episode_length=5))
    hp = make_hparams(config)
    state = trainer.init_batch(seed_keys([0, 1]), stack_hparams([hp, hp]))
    assert state.buffer is None and trainer.buffer_bytes_per_seed == 0
    before = jax.tree.map(np.asarray, state.learner.actor)
    state, metrics = trainer.train_chunk_batch(state, True)
    np.testing.assert_array_equal(state.env_steps, [20, 20])  # 2 iterations x 5 steps x 2 envs
    np.testing.assert_array_equal(metrics["train_episodes"], [4.0, 4.0])  # 20 steps / 5-step episodes
    assert changed(state.learner.actor, before)
    for key in mappo.METRICS:
        assert np.isfinite(metrics[key]).all(), key
    # Seed 1 gives the same run in either position of the batch (same batch size: no recompilation).
    swapped = trainer.init_batch(seed_keys([1, 0]), stack_hparams([hp, hp]))
    swapped, _ = trainer.train_chunk_batch(swapped, True)
    pick = lambda tree, i: jax.tree.map(lambda x: x[i], tree)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5),
                 pick(state.learner.actor, 1), pick(swapped.learner.actor, 0))  # fmt: skip


# ---------------------------------------------------------------- n-step targets and HARL's settings


def test_hatd3_critic_loss_uses_the_nstep_target_hand_formula():
    """y = R^(n) + discount * min_j Q_target_j(s_{t+m}, mu'(o_{t+m})) (no smoothing noise here), and the
    critic loss is sum_j mean((Q_j(s, a) - y)^2): redone by hand from the batch's n-step fields."""
    env = ToyEnv()
    config = Config(algo="hatd3", n_step=3, hatd3_policy_noise=0.0, **SMALL)
    algo, hp = hatd3.make_hatd3(config, env), make_hparams(config)
    batch = replay_batch(env, n_step=3)
    discount = np.asarray(batch.nstep_discount)
    assert np.any(np.isclose(discount, 0.99**3)) and np.any(discount == 0.0), "3-step and terminated rows"
    scale = lambda x: x / 100.0
    batch = batch.replace(
        global_state=scale(batch.global_state),
        nstep_obs_history=scale(batch.nstep_obs_history),
        nstep_global_state=scale(batch.nstep_global_state),
    )
    learner = algo.init(jax.random.key(0), hp)
    _, metrics = jax.jit(algo.update)(learner, batch, jax.random.key(1), hp)

    _, policy = hatd3.make_tanh_actor(config.harl_hidden, env.act_dim, config.feature_norm)
    critic, mask = hatd3.make_harl_critic(config), jnp.asarray(env.action_mask)
    next_obs = batch.nstep_obs_history[:, :, -1]  # [B, n_agents, obs_dim]
    next_actions = jnp.stack(
        [policy(take_agent(learner.actor_target.tree, i), next_obs[:, i]) * mask[i] for i in range(2)],
        axis=1,
    )
    next_q = np.asarray(critic.apply(learner.critic_target.tree, batch.nstep_global_state, next_actions))
    target = np.asarray(batch.nstep_reward) + discount * next_q.min(axis=0)
    q = np.asarray(critic.apply(learner.critic.tree, batch.global_state, batch.actions))
    hand_loss = np.sum(np.mean((q - target[None]) ** 2, axis=-1))
    np.testing.assert_allclose(float(metrics["critic_loss"]), hand_loss, rtol=1e-5)
    one_step = np.asarray(batch.reward) + 0.99 * (1 - np.asarray(batch.terminal)) * next_q.min(axis=0)
    assert not np.isclose(np.sum(np.mean((q - one_step[None]) ** 2, axis=-1)), hand_loss)


def test_nstep_td_target_hand_values():
    # min Q = [2, 1, 4]: y = 2.75 + 0.125 * 2, 5 + 0.25 * 1, 3 + 0 * 4.
    next_q = jnp.array([[2.0, 5.0, 4.0], [3.0, 1.0, 6.0]])
    y = td.nstep_td_target(jnp.array([2.75, 5.0, 3.0]), jnp.array([0.125, 0.25, 0.0]), next_q)
    np.testing.assert_allclose(y, [3.0, 5.25, 3.0])


def test_n_step_validation():
    n_step_algos = "cpig, cpig_wo_cp, cpig_wo_ig, cpig_wo_sr, cpig_dm, cpig_dpm, hatd3, hasac"
    with pytest.raises(ConfigError, match=f"n_step=3: only {n_step_algos} use n-step; algo=mappo needs 1"):
        validate(Config(algo="mappo", n_step=3))
    assert validate(Config(algo="cpig", n_step=3)).n_step == 3  # CPIG's critic target reads n-step too
    with pytest.raises(ConfigError, match="n_step=0: must be an integer >= 1"):
        validate(Config(algo="hatd3", n_step=0))
    with pytest.raises(ConfigError, match="n_step=100: must be < the buffer's steps per env"):
        validate(Config(algo="hatd3", n_step=100, buffer_size=1000, n_envs=10, warmup_steps=256))


@pytest.mark.parametrize(
    "env, algo, want",
    [
        (
            "hopper_3x1",
            "hatd3",
            dict(n_step=5, n_envs=10, actor_lr=5e-4, critic_lr=1e-3, harl_hidden=(256, 256)),
        ),
        ("halfcheetah_2x3", "hatd3", dict(n_step=10, n_envs=10, batch_size=1000, exploration_noise=0.1)),
        ("halfcheetah_6x1", "hatd3", dict(n_step=10, n_envs=10, tau=0.005)),
        ("navigation", "hatd3", dict(n_step=1, n_envs=20, harl_hidden=(128, 128))),
        ("halfcheetah_2x3", "hasac", dict(n_step=10, n_envs=20, actor_lr=1e-3, critic_lr=1e-3)),
        ("reference", "hasac", dict(n_step=20, n_envs=20, actor_lr=5e-4, critic_lr=5e-4)),
        ("hopper_3x1", "cpig", dict(n_step=1, feature_norm=False)),
        # MAPPO's MPE code ends the return at the time limit; HARL's MAMuJoCo configs bootstrap there.
        ("navigation", "mappo", dict(mappo_truncation_bootstrap=False, mappo_clip=0.2)),
        ("halfcheetah_2x3", "mappo", dict(mappo_truncation_bootstrap=True, mappo_clip=0.05)),
    ],
)
def test_paper_config_applies_harl_family_then_task_settings(env, algo, want):
    config = validate(paper_config(env, algo=algo))
    assert {k: getattr(config, k) for k in want} == want
    assert paper_config(env, algo="hasac").hasac_alpha_init == 1.0  # HARL: log alpha starts at 0
    assert paper_config(env, algo=algo, n_step=1).n_step == 1  # explicit changes win


@pytest.mark.parametrize("bootstrap", [True, False])
def test_mappo_truncation_bootstrap_setting(bootstrap):
    """A one-step rollout that hits the time limit with reward 0: bootstrapping gives the return
    gamma V(s') (not 0 for the untrained critic); with `mappo_truncation_bootstrap=false` the time limit
    ends the return, which is then the reward, exactly 0."""
    env = ToyEnv()
    config = validate(
        Config(
            algo="mappo",
            mappo_hidden=(8,),
            n_envs=2,
            mappo_rollout_length=1,
            mappo_truncation_bootstrap=bootstrap,
        )
    )
    algo = mappo.make_mappo(config, env)
    hp = make_hparams(config)
    learner = algo.init(jax.random.key(0), hp)
    keys = jax.random.split(jax.random.key(1), 4)
    shape = (1, config.n_envs)
    traj = Trajectory(
        obs_history=jax.random.normal(keys[0], shape + (env.n_agents, config.history_len, env.obs_dim)),
        global_state=jax.random.normal(keys[1], shape + (env.state_dim,)),
        actions=jnp.zeros(shape + (env.n_agents, env.act_dim)),
        reward=jnp.zeros(shape),
        terminal=jnp.zeros(shape, bool),
        truncated=jnp.ones(shape, bool),
        next_global_state=jax.random.normal(keys[2], shape + (env.state_dim,)),
        next_obs=jax.random.normal(keys[3], shape + (env.n_agents, env.obs_dim)),
    )
    _, metrics = algo.update_rollout(learner, traj, jax.random.key(2), hp)
    if bootstrap:
        assert abs(float(metrics["return_mean"])) > 1e-6
    else:
        assert float(metrics["return_mean"]) == 0.0
