import sys
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).parent))  # helpers.py, scipy_hard_law.py

import arfbl_jax as aj  # noqa: E402


@pytest.fixture
def strict_promotion():
    """Strict dtype promotion for tests of the package's own numerics (optax and
    GPJax promote implicitly, so it cannot be global)."""
    with jax.numpy_dtype_promotion("strict"):
        yield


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
