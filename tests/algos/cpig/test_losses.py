"""CPIG losses with hand-worked values: TD target (eq. 7), policy loss (eq. 6), reference mask
(docs/reference.md §1.5)."""

import jax
import jax.numpy as jnp
import numpy as np

from cpig_jax.algos.cpig import losses
from cpig_jax.rl import td


def test_td_target_clipped_double_q_and_termination():
    reward = jnp.array([1.0, 1.0, 0.5])
    terminal = jnp.array([False, True, False])  # a truncated step is simply not terminal
    next_q = jnp.array([[10.0, 10.0, -2.0], [8.0, 12.0, -1.0]])  # twin target critics
    y = td.td_target(reward, terminal, next_q, 0.9)
    np.testing.assert_allclose(y, [1.0 + 0.9 * 8.0, 1.0, 0.5 + 0.9 * -2.0], rtol=1e-6)


def test_critic_loss_sums_twins_and_stops_target_gradient():
    q = jnp.array([[1.0, 2.0], [0.0, 4.0]])
    target = jnp.array([0.0, 2.0])
    assert float(td.critic_loss(q, target)) == (1.0 + 0.0) / 2 + (0.0 + 4.0) / 2
    grad_target = jax.grad(lambda t: td.critic_loss(q, t))(target)
    np.testing.assert_array_equal(grad_target, 0.0)


def test_policy_loss_normalised_by_mean_abs_q():
    q = jnp.array([2.0, -4.0])
    assert float(losses.policy_loss(q, normalize=False)) == 1.0
    np.testing.assert_allclose(losses.policy_loss(q, normalize=True), 1.0 / 3.0)
    # The normaliser is held fixed: d/dq of -mean(q)/3 is -1/(2*3) per entry.
    np.testing.assert_allclose(jax.grad(lambda x: losses.policy_loss(x, True))(q), [-1 / 6, -1 / 6])


def test_reference_mask_and_masked_mean():
    rtg = jnp.array([5.0, 1.0, -jnp.inf, 3.0])
    q = jnp.array([4.0, 2.0, -100.0, 3.0])
    mask = losses.reference_mask(rtg, q)
    np.testing.assert_array_equal(mask, [1.0, 0.0, 0.0, 1.0])  # unfinished episodes (R = -inf) never enter
    np.testing.assert_allclose(losses.masked_mean(jnp.array([2.0, 7.0, 7.0, 4.0]), mask), 3.0)
    assert float(losses.masked_mean(jnp.ones(3), jnp.zeros(3))) == 0.0


def test_actor_loss_weights():
    assert float(losses.actor_loss(jnp.array(2.0), jnp.array(10.0), 1.0, 0.05)) == 2.5


def test_policy_loss_floor_keeps_small_q_small():
    # Sparse rewards before the first success: Q is critic noise of size ~1e-4. Divided by its own size
    # (floor 1e-6, the old behaviour) the Q term is unit-strength; with the floor 1 it is as small as Q.
    q = jnp.array([1e-4, -3e-4, 2e-4])  # mean 0, mean |Q| = 2e-4
    q = q + 1e-4  # mean 1e-4, mean |Q| = (2 + 2 + 3) / 3 * 1e-4
    noise_level = float(losses.policy_loss(q, normalize=True, floor=1e-6))
    np.testing.assert_allclose(noise_level, -1e-4 / (7e-4 / 3), rtol=1e-5)  # ~ -0.43: unit strength
    floored = float(losses.policy_loss(q, normalize=True, floor=1.0))
    np.testing.assert_allclose(floored, -1e-4, rtol=1e-5)
    grad = jax.grad(lambda x: losses.policy_loss(x, True, 1.0))(q)
    np.testing.assert_allclose(grad, [-1 / 3] * 3, rtol=1e-6)  # the gradient of -mean(Q), not of -mean/2e-4
    # Above the floor the normalisation is unchanged.
    big = jnp.array([2.0, -4.0])
    np.testing.assert_allclose(losses.policy_loss(big, True, 1.0), 1.0 / 3.0)


def test_reference_mask_margin_and_batch_baseline():
    rtg = jnp.array([5.0, 4.05, 1.0, -jnp.inf])
    q = jnp.array([4.0, 4.0, -3.0, -100.0])
    np.testing.assert_array_equal(losses.reference_mask(rtg, q, margin=0.1), [1.0, 0.0, 1.0, 0.0])
    # Baseline: mean of the finite empirical returns (5 + 4.05 + 1) / 3 = 3.35; only 5 and 4.05 beat it.
    np.testing.assert_array_equal(
        losses.reference_mask(rtg, q, margin=0.0, baseline_returns=rtg), [1.0, 1.0, 0.0, 0.0]
    )
    # Sparse task before any reward: every empirical return is 0 and Q is noise around 0 (R = Q = 0 would
    # let about half in under the paper's R >= Q): nothing enters.
    zeros = jnp.zeros(6)
    q_noise = jnp.array([-0.3, 0.2, -1e-3, 0.0, 1e-4, -0.05])
    assert float(jnp.sum(losses.reference_mask(zeros, q_noise))) == 4.0  # the paper's rule, margin 0
    assert float(jnp.sum(losses.reference_mask(zeros, q_noise, 0.1, baseline_returns=zeros))) == 0.0
    # Batched over agents: the baseline is per row of the trailing axis.
    two = losses.reference_mask(jnp.stack([rtg, rtg]), jnp.stack([q, q]), 0.0, jnp.stack([rtg, rtg]))
    np.testing.assert_array_equal(two, [[1.0, 1.0, 0.0, 0.0]] * 2)
