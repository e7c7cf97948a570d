"""Row blocks (:func:`sphjax.blocks.in_blocks`): the same rows as a whole evaluation, in blocks
that share the rows evenly."""

import jax
import jax.numpy as jnp
import numpy as np

from sphjax.blocks import in_blocks


def _rowwise(a, b):
    return (jnp.sum(jnp.sin(a) * b[:, None], axis=1), a[:, ::-1] * 2.0)


def test_blocks_equal_the_whole_evaluation_for_a_ragged_last_block():
    a = jax.random.normal(jax.random.PRNGKey(0), (301, 7))
    b = jnp.arange(301.0)
    whole = _rowwise(a, b)
    for size in (1, 64, 128, 300, 301, 1000):
        blocked = in_blocks(_rowwise, a, b, size=size)
        for w, k in zip(whole, blocked, strict=True):
            assert k.shape == w.shape
            # float32 rounding of the same row sums, vectorised differently
            np.testing.assert_allclose(k, w, rtol=1e-6, atol=1e-6 * float(jnp.max(jnp.abs(w))))


def test_blocks_share_the_rows_evenly():
    seen = []

    def fn(a):
        seen.append(a.shape[0])
        return (a * 2.0,)

    # 150 rows in blocks of at most 128: two blocks of 75, not 128 and 22 padded to 128.
    in_blocks(fn, jnp.ones((150, 3)), size=128)
    assert seen == [75]
    seen.clear()
    in_blocks(fn, jnp.ones((1000, 3)), size=128)  # 8 blocks of 125
    assert seen == [125]


def test_blocks_are_differentiable():
    a = jax.random.normal(jax.random.PRNGKey(1), (150, 5))
    b = jnp.linspace(0.0, 1.0, 150)

    def loss(a, size):
        return jnp.sum(in_blocks(_rowwise, a, b, size=size)[0] ** 2)

    np.testing.assert_allclose(jax.grad(loss)(a, 128), jax.grad(loss)(a, 0), rtol=1e-5, atol=1e-6)
