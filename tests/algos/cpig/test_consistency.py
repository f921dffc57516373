"""Hand-worked checks of the consistency policy (paper eq. 4) and the self-reference loss (eq. 12)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpig_jax.algos.cpig.consistency import (
    ConsistencyNet,
    ConsistencySchedule,
    consistency_fn,
    init_consistency_params,
    karras_boundaries,
    reconstruction_reference_loss,
    reference_loss,
    sample_actions,
    sample_and_reconstruction_loss,
    sampling_taus,
    scalings,
)
from cpig_jax.nets.mlp import MLP, mish

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

OBS_DIM, ACT_DIM, CODE_DIM, BATCH = 5, 3, 4, 8
SCHEDULE = ConsistencySchedule()
NET = ConsistencyNet(act_dim=ACT_DIM, hidden=32)

# Jitted once per static setting: eager op-by-op dispatch is what makes small tests slow on CPU.
ref_loss = jax.jit(reference_loss, static_argnames=("net", "schedule", "weighting"))
recon_loss = jax.jit(reconstruction_reference_loss, static_argnames=("net", "schedule", "weighting"))
cons_fn = jax.jit(consistency_fn, static_argnames=("net", "schedule"))
init_params = jax.jit(init_consistency_params, static_argnames=("net", "obs_dim", "code_dim"))


def _params(seed=0, code_dim=CODE_DIM, net=NET):
    return init_params(net, jax.random.key(seed), OBS_DIM, code_dim)


def _inputs(seed=1, code_dim=CODE_DIM, batch=(BATCH,)):
    obs_key, psi_key, act_key = jax.random.split(jax.random.key(seed), 3)
    obs = jax.random.normal(obs_key, batch + (OBS_DIM,))
    psi = jax.random.normal(psi_key, batch + (code_dim,))
    actions = jax.random.uniform(act_key, batch + (ACT_DIM,), minval=-1.0, maxval=1.0)
    return obs, psi, actions, jnp.ones(batch)


def test_mish_and_mlp():
    assert float(mish(jnp.array(0.0))) == 0.0
    # mish(1) = tanh(ln(1 + e)), worked out by hand.
    np.testing.assert_allclose(float(mish(jnp.array(1.0))), 0.8650983882673103, rtol=1e-6)
    mlp = MLP(hidden=(7, 6), out_dim=2)
    params = mlp.init(jax.random.key(0), jnp.zeros((1, 3)))["params"]
    assert [params[f"Dense_{i}"]["kernel"].shape for i in range(3)] == [(3, 7), (7, 6), (6, 2)]
    with pytest.raises(ValueError, match="activation='swish'"):
        MLP(hidden=(4,), out_dim=1, activation="swish")


def test_karras_boundaries_endpoints_middle_and_monotone():
    k = np.asarray(karras_boundaries(SCHEDULE))
    assert k.shape == (40,)
    np.testing.assert_allclose(k[0], 0.002, rtol=1e-6)
    np.testing.assert_allclose(k[-1], 80.0, rtol=1e-6)
    assert np.all(np.diff(k) > 0)
    # M = 3: middle = ((eps^(1/7) + T^(1/7)) / 2)^7 = 2.515218976...
    k3 = np.asarray(karras_boundaries(ConsistencySchedule(n_boundaries=3)))
    np.testing.assert_allclose(k3, [0.002, 2.515218976147159, 80.0], rtol=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"eps": 0.0}, "eps=0.0"),
        ({"eps": 100.0}, "eps=100.0"),
        ({"rho": -1.0}, "rho=-1.0"),
        ({"n_boundaries": 1}, "n_boundaries=1"),
        ({"sigma_data": 0.0}, "sigma_data=0.0"),
    ],
)
def test_invalid_schedule_raises(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ConsistencySchedule(**kwargs)


def test_scalings_boundary_and_hand_values():
    c_skip, c_out, c_in = scalings(jnp.float32(0.002), 0.5, 0.002)
    assert float(c_skip) == 1.0 and float(c_out) == 0.0
    c_skip, c_out, c_in = scalings(jnp.float32(1.0), 0.5, 0.002)
    # tau = 1: c_in = 1/sqrt(1.25), c_out = 0.998 * 0.5 / sqrt(1.25), c_skip = 0.25 / (0.998^2 + 0.25).
    np.testing.assert_allclose(
        [float(c_skip), float(c_out), float(c_in)],
        [0.2006414104609616, 0.446319168308958, 0.8944271909999159],
        rtol=1e-6,
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_boundary_condition_returns_clipped_input(seed):
    obs, psi, _, mask = _inputs()
    u = 3.0 * jax.random.normal(jax.random.key(7), (BATCH, ACT_DIM))
    out = cons_fn(NET, _params(seed), obs, u, psi, mask, SCHEDULE.eps, SCHEDULE)
    np.testing.assert_array_equal(np.asarray(out), np.clip(np.asarray(u), -1.0, 1.0))


def test_one_step_sampling_shape_range_determinism():
    params = _params()
    obs, psi, _, mask = _inputs()
    sample = jax.jit(lambda p, k: sample_actions(NET, p, obs, psi, mask, k, SCHEDULE))
    a1, a2 = sample(params, jax.random.key(3)), sample(params, jax.random.key(3))
    a3 = sample(params, jax.random.key(4))
    assert a1.shape == (BATCH, ACT_DIM)
    assert float(jnp.max(jnp.abs(a1))) <= 1.0
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    assert not np.array_equal(np.asarray(a1), np.asarray(a3))


def test_multi_step_sampling_taus_and_shape():
    k = np.asarray(karras_boundaries(SCHEDULE))
    assert sampling_taus(SCHEDULE, 1) == pytest.approx((80.0,))
    # 2 steps over boundary indices 39 .. 0: T, then index 39 - 39 // 2 = 20.
    assert sampling_taus(SCHEDULE, 2) == pytest.approx((80.0, float(k[20])), rel=1e-6)
    assert len(set(sampling_taus(SCHEDULE, 39))) == 39
    for bad in (0, 40):
        with pytest.raises(ValueError, match=f"n_steps={bad}"):
            sampling_taus(SCHEDULE, bad)
    obs, psi, _, mask = _inputs(batch=(2, 3))
    actions = sample_actions(NET, _params(), obs, psi, mask, jax.random.key(0), SCHEDULE, n_steps=3)
    assert actions.shape == (2, 3, ACT_DIM)
    assert float(jnp.max(jnp.abs(actions))) <= 1.0


def test_reference_loss_gradients_flow_to_online_only():
    params, ema_params = _params(0), _params(1)
    obs, psi, actions, mask = _inputs()
    key = jax.random.key(5)

    def mean_loss(p, ema):
        return jnp.mean(ref_loss(NET, p, ema, obs, actions, psi, mask, key, SCHEDULE))

    per_sample = ref_loss(NET, params, ema_params, obs, actions, psi, mask, key, SCHEDULE)
    assert per_sample.shape == (BATCH,)
    assert bool(jnp.all(per_sample >= 0))
    grad_online, grad_ema = jax.grad(mean_loss, argnums=(0, 1))(params, ema_params)
    online_norm = sum(float(jnp.sum(g**2)) for g in jax.tree.leaves(grad_online))
    ema_norm = sum(float(jnp.sum(g**2)) for g in jax.tree.leaves(grad_ema))
    assert online_norm > 0.0
    assert ema_norm == 0.0


def test_karras_weighting_is_uniform_times_hand_lambda():
    # With M = 2 every sample has n = 1, k_n = eps: lambda = 1/0.002^2 + 1/0.5^2 = 250004.
    schedule = ConsistencySchedule(n_boundaries=2)
    params, ema_params = _params(0), _params(1)
    obs, psi, actions, mask = _inputs()
    key = jax.random.key(9)
    uniform = ref_loss(NET, params, ema_params, obs, actions, psi, mask, key, schedule, "uniform")
    karras = ref_loss(NET, params, ema_params, obs, actions, psi, mask, key, schedule, "karras")
    assert float(jnp.min(uniform)) > 0.0
    np.testing.assert_allclose(np.asarray(karras), 250004.0 * np.asarray(uniform), rtol=1e-5)
    # Default M = 40: each sample's ratio must be 1/k^2 + 4 for one of k_1 .. k_39.
    k = np.asarray(karras_boundaries(SCHEDULE), np.float64)[:-1]
    uniform = ref_loss(NET, params, ema_params, obs, actions, psi, mask, key, SCHEDULE, "uniform")
    karras = ref_loss(NET, params, ema_params, obs, actions, psi, mask, key, SCHEDULE, "karras")
    ratios = np.asarray(karras, np.float64) / np.asarray(uniform, np.float64)
    lambdas = 1.0 / k**2 + 4.0
    assert np.all(np.min(np.abs(ratios[:, None] / lambdas[None, :] - 1.0), axis=1) < 1e-4)
    with pytest.raises(ValueError, match="weighting='snr'"):
        ref_loss(NET, params, ema_params, obs, actions, psi, mask, key, SCHEDULE, "snr")


def test_empty_psi_and_guide_mask():
    params = _params(code_dim=0)
    obs, psi, actions, mask = _inputs(code_dim=0)
    assert psi.shape == (BATCH, 0)
    assert sample_actions(NET, params, obs, psi, mask, jax.random.key(0), SCHEDULE).shape == (BATCH, ACT_DIM)
    loss = ref_loss(NET, params, params, obs, actions, psi, mask, jax.random.key(1), SCHEDULE)
    assert loss.shape == (BATCH,)
    # Mask 0 hides psi entirely; mask 1 lets it change the action.
    params = _params()
    obs, psi, _, _ = _inputs()
    u = jnp.zeros((BATCH, ACT_DIM))
    out = lambda p, m: cons_fn(NET, params, obs, u, p, m, 1.0, SCHEDULE)
    zeros, ones = jnp.zeros(BATCH), jnp.ones(BATCH)
    np.testing.assert_array_equal(np.asarray(out(psi, zeros)), np.asarray(out(2.0 * psi, zeros)))
    assert not np.allclose(np.asarray(out(psi, ones)), np.asarray(out(2.0 * psi, ones)))


def test_default_net_input_layout_and_agent_vmap():
    net = ConsistencyNet(act_dim=ACT_DIM)
    keys = jax.random.split(jax.random.key(0), 2)
    stacked = jax.jit(jax.vmap(lambda k: init_consistency_params(net, k, OBS_DIM, CODE_DIM)))(keys)
    # obs + u + psi + mask flag + 16-dim time embedding -> 3 hidden layers of 256 -> act_dim.
    kernels = [stacked["MLP_0"][f"Dense_{i}"]["kernel"].shape for i in range(4)]
    assert kernels == [
        (2, OBS_DIM + ACT_DIM + CODE_DIM + 1 + 16, 256),
        (2, 256, 256),
        (2, 256, 256),
        (2, 256, 3),
    ]
    obs, psi, _, mask = _inputs()
    sample = jax.vmap(lambda p, k: sample_actions(net, p, obs, psi, mask, k, SCHEDULE))
    actions = jax.jit(sample)(stacked, keys)
    assert actions.shape == (2, BATCH, ACT_DIM)


@pytest.mark.parametrize("weighting", ["uniform", "karras"])
def test_reconstruction_loss_by_hand(weighting):
    """||f(o, u + k_n z, k_n) - u||^2 (mean over action dims) times lambda(k_n), n ~ U{2..M}: rebuilt here
    from the same key split, the boundaries and consistency_fn."""
    params = _params()
    obs, psi, actions, mask = _inputs()
    key = jax.random.key(3)
    got = recon_loss(NET, params, obs, actions, psi, mask, key, SCHEDULE, weighting)
    index_key, noise_key = jax.random.split(key)
    idx = jax.random.randint(index_key, (BATCH,), 1, SCHEDULE.n_boundaries)
    assert int(idx.min()) >= 1  # k_1 = eps never drawn (f is the identity there)
    tau = karras_boundaries(SCHEDULE)[idx]
    noise = jax.random.normal(noise_key, actions.shape)
    denoised = cons_fn(NET, params, obs, actions + tau[:, None] * noise, psi, mask, tau, SCHEDULE)
    lam = 1.0 if weighting == "uniform" else tau**-2 + 1.0 / SCHEDULE.sigma_data**2
    np.testing.assert_allclose(got, lam * np.mean((denoised - actions) ** 2, axis=-1), rtol=1e-5)
    # At the top level T the target is the reference action itself (no EMA model involved).
    assert got.shape == (BATCH,) and np.all(np.asarray(got) >= 0)


def _one_step_distance_after_training(form: str, n_updates: int) -> tuple[float, float]:
    """Train F_theta with the reference loss ALONE (eta = 0) on fixed (observation, reference action) pairs;
    return the mean distance |a - u_ref| of the one-step actions a = f(o, u^T, T) that `sample_actions`
    executes, before and after `n_updates` Adam steps (lr 5e-4, clip 2, EMA 0.995 as the learner)."""
    import optax

    net = ConsistencyNet(act_dim=2, hidden=64)
    obs_key, act_key, init_key = jax.random.split(jax.random.key(0), 3)
    obs = jax.random.normal(obs_key, (32, 4))
    ref = jax.random.uniform(act_key, (32, 2), minval=-0.8, maxval=0.8)
    psi, mask = jnp.zeros((32, 0)), jnp.ones((32,))
    params = init_consistency_params(net, init_key, 4, 0)
    tx = optax.chain(optax.clip_by_global_norm(2.0), optax.adam(5e-4))

    def loss(p, ema, key):
        if form == "reconstruction":
            return jnp.mean(reconstruction_reference_loss(net, p, obs, ref, psi, mask, key, SCHEDULE))
        return jnp.mean(reference_loss(net, p, ema, obs, ref, psi, mask, key, SCHEDULE))

    def update(carry, key):
        p, ema, opt = carry
        updates, opt = tx.update(jax.grad(loss)(p, ema, key), opt, p)
        p = optax.apply_updates(p, updates)
        return (p, jax.tree.map(lambda e, n: 0.995 * e + 0.005 * n, ema, p), opt), None

    def distance(p):
        keys = jax.random.split(jax.random.key(7), 16)
        a = jax.vmap(lambda k: sample_actions(net, p, obs, psi, mask, k, SCHEDULE))(keys)
        return jnp.mean(jnp.linalg.norm(a - ref, axis=-1))

    @jax.jit
    def run(p):
        (trained, _, _), _ = jax.lax.scan(
            update, (p, p, tx.init(p)), jax.random.split(jax.random.key(1), n_updates)
        )
        return distance(p), distance(trained)

    before, after = run(params)
    return float(before), float(after)


def test_reference_loss_moves_the_executed_one_step_actions():
    """The mechanism, not the formula: does eq. 12 pull the actions the agents execute (one step at T)
    toward the reference actions? Measured (CPU, 2026-12-15): mean distance 0.683 at init; after 900
    updates the reconstruction form reaches 0.19 (0.29 after 600, 0.13 after 1200), while the
    consistency-training form stays at 0.665 (0.662 after 1200): its pull reaches T only through M - 1
    EMA-coupled levels. The default `ref_loss` is the form that passes."""
    from cpig_jax.core.config import Config

    before, recon = _one_step_distance_after_training("reconstruction", 900)
    _, consistency = _one_step_distance_after_training("consistency", 900)
    assert before > 0.6
    assert recon < 0.25
    assert consistency > 0.55  # documents why the consistency form is not the default
    assert Config().ref_loss == "reconstruction"


@pytest.mark.parametrize("weighting", ["uniform", "karras"])
def test_one_call_sample_and_reconstruction_loss_equal_the_two_calls(weighting):
    """The actor update's one network call over the stacked batches gives the actions, the per-sample
    reference loss and their parameter gradients of `sample_actions` and `reconstruction_reference_loss`
    with the same keys (a mask of zeros and ones, as the intention mask draws them)."""
    params = _params()
    obs, psi, actions, _ = _inputs(seed=4)
    mask = (jnp.arange(BATCH) % 3 > 0).astype(jnp.float32)
    sample_key, ref_key = jax.random.key(11), jax.random.key(12)
    weights = jnp.linspace(0.5, 1.5, BATCH)

    def separate(p):
        action = sample_actions(NET, p, obs, psi, mask, sample_key, SCHEDULE)
        loss = reconstruction_reference_loss(NET, p, obs, actions, psi, mask, ref_key, SCHEDULE, weighting)
        return action, loss

    def fused(p):
        keys = (sample_key, ref_key)
        return sample_and_reconstruction_loss(NET, p, obs, actions, psi, mask, *keys, SCHEDULE, weighting)

    (a1, l1), (a2, l2) = jax.jit(separate)(params), jax.jit(fused)(params)
    np.testing.assert_allclose(a2, a1, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(l2, l1, rtol=1e-5, atol=1e-7)
    assert float(jnp.std(l1)) > 0 and float(jnp.max(jnp.abs(a1))) > 0  # not a degenerate case
    scalar = lambda f: lambda p: jnp.sum(f(p)[0] * weights[:, None]) + jnp.sum(f(p)[1] * weights)
    g1, g2 = jax.jit(jax.grad(scalar(separate)))(params), jax.jit(jax.grad(scalar(fused)))(params)
    for x, y in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-6)
