import jax
import jax.numpy as jnp
import numpy as np
import pytest

import arfbl_jax as aj

pytestmark = pytest.mark.usefixtures("strict_promotion")


def test_derivatives_are_exact():
    ref = aj.SinusoidReference.random(jax.random.key(3))
    ts = jnp.linspace(0.0, 10.0, 57)
    pos = lambda t: ref(t)[0]
    vel = jax.vmap(jax.jacfwd(pos))(ts)
    acc = jax.vmap(jax.jacfwd(jax.jacfwd(pos)))(ts)
    _, v, a = jax.vmap(ref)(ts)
    np.testing.assert_allclose(v, vel, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a, acc, rtol=1e-12, atol=1e-12)


def test_random_frequencies_reproducible_and_in_range():
    refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(0), 500))
    assert refs.omega.shape == (500, 2, 3)
    assert refs.omega.min() >= np.pi and refs.omega.max() <= 3 * np.pi
    again = aj.SinusoidReference.random(jax.random.key(0))
    np.testing.assert_array_equal(again.omega, aj.SinusoidReference.random(jax.random.key(0)).omega)
    explicit = aj.SinusoidReference(np.asarray(again.omega), 0.25)
    np.testing.assert_array_equal(explicit(1.3)[0], again(1.3)[0])
    q = explicit(jnp.asarray(0.7))[0]
    np.testing.assert_allclose(q, 0.25 * np.sin(np.asarray(again.omega) * 0.7).sum(-1), rtol=1e-14)


def test_bad_shape_rejected():
    with pytest.raises(ValueError, match="omega"):
        aj.SinusoidReference(jnp.ones(3))


def test_per_joint_amplitude_and_home():
    omega = jax.random.uniform(jax.random.key(1), (7, 3), minval=1.0, maxval=4.0)
    amplitude, home = jnp.linspace(0.05, 0.2, 7), jnp.linspace(-1.0, 1.0, 7)
    ref = aj.SinusoidReference(omega, amplitude, home)
    t = jnp.asarray(0.9)
    np.testing.assert_allclose(ref(t)[0], home + amplitude * jnp.sin(omega * t).sum(-1), rtol=1e-14)
    pos = lambda t: ref(t)[0]
    np.testing.assert_allclose(ref(t)[2], jax.jacfwd(jax.jacfwd(pos))(t), rtol=1e-12)
    with pytest.raises(ValueError, match="home must be a number or one per joint"):
        aj.SinusoidReference(omega, 0.1, jnp.zeros(2))
