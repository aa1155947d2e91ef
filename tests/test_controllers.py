import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import arfbl_jax as aj

pytestmark = pytest.mark.usefixtures("strict_promotion")


def test_Q_solves_lyapunov_equation():
    gains = aj.Gains(jnp.array([100.0, 64.0]), jnp.array([20.0, 10.0]), 1000.0)
    H = np.asarray(gains.H())
    Q = np.asarray(gains.Q())
    expected = scipy.linalg.solve_continuous_lyapunov(H.T, -1000.0 * np.eye(4))
    np.testing.assert_allclose(Q, expected, rtol=1e-12, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(Q) > 0)
    # The paper's default: z = 5 e + 25.25 edot per joint.
    Q0 = np.asarray(aj.Gains.default().Q())
    np.testing.assert_allclose(Q0[2:, :2], 5 * np.eye(2), atol=1e-12)
    np.testing.assert_allclose(Q0[2:, 2:], 25.25 * np.eye(2), atol=1e-12)


def test_smooth_switches_converge_to_hard():
    hard = aj.Switching("hard")
    x = jnp.linspace(-1, 1, 2001)
    away = np.abs(np.asarray(x)) > 0.05
    errs = []
    for T in (1e-1, 1e-2, 1e-3):
        s = aj.Switching("smooth", T)
        errs.append(
            (
                np.max(np.abs(s.indicator(x, 1.0) - hard.indicator(x, 1.0))[away]),
                np.max(np.abs(s.maximum(x, 0.5, 0.5) - hard.maximum(x, 0.5, 0.5))),
            )
        )
    ind, mx = np.array(errs).T
    assert np.all(np.diff(ind) < 0) and ind[-1] < 1e-12
    # softplus smoothing of max errs by at most width * log 2
    np.testing.assert_allclose(mx, 0.5 * np.array([1e-1, 1e-2, 1e-3]) * np.log(2), rtol=1e-6)


def test_smoothstep_kernel_has_compact_support():
    s = aj.Switching("smooth", 0.1, kernel="smoothstep")
    x = jnp.linspace(-1, 1, 2001)
    ind = np.asarray(s.indicator(x, 2.0))  # width 0.2: the ramp is |x| <= 0.1
    hard = np.asarray(aj.Switching("hard").indicator(x, 2.0))
    outside = np.abs(np.asarray(x)) > 0.1 + 1e-12
    np.testing.assert_array_equal(ind[outside], hard[outside])  # exactly 0 or 1
    assert float(s.indicator(jnp.asarray(0.0), 2.0)) == 0.5
    # C^1: the derivative is continuous and vanishes at the ends of the ramp.
    d = jax.vmap(jax.grad(lambda v: s.indicator(v, 2.0)))(jnp.array([-0.1, -0.0999, 0.0, 0.0999, 0.1]))
    np.testing.assert_allclose(d, [0.0, 0.0, 7.5, 0.0, 0.0], atol=0.02)
    with pytest.raises(ValueError, match="kernel"):
        aj.Switching("smooth", 0.1, kernel="tanh")


@pytest.mark.parametrize(
    "kwargs, field",
    [({"k_rho": -1.0}, "k_rho"), ({"eps": 0.0}, "eps"), ({"eps1": -0.1}, "eps1")],
)
def test_arfbl_rejects_out_of_range(model, gains, kwargs, field):
    with pytest.raises(ValueError, match=field):
        aj.ARFBL(model, gains, **kwargs)


def test_switching_rejects_bad_values():
    with pytest.raises(ValueError, match="law"):
        aj.Switching("fuzzy")
    with pytest.raises(ValueError, match="temperature"):
        aj.Switching("smooth", 0.0)
