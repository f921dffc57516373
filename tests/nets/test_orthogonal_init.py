"""The LAPACK-free orthogonal initializer (cpig_jax.nets.mlp.orthogonal) that MAPPO and MAT use.

jaxlib 0.10's CPU QR kernel can deadlock XLA's intra-op thread pool (2 threads on a 2-core machine): two
batched QRs of a seeds-vmapped init each wait inside a pool thread for work queued behind them. gdb showed
both pool threads in `lapack_sgeqrf_ffi` -> `BlockingCounter::Wait`; MAT's init with flax's orthogonal
initializer hung at 0 % CPU on this project's 2-core machine (2026-12-18), with ours 200 inits ran in 13 s.
The tests here check that ours is the same initializer and that no QR kernel is left in those programs.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from cpig_jax.core.config import Config, make_hparams
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
from cpig_jax.nets.mlp import orthogonal, orthonormalize_columns

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

LAPACK_QR = 'custom_call_target="lapack_sgeqrf'  # (metadata names test functions: match the call)


def test_gram_schmidt_hand_example():
    # z's columns (3, 4) and (1, 2): q1 = (0.6, 0.8); (1, 2) - 2.2 q1 = (-0.32, 0.24), norm 0.4 -> q2.
    q = orthonormalize_columns(jnp.array([[3.0, 1.0], [4.0, 2.0]]))
    np.testing.assert_allclose(q, [[0.6, -0.8], [0.8, 0.6]], atol=1e-6)
    # A tall z: the reduced Q, 3 x 2, whose R has a positive diagonal (q1 along +z1).
    q = orthonormalize_columns(jnp.array([[2.0, 1.0], [0.0, 1.0], [0.0, 0.0]]))
    np.testing.assert_allclose(q, [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], atol=1e-6)


SHAPES = [((5, 5), -1), ((7, 3), -1), ((3, 7), -1), ((64, 64), -1), ((17, 64), -1), ((4, 3, 6), -1),
          ((6, 4), 0), ((128, 256), -1)]  # fmt: skip


@pytest.mark.parametrize(("shape", "column_axis"), SHAPES)
def test_same_matrix_as_jax_orthogonal_initializer(shape, column_axis):
    key = jax.random.key(7)
    ours = orthogonal(1.3, column_axis)(key, shape)
    theirs = jax.nn.initializers.orthogonal(1.3, column_axis)(key, shape)
    assert ours.shape == theirs.shape == shape and ours.dtype == jnp.float32
    np.testing.assert_allclose(ours, theirs, atol=2e-6)


def test_columns_orthonormal_to_float32_rounding():
    q = orthogonal()(jax.random.key(0), (256, 256))
    np.testing.assert_allclose(q.T @ q, np.eye(256), atol=2e-6)
    wide = orthogonal(2.0)(jax.random.key(1), (8, 32))  # rows orthonormal, times the gain
    np.testing.assert_allclose(wide @ wide.T, 4.0 * np.eye(8), atol=1e-5)


def test_bad_shapes_are_refused_with_the_shape():
    with pytest.raises(ValueError, match=r"rank >= 2, got \(5,\)"):
        orthogonal()(jax.random.key(0), (5,))
    with pytest.raises(ValueError, match=r"rows >= columns, got shape \(2, 3\)"):
        orthonormalize_columns(jnp.ones((2, 3)))


def compiled_init(algo: str, **settings) -> str:
    trainer = make_trainer(Config(algo=algo, n_envs=2, **settings), envs.make("navigation"))
    hparams = stack_hparams([make_hparams(trainer.config)] * 3)
    return trainer.init_batch.lower(seed_keys([0, 1, 2]), hparams).compile().as_text()


def test_the_check_sees_a_qr_kernel_where_there_is_one():
    # Flax's initializer in a seeds-vmapped program: the batched LAPACK QR that deadlocked.
    init = jax.jit(jax.vmap(lambda k: jax.nn.initializers.orthogonal()(k, (8, 8))))
    assert LAPACK_QR in init.lower(jax.random.split(jax.random.key(0), 3)).compile().as_text()


@pytest.mark.parametrize("algo", ["mappo", "mat"])
def test_on_policy_init_programs_call_no_lapack_qr(algo):
    settings = {"mat_n_embd": 8} if algo == "mat" else {}
    text = compiled_init(algo, **settings)
    assert LAPACK_QR not in text and 'custom_call_target="lapack' not in text
