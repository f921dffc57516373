"""Hand-worked checks of the intention learner (paper eqs. 8-11)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpig_jax.algos.cpig.intention import (
    Codebook,
    HistoryEncoder,
    StateDecoder,
    codebook_stats,
    commitment_loss,
    ema_update,
    init_codebook,
    nearest_code,
    reconstruction_loss,
    restart_dead_codes,
    straight_through,
)


def _codebook(embeddings, cluster_size=None):
    embeddings = jnp.asarray(embeddings, jnp.float32)
    if cluster_size is None:
        cluster_size = jnp.ones(embeddings.shape[0])
    cluster_size = jnp.asarray(cluster_size, jnp.float32)
    return Codebook(
        embeddings=embeddings, cluster_size=cluster_size, embed_sum=embeddings * cluster_size[:, None]
    )


def test_init_codebook_is_self_consistent():
    codebook = init_codebook(jax.random.key(0), n_codes=5, code_dim=128)
    assert codebook.embeddings.shape == (5, 128) and codebook.cluster_size.shape == (5,)
    np.testing.assert_array_equal(
        np.asarray(codebook.embed_sum / codebook.cluster_size[:, None]), np.asarray(codebook.embeddings)
    )
    # decay = 1 must leave it untouched (the Laplace smoothing of equal counts is exact).
    z = jax.random.normal(jax.random.key(1), (7, 128))
    indices, _ = nearest_code(z, codebook)
    same = ema_update(codebook, z, indices, 1.0)
    np.testing.assert_allclose(np.asarray(same.embeddings), np.asarray(codebook.embeddings), rtol=1e-6)
    with pytest.raises(ValueError, match="n_codes=0"):
        init_codebook(jax.random.key(0), n_codes=0)


def test_nearest_code_hand_codebook():
    codebook = _codebook([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
    z = jnp.array([[0.9, 0.1], [0.1, 0.2], [-0.6, -0.6], [0.2, 0.7]])
    indices, quantized = nearest_code(z, codebook)
    assert indices.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(indices), [1, 0, 3, 2])
    np.testing.assert_array_equal(np.asarray(quantized), [[1, 0], [0, 0], [-1, -1], [0, 1]])
    indices, quantized = nearest_code(jnp.broadcast_to(z, (3, 4, 2)), codebook)
    assert indices.shape == (3, 4) and quantized.shape == (3, 4, 2)


def test_ema_update_by_hand():
    # e0 = (0, 0), e1 = (4, 4), one pseudo-count each; z = (1,0), (0,1) -> code 0, (5,5) -> code 1.
    codebook = _codebook([[0.0, 0.0], [4.0, 4.0]])
    z = jnp.array([[1.0, 0.0], [0.0, 1.0], [5.0, 5.0]])
    indices = jnp.array([0, 0, 1])
    # decay 0.5: cluster_size = 0.5 * (1, 1) + 0.5 * (2, 1) = (1.5, 1);
    # embed_sum = 0.5 * e + 0.5 * sums = (0.5, 0.5), (4.5, 4.5); no smoothing: e0 = 1/3, e1 = 4.5.
    new = ema_update(codebook, z, indices, 0.5, eps=0.0)
    np.testing.assert_allclose(np.asarray(new.cluster_size), [1.5, 1.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new.embed_sum), [[0.5, 0.5], [4.5, 4.5]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new.embeddings), [[1 / 3, 1 / 3], [4.5, 4.5]], rtol=1e-6)
    # Default Laplace smoothing barely moves it; leading dims are flattened.
    smoothed = ema_update(codebook, z.reshape(3, 1, 2), indices.reshape(3, 1), 0.5)
    np.testing.assert_allclose(np.asarray(smoothed.embeddings), [[1 / 3, 1 / 3], [4.5, 4.5]], rtol=1e-4)


def test_ema_update_traced_decay():
    codebook = _codebook([[0.0, 0.0], [4.0, 4.0]])
    z = jnp.array([[1.0, 0.0], [0.0, 1.0], [5.0, 5.0]])
    indices = jnp.array([0, 0, 1])
    update = jax.jit(jax.vmap(lambda d: ema_update(codebook, z, indices, d, eps=0.0).embeddings))
    out = np.asarray(update(jnp.array([0.5, 1.0])))
    np.testing.assert_allclose(out[0], [[1 / 3, 1 / 3], [4.5, 4.5]], rtol=1e-6)
    np.testing.assert_allclose(out[1], [[0.0, 0.0], [4.0, 4.0]], rtol=1e-6)


def test_straight_through_gradient_is_identity():
    encoder = HistoryEncoder(code_dim=3, hidden=8)
    history = jax.random.normal(jax.random.key(0), (4, 2, 5))  # [B, h, obs_dim]
    params = encoder.init(jax.random.key(1), history)["params"]
    quantized = jax.random.normal(jax.random.key(2), (4, 3))
    weights = jax.random.normal(jax.random.key(3), (4, 3))
    encode = lambda p: encoder.apply({"params": p}, history)

    loss = lambda p: jnp.sum(weights * straight_through(encode(p), quantized))
    value, grads = jax.value_and_grad(loss)(params)
    # Forward pass sees the code; backward pass sees d loss / d z_e = weights through the identity.
    np.testing.assert_allclose(float(value), float(jnp.sum(weights * quantized)), rtol=1e-5)
    _, encoder_vjp = jax.vjp(encode, params)
    (expected,) = encoder_vjp(weights)
    for got, want in zip(jax.tree.leaves(grads), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-7)
    assert sum(float(jnp.sum(g**2)) for g in jax.tree.leaves(grads)) > 0.0


def test_commitment_loss_hand_value_and_stop_gradient():
    z_e = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    quantized = jnp.array([[0.0, 0.0], [3.0, 3.0]])
    # Squared errors 1, 4, 0, 1 -> mean 1.5 -> beta 0.2 gives 0.3.
    np.testing.assert_allclose(float(commitment_loss(z_e, quantized, 0.2)), 0.3, rtol=1e-6)
    grad_q = jax.grad(lambda q: commitment_loss(z_e, q, 0.2))(quantized)
    np.testing.assert_array_equal(np.asarray(grad_q), np.zeros((2, 2)))


def test_reconstruction_loss_and_decoder_shape():
    decoded = jnp.array([[1.0, 2.0]])
    state = jnp.array([[0.0, 4.0]])
    np.testing.assert_allclose(float(reconstruction_loss(decoded, state)), 2.5, rtol=1e-6)
    decoder = StateDecoder(state_dim=6, hidden=(16,))
    joint_code = jnp.zeros((4, 3 * 8))
    params = decoder.init(jax.random.key(0), joint_code)["params"]
    assert decoder.apply({"params": params}, joint_code).shape == (4, 6)


def test_codebook_stats_perplexity_and_usage():
    uniform = codebook_stats(jnp.array([0, 1, 2, 0, 1, 2]), 5)
    np.testing.assert_allclose(float(uniform["perplexity"]), 3.0, rtol=1e-6)
    np.testing.assert_allclose(float(uniform["usage"]), 0.6, rtol=1e-6)
    single = codebook_stats(jnp.array([[4, 4], [4, 4]]), 5)
    np.testing.assert_allclose(float(single["perplexity"]), 1.0, rtol=1e-6)
    np.testing.assert_allclose(float(single["usage"]), 0.2, rtol=1e-6)
    # Usage (3/4, 1/4): exp(-(0.75 ln 0.75 + 0.25 ln 0.25)) = 1.754765...
    skewed = codebook_stats(jnp.array([1, 1, 1, 0]), 2)
    np.testing.assert_allclose(float(skewed["perplexity"]), 1.7547653506033232, rtol=1e-6)


def test_restart_dead_codes_replaces_exactly_the_dead():
    codebook = _codebook(jnp.arange(8.0).reshape(4, 2), cluster_size=[2.0, 0.1, 3.0, 0.5])
    z = 100.0 + jax.random.normal(jax.random.key(0), (3, 2, 2))  # leading dims get flattened
    new = restart_dead_codes(codebook, z, jax.random.key(1), 1.0)
    old_e, new_e = np.asarray(codebook.embeddings), np.asarray(new.embeddings)
    np.testing.assert_array_equal(new_e[[0, 2]], old_e[[0, 2]])
    np.testing.assert_array_equal(np.asarray(new.cluster_size), [2.0, 1.0, 3.0, 1.0])
    rows = np.asarray(z).reshape(-1, 2)
    for code in (1, 3):
        assert np.any(np.all(rows == new_e[code], axis=1)), "a restarted code must be a batch encoder output"
    assert not np.array_equal(new_e[1], new_e[3])  # distinct rows when the batch is large enough
    np.testing.assert_array_equal(np.asarray(new.embed_sum)[[1, 3]], new_e[[1, 3]])
    np.testing.assert_array_equal(np.asarray(new.embed_sum)[[0, 2]], np.asarray(codebook.embed_sum)[[0, 2]])
