import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import arfbl_jax as aj  # noqa: E402


def assert_tree_allclose(a, b, *, rtol=1e-12, atol=1e-12):
    """Leafwise ``np.testing.assert_allclose`` over two pytrees of one structure."""
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb, f"tree structures differ: {ta} vs {tb}"
    for x, y in zip(la, lb):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


@pytest.fixture(scope="session")
def plant():
    return aj.RRArm()


@pytest.fixture(scope="session")
def model(plant):
    return aj.nominal_model(plant)


@pytest.fixture(scope="session")
def reference():
    return aj.SinusoidReference.random(jax.random.key(0))


@pytest.fixture(scope="session")
def gains():
    return aj.Gains.default()
