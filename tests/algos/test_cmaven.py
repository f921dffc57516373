"""CMAVEN's distinctive parts, checked by hand: CEM on a known quadratic, the monotonic mixer, MAVEN's
discriminator (MI) loss, the hierarchical policy's REINFORCE loss and the per-episode latent."""

from __future__ import annotations

import dataclasses
import functools
import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from cpig_jax.algos.cmaven import learner as cmaven
from cpig_jax.algos.cmaven.cem import cem_maximize, elites
from cpig_jax.algos.cmaven.mixing import QMixer, monotonic_mix
from tests.toy_env import ToyEnv

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

# ----- CEM -----

TARGETS = np.array([[0.5, -0.3, 0.8], [-0.9, 0.0, 0.2], [0.1, 0.7, -0.6], [0.95, -0.95, 0.4]], np.float32)


def quadratic(actions: jax.Array) -> jax.Array:
    """-(a - a*)^2 summed over the action dims, a different a* per batch row: [M, 4, 3] -> [M, 4]."""
    return -jnp.sum((actions - TARGETS) ** 2, axis=-1)


def test_elites_are_the_top_scored_samples_per_batch_element():
    samples = jnp.arange(10.0).reshape(5, 2, 1)  # sample m of row b holds 2m + b
    scores = jnp.array([[1.0, 5.0], [4.0, 0.0], [3.0, 2.0], [0.0, 9.0], [2.0, 1.0]])
    top = elites(samples, scores, 2)  # row 0: samples 1, 2 (scores 4, 3); row 1: samples 3, 0 (9, 5)
    np.testing.assert_array_equal(top[:, :, 0], [[2.0, 7.0], [4.0, 1.0]])


def test_cem_finds_the_argmax_of_a_quadratic_in_the_box():
    result = cem_maximize(quadratic, jax.random.key(0), TARGETS.shape, n_samples=64, n_elites=6, n_iters=8)
    np.testing.assert_allclose(result.action, TARGETS, atol=0.05)
    np.testing.assert_allclose(result.value, quadratic(result.action[None])[0], rtol=1e-6)
    assert float(jnp.max(jnp.abs(result.action))) <= 1.0


def test_cem_elite_mean_value_improves_monotonically():
    """Averaged over 64 seeds, the score at the refitted mean rises every round (one run's can dip by a few
    1e-3 near the optimum, where 6 elites of 64 give a noisy mean), and every run gains a wide margin."""
    run = lambda key: cem_maximize(quadratic, key, TARGETS.shape, n_iters=5)
    results = jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(0), 64))
    values = np.asarray(results.mean_values)  # [64 seeds, 6, 4]: before the first refit, then after each
    assert np.all(np.diff(values.mean(axis=0), axis=0) > 0.0), values.mean(axis=0)
    assert np.all(values[:, -1] > values[:, 0] + 0.8)  # centre scores -0.85 .. -1.97; optimum 0
    assert np.all(np.asarray(results.value) >= values[:, -1] - 1e-6)  # the best point beats the mean


def test_more_cem_rounds_never_return_a_worse_point():
    short = cem_maximize(quadratic, jax.random.key(1), TARGETS.shape, n_iters=1)
    long = cem_maximize(quadratic, jax.random.key(1), TARGETS.shape, n_iters=4)  # same first round
    assert np.all(np.asarray(long.value) >= np.asarray(short.value))
    assert np.all(np.asarray(short.value) > np.asarray(quadratic(jnp.zeros((1, 4, 3)))[0]))


def test_cem_sizes_are_checked_before_tracing():
    with pytest.raises(ValueError, match="n_elites=1"):
        cem_maximize(quadratic, jax.random.key(0), TARGETS.shape, n_samples=8, n_elites=1)
    with pytest.raises(ValueError, match="n_elites=9"):
        cem_maximize(quadratic, jax.random.key(0), TARGETS.shape, n_samples=8, n_elites=9)
    with pytest.raises(ValueError, match="n_iters=0"):
        cem_maximize(quadratic, jax.random.key(0), TARGETS.shape, n_iters=0)


# ----- the monotonic mixer -----


def test_monotonic_mix_by_hand():
    # q |W1| = [1*1 + 2*0.5, 1*2 + 2*1] = [2, 4]; + b1 = [-1, 4]; elu = [e^-1 - 1, 4];
    # . |w2| = [2, 0.5] -> 2 (e^-1 - 1) + 2; + b2 = 0.1.
    q = jnp.array([1.0, 2.0])
    w1 = jnp.array([[1.0, -2.0], [0.5, 1.0]])
    out = monotonic_mix(q, w1, jnp.array([-3.0, 0.0]), jnp.array([2.0, -0.5]), jnp.array(0.1))
    np.testing.assert_allclose(out, 2 * (math.exp(-1) - 1) + 2 + 0.1, rtol=1e-6)


def test_mixer_is_monotone_in_every_agent_utility():
    mixer = QMixer(n_agents=3, embed_dim=8, hypernet_hidden=16)
    k_params, k_q, k_s = jax.random.split(jax.random.key(0), 3)
    q = 3.0 * jax.random.normal(k_q, (256, 3))
    states = 3.0 * jax.random.normal(k_s, (256, 5))
    params = mixer.init(k_params, q, states)
    grads = jax.vmap(jax.grad(lambda qi, si: mixer.apply(params, qi, si)))(q, states)  # [256, 3]
    assert np.all(np.asarray(grads) >= 0.0)
    assert np.mean(np.asarray(grads) > 1e-6) > 0.5  # monotone, not flat
    # the bias side is free: the state can lower Q_tot (V(s) and b1 are not constrained)
    assert float(jnp.min(mixer.apply(params, jnp.zeros((256, 3)), states))) < 0.0


# ----- MAVEN's losses -----


def test_discriminator_loss_by_hand():
    # softmax([0, ln 3]) = [1/4, 3/4]; z = 1 -> -log 3/4; softmax([ln 3, 0]) = [3/4, 1/4]; z = 1 -> -log 1/4
    logits = jnp.array([[0.0, math.log(3.0)], [math.log(3.0), 0.0]])
    loss = cmaven.discriminator_loss(logits, jnp.array([1, 1]))
    np.testing.assert_allclose(loss, (-math.log(0.75) - math.log(0.25)) / 2, rtol=1e-6)


def test_discriminator_input_is_blind_to_a_shift_of_the_utilities():
    # probes of a 2-d box: centre, +e1, +e2, -e1, -e2
    np.testing.assert_array_equal(
        cmaven.probe_actions(2), [[0, 0], [1, 0], [0, 1], [-1, 0], [0, -1]]
    )  # fmt: skip
    probe_q = jax.random.normal(jax.random.key(0), (5, 4, 3))  # [P, B, n agents]
    state = jnp.ones((4, 2))
    sigma = cmaven.discriminator_input(state, probe_q)
    assert sigma.shape == (4, 2 + 3 * 5)
    shifted = probe_q + jnp.array([10.0, -3.0, 7.0])  # a different offset per agent
    np.testing.assert_allclose(cmaven.discriminator_input(state, shifted), sigma, rtol=1e-5, atol=1e-6)
    # agent 0's entries are its softmax over the probes: sum to 1
    np.testing.assert_allclose(jnp.sum(sigma[:, 2:7], axis=-1), 1.0, rtol=1e-6)


def test_z_policy_loss_by_hand():
    # pi = softmax([0, ln 3]) = [1/4, 3/4]; samples z = 1 (log pi = log 3/4) and z = 0 (log 1/4).
    logits = jnp.array([[0.0, math.log(3.0)], [0.0, math.log(3.0)]])
    z = jnp.array([1, 0])
    reward = jnp.array([2.0, 0.0])  # advantages +1, -1 around the batch mean 1
    behaviour = jnp.log(jnp.array([0.75, 0.5]))  # rho = 1 (on-policy) and 0.5 (z = 0 was likelier then)
    entropy = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    loss, mean_entropy = cmaven.z_policy_loss(logits, z, behaviour, reward, 0.1, 1.0)
    expected = -(1.0 * math.log(0.75) * 1.0 + 0.5 * math.log(0.25) * -1.0) / 2 - 0.1 * entropy
    np.testing.assert_allclose(loss, expected, rtol=1e-6)
    np.testing.assert_allclose(mean_entropy, entropy, rtol=1e-6)
    # the truncation caps rho at is_clip: pi / mu = (3/4) / (1/4) = 3 -> 1
    clipped, _ = cmaven.z_policy_loss(logits[:1], z[:1], jnp.log(jnp.array([0.25])), reward[:1], 0.0, 1.0)
    np.testing.assert_allclose(clipped, 0.0, atol=1e-7)  # one sample: advantage 0
    # its gradient raises the probability of the better-than-average z
    grad = jax.grad(lambda lg: cmaven.z_policy_loss(lg, z, behaviour, reward, 0.0, 1.0)[0])(logits)
    assert float(grad[0, 1]) < 0.0 and float(grad[1, 0]) > 0.0


def test_cem_init_std_keeps_the_first_round_near_the_box_centre():
    """Against a score that pays for corners (sum |a|), one round from std 1 ends near a corner; from std
    0.1 every sample is tanh(N(0, 0.01)), so the pick stays within |a| < tanh(0.5) (5 sigma)."""
    corners = lambda a: jnp.sum(jnp.abs(a), axis=-1)
    wide = cem_maximize(corners, jax.random.key(0), (16, 3), n_iters=1, init_std=1.0)
    narrow = cem_maximize(corners, jax.random.key(0), (16, 3), n_iters=1, init_std=0.1)
    assert float(jnp.min(jnp.abs(wide.action))) > 0.5
    assert float(jnp.max(jnp.abs(narrow.action))) < math.tanh(0.5)


def test_utility_readout_depends_on_z_by_its_hypernetwork():
    net = cmaven.UtilityNet(hidden=(8, 8))
    obs, act = jnp.ones((4, 5)), jnp.linspace(-1, 1, 8).reshape(4, 2)
    z0, z1 = jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0])
    params = net.init(jax.random.key(0), obs, act, z0)
    q0, q1 = net.apply(params, obs, act, z0), net.apply(params, obs, act, z1)
    assert q0.shape == (4,) and not np.allclose(q0, q1)
    # the same features read out by the z-row of the hypernetwork: linear in z, so z = 1/2 (z0 + z1) mixes
    np.testing.assert_allclose(net.apply(params, obs, act, 0.5 * (z0 + z1)), 0.5 * (q0 + q1), rtol=1e-5)


def test_settings_are_checked():
    with pytest.raises(ValueError, match="n_latents=0"):
        cmaven.CMAVENSettings(n_latents=0)
    with pytest.raises(ValueError, match="n_elites=1"):
        cmaven.CMAVENSettings(cem_elites=1)
    with pytest.raises(ValueError, match="is_clip"):
        cmaven.CMAVENSettings(is_clip=0.0)
    with pytest.raises(ValueError, match="cem_init_std"):
        cmaven.CMAVENSettings(cem_init_std=0.0)


# ----- the learner's mechanisms (tiny networks, the toy env's sizes) -----


@struct.dataclass
class FakeBatch:
    """The Batch fields CMAVEN reads, for a hand-made batch."""

    obs: jax.Array
    next_obs: jax.Array
    actions: jax.Array
    global_state: jax.Array
    next_global_state: jax.Array
    reward: jax.Array
    terminal: jax.Array
    latent: cmaven.Latent


TINY = cmaven.CMAVENSettings(
    hidden=(16, 16), discrim_hidden=(16,), z_policy_hidden=(16,), mixer_embed=8, hypernet_hidden=8,
    cem_samples=16, cem_elites=4,
)  # fmt: skip


def tiny_learner(settings=TINY):
    from cpig_jax.core.config import Config, make_hparams

    env = ToyEnv()
    nets = cmaven.make_nets(settings, env)
    steps = ("init", "episode_start", "act", "update", "update_q", "update_z_policy")
    f = types.SimpleNamespace(
        nets=nets, **{name: functools.partial(getattr(cmaven, name), nets) for name in steps}
    )
    hp = make_hparams(Config(actor_lr=1e-2, critic_lr=1e-3))
    return env, f, hp, f.init(jax.random.key(0), hp)


def hand_batch(env, z_index, reward, n=64):
    keys = jax.random.split(jax.random.key(1), 5)
    obs = jax.random.normal(keys[0], (n, env.n_agents, env.obs_dim))
    s0 = jnp.ones((n, env.state_dim))
    return FakeBatch(
        obs=obs,
        next_obs=obs,
        actions=jax.random.uniform(keys[1], (n, env.n_agents, env.act_dim), minval=-1.0, maxval=1.0),
        global_state=jax.random.normal(keys[2], (n, env.state_dim)),
        next_global_state=jax.random.normal(keys[3], (n, env.state_dim)),
        reward=reward,
        terminal=jnp.ones((n,), bool),
        latent=cmaven.Latent(jax.nn.one_hot(z_index, TINY.n_latents), s0, jnp.full((n,), math.log(0.5))),
    )


def test_episode_start_draws_z_from_the_policy_and_records_its_probability():
    env, f, hp, learner = tiny_learner()
    s0 = jnp.array([3.0, -1.0, 2.0])
    latents = jax.vmap(lambda k: f.episode_start(learner, None, s0, k, hp))(
        jax.random.split(jax.random.key(2), 4000)
    )
    probs = jax.nn.softmax(f.nets.z_policy.apply(learner.z_policy, s0))
    np.testing.assert_allclose(jnp.mean(latents.z, axis=0), probs, atol=0.03)
    np.testing.assert_allclose(latents.behaviour_log_prob, jnp.log(latents.z @ probs), rtol=1e-5)
    np.testing.assert_array_equal(latents.initial_state, jnp.broadcast_to(s0, (4000, 3)))


def test_act_uses_the_latent_and_stays_in_the_box():
    env, f, hp, learner = tiny_learner()
    history = jax.random.normal(jax.random.key(3), (env.n_agents, 1, env.obs_dim))
    latent = lambda i: cmaven.Latent(jax.nn.one_hot(i, TINY.n_latents), jnp.zeros(3), jnp.zeros(()))
    a0 = f.act(learner, history, None, jax.random.key(4), hp, False, latent(0))
    a1 = f.act(learner, history, None, jax.random.key(4), hp, False, latent(1))
    assert not np.allclose(a0, a1)  # the same CEM draws: only z differs
    np.testing.assert_array_equal(a0 * (1 - env.action_mask), 0.0)  # padded action entries stay 0
    assert float(jnp.max(jnp.abs(a0))) <= 1.0


def test_the_mi_term_trains_the_utilities_through_their_q_values():
    env, f, hp, learner = tiny_learner()
    batch = hand_batch(env, jnp.arange(64) % 2, jnp.zeros(64))
    target = jnp.zeros(64)

    def grads(mi_weight):
        loss = lambda p: cmaven.q_loss(f.nets, p, batch, batch.latent.z, target, mi_weight)[0]
        return jax.grad(loss)(learner.q_params)

    without, with_mi = grads(0.0), grads(1.0)
    diff = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), with_mi["utility"], without["utility"])
    assert max(jax.tree.leaves(diff)) > 1e-6  # MAVEN: the MI gradient reaches the agents
    assert (
        max(jax.tree.leaves(jax.tree.map(lambda g: float(jnp.max(jnp.abs(g))), without["discriminator"])))
        == 0
    )


def test_twin_sets_are_separate_and_the_target_is_their_minimum():
    """twin_q: a second utility + mixer set from its own keys, both copied to the targets; the target
    Q_tot is the element-wise minimum of the two sets' (clipped double Q), and one set alone is itself."""
    env, f, hp, learner = tiny_learner(dataclasses.replace(TINY, twin_q=True))
    assert set(learner.q_target) == {"utility", "mixer", "utility2", "mixer2"}
    first, second = learner.q_params["utility"], learner.q_params["utility2"]
    differ = jax.tree.map(lambda a, b: not np.allclose(a, b), first, second)
    assert any(jax.tree.leaves(differ))  # kernels from other keys (biases both start at 0)
    batch = hand_batch(env, jnp.arange(64) % 2, jnp.zeros(64))
    args = (batch.next_obs, batch.actions, batch.next_global_state, batch.latent.z)
    q1 = cmaven.mixed_q(f.nets, learner.q_target["utility"], learner.q_target["mixer"], *args)
    q2 = cmaven.mixed_q(f.nets, learner.q_target["utility2"], learner.q_target["mixer2"], *args)
    assert np.any(q1 < q2) and np.any(q2 < q1)  # the minimum picks from both
    np.testing.assert_allclose(cmaven.clipped_q_tot(f.nets, learner.q_target, *args), jnp.minimum(q1, q2))
    one = {"utility": learner.q_target["utility"], "mixer": learner.q_target["mixer"]}
    np.testing.assert_allclose(cmaven.clipped_q_tot(f.nets, one, *args), q1)


@pytest.mark.parametrize("twin_q", [False, True])
def test_updates_fit_q_tot_to_terminal_rewards_and_move_pi_z_to_the_better_latent(twin_q):
    """On a fixed batch of terminal steps where z = 0 earned +1 and z = 1 earned -1: the TD loss falls
    (Q_tot -> r; with twin sets, both sets' losses summed), the discriminator learns z and pi_z(z = 0 | s_0)
    rises from about 1/2."""
    env, f, hp, learner = tiny_learner(dataclasses.replace(TINY, twin_q=twin_q))
    z_index = jnp.arange(64) % 2
    batch = hand_batch(env, z_index, jnp.where(z_index == 0, 1.0, -1.0))
    update = jax.jit(f.update)
    first = None
    for i in range(150):
        learner, metrics = update(learner, batch, jax.random.key(i), hp)
        first = metrics if first is None else first
    assert float(metrics["td_loss"]) < 0.2 * float(first["td_loss"])
    assert float(metrics["mi_loss"]) < 0.5 * math.log(2.0)
    p0 = float(jax.nn.softmax(f.nets.z_policy.apply(learner.z_policy, jnp.ones(3)))[0])
    assert p0 > 0.8, p0


def test_steps_alone_touch_only_their_own_parts_and_update_averages_the_targets_by_tau():
    """`update_q` changes the utilities, mixer and discriminator (and their optimiser) only; `update_z_policy`
    the latent policy only; `update` is the two from the same learner, then the targets Polyak-averaged:
    q_target' = (1 - tau) q_target + tau q_params' exactly."""
    env, f, hp, learner = tiny_learner()
    z_index = jnp.arange(64) % 2
    batch = hand_batch(env, z_index, jnp.where(z_index == 0, 1.0, -1.0))
    q_step, _ = f.update_q(learner, batch, jax.random.key(5), hp)
    z_step, _ = f.update_z_policy(learner, batch, hp)
    both, _ = f.update(learner, batch, jax.random.key(5), hp)

    def same(a, b):
        return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))

    for part in ("utility", "mixer", "discriminator"):
        assert not same(q_step.q_params[part], learner.q_params[part]), part
    assert same(q_step.z_policy, learner.z_policy) and same(q_step.q_target, learner.q_target)
    assert not same(z_step.z_policy, learner.z_policy)
    assert same(z_step.q_params, learner.q_params) and same(z_step.q_target, learner.q_target)
    assert same(both.q_params, q_step.q_params) and same(both.z_policy, z_step.z_policy)
    tau = float(hp.tau)
    for name in ("utility", "mixer"):
        want = jax.tree.map(
            lambda t, o: (1 - tau) * t + tau * o, learner.q_target[name], q_step.q_params[name]
        )
        for got, w in zip(jax.tree.leaves(both.q_target[name]), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(got, w, rtol=1e-6, atol=1e-7)


def test_the_trainer_holds_z_fixed_within_each_episode_and_redraws_it_at_resets():
    """Two chunks (warm-up, then learning) of tiny CMAVEN on the toy env (5-step episodes, 4 envs): every
    stored step carries its episode's latent; a latent changes only where a new episode starts, and its s_0 is
    that episode's first state."""
    from cpig_jax.core.config import Config, make_hparams, validate
    from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams

    config = validate(
        Config(
            algo="cmaven", env="navigation", n_envs=4, eval_every=40, eval_episodes=2, buffer_size=400,
            warmup_steps=40, total_steps=80, batch_size=16, updates_per_step=1, history_len=1,
            cmaven_hidden=(8,), cmaven_discrim_hidden=(8,), cmaven_z_policy_hidden=(8,), cmaven_mixer_embed=4,
            cmaven_hypernet_hidden=4, cmaven_cem_samples=8, cmaven_cem_elites=2, cmaven_cem_iters=1,
        )
    )  # fmt: skip
    trainer = make_trainer(config, ToyEnv(episode_length=5))
    state = trainer.init_batch(seed_keys([0]), stack_hparams([make_hparams(config)]))
    for learn in (False, True):
        state, _ = trainer.train_chunk_batch(state, learn)
    buf = jax.tree.map(lambda x: np.asarray(x[0]), state.buffer)  # [C, E, ...], 80 / 4 = 20 steps per env
    steps = 20
    t_in_episode, z = buf.t_in_episode[:steps], buf.latent.z[:steps]
    s0, states = buf.latent.initial_state[:steps], buf.global_state[:steps]
    for env in range(4):
        for t in range(steps):
            if t_in_episode[t, env] == 0:  # a new episode: its first state is s_0
                np.testing.assert_array_equal(s0[t, env], states[t, env])
            else:  # inside an episode: the latent of the step before
                np.testing.assert_array_equal(z[t, env], z[t - 1, env])
                np.testing.assert_array_equal(s0[t, env], s0[t - 1, env])
    assert np.all(z.sum(-1) == 1.0)  # one-hot
    assert np.sum(t_in_episode[1:] == 0) >= 4  # episodes did restart inside the window (5-step episodes)
