"""Intention learner of CPIG (paper §Intention Guidance, eqs. 8-11): a VQ-VAE with an EMA codebook.

Each agent encodes its observation history into z_e, snaps it to the nearest of K codebook vectors
(eq. 8) and passes that vector psi to its policy. In training, all agents' psi are decoded into the
global state (eq. 11); gradients reach the encoder through the straight-through estimator, the
commitment loss (eq. 9) keeps z_e near its code, and the codebook itself moves by EMA only (eq. 10).

Codebook convention (a choice, documented here once): the codebook starts with one pseudo-sample per
code, cluster_size = 1 and embed_sum = embeddings. Then embeddings == embed_sum / cluster_size holds from
the start, the first EMA update is a proper weighted mean of the old code and its assigned encoder
outputs, and a code that receives nothing keeps its vector instead of being divided by ~0 (Sonnet's
zero-initialised counts need zero-debiasing to avoid that blow-up; pseudo-counts need none).
"""

from __future__ import annotations

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from cpig_jax.nets.mlp import MLP


class HistoryEncoder(nn.Module):
    """Encoder z_e of eq. 8: history [..., h, obs_dim] -> flatten -> Dense(hidden), GELU, Dense(code_dim)."""

    code_dim: int = 128
    hidden: int = 128

    @nn.compact
    def __call__(self, history: jax.Array) -> jax.Array:
        flat = history.reshape(history.shape[:-2] + (history.shape[-2] * history.shape[-1],))
        return MLP(hidden=(self.hidden,), out_dim=self.code_dim, activation="gelu")(flat)


class StateDecoder(nn.Module):
    """Decoder z_d of eq. 11: all agents' psi concatenated [..., n_agents * m] -> GELU MLP -> state."""

    state_dim: int
    hidden: tuple[int, ...] = (256, 256)

    @nn.compact
    def __call__(self, joint_code: jax.Array) -> jax.Array:
        return MLP(hidden=self.hidden, out_dim=self.state_dim, activation="gelu")(joint_code)


@flax.struct.dataclass
class Codebook:
    """EMA codebook (eq. 10). Not a trainable parameter: it lives in the train state, updated by EMA only."""

    embeddings: jax.Array  # [K, m] code vectors e_j
    cluster_size: jax.Array  # [K] EMA of how many encoder outputs each code received
    embed_sum: jax.Array  # [K, m] EMA of the sum of the encoder outputs each code received


def init_codebook(key: jax.Array, n_codes: int = 5, code_dim: int = 128) -> Codebook:
    """Initial codebook for eq. 8-10: e_j ~ N(0, I / m), one pseudo-sample per code (module docstring).

    The 1/sqrt(m) scale gives codes of norm ~1, the scale of a freshly initialised encoder's output.
    """
    if n_codes < 1 or code_dim < 1:
        raise ValueError(f"n_codes={n_codes} and code_dim={code_dim} must both be >= 1")
    embeddings = jax.random.normal(key, (n_codes, code_dim), jnp.float32) / jnp.sqrt(code_dim)
    return Codebook(
        embeddings=embeddings, cluster_size=jnp.ones((n_codes,), jnp.float32), embed_sum=embeddings
    )


def nearest_code(z_e: jax.Array, codebook: Codebook) -> tuple[jax.Array, jax.Array]:
    """Eq. 8: k = argmin_j ||z_e - e_j||^2 (ties -> lowest index); returns (k [...] int32, e_k [..., m])."""
    e = codebook.embeddings
    # ||z||^2 - 2 z.e + ||e||^2 without materialising [..., K, m] differences; z.e contracts the codebook on
    # its own last axis, so XLA does not copy a transposed codebook for the matmul.
    dist = (
        jnp.sum(z_e**2, axis=-1, keepdims=True)
        - 2.0 * jnp.einsum("...m,km->...k", z_e, e)
        + jnp.sum(e**2, axis=-1)
    )
    indices = jnp.argmin(dist, axis=-1).astype(jnp.int32)
    return indices, e[indices]


def straight_through(z_e: jax.Array, quantized: jax.Array) -> jax.Array:
    """Straight-through estimator of the VQ-VAE (used with eq. 11): value e_k, gradient identity to z_e."""
    return z_e + jax.lax.stop_gradient(quantized - z_e)


def commitment_loss(z_e: jax.Array, quantized: jax.Array, beta: float) -> jax.Array:
    """Eq. 9: beta * ||z_e - sg(e_k)||^2, as a MEAN over all elements (batch and code dims).

    Mean over code dims (Sonnet's VQ-VAE and PyTorch's mse_loss) keeps beta = 0.2 meaningful for any m;
    the per-vector squared norm would be m times larger.
    """
    return beta * jnp.mean((z_e - jax.lax.stop_gradient(quantized)) ** 2)


def _smoothed_counts(cluster_size: jax.Array, eps: float) -> jax.Array:
    # Laplace smoothing (VQ-VAE-2 / Sonnet): no code divides by ~0, total count unchanged.
    total = jnp.sum(cluster_size)
    n_codes = cluster_size.shape[0]
    return (cluster_size + eps) / (total + n_codes * eps) * total


def ema_update(
    codebook: Codebook, z_e: jax.Array, indices: jax.Array, decay: jax.Array | float, eps: float = 1e-5
) -> Codebook:
    """Eq. 10, EMA codebook update (VQ-VAE-2): e_k moves toward the mean of the z_e assigned to it.

    cluster_size <- decay * cluster_size + (1 - decay) * counts; embed_sum <- decay * embed_sum
    + (1 - decay) * sum of assigned z_e; embeddings = embed_sum / Laplace-smoothed cluster_size.
    z_e [..., m] and indices [...] may have any leading dims. decay may be traced (swept hyperparameter).
    """
    n_codes, code_dim = codebook.embeddings.shape
    z = jax.lax.stop_gradient(z_e).reshape(-1, code_dim)
    one_hot = jax.nn.one_hot(indices.reshape(-1), n_codes, dtype=z.dtype)  # [N, K]
    decay = jnp.asarray(decay, z.dtype)
    cluster_size = decay * codebook.cluster_size + (1.0 - decay) * jnp.sum(one_hot, axis=0)
    # one_hot^T z, contracted on the shared sample axis: no transposed copy of one_hot.
    embed_sum = decay * codebook.embed_sum + (1.0 - decay) * jnp.einsum("nk,nm->km", one_hot, z)
    embeddings = embed_sum / _smoothed_counts(cluster_size, eps)[:, None]
    return Codebook(embeddings=embeddings, cluster_size=cluster_size, embed_sum=embed_sum)


def restart_dead_codes(
    codebook: Codebook, z_e: jax.Array, key: jax.Array, threshold: jax.Array | float
) -> Codebook:
    """Optional dead-code restart for eq. 10 (Jukebox / SoundStream practice; off unless the trainer asks).

    Codes with cluster_size < threshold get a random encoder output of the batch (distinct rows when the
    batch has at least K of them) and restart with one pseudo-sample: cluster_size = 1, embed_sum = e.
    Other codes are untouched. As in Jukebox, threshold = 1 pairs with that pseudo-count: a restarted
    code that then wins at least one sample per step stays alive.
    """
    n_codes, code_dim = codebook.embeddings.shape
    z = jax.lax.stop_gradient(z_e).reshape(-1, code_dim)
    n_rows = z.shape[0]
    rows = jax.random.choice(key, n_rows, shape=(n_codes,), replace=n_rows < n_codes)
    candidates = z[rows]
    dead = (codebook.cluster_size < threshold)[:, None]
    return Codebook(
        embeddings=jnp.where(dead, candidates, codebook.embeddings),
        cluster_size=jnp.where(dead[:, 0], 1.0, codebook.cluster_size),
        embed_sum=jnp.where(dead, candidates, codebook.embed_sum),
    )


def reconstruction_loss(decoded: jax.Array, global_state: jax.Array) -> jax.Array:
    """Eq. 11: mean squared error between the decoded and the true global state, over all elements."""
    return jnp.mean((decoded - global_state) ** 2)


def codebook_stats(indices: jax.Array, n_codes: int) -> dict[str, jax.Array]:
    """Code-usage diagnostics for eq. 8: perplexity = exp(entropy of usage), usage = share of codes used."""
    counts = jnp.sum(jax.nn.one_hot(indices.reshape(-1), n_codes), axis=0)
    probs = counts / jnp.maximum(jnp.sum(counts), 1.0)
    # 0 log 0 = 0: unused codes contribute nothing to the entropy.
    entropy = -jnp.sum(jnp.where(probs > 0, probs * jnp.log(jnp.where(probs > 0, probs, 1.0)), 0.0))
    return {"perplexity": jnp.exp(entropy), "usage": jnp.mean(counts > 0)}
