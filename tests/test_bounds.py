import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import batched

import arfbl_jax as aj
from arfbl_jax.controllers._bounds import _compass, _search, _spectral_norm

pytestmark = pytest.mark.usefixtures("strict_promotion")


def test_robust_bounds_against_brute_force(plant, model, reference):
    b = aj.robust_bounds(plant, model, reference)
    # NumPy's inverses and spectral norms on a grid 20x finer than the search's.
    q2 = np.linspace(-np.pi, np.pi, 4001)
    qs = jnp.stack([jnp.zeros(q2.size), jnp.asarray(q2)], -1)
    M_inv = np.linalg.inv(np.asarray(batched(plant.M)(qs)))
    alpha = np.linalg.norm(np.eye(2) - M_inv @ np.asarray(batched(model.M)(qs)), 2, axis=(1, 2)).max()
    m_inv = np.linalg.norm(M_inv, 2, axis=(1, 2)).max()
    assert float(b.alpha) == pytest.approx(alpha, rel=1e-6)
    assert float(b.M_max) == pytest.approx(m_inv, rel=1e-6)
    # Phi: the bound must dominate every random sample in its box.
    ts = jnp.linspace(0, 10, 10001)
    _, v, a = batched(reference)(ts)
    vmax = 1.5 * np.abs(np.asarray(v)).max(0)
    # Q_M: the maximum of ||qdd^d||, refined beyond the 1 ms grid (its maximum is
    # found again on a 0.1 us grid around the 1 ms grid's best point).
    norms = np.linalg.norm(np.asarray(a), axis=1)
    fine = jnp.linspace(ts[norms.argmax()] - 1e-3, ts[norms.argmax()] + 1e-3, 20001)
    fine_max = np.linalg.norm(np.asarray(batched(reference)(fine)[2]), axis=1).max()
    assert fine_max > norms.max()
    assert float(b.Q_M) == pytest.approx(fine_max, rel=1e-12)
    key_q, key_v = jax.random.split(jax.random.key(0))
    qs = jax.random.uniform(key_q, (100_000, 2), minval=-np.pi, maxval=np.pi)
    vs = jax.random.uniform(key_v, (100_000, 2), minval=-1, maxval=1) * vmax
    errs = batched(lambda q, v: jnp.linalg.norm(model.n(q, v) - plant.n(q, v)))(qs, vs)
    assert float(errs.max()) <= float(b.Phi) * (1 + 1e-9)
    assert float(errs.max()) >= 0.97 * float(b.Phi)


def test_the_compass_search_finds_each_maximum_in_one_loop():
    """Two searches of different dimension run together (the chain's estimates run
    three): from poor starts each finds its own concave maximum, one inside its box
    and one on its boundary, and never reports less than its best start."""
    peak_a, peak_b = jnp.array([0.3, -0.7, 0.2]), jnp.array([0.4, 0.5])
    box_a = (-jnp.ones(3), jnp.ones(3))
    box_b = (jnp.zeros(2), jnp.array([0.25, 1.0]))  # the peak lies beyond the box in x_1
    f_a = lambda x: -jnp.sum((x - peak_a) ** 2 * jnp.array([1.0, 3.0, 0.5]), -1)
    f_b = lambda x: 2.0 - jnp.sum((x - peak_b) ** 2, -1)
    starts = [jnp.array([[-0.9, 0.9, -0.9], [0.9, 0.9, 0.9]]), jnp.array([[0.0, 0.0]])]
    values = [f_a(starts[0]), f_b(starts[1])]
    calls = []

    def evaluate(points):
        calls.append([p.shape for p in points])
        return [f_a(points[0]), f_b(points[1])]

    best_a, best_b = jax.jit(lambda s, v: _compass(evaluate, s, v, (box_a, box_b), 60))(starts, values)
    assert calls == [[(12, 3), (4, 2)]]  # traced once: both searches, all starts in each call
    assert float(best_a) == pytest.approx(0.0, abs=1e-12)
    assert float(best_b) == pytest.approx(float(f_b(jnp.array([0.25, 0.5]))), abs=1e-12)
    assert float(best_b) > float(values[1][0])


def test_the_2x2_spectral_norm_is_the_svds_without_lapack():
    """The closed form (no LAPACK call, so sweeps of RFBL on the RR arm can run on
    several CPU devices) against the SVD's norm and its gradient: random, rank-one,
    rotation-like and zero matrices."""
    A = np.random.default_rng(0).normal(size=(500, 2, 2)) * np.logspace(-6, 6, 500)[:, None, None]
    A[:3] = [np.outer([1.0, 2.0], [3.0, -1.0]), [[0.6, -0.8], [0.8, 0.6]], [[0.0, 0.0], [0.0, 0.0]]]
    ours = jax.vmap(_spectral_norm)(jnp.asarray(A))
    np.testing.assert_allclose(ours, np.linalg.norm(A, 2, axis=(1, 2)), rtol=4e-16 * 4, atol=0)
    assert "lapack" not in jax.jit(_spectral_norm).lower(jnp.asarray(A[3])).as_text()
    svd = lambda a: jnp.linalg.svd(a, compute_uv=False)[0]
    gradients = lambda f: batched(jax.grad(f))(jnp.asarray(A[3:50]))
    np.testing.assert_allclose(gradients(_spectral_norm), gradients(svd), rtol=1e-10, atol=1e-12)
    assert np.all(np.isfinite(jax.grad(_spectral_norm)(jnp.zeros((2, 2)))))


def test_rfbl_refuses_alpha_at_least_one(plant, reference, gains):
    with pytest.raises(ValueError, match="alpha"):
        aj.RobustBounds(alpha=1.0, M_max=1.0, Phi=1.0, Q_M=1.0)
    bad = plant.scaled(m1=3.0, m2=3.0, I1=3.0, I2=3.0)  # M_hat = 3 M: alpha = 2
    with pytest.raises(ValueError, match="alpha"):
        aj.robust_bounds(plant, bad, reference)


def test_the_search_compiles_once(plant, model, reference):
    grid = aj.BoundsGrid(q=31, q_coarse=9, qdot=3)
    aj.robust_bounds(plant, model, reference, grid=grid)
    size = lambda: len(_search.programs) + _search.jitted._cached._cache_size()
    before = size()
    other = aj.SinusoidReference.random(jax.random.key(5))
    aj.robust_bounds(plant, plant.scaled(m1=1.2, I2=0.9), other, grid=grid, velocity_factor=2.0)
    assert size() == before  # new values, no new program


def test_infeasible_bounds_under_jit_give_a_status(plant, reference, gains):
    bad = plant.scaled(m1=3.0, m2=3.0, I1=3.0, I2=3.0)
    grid = aj.BoundsGrid(q=31, q_coarse=9, qdot=3)

    def run(model):
        bounds = aj.robust_bounds(plant, model, reference, t1=0.1, grid=grid)
        return aj.simulate(plant, aj.RFBL(model, gains, bounds), reference, t1=0.1, throw=False)

    sol = jax.jit(run)(bad)
    assert int(sol.status) == aj.Status.INFEASIBLE
    with pytest.raises(Exception, match="alpha >= 1"):
        jax.jit(
            lambda m: aj.simulate(
                plant, aj.RFBL(m, gains, aj.robust_bounds(plant, m, reference, t1=0.1, grid=grid)), reference, t1=0.1
            )
        )(bad)
