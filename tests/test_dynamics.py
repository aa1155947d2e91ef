import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import batched

import arfbl_jax as aj

pytestmark = pytest.mark.usefixtures("strict_promotion")


def _random_states(key, n=64):
    kq, kv, ka = jax.random.split(key, 3)
    q = jax.random.uniform(kq, (n, 2), minval=-np.pi, maxval=np.pi)
    qdot = jax.random.normal(kv, (n, 2)) * 3
    qdd = jax.random.normal(ka, (n, 2)) * 10
    return q, qdot, qdd


def test_inertia_symmetric_positive_definite(plant):
    q, _, _ = _random_states(jax.random.key(1))
    M = batched(plant.M)(q)
    np.testing.assert_allclose(M, jnp.swapaxes(M, -1, -2), rtol=0, atol=0)
    assert np.all(np.linalg.eigvalsh(np.asarray(M)) > 0)


def test_Mdot_minus_2C_skew_symmetric(plant):
    q, qdot, _ = _random_states(jax.random.key(2))

    def skew_part(q, qdot):
        Mdot = jax.jacfwd(plant.M)(q) @ qdot  # sum_k dM/dq_k qdot_k
        return Mdot - 2 * plant.C(q, qdot)

    S = batched(skew_part)(q, qdot)
    assert np.max(np.abs(S + jnp.swapaxes(S, -1, -2))) < 1e-12
    assert np.max(np.abs(S)) > 1e-3  # not trivially zero


def test_equations_of_motion_match_lagrangian(plant):
    """M, C, g of docs/conventions.md against the Euler-Lagrange equations of an
    independently written Lagrangian (centre-of-mass kinematics)."""
    p = plant

    def lagrangian(q, qdot):
        def com(q):
            x1 = p.lc1 * jnp.array([jnp.cos(q[0]), jnp.sin(q[0])])
            x2 = p.l1 * jnp.array([jnp.cos(q[0]), jnp.sin(q[0])]) + p.lc2 * jnp.array(
                [jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])]
            )
            return x1, x2

        v1, v2 = jax.jvp(com, (q,), (qdot,))[1]
        w1, w2 = qdot[0], qdot[0] + qdot[1]
        T = 0.5 * (p.m1 * v1 @ v1 + p.m2 * v2 @ v2 + p.I1 * w1**2 + p.I2 * w2**2)
        x1, x2 = com(q)
        V = p.gravity * (p.m1 * x1[1] + p.m2 * x2[1])
        return T - V

    def tau_el(q, qdot, qdd):
        dL_dqdot = lambda q, qdot: jax.grad(lagrangian, 1)(q, qdot)
        ddt = jax.jacfwd(dL_dqdot, 0)(q, qdot) @ qdot + jax.jacfwd(dL_dqdot, 1)(q, qdot) @ qdd
        return ddt - jax.grad(lagrangian, 0)(q, qdot)

    q, qdot, qdd = _random_states(jax.random.key(3))
    expected = batched(tau_el)(q, qdot, qdd)
    np.testing.assert_allclose(batched(p.inverse_dynamics)(q, qdot, qdd), expected, rtol=1e-11, atol=1e-11)
    M = batched(p.M)(q)
    n = batched(p.n)(q, qdot)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", M, qdd) + n, expected, rtol=1e-11, atol=1e-11)
    # Derivatives w.r.t. q too: the arm's trigonometry has a hand-written JVP rule.
    expected_jacobian = batched(jax.jacfwd(tau_el))(q, qdot, qdd)
    for jac in (jax.jacfwd, jax.jacrev):
        got = batched(jac(p.inverse_dynamics))(q, qdot, qdd)
        np.testing.assert_allclose(got, expected_jacobian, rtol=1e-10, atol=1e-10)


def test_forward_and_inverse_dynamics_invert_each_other(plant, model):
    q, qdot, qdd = _random_states(jax.random.key(4))
    for arm in (plant, model):
        tau = batched(arm.inverse_dynamics)(q, qdot, qdd)
        np.testing.assert_allclose(batched(arm.forward_dynamics)(q, qdot, tau), qdd, rtol=1e-10, atol=1e-10)
        # The closed forms agree with a matrix solve of M qdd = tau - n.
        M, n = batched(arm.M)(q), batched(arm.n)(q, qdot)
        np.testing.assert_allclose(np.linalg.solve(M, (tau - n)[..., None])[..., 0], qdd, rtol=1e-10, atol=1e-10)


def test_energy_conserved_without_torque(plant):
    def field(t, y, args):
        q, qdot = y
        return qdot, plant.forward_dynamics(q, qdot, jnp.zeros(2))

    y0 = (jnp.array([1.2, 0.5]), jnp.array([1.0, -2.0]))
    ts = jnp.linspace(0, 10, 201)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        diffrax.Dopri8(),
        0.0,
        10.0,
        1e-3,
        y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-13, atol=1e-13),
        max_steps=200_000,
    )
    q, qdot = sol.ys
    E = batched(lambda q, v: plant.kinetic_energy(q, v) + plant.potential_energy(q))(q, qdot)
    drift = np.max(np.abs(E - E[0])) / abs(E[0])
    assert drift < 1e-8
    assert np.ptp(np.asarray(batched(plant.potential_energy)(q))) > 1.0  # it moved


def test_nominal_model_and_perturbations(plant):
    nom = aj.nominal_model(plant)
    assert float(nom.m1) == pytest.approx(7.8 * 1.1) and float(nom.I2) == pytest.approx(0.0411 * 1.1)
    assert float(nom.lc2) == pytest.approx(0.0341 * 0.95) and float(nom.gravity) == 9.8
    arms = jax.vmap(lambda k: aj.random_perturbation(k, plant, 0.2))(jax.random.split(jax.random.key(5), 200))
    for name in ("m1", "m2", "l1", "l2", "lc1", "lc2", "I1", "I2"):
        ratio = np.asarray(getattr(arms, name)) / float(getattr(plant, name))
        assert ratio.min() >= 0.8 and ratio.max() <= 1.2 and ratio.std() > 0.05
    assert np.all(np.asarray(arms.gravity) == 9.8)
    with pytest.raises(ValueError, match="gravity"):
        plant.scaled(gravity=1.1)
