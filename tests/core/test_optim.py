"""cpig_jax.core.optim.Flat: a parameter tree stored as one vector, and the optimiser on it."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from cpig_jax.core.optim import Flat, adam, init_opt, tree_ema


def params(key):
    a, b, c = jax.random.split(key, 3)
    return {"dense": {"kernel": jax.random.normal(a, (3, 4)), "bias": jax.random.normal(b, (4,))},
            "out": jax.random.normal(c, (4, 2))}  # fmt: skip


def test_flat_is_the_raveled_tree_and_gives_the_tree_back_with_leading_axes():
    tree = params(jax.random.key(0))
    flat = Flat.of(tree)
    np.testing.assert_array_equal(flat.flat, ravel_pytree(tree)[0])  # ravel_pytree's order, as Adam sees it
    assert jax.tree.structure(flat.tree) == jax.tree.structure(tree)
    jax.tree.map(np.testing.assert_array_equal, flat.tree, tree)
    # per agent: vmapped construction stacks the vector; .tree stacks every leaf the same way
    stacked = jax.vmap(lambda k: Flat.of(params(k)))(jax.random.split(jax.random.key(1), 3))
    assert stacked.flat.shape == (3, 3 * 4 + 4 + 4 * 2)
    trees = jax.vmap(params)(jax.random.split(jax.random.key(1), 3))
    jax.tree.map(np.testing.assert_array_equal, stacked.tree, trees)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path({"actor": stacked})]
    assert paths == ["['actor'].flat"]  # a checkpoint names the leaf
    assert Flat.of({}).flat.shape == (0,) and Flat.of({}).tree == {}


def test_the_optimiser_and_averages_on_a_flat_tree_give_the_trees_numbers():
    """The clipped Adam step, the parameter add and the EMA on the one vector equal the same on the tree
    (the step of a loss through `.tree`, gradients coming back as a Flat)."""
    tree = params(jax.random.key(2))
    target = params(jax.random.key(3))

    def loss(p):
        return sum(
            jnp.sum((x - y) ** 2) for x, y in zip(jax.tree.leaves(p), jax.tree.leaves(target), strict=True)
        )

    tx = adam(0.5)  # a clip that binds: the global norm is far above 0.5
    lr = jnp.asarray(1e-2)

    def step(p, opt, unwrap):
        grads = jax.grad(lambda q: loss(unwrap(q)))(p)
        updates, opt = tx.update(grads, opt, p)
        new = jax.tree.map(jnp.add, p, updates)
        return new, opt, tree_ema(p, new, jnp.asarray(0.9))

    p_tree, opt_tree = tree, init_opt(tx, tree, lr)
    flat = Flat.of(tree)
    p_flat, opt_flat = flat, init_opt(tx, flat, lr)
    for _ in range(3):
        p_tree, opt_tree, ema_tree = jax.jit(lambda p, o: step(p, o, lambda q: q))(p_tree, opt_tree)
        p_flat, opt_flat, ema_flat = jax.jit(lambda p, o: step(p, o, lambda q: q.tree))(p_flat, opt_flat)
    assert isinstance(p_flat, Flat) and isinstance(ema_flat, Flat)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7), p_flat.tree, p_tree)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7), ema_flat.tree, ema_tree)
    assert not np.allclose(p_flat.flat, flat.flat)  # it moved
