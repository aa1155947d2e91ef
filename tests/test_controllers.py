import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import arfbl_jax as aj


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


def test_robust_bounds_against_brute_force(plant, model, reference):
    b = aj.robust_bounds(plant, model, reference)
    q2 = np.linspace(-np.pi, np.pi, 4001)
    alpha, m_inv = 0.0, 0.0
    for x in q2:
        q = jnp.array([0.0, x])
        Minv = np.linalg.inv(np.asarray(plant.M(q)))
        alpha = max(alpha, np.linalg.norm(np.eye(2) - Minv @ np.asarray(model.M(q)), 2))
        m_inv = max(m_inv, np.linalg.norm(Minv, 2))
    assert float(b.alpha) == pytest.approx(alpha, rel=1e-6)
    assert float(b.M_max) == pytest.approx(m_inv, rel=1e-6)
    # Phi: the bound must dominate every random sample in its box.
    ts = jnp.linspace(0, 10, 10001)
    _, v, a = jax.vmap(reference)(ts)
    vmax = 1.5 * np.abs(np.asarray(v)).max(0)
    assert float(b.Q_M) == pytest.approx(np.linalg.norm(np.asarray(a), axis=1).max())
    key_q, key_v = jax.random.split(jax.random.key(0))
    qs = jax.random.uniform(key_q, (100_000, 2), minval=-np.pi, maxval=np.pi)
    vs = jax.random.uniform(key_v, (100_000, 2), minval=-1, maxval=1) * vmax
    errs = jax.vmap(lambda q, v: jnp.linalg.norm(model.n(q, v) - plant.n(q, v)))(qs, vs)
    assert float(errs.max()) <= float(b.Phi) * (1 + 1e-9)
    assert float(errs.max()) >= 0.97 * float(b.Phi)


def test_rfbl_refuses_alpha_at_least_one(plant, reference, gains):
    with pytest.raises(ValueError, match="alpha"):
        aj.RobustBounds(alpha=1.0, M_max=1.0, Phi=1.0, Q_M=1.0)
    bad = plant.scaled(m1=3.0, m2=3.0, I1=3.0, I2=3.0)  # M_hat = 3 M: alpha = 2
    with pytest.raises(ValueError, match="alpha"):
        aj.robust_bounds(plant, bad, reference)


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
