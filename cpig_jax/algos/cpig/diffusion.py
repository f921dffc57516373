"""Diffusion policy math for CPIG-DM and CPIG-DPM (paper Table II): DDPM and DPM-Solver on a VP schedule.

The noise schedule is Diffusion-QL's "vp" schedule, which is the N-step discretisation of the
variance-preserving SDE with a linear beta(t) = beta_min + t (beta_max - beta_min), t in [0, 1]:

    alpha_bar(t) = exp(-beta_min t - (beta_max - beta_min) t^2 / 2),
    x_t = sqrt(alpha_bar(t)) x_0 + sqrt(1 - alpha_bar(t)) z,

and DDPM step i in 1..N sits at t_i = i / N (Diffusion-QL's alphas_i = exp(-beta_min/N - (beta_max-beta_min)
(2i-1)/(2N^2)) multiply up to exactly alpha_bar(i/N)). So one noise predictor eps(x, t) with a continuous time
input serves both samplers: DDPM ancestral sampling on the grid (Ho et al. 2020; Diffusion-QL) and the
DPM-Solver ODE solver (Lu et al. 2022) on a few log-SNR-uniform steps.

Samplers take `eps_fn(x, t) -> predicted noise` so that they can be tested with the closed-form noise
predictor of Gaussian data. Everything is differentiable through the chain: eq. 6's policy gradient
backpropagates through every denoising step, as in Diffusion-QL.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cpig_jax.nets.mlp import MLP, mish, normalize_features

EpsFn = Callable[[jax.Array, jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class VPSchedule:
    """Variance-preserving schedule (Diffusion-QL "vp"; Song et al. 2021 VP-SDE) with N training steps."""

    n_steps: int = 10  # N: DDPM denoising steps; training times are the grid t_i = i / N
    beta_min: float = 0.1
    beta_max: float = 10.0

    def __post_init__(self) -> None:
        if not (isinstance(self.n_steps, int) and self.n_steps >= 1):
            raise ValueError(f"n_steps={self.n_steps!r}: must be an int >= 1")
        if not 0.0 < self.beta_min < self.beta_max:
            raise ValueError(
                f"beta_min={self.beta_min}, beta_max={self.beta_max}: need 0 < beta_min < beta_max"
            )

    def log_alpha_bar(self, t):
        """log alpha_bar(t) = -beta_min t - (beta_max - beta_min) t^2 / 2 (numpy or jax input)."""
        return -self.beta_min * t - 0.5 * (self.beta_max - self.beta_min) * t**2

    def marginal(self, t) -> tuple:
        """(alpha_t, sigma_t) of q(x_t | x_0) = N(alpha_t x_0, sigma_t^2 I); works on floats and arrays."""
        log_a = 0.5 * self.log_alpha_bar(t)
        exp = np.exp if isinstance(t, float | np.ndarray) else jnp.exp
        sqrt = np.sqrt if isinstance(t, float | np.ndarray) else jnp.sqrt
        return exp(log_a), sqrt(1.0 - exp(2.0 * log_a))

    def grid_alpha_bar(self) -> np.ndarray:
        """[N + 1] alpha_bar at t_i = i / N, i = 0..N (alpha_bar_0 = 1), float64 on the host."""
        t = np.arange(self.n_steps + 1, dtype=np.float64) / self.n_steps
        return np.exp(self.log_alpha_bar(t))


def predict_x0(x: jax.Array, eps: jax.Array, alpha: jax.Array, sigma: jax.Array) -> jax.Array:
    """x_0 estimate from x_t = alpha x_0 + sigma eps (Ho et al. eq. 15)."""
    return (x - sigma * eps) / alpha


def noise_prediction_loss(eps_fn: EpsFn, x0: jax.Array, key: jax.Array, schedule: VPSchedule) -> jax.Array:
    """Diffusion-QL's behaviour-cloning loss (Ho et al. 2020 eq. 14, L_simple), per sample: x0.shape[:-1].

    i ~ U{1..N}, z ~ N(0, I), x_i = sqrt(alpha_bar_i) x0 + sqrt(1 - alpha_bar_i) z;
    loss = mean over action dims of (eps(x_i, i / N) - z)^2. The mean (not sum) over action dims keeps the
    scale of the reference weight alpha independent of the action size, as for the consistency loss.
    """
    step_key, noise_key = jax.random.split(key)
    batch = x0.shape[:-1]
    i = jax.random.randint(step_key, batch, 1, schedule.n_steps + 1)
    t = i.astype(x0.dtype) / schedule.n_steps
    alpha, sigma = schedule.marginal(t)
    noise = jax.random.normal(noise_key, x0.shape, x0.dtype)
    x_t = alpha[..., None] * x0 + sigma[..., None] * noise
    return jnp.mean((eps_fn(x_t, t) - noise) ** 2, axis=-1)


def ddpm_sample(
    eps_fn: EpsFn, key: jax.Array, shape: tuple[int, ...], schedule: VPSchedule, clip_denoised: bool = True
) -> jax.Array:
    """DDPM ancestral sampling (Ho et al. 2020 Alg. 2, Diffusion-QL's p_sample_loop), N model calls.

    x_N ~ N(0, I); for i = N..1: x0_hat from eps(x_i, i/N) (clipped to [-1, 1] when `clip_denoised`, as
    Diffusion-QL does), x_{i-1} = posterior mean of q(x_{i-1} | x_i, x0_hat) + sqrt(posterior variance) z,
    with no noise at the last step. Returns x_0 clipped to [-1, 1]. A `lax.scan` over the steps (one
    compiled body whatever N); the gradient of the output flows through every step.
    """
    abar = schedule.grid_alpha_bar()
    n = schedule.n_steps
    i = np.arange(n, 0, -1)  # N..1
    beta = 1.0 - abar[i] / abar[i - 1]
    coefs = dict(
        t=i / n,
        sqrt_abar=np.sqrt(abar[i]),
        sqrt_one_minus=np.sqrt(1.0 - abar[i]),
        coef_x0=np.sqrt(abar[i - 1]) * beta / (1.0 - abar[i]),
        coef_xt=np.sqrt(1.0 - beta) * (1.0 - abar[i - 1]) / (1.0 - abar[i]),
        noise_std=np.sqrt(beta * (1.0 - abar[i - 1]) / (1.0 - abar[i])),  # 0 at i = 1 (abar_0 = 1)
    )
    coefs = {k: jnp.asarray(v, jnp.float32) for k, v in coefs.items()}
    noise = jax.random.normal(key, (n + 1,) + shape)  # one RNG call: x_N, then each step's noise

    def step(x, inputs):
        c, z = inputs
        x0 = predict_x0(x, eps_fn(x, jnp.full(shape[:-1], c["t"])), c["sqrt_abar"], c["sqrt_one_minus"])
        if clip_denoised:
            x0 = jnp.clip(x0, -1.0, 1.0)
        return c["coef_x0"] * x0 + c["coef_xt"] * x + c["noise_std"] * z, None

    x, _ = jax.lax.scan(step, noise[0], (coefs, noise[1:]))
    return jnp.clip(x, -1.0, 1.0)


def dpm_solver_times(schedule: VPSchedule, n_steps: int, t_end: float | None = None) -> np.ndarray:
    """[n_steps + 1] times from t = 1 down to t_end (default 1/N, the last DDPM grid point), uniform in
    log-SNR lambda = log(alpha / sigma) (DPM-Solver's "logSNR" spacing, Lu et al. 2022 §3.4)."""
    t_end = 1.0 / schedule.n_steps if t_end is None else t_end
    lam = lambda t: _half_log_snr(schedule, t)
    lambdas = np.linspace(lam(1.0), lam(t_end), n_steps + 1)
    return np.array([_time_of_lambda(schedule, float(x)) for x in lambdas])


def _half_log_snr(schedule: VPSchedule, t: float) -> float:
    alpha, sigma = schedule.marginal(float(t))
    return float(np.log(alpha) - np.log(sigma))


def _time_of_lambda(schedule: VPSchedule, lam: float) -> float:
    """Inverse of lambda(t) for the linear VP schedule (Lu et al. 2022, App. D): solve the quadratic in t."""
    # log alpha_bar(t) = -log(1 + e^{-2 lambda}); alpha_bar(t) = exp(-b0 t - (b1 - b0) t^2 / 2).
    log_abar = -np.logaddexp(0.0, -2.0 * lam)
    b0, db = schedule.beta_min, schedule.beta_max - schedule.beta_min
    return float(2.0 * (-log_abar) / (b0 + np.sqrt(b0**2 + 2.0 * db * (-log_abar))))


def dpm_solver_sample(
    eps_fn: EpsFn,
    key: jax.Array,
    shape: tuple[int, ...],
    schedule: VPSchedule,
    n_steps: int,
    order: int = 2,
    t_end: float | None = None,
    data_prediction: bool = True,
    clip_denoised: bool = True,
) -> jax.Array:
    """DPM-Solver for the probability-flow ODE from x_1 ~ N(0, I) to t_end, then one denoising call.

    h = lambda_t - lambda_s per step (log-SNR uniform times, `dpm_solver_times`).
    - `data_prediction=False`: DPM-Solver (Lu et al. 2022) in the noise-prediction form; order 1 (= DDIM,
      eq. 3.7) x_t = (alpha_t / alpha_s) x_s - sigma_t (e^h - 1) eps(x_s, s); order 2 (DPM-Solver-2, r1 = 1/2)
      evaluates eps at u, the order-1 step to the log-SNR midpoint s1, instead.
    - `data_prediction=True` (default): DPM-Solver++ (Lu et al. 2022b, its data-prediction form, 2S with
      r = 1/2): x_t = (sigma_t / sigma_s) x_s - alpha_t (e^-h - 1) x0(., .) with x0 = (x - sigma eps) / alpha,
      clipped to [-1, 1] when `clip_denoised`. Both solve the same ODE; the data form lets x0 be clipped at
      every step (as Diffusion-QL clips DDPM's x0), which keeps an untrained model's samples in the action box
      instead of saturating the final clip (where eq. 6's gradient would vanish).
    The last call maps x_{t_end} to its x0 estimate (the DDPM sampler's last step does the same).
    Model calls: order * n_steps + 1. Output clipped to [-1, 1].
    """
    if order not in (1, 2):
        raise ValueError(f"order={order}: DPM-Solver order must be 1 or 2")
    if not (isinstance(n_steps, int) and n_steps >= 1):
        raise ValueError(f"n_steps={n_steps!r}: must be an int >= 1")
    times = dpm_solver_times(schedule, n_steps, t_end)
    lam = np.array([_half_log_snr(schedule, t) for t in times])
    h = np.diff(lam)
    alpha, sigma = schedule.marginal(times)
    mid = np.array([_time_of_lambda(schedule, x) for x in lam[:-1] + 0.5 * h])  # log-SNR midpoints s1
    alpha_mid, sigma_mid = schedule.marginal(mid)
    if data_prediction:  # linear coefficients of x_s and of the x0 prediction
        coefs = dict(ratio=sigma[1:] / sigma[:-1], scale=-alpha[1:] * np.expm1(-h),
                     ratio_mid=sigma_mid / sigma[:-1], scale_mid=-alpha_mid * np.expm1(-0.5 * h))  # fmt: skip
    else:  # ... of x_s and of the noise prediction (entering with a minus sign)
        coefs = dict(ratio=alpha[1:] / alpha[:-1], scale=-sigma[1:] * np.expm1(h),
                     ratio_mid=alpha_mid / alpha[:-1], scale_mid=-sigma_mid * np.expm1(0.5 * h))  # fmt: skip
    coefs.update(
        s=times[:-1], s1=mid, alpha_s=alpha[:-1], sigma_s=sigma[:-1], alpha_s1=alpha_mid, sigma_s1=sigma_mid
    )
    coefs = {k: jnp.asarray(v, jnp.float32) for k, v in coefs.items()}
    full = lambda t: jnp.full(shape[:-1], t)

    def x0_of(x, t, a, sig):
        x0 = predict_x0(x, eps_fn(x, full(t)), a, sig)
        return jnp.clip(x0, -1.0, 1.0) if clip_denoised else x0

    def model(x, t, a, sig):
        return x0_of(x, t, a, sig) if data_prediction else eps_fn(x, full(t))

    def step(x, c):
        out = model(x, c["s"], c["alpha_s"], c["sigma_s"])
        if order == 2:
            u = c["ratio_mid"] * x + c["scale_mid"] * out
            out = model(u, c["s1"], c["alpha_s1"], c["sigma_s1"])
        return c["ratio"] * x + c["scale"] * out, None

    x, _ = jax.lax.scan(step, jax.random.normal(key, shape), coefs)
    x0 = predict_x0(x, eps_fn(x, full(float(times[-1]))), float(alpha[-1]), float(sigma[-1]))
    return jnp.clip(x0, -1.0, 1.0)


class DiffusionTimeEmbedding(nn.Module):
    """Sinusoidal features of 1000 t, then an MLP 16 -> 32 -> 16 with Mish (Diffusion-QL's time embedding,
    with the continuous t in place of the integer step so DPM-Solver can query between grid points)."""

    dim: int = 16

    @nn.compact
    def __call__(self, t: jax.Array) -> jax.Array:
        half = self.dim // 2
        freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half) / max(half - 1, 1))
        angles = 1000.0 * jnp.asarray(t, jnp.float32)[..., None] * freqs
        features = jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)
        return nn.Dense(self.dim)(mish(nn.Dense(2 * self.dim)(features)))


class NoiseNet(nn.Module):
    """eps_theta(o, x_t, psi, t): an MLP (n_layers x hidden, Mish) on [obs, x_t, psi * mask, mask, emb(t)]
    (Diffusion-QL's noise-prediction MLP, with CPIG's intention input and mask as in ConsistencyNet);
    `obs_norm`: a LayerNorm over the observation part only (`Config.feature_norm`)."""

    act_dim: int
    hidden: int = 256
    n_layers: int = 3
    time_dim: int = 16
    obs_norm: bool = False

    @nn.compact
    def __call__(self, obs, x, psi, guide_mask, t):
        batch = obs.shape[:-1]
        obs = normalize_features(obs, self.obs_norm)
        mask = jnp.broadcast_to(jnp.asarray(guide_mask, obs.dtype), batch)
        psi = jnp.broadcast_to(psi, batch + psi.shape[-1:]).astype(obs.dtype)
        t = jnp.broadcast_to(jnp.asarray(t, obs.dtype), batch)
        inputs = jnp.concatenate(
            [obs, jnp.broadcast_to(x, batch + x.shape[-1:]), psi * mask[..., None], mask[..., None],
             DiffusionTimeEmbedding(self.time_dim)(t)],
            axis=-1,
        )  # fmt: skip
        return MLP(hidden=(self.hidden,) * self.n_layers, out_dim=self.act_dim, activation="mish")(inputs)
