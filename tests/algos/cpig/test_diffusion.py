"""DDPM / DPM-Solver math (cpig_jax/algos/cpig/diffusion.py) against closed forms for Gaussian data.

For data x_0 ~ N(mu, s^2) the exact noise predictor is E[z | x_t] = sigma (x_t - alpha mu) / (alpha^2 s^2 +
sigma^2). With it, every sampler step is affine in x, so the samplers' output distributions (DDPM) or
per-sample maps (DPM-Solver's ODE) can be worked out by hand and compared with the implementation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpig_jax.algos.cpig import diffusion
from cpig_jax.algos.cpig.diffusion import VPSchedule
from cpig_jax.algos.cpig.policies import make_policy
from cpig_jax.core.config import Config

MU, STD = 0.3, 0.2


def gaussian_eps_fn(mu, std, schedule):
    def eps_fn(x, t):
        alpha, sigma = schedule.marginal(t)
        alpha, sigma = alpha[..., None], sigma[..., None]
        return sigma * (x - alpha * mu) / (alpha**2 * std**2 + sigma**2)

    return eps_fn


def test_vp_schedule_is_diffusion_ql_discrete_schedule():
    # Diffusion-QL's vp_beta_schedule: alpha_i = exp(-b_min / N - (b_max - b_min) (2i - 1) / (2 N^2)).
    n, b_min, b_max = 5, 0.1, 10.0
    i = np.arange(1, n + 1)
    alphas = np.exp(-b_min / n - 0.5 * (b_max - b_min) * (2 * i - 1) / n**2)
    np.testing.assert_allclose(VPSchedule(n).grid_alpha_bar()[1:], np.cumprod(alphas), rtol=1e-12)
    # By hand: alpha_bar(1) = exp(-0.1 - 9.9 / 2) = exp(-5.05).
    np.testing.assert_allclose(VPSchedule(n).grid_alpha_bar()[-1], np.exp(-5.05), rtol=1e-12)


def ddpm_exact_moments(mu, std, schedule):
    """Mean and std of the DDPM sampler's output with the exact predictor (no clipping): each step is
    x_{i-1} = A_i x_i + b_i + sqrt(var_i) z, so m <- A m + b, v <- A^2 v + var, from m = 0, v = 1."""
    abar = schedule.grid_alpha_bar()
    m, v = 0.0, 1.0
    for i in range(schedule.n_steps, 0, -1):
        a, sig = np.sqrt(abar[i]), np.sqrt(1.0 - abar[i])
        marg_var = a**2 * std**2 + sig**2
        beta = 1.0 - abar[i] / abar[i - 1]
        c0 = np.sqrt(abar[i - 1]) * beta / (1.0 - abar[i])
        ct = np.sqrt(1.0 - beta) * (1.0 - abar[i - 1]) / (1.0 - abar[i])
        # x0_hat = (x - sig eps) / a = x (1 - sig^2 / V) / a + sig^2 mu / V
        big_a = c0 * (1.0 - sig**2 / marg_var) / a + ct
        b = c0 * sig**2 * mu / marg_var
        var = beta * (1.0 - abar[i - 1]) / (1.0 - abar[i])
        m, v = big_a * m + b, big_a**2 * v + var
    return m, np.sqrt(v)


@pytest.mark.parametrize("n_steps", [10, 400])
def test_ddpm_sampling_matches_closed_form_moments(n_steps):
    schedule = VPSchedule(n_steps)
    samples = diffusion.ddpm_sample(
        gaussian_eps_fn(MU, STD, schedule), jax.random.key(0), (40_000, 1), schedule, clip_denoised=False
    )
    mean, std = ddpm_exact_moments(MU, STD, schedule)
    # Monte-Carlo error of the mean: std / sqrt(40000) = 0.001 at most.
    np.testing.assert_allclose(float(jnp.mean(samples)), mean, atol=4e-3)
    np.testing.assert_allclose(float(jnp.std(samples)), std, rtol=2e-2)
    # DDPM's fixed posterior variance makes few-step sampling under-dispersed (std 0.112 at N = 10); it
    # tends to the data distribution N(0.3, 0.2^2) as N grows.
    assert abs(mean - MU) < 1e-3
    if n_steps == 10:
        np.testing.assert_allclose(std, 0.1117, atol=1e-3)
    else:
        assert abs(std - STD) < 0.01 and abs(float(jnp.std(samples)) - STD) < 0.012


def probability_flow_map(x1, mu, std, schedule, t_end):
    """Exact ODE solution for Gaussian data: x_t = alpha_t mu + sqrt(V_t) (x_1 - alpha_1 mu) / sqrt(V_1),
    V_t = alpha_t^2 std^2 + sigma_t^2; then the denoising step
    E[x_0 | x_t] = mu + alpha_t std^2 (x_t - alpha_t mu) / V_t."""
    (a1, s1), (at, st) = schedule.marginal(1.0), schedule.marginal(t_end)
    v1, vt = a1**2 * std**2 + s1**2, at**2 * std**2 + st**2
    xt = at * mu + np.sqrt(vt / v1) * (x1 - a1 * mu)
    return mu + at * std**2 * (xt - at * mu) / vt


def dpm_max_error(order, n_steps, data_prediction, n=2_000):
    schedule = VPSchedule(10)
    key = jax.random.key(1)
    out = diffusion.dpm_solver_sample(
        gaussian_eps_fn(MU, STD, schedule), key, (n, 1), schedule, n_steps, order=order,
        data_prediction=data_prediction, clip_denoised=False,
    )  # fmt: skip
    x1 = np.asarray(jax.random.normal(key, (n, 1)))  # the sampler's own starting noise
    expected = probability_flow_map(x1, MU, STD, schedule, 1.0 / schedule.n_steps)
    return float(np.max(np.abs(np.asarray(out) - expected)))


@pytest.mark.parametrize("data_prediction", [False, True])
@pytest.mark.parametrize("order,n_steps,tol", [(1, 64, 4e-3), (2, 16, 1e-3), (2, 2, 0.05)])
def test_dpm_solver_follows_the_exact_probability_flow(order, n_steps, tol, data_prediction):
    # Max error over 2000 samples (the tails |x_1| ~ 3.8 dominate); measured 2.9e-3, 7e-4, 0.045 / 0.031.
    assert dpm_max_error(order, n_steps, data_prediction) < tol


@pytest.mark.parametrize("data_prediction", [False, True])
def test_dpm_solver_convergence_order(data_prediction):
    # Doubling the steps halves the error of the first-order solver and quarters that of the second-order one.
    ratio = lambda order: dpm_max_error(order, 8, data_prediction) / dpm_max_error(order, 16, data_prediction)
    assert 1.8 < ratio(1) < 2.2
    assert 3.5 < ratio(2) < 4.5


def test_dpm_solver_matches_gaussian_data_distribution_with_small_t_end():
    # Down to t_end = 1e-3 the ODE carries N(0, 1) almost onto N(mu, std^2): the only mismatch is the prior,
    # x_1 ~ N(0, 1) instead of N(alpha_1 mu, V_1), which shifts the mean by -std alpha_1 mu / sqrt(V_1).
    schedule = VPSchedule(10)
    samples = diffusion.dpm_solver_sample(
        gaussian_eps_fn(MU, STD, schedule),
        jax.random.key(3),
        (40_000, 1),
        schedule,
        20,
        t_end=1e-3,
        clip_denoised=False,
    )
    a1, s1 = schedule.marginal(1.0)
    v1 = a1**2 * STD**2 + s1**2
    np.testing.assert_allclose(float(jnp.mean(samples)), MU - STD * a1 * MU / np.sqrt(v1), atol=3e-3)
    np.testing.assert_allclose(float(jnp.std(samples)), STD / np.sqrt(v1), rtol=2e-2)


def test_time_of_lambda_inverts_log_snr_and_times_are_log_snr_uniform():
    schedule = VPSchedule(10)
    for t in (0.05, 0.3, 0.9):
        lam = diffusion._half_log_snr(schedule, t)
        np.testing.assert_allclose(diffusion._time_of_lambda(schedule, lam), t, rtol=1e-9)
    times = diffusion.dpm_solver_times(schedule, 4)
    np.testing.assert_allclose([times[0], times[-1]], [1.0, 0.1], rtol=1e-9)
    lams = [diffusion._half_log_snr(schedule, t) for t in times]
    np.testing.assert_allclose(np.diff(lams), np.full(4, np.diff(lams)[0]), rtol=1e-9)


def test_noise_prediction_loss_of_exact_predictor_is_posterior_variance():
    # E[(E[z | x_t] - z)^2] = Var(z | x_t) = 1 - sigma^2 / (alpha^2 s^2 + sigma^2), averaged over i = 1..N.
    schedule = VPSchedule(5)
    x0 = MU + STD * jax.random.normal(jax.random.key(4), (200_000, 1))
    loss = diffusion.noise_prediction_loss(
        gaussian_eps_fn(MU, STD, schedule), x0, jax.random.key(5), schedule
    )
    t = np.arange(1, 6) / 5
    alpha, sigma = schedule.marginal(t)
    expected = np.mean(1.0 - sigma**2 / (alpha**2 * STD**2 + sigma**2))
    np.testing.assert_allclose(float(jnp.mean(loss)), expected, rtol=2e-2)


@pytest.mark.parametrize("sampler", ["ddpm", "dpm"])
def test_gradient_flows_through_the_whole_chain(sampler):
    # eps = w * exact predictor: d sample / d w sums contributions from every step; finite differences agree.
    schedule = VPSchedule(5)
    key = jax.random.key(6)

    exact = gaussian_eps_fn(MU, STD, schedule)

    def mean_action(w):
        eps_fn = lambda x, t: w * exact(x, t)
        if sampler == "ddpm":
            out = diffusion.ddpm_sample(eps_fn, key, (64, 2), schedule, clip_denoised=False)
        else:
            out = diffusion.dpm_solver_sample(eps_fn, key, (64, 2), schedule, 2, clip_denoised=False)
        return jnp.mean(jnp.tanh(out))

    grad = jax.jit(jax.grad(mean_action))(0.9)
    mean_action = jax.jit(mean_action)
    fd = (mean_action(0.9 + 1e-3) - mean_action(0.9 - 1e-3)) / 2e-3
    assert abs(float(grad)) > 1e-4
    np.testing.assert_allclose(float(grad), float(fd), rtol=2e-2)


@pytest.mark.parametrize("kind", ["ddpm", "dpm", "deterministic"])
def test_policy_variants_sample_in_box_with_parameter_gradients(kind):
    config = Config(actor_hidden=16, actor_layers=2, diffusion_steps=4, dpm_steps=2)
    policy = make_policy(config, act_dim=3, kind=kind)
    obs, psi, mask = jnp.ones((8, 5)), jnp.ones((8, 2)), jnp.ones((8,))
    params = jax.jit(policy.init)(jax.random.key(0), obs, psi, mask)

    def total_action(p):
        actions = policy.sample(p, obs, psi, mask, jax.random.key(1))
        return jnp.sum(actions), actions

    (_, actions), grads = jax.jit(jax.value_and_grad(total_action, has_aux=True))(params)
    assert actions.shape == (8, 3) and float(jnp.max(jnp.abs(actions))) <= 1.0
    assert all(np.isfinite(g).all() for g in jax.tree.leaves(grads))
    assert sum(float(jnp.sum(jnp.abs(g))) for g in jax.tree.leaves(grads)) > 0
    ref = jax.jit(policy.reference_loss)(params, params, obs, jnp.zeros((8, 3)), psi, mask, jax.random.key(2))
    assert ref.shape == (8,) and bool(jnp.all(ref >= 0))


def test_deterministic_policy_reference_loss_is_mse_to_reference_action():
    config = Config(algo="cpig_wo_cp", actor_hidden=8, actor_layers=1)
    policy = make_policy(config, act_dim=2, kind="deterministic")
    obs, psi, mask = jnp.ones((3, 4)), jnp.zeros((3, 0)), jnp.ones((3,))
    params = policy.init(jax.random.key(0), obs, psi, mask)
    a = policy.sample(params, obs, psi, mask, None)
    ref = jnp.array([[0.5, -0.5], [0.0, 0.0], [1.0, 1.0]])
    loss = policy.reference_loss(params, None, obs, ref, psi, mask, None)
    np.testing.assert_allclose(loss, jnp.mean((a - ref) ** 2, axis=-1), rtol=1e-6)
