"""Tolerances and comparison helpers shared by the tests."""

import jax
import numpy as np

# Two computations of one quantity that differ only in rounding (another program,
# another order of operations): equal to this relative tolerance.
ROUNDING = 1e-12


def assert_tree_allclose(a, b, *, rtol=ROUNDING, atol=ROUNDING):
    """Leafwise ``np.testing.assert_allclose`` over two pytrees of one structure."""
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb, f"tree structures differ: {ta} vs {tb}"
    for x, y in zip(la, lb):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)
