"""Input feature normalisation (Config.feature_norm, HARL's use_feature_normalization): a LayerNorm over the
raw input features before the first Dense layer; off, every network keeps its parameter tree exactly."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpig_jax.algos import make_algorithm
from cpig_jax.algos.cpig.consistency import ConsistencyNet
from cpig_jax.algos.cpig.diffusion import NoiseNet
from cpig_jax.algos.cpig.policies import DeterministicNet
from cpig_jax.core.config import Config, make_hparams
from cpig_jax.core.optim import Flat
from cpig_jax.nets.critics import make_twin_critic
from cpig_jax.nets.mlp import MLP
from tests.toy_env import ToyEnv


def has_input_norm(tree) -> bool:
    tree = tree.tree if isinstance(tree, Flat) else tree  # learners that store their parameters flat
    return any(
        "input_norm" in jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_leaves_with_path(tree)
    )


X = jnp.array([[1.0, 2.0, 3.0, 6.0]])  # mean 3, variance (4 + 1 + 0 + 9) / 4 = 3.5


def test_mlp_first_layer_sees_the_layer_normed_input():
    hand = (X - 3.0) / np.sqrt(3.5 + 1e-6)  # flax LayerNorm, epsilon 1e-6, scale 1 / bias 0 at init
    np.testing.assert_allclose(hand.mean(), 0.0, atol=1e-6)
    np.testing.assert_allclose(hand.var(), 1.0, rtol=1e-5)
    normed, plain = MLP((8,), 2, "relu", input_norm=True), MLP((8,), 2, "relu")
    params = normed.init(jax.random.key(0), X)["params"]
    np.testing.assert_array_equal(params["input_norm"]["scale"], np.ones(4))
    np.testing.assert_array_equal(params["input_norm"]["bias"], np.zeros(4))
    rest = {k: v for k, v in params.items() if k != "input_norm"}
    np.testing.assert_allclose(
        normed.apply({"params": params}, X), plain.apply({"params": rest}, hand), rtol=1e-6
    )


def nets(norm: bool):
    """(module, init args) of every off-policy net, with the feature normalisation on or off."""
    obs, u, psi = jnp.ones((1, 5)), jnp.zeros((1, 2)), jnp.zeros((1, 3))
    return [
        (MLP((8,), 1, input_norm=norm), (X,)),
        (ConsistencyNet(act_dim=2, hidden=8, n_layers=2, obs_norm=norm), (obs, u, psi, 1.0, 1.0)),
        (NoiseNet(act_dim=2, hidden=8, n_layers=2, obs_norm=norm), (obs, u, psi, 1.0, 0.5)),
        (DeterministicNet(act_dim=2, hidden=8, n_layers=2, obs_norm=norm), (obs, psi, 1.0)),
    ]


@pytest.mark.parametrize("index", range(4))
def test_normalisation_adds_only_its_layer_and_off_changes_nothing(index):
    (net_on, args), (net_off, _) = nets(True)[index], nets(False)[index]
    on = net_on.init(jax.random.key(3), *args)["params"]
    off = net_off.init(jax.random.key(3), *args)["params"]
    assert has_input_norm(on) and not has_input_norm(off)
    # Every other parameter is initialised exactly as without the normalisation (same key).
    paths_off = dict(jax.tree_util.tree_leaves_with_path(off))
    paths_on = dict(jax.tree_util.tree_leaves_with_path(on))
    for path, leaf in paths_off.items():
        np.testing.assert_array_equal(paths_on[path], leaf)


@pytest.mark.parametrize("net_cls", [ConsistencyNet, NoiseNet])
def test_only_the_observation_is_normalised(net_cls):
    """LayerNorm(a x + b) = LayerNorm(x) for a scalar a > 0: an affine change of the observation leaves the
    output unchanged, while the (unnormalised) noisy action still moves it."""
    net = net_cls(act_dim=2, hidden=8, n_layers=2, obs_norm=True)
    obs, u, psi = jnp.array([[0.3, -1.0, 2.0, 0.5]]), jnp.array([[0.2, -0.4]]), jnp.zeros((1, 3))
    params = net.init(jax.random.key(0), obs, u, psi, 1.0, 1.0)
    out = net.apply(params, obs, u, psi, 1.0, 1.0)
    np.testing.assert_allclose(net.apply(params, 3.0 * obs + 5.0, u, psi, 1.0, 1.0), out, atol=1e-5)
    assert not np.allclose(net.apply(params, obs, 3.0 * u + 5.0, psi, 1.0, 1.0), out, atol=1e-3)


def test_twin_critic_normalises_state_and_joint_action():
    critic = make_twin_critic((8,), feature_norm=True)
    state, joint = jnp.array([[1.0, 2.0, 3.0]]), jnp.array([[[0.5, -0.5], [0.1, 0.2]]])
    params = critic.init(jax.random.key(0), state, joint)
    q = critic.apply(params, state, joint)
    np.testing.assert_allclose(critic.apply(params, 2.0 * state + 1.0, 2.0 * joint + 1.0), q, atol=1e-5)


@pytest.mark.parametrize("algo", ["cpig", "hatd3", "hasac"])
def test_learners_carry_the_normalisation_in_actor_and_critic(algo):
    env = ToyEnv()
    small = dict(actor_hidden=8, critic_hidden=(8,), code_dim=4, encoder_hidden=8, decoder_hidden=(8,),
                 harl_hidden=(8,), history_len=2)  # fmt: skip
    for norm in (True, False):
        config = Config(algo=algo, feature_norm=norm, **small)
        learner = make_algorithm(config, env).init(jax.random.key(0), make_hparams(config))
        for name in ("actor", "critic"):
            assert has_input_norm(getattr(learner, name)) == norm, (algo, name, norm)
