"""The network blocks' hand-written parts: the derivatives of Mish and exact GELU, and the first critic of the
twin pair alone."""

from __future__ import annotations

import io
from contextlib import redirect_stdout

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import print_saved_residuals

from cpig_jax.nets.critics import make_twin_critic
from cpig_jax.nets.mlp import _exact_gelu, mish


def autodiff_mish(x):
    return x * jnp.tanh(jax.nn.softplus(x))


def test_mish_derivative_is_autodiffs_in_float64():
    x = np.linspace(-40.0, 40.0, 4001)
    with jax.enable_x64():
        got = jax.vmap(jax.grad(mish))(jnp.asarray(x, jnp.float64))
        want = jax.vmap(jax.grad(autodiff_mish))(jnp.asarray(x, jnp.float64))
        xs = jnp.asarray(x, jnp.float64)
        np.testing.assert_allclose(np.asarray(mish(xs)), np.asarray(autodiff_mish(xs)))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
        # by hand at 0: tanh(log 2) = 3/5, so the slope is 0.6 and the value 0
        assert abs(float(jax.grad(mish)(0.0)) - 0.6) < 1e-15
        # second order still differentiates (the jvp rule is written in jax ops)
        np.testing.assert_allclose(jax.grad(jax.grad(mish))(0.3), jax.grad(jax.grad(autodiff_mish))(0.3))


def saved_residuals(f, *args) -> list[str]:
    buf = io.StringIO()
    with redirect_stdout(buf):
        print_saved_residuals(f, *args)
    return [line for line in buf.getvalue().splitlines() if "from a constant" not in line]


def test_mish_keeps_one_tensor_for_reverse_mode_where_autodiff_keeps_five():
    x, w = jnp.ones((4, 8)), jnp.ones((8, 8))
    ours = saved_residuals(lambda w: jnp.sum(mish(x @ w)), w)
    theirs = saved_residuals(lambda w: jnp.sum(autodiff_mish(x @ w)), w)
    assert len(ours) == 1 and len(theirs) >= 4, (ours, theirs)


def test_exact_gelu_derivative_is_autodiffs_in_float64_and_keeps_one_tensor():
    x = np.linspace(-12.0, 12.0, 2401)
    autodiff_gelu = lambda v: jax.nn.gelu(v, approximate=False)  # noqa: E731
    with jax.enable_x64():
        xs = jnp.asarray(x, jnp.float64)
        np.testing.assert_array_equal(np.asarray(_exact_gelu(xs)), np.asarray(autodiff_gelu(xs)))
        got, want = (jax.vmap(jax.grad(f))(xs) for f in (_exact_gelu, autodiff_gelu))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
        assert float(jax.grad(_exact_gelu)(0.0)) == 0.5  # Phi(0) + 0 phi(0)
        curvature = [jax.grad(jax.grad(f))(0.3) for f in (_exact_gelu, autodiff_gelu)]
        np.testing.assert_allclose(*curvature)
    xw, w = jnp.ones((4, 8)), jnp.ones((8, 8))
    assert len(saved_residuals(lambda w: jnp.sum(_exact_gelu(xw @ w)), w)) == 1


def test_apply_first_is_the_first_critic_with_its_action_gradient():
    critic = make_twin_critic((16, 16))
    key = jax.random.key(3)
    state = jax.random.normal(key, (7, 5))
    actions = jax.random.uniform(jax.random.key(4), (7, 3, 2), minval=-1.0, maxval=1.0)
    params = critic.init(jax.random.key(5), state, actions)
    both = critic.apply(params, state, actions)
    assert both.shape == (2, 7) and not np.allclose(both[0], both[1])  # two different critics
    np.testing.assert_allclose(critic.apply_first(params, state, actions), both[0], rtol=1e-6, atol=1e-6)
    g_first = jax.grad(lambda a: jnp.sum(critic.apply_first(params, state, a)))(actions)
    g_both = jax.grad(lambda a: jnp.sum(critic.apply(params, state, a)[0]))(actions)
    np.testing.assert_allclose(g_first, g_both, rtol=1e-5, atol=1e-6)


def test_critic_layer_norm_normalises_every_hidden_layer_and_bounds_q_by_the_last_layer():
    """`layer_norm`: LayerNorm after each hidden Dense, by hand from the parameters; off, the tree has no
    LayerNorm. What it exists for: Q of inputs scaled by 1e3 stays within the last layer's bound
    |w|_1 max|mish(z)| + |b| of unit-scale features (z within sqrt(width) of 0), where the plain critic's
    grows with the input."""
    state = jax.random.normal(jax.random.key(0), (9, 5))
    actions = jax.random.uniform(jax.random.key(1), (9, 3, 2), minval=-1.0, maxval=1.0)
    plain, normed = make_twin_critic((16, 8)), make_twin_critic((16, 8), layer_norm=True)
    p_plain = plain.init(jax.random.key(2), state, actions)["params"]
    p_norm = normed.init(jax.random.key(2), state, actions)["params"]
    assert sorted(p_plain) == ["Dense_0", "Dense_1", "Dense_2"]
    assert sorted(p_norm) == ["Dense_0", "Dense_1", "Dense_2", "LayerNorm_0", "LayerNorm_1"]

    def by_hand(p, critic_index, x):
        for i in range(2):
            dense, ln = p[f"Dense_{i}"], p[f"LayerNorm_{i}"]
            z = x @ dense["kernel"][critic_index] + dense["bias"][critic_index]
            z = (z - z.mean(-1, keepdims=True)) / np.sqrt(z.var(-1, keepdims=True) + 1e-6)
            x = np.asarray(mish(z * ln["scale"][critic_index] + ln["bias"][critic_index]))
        last = p["Dense_2"]
        return (x @ last["kernel"][critic_index] + last["bias"][critic_index])[..., 0]

    x = np.concatenate([np.asarray(state), np.asarray(actions).reshape(9, -1)], axis=-1)
    q = np.asarray(normed.apply({"params": p_norm}, state, actions))
    for c in range(2):
        want = by_hand(jax.tree.map(np.asarray, p_norm), c, x)
        np.testing.assert_allclose(q[c], want, rtol=1e-4, atol=1e-5)

    big = (1e3 * state, 1e3 * actions)
    q_norm = np.abs(np.asarray(normed.apply({"params": p_norm}, *big)))
    last = p_norm["Dense_2"]
    feature_bound = float(mish(np.sqrt(8.0)))  # |z| <= sqrt(width) for a normalised 8-vector
    bound = np.sum(np.abs(last["kernel"]), axis=(1, 2)) * feature_bound + np.abs(last["bias"][:, 0])
    assert np.all(q_norm <= bound[:, None] + 1e-5)
    q_plain = np.abs(np.asarray(plain.apply({"params": p_plain}, *big)))
    assert q_plain.max() > 100 * q_norm.max()
