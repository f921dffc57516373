"""Consistency policy of CPIG (paper eq. 4) and its self-reference loss (paper eq. 12).

Conventions follow CPQL's `karras_diffusion.py` (itself from OpenAI's consistency models): Karras
noise boundaries, boundary-condition scalings, one-step sampling from u^T ~ N(0, T^2 I), optional
multi-step sampling, and the consistency-training loss against an EMA copy of the network.

Everything here concerns ONE agent; leading batch dims are free. The trainer vmaps over agents.
`params` arguments are the network's "params" collection (what `net.init(...)["params"]` returns).
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cpig_jax.nets.mlp import MLP, mish, normalize_features

WEIGHTINGS = ("uniform", "karras")


@dataclasses.dataclass(frozen=True)
class ConsistencySchedule:
    """Noise schedule of the consistency policy (paper §Training Details; CPQL defaults)."""

    sigma_data: float = 0.5  # std of the (action) data the scalings assume
    eps: float = 0.002  # smallest noise level; f(u, eps) = u (boundary condition)
    T: float = 80.0  # largest noise level; acting starts from u ~ N(0, T^2 I)
    rho: float = 7.0  # Karras spacing exponent of the boundaries
    n_boundaries: int = 40  # M, number of discretisation boundaries k_1 = eps .. k_M = T

    def __post_init__(self) -> None:
        if not self.sigma_data > 0:
            raise ValueError(f"sigma_data={self.sigma_data} must be > 0")
        if not 0 < self.eps < self.T:
            raise ValueError(f"eps={self.eps} must satisfy 0 < eps < T={self.T}")
        if not self.rho > 0:
            raise ValueError(f"rho={self.rho} must be > 0")
        if not (isinstance(self.n_boundaries, int) and self.n_boundaries >= 2):
            raise ValueError(f"n_boundaries={self.n_boundaries} must be an int >= 2")


def _boundaries_np(schedule: ConsistencySchedule) -> np.ndarray:
    # float64 on the host: the boundaries are static, and sampling picks Python floats from them.
    inv_rho = 1.0 / schedule.rho
    frac = np.arange(schedule.n_boundaries, dtype=np.float64) / (schedule.n_boundaries - 1)
    lo, hi = schedule.eps**inv_rho, schedule.T**inv_rho
    return (lo + frac * (hi - lo)) ** schedule.rho


def karras_boundaries(schedule: ConsistencySchedule) -> jax.Array:
    """Karras boundaries k_1 = eps < ... < k_M = T of the paper (§Consistency policy, used in eq. 12).

    k_i = (eps^(1/rho) + (i-1)/(M-1) * (T^(1/rho) - eps^(1/rho)))^rho, i = 1..M; returned as [M] float32.
    """
    return jnp.asarray(_boundaries_np(schedule), dtype=jnp.float32)


def scalings(tau: jax.Array, sigma_data: float, eps: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Boundary-condition scalings (c_skip, c_out, c_in) of eq. 4 (CPQL / consistency models).

    c_skip = sd^2 / ((tau - eps)^2 + sd^2), c_out = (tau - eps) sd / sqrt(tau^2 + sd^2),
    c_in = 1 / sqrt(tau^2 + sd^2); c_skip(eps) = 1 and c_out(eps) = 0, so f(u, eps) = u.
    """
    tau = jnp.asarray(tau)
    sd2 = sigma_data**2
    c_skip = sd2 / ((tau - eps) ** 2 + sd2)
    c_out = (tau - eps) * sigma_data / jnp.sqrt(tau**2 + sd2)
    c_in = 1.0 / jnp.sqrt(tau**2 + sd2)
    return c_skip, c_out, c_in


class TimeEmbedding(nn.Module):
    """emb(tau) of eq. 4: sinusoidal features of 250 ln(tau), then an MLP 16 -> 32 -> 16 with Mish (CPQL)."""

    dim: int = 16

    @nn.compact
    def __call__(self, tau: jax.Array) -> jax.Array:
        # CPQL feeds 1000 * 0.25 * ln(sigma) to its sinusoidal embedding (EDM's c_noise); the tiny offset
        # keeps ln finite if a caller ever passes tau = 0.
        t = 250.0 * jnp.log(jnp.asarray(tau, jnp.float32) + 1e-44)
        half = self.dim // 2
        freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half) / max(half - 1, 1))
        angles = t[..., None] * freqs
        features = jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)
        h = mish(nn.Dense(2 * self.dim)(features))
        return nn.Dense(self.dim)(h)


class ConsistencyNet(nn.Module):
    """F_theta of eq. 4: an MLP (n_layers x hidden, Mish) on [obs, c_in u, psi * mask, mask, emb(tau)].

    `__call__(obs [..., obs_dim], u_in [..., act_dim], psi [..., m], guide_mask [...], tau [...])`
    returns [..., act_dim]. `u_in` is already scaled by c_in. guide_mask = 0 replaces psi by the null
    input (zeros) and the mask flag tells the network which case it is in (reference §1.4). psi may have
    m = 0 (ablation without intentions). guide_mask and tau broadcast against obs.shape[:-1].
    `obs_norm`: a LayerNorm over the observation part only (`Config.feature_norm`).
    """

    act_dim: int
    hidden: int = 256
    n_layers: int = 3
    time_dim: int = 16
    obs_norm: bool = False

    @nn.compact
    def __call__(
        self,
        obs: jax.Array,
        u_in: jax.Array,
        psi: jax.Array,
        guide_mask: jax.Array,
        tau: jax.Array,
    ) -> jax.Array:
        batch = obs.shape[:-1]
        obs = normalize_features(obs, self.obs_norm)
        mask = jnp.broadcast_to(jnp.asarray(guide_mask, obs.dtype), batch)
        tau = jnp.broadcast_to(jnp.asarray(tau, obs.dtype), batch)
        psi = jnp.broadcast_to(psi, batch + psi.shape[-1:]).astype(obs.dtype)
        u_in = jnp.broadcast_to(u_in, batch + u_in.shape[-1:])
        inputs = jnp.concatenate(
            [obs, u_in, psi * mask[..., None], mask[..., None], TimeEmbedding(self.time_dim)(tau)], axis=-1
        )
        return MLP(hidden=(self.hidden,) * self.n_layers, out_dim=self.act_dim, activation="mish")(inputs)


def init_consistency_params(net: ConsistencyNet, key: jax.Array, obs_dim: int, code_dim: int) -> dict:
    """Initial "params" collection of F_theta (eq. 4) for one agent, from dummy inputs of the given sizes."""
    obs = jnp.zeros((1, obs_dim), jnp.float32)
    u_in = jnp.zeros((1, net.act_dim), jnp.float32)
    psi = jnp.zeros((1, code_dim), jnp.float32)
    return net.init(key, obs, u_in, psi, jnp.ones((1,)), jnp.ones((1,)))["params"]


def consistency_fn(
    net: ConsistencyNet,
    params: dict,
    obs: jax.Array,
    u: jax.Array,
    psi: jax.Array,
    guide_mask: jax.Array,
    tau: jax.Array,
    schedule: ConsistencySchedule,
    clip: bool = True,
) -> jax.Array:
    """Consistency function f_theta(o, u^tau, psi, tau) of eq. 4, clipped to the action box [-1, 1].

    f = clip(c_skip(tau) u + c_out(tau) F_theta(o, c_in(tau) u, psi, mask, tau), -1, 1). tau may be a
    scalar or have the batch shape obs.shape[:-1]. At tau = eps, f(u) = clip(u) whatever the params.
    `clip=False` returns the value before the clip: the reference losses regress that one, because the
    clip has zero gradient outside the box, so an output the Q term pushed past +-1 could never be pulled
    back toward a reference action inside it.
    """
    tau = jnp.broadcast_to(jnp.asarray(tau, u.dtype), obs.shape[:-1])
    c_skip, c_out, c_in = scalings(tau, schedule.sigma_data, schedule.eps)
    net_out = net.apply({"params": params}, obs, c_in[..., None] * u, psi, guide_mask, tau)
    out = c_skip[..., None] * u + c_out[..., None] * net_out
    return jnp.clip(out, -1.0, 1.0) if clip else out


def sampling_taus(schedule: ConsistencySchedule, n_steps: int) -> tuple[float, ...]:
    """Noise levels of (multi-step) consistency sampling (CPQL / consistency models, Alg. 1 of Song et al.).

    n_steps boundaries, evenly spaced in boundary index, descending from T and excluding eps (at eps the
    consistency function is the identity, so a step there would do nothing).
    """
    if not (isinstance(n_steps, int) and 1 <= n_steps <= schedule.n_boundaries - 1):
        raise ValueError(
            f"n_steps={n_steps} must be an int in [1, n_boundaries - 1={schedule.n_boundaries - 1}]"
        )
    boundaries = _boundaries_np(schedule)
    last = schedule.n_boundaries - 1
    indices = [last - (i * last) // n_steps for i in range(n_steps)]
    return tuple(float(boundaries[i]) for i in indices)


def sample_actions(
    net: ConsistencyNet,
    params: dict,
    obs: jax.Array,
    psi: jax.Array,
    guide_mask: jax.Array,
    key: jax.Array,
    schedule: ConsistencySchedule,
    n_steps: int = 1,
) -> jax.Array:
    """Act with the consistency policy (eq. 4): a = f(o, u^T, psi, T), u^T ~ N(0, T^2 I).

    n_steps > 1 (a static int): after each step re-noise x = a + sqrt(tau_next^2 - eps^2) z and apply f at
    tau_next, tau from `sampling_taus` (CPQL's multi-step sampler). Returns [*obs.shape[:-1], act_dim].
    """
    taus = sampling_taus(schedule, n_steps)
    shape = obs.shape[:-1] + (net.act_dim,)
    u, keys = initial_noise(key, shape, obs.dtype, taus[0], n_steps)
    action = consistency_fn(net, params, obs, u, psi, guide_mask, taus[0], schedule)
    for tau_next, noise_key in zip(taus[1:], keys[1:], strict=True):
        noise_scale = math.sqrt(tau_next**2 - schedule.eps**2)
        u = action + noise_scale * jax.random.normal(noise_key, shape, obs.dtype)
        action = consistency_fn(net, params, obs, u, psi, guide_mask, tau_next, schedule)
    return action


def initial_noise(key: jax.Array, shape, dtype, tau: float, n_steps: int) -> tuple[jax.Array, jax.Array]:
    """u^T = tau z of the sampler's first step, and the `n_steps` keys it splits `key` into (the first drew
    z; the others re-noise the later steps)."""
    keys = jax.random.split(key, n_steps)
    return tau * jax.random.normal(keys[0], shape, dtype), keys


def reference_weighting(tau: jax.Array, weighting: str, sigma_data: float) -> jax.Array:
    """lambda(tau) of eq. 12: "uniform" -> 1; "karras" -> 1/tau^2 + 1/sigma_data^2 (CPQL's names)."""
    if weighting == "uniform":
        return jnp.ones_like(tau)
    if weighting == "karras":
        return tau**-2 + 1.0 / sigma_data**2
    raise ValueError(f"weighting={weighting!r} is not supported; allowed: {WEIGHTINGS}")


def reference_loss(
    net: ConsistencyNet,
    params: dict,
    ema_params: dict,
    obs: jax.Array,
    actions: jax.Array,
    psi: jax.Array,
    guide_mask: jax.Array,
    key: jax.Array,
    schedule: ConsistencySchedule,
    weighting: str = "uniform",
) -> jax.Array:
    """Per-sample self-reference loss of eq. 12 in its consistency-training form, shape obs.shape[:-1].

    n ~ U{1..M-1} and z ~ N(0, I) per sample; online = f_params(o, u + k_{n+1} z, k_{n+1}),
    target = stop_gradient(f_ema(o, u + k_n z, k_n)); loss = lambda(k_n) * mean over action dims of
    (online - target)^2. The MEAN over action dims (CPQL's mean_flat) keeps the scale of alpha independent
    of the action size; the paper's ||.||^2 is act_dim times larger. The online output is taken before the
    action clip (see `consistency_fn`). The trainer applies the reference mask (B+ membership) and averages
    over samples.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting={weighting!r} is not supported; allowed: {WEIGHTINGS}")
    batch = obs.shape[:-1]
    index_key, noise_key = jax.random.split(key)
    boundaries = karras_boundaries(schedule)
    # 0-based n - 1 in [0, M-2]: k_n = boundaries[n - 1] (target), k_{n+1} = boundaries[n] (online).
    lower = jax.random.randint(index_key, batch, 0, schedule.n_boundaries - 1)
    tau_target, tau_online = boundaries[lower], boundaries[lower + 1]
    noise = jax.random.normal(noise_key, actions.shape, actions.dtype)
    online = consistency_fn(
        net,
        params,
        obs,
        actions + tau_online[..., None] * noise,
        psi,
        guide_mask,
        tau_online,
        schedule,
        clip=False,
    )
    target = consistency_fn(
        net, ema_params, obs, actions + tau_target[..., None] * noise, psi, guide_mask, tau_target, schedule
    )
    target = jax.lax.stop_gradient(target)
    sq_err = jnp.mean((online - target) ** 2, axis=-1)
    return reference_weighting(tau_target, weighting, schedule.sigma_data) * sq_err


def reconstruction_reference_loss(
    net: ConsistencyNet,
    params: dict,
    obs: jax.Array,
    actions: jax.Array,
    psi: jax.Array,
    guide_mask: jax.Array,
    key: jax.Array,
    schedule: ConsistencySchedule,
    weighting: str = "uniform",
) -> jax.Array:
    """Per-sample self-reference loss of eq. 12 in its reconstruction form (CPQL's online `recon_loss`).

    n ~ U{2..M} and z ~ N(0, I) per sample; loss = lambda(k_n) * mean over action dims of
    (f_params(o, u + k_n z, k_n) - u)^2, u the reference action. Unlike the consistency form, every
    level k_2..k_M = T is pulled onto the reference action directly, so the one-step action f(o, u^T, T)
    that the agents execute moves toward it (tests/algos/cpig/test_consistency.py measures both forms). k_1 =
    eps is left out: there f is the identity and the loss is 0 whatever the params. Same mean over action
    dims, same lambda and the same unclipped online output as `reference_loss`; the trainer applies the B+
    mask."""
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting={weighting!r} is not supported; allowed: {WEIGHTINGS}")
    noisy, tau = reconstruction_inputs(actions, key, schedule)
    denoised = consistency_fn(net, params, obs, noisy, psi, guide_mask, tau, schedule, clip=False)
    return reconstruction_error(denoised, actions, tau, weighting, schedule)


def reconstruction_inputs(
    actions: jax.Array, key: jax.Array, schedule: ConsistencySchedule
) -> tuple[jax.Array, jax.Array]:
    """(u + k_n z, k_n) of the reconstruction form, n ~ U{2..M} and z ~ N(0, I) per sample."""
    index_key, noise_key = jax.random.split(key)
    boundaries = karras_boundaries(schedule)
    tau = boundaries[jax.random.randint(index_key, actions.shape[:-1], 1, schedule.n_boundaries)]
    noise = jax.random.normal(noise_key, actions.shape, actions.dtype)
    return actions + tau[..., None] * noise, tau


def reconstruction_error(denoised, actions, tau, weighting: str, schedule: ConsistencySchedule) -> jax.Array:
    """lambda(k_n) * mean over action dims of (denoised - u)^2: the reconstruction form's per-sample loss."""
    sq_err = jnp.mean((denoised - actions) ** 2, axis=-1)
    return reference_weighting(tau, weighting, schedule.sigma_data) * sq_err


def sample_and_reconstruction_loss(
    net: ConsistencyNet,
    params: dict,
    obs: jax.Array,
    actions: jax.Array,
    psi: jax.Array,
    guide_mask: jax.Array,
    sample_key: jax.Array,
    ref_key: jax.Array,
    schedule: ConsistencySchedule,
    weighting: str = "uniform",
) -> tuple[jax.Array, jax.Array]:
    """`sample_actions(..., sample_key)` (one step) and `reconstruction_reference_loss(..., ref_key)` on the
    same observations, with the same random draws, through ONE call of F_theta on the two batches stacked:
    the same numbers per sample, but each layer's weight gradient comes from one matmul over both batches
    instead of two matmuls and their sum (the actor update's largest elementwise kernels on the GPU)."""
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting={weighting!r} is not supported; allowed: {WEIGHTINGS}")
    (tau_t,) = sampling_taus(schedule, 1)
    u_t, _ = initial_noise(sample_key, obs.shape[:-1] + (net.act_dim,), obs.dtype, tau_t, 1)
    noisy, tau = reconstruction_inputs(actions, ref_key, schedule)
    batch = obs.shape[:-1]
    twice = lambda x: jnp.concatenate([x, x])  # the two batches stacked on the first batch axis
    out = consistency_fn(
        net,
        params,
        twice(obs),
        jnp.concatenate([u_t, noisy]),
        twice(jnp.broadcast_to(psi, batch + psi.shape[-1:])),
        twice(jnp.broadcast_to(jnp.asarray(guide_mask, obs.dtype), batch)),
        jnp.concatenate([jnp.full(batch, tau_t, obs.dtype), tau.astype(obs.dtype)]),
        schedule,
        clip=False,
    )
    action, denoised = jnp.clip(out[: batch[0]], -1.0, 1.0), out[batch[0] :]
    return action, reconstruction_error(denoised, actions, tau, weighting, schedule)
