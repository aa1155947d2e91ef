"""Slotine-Li adaptive computed torque: the regressor from automatic differentiation on
the planar arm (closed form and URDF) and a seven-joint chain, the Christoffel
Coriolis matrix, the Lyapunov identity the stability proof rests on, and the
reductions to computed torque."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import arfbl_jax as aj
from arfbl_jax.controllers._adaptive import matched_gains

ARMS = {
    "rr": aj.RRArm(viscous=jnp.array([0.3, 0.2]), coulomb=jnp.array([0.5, 0.1])),
    "rr_urdf": aj.robots.load("rr"),
    # The Panda's first four joints run the chain's code for any length and compile in
    # less time (the whole Panda and the iiwa14 are checked against Pinocchio).
    "panda4": aj.SerialArm.from_urdf(
        aj.robots.urdf_path("panda"),
        tip_link="panda_link4",
        viscous=jnp.linspace(0.1, 0.7, 4),
        coulomb=jnp.full(4, 0.2),
    ),
}


def _states(n, count=3, seed=0):
    return jax.random.normal(jax.random.key(seed), (count, 4, n))


@pytest.mark.parametrize("name", ARMS)
def test_regressor_times_parameters_is_the_inverse_dynamics(name):
    arm = ARMS[name]
    theta = arm.parameters()
    Y = jax.jit(aj.regressor)
    for q, qdot, _, qdd in _states(arm.n_joints):
        tau = arm.inverse_dynamics(q, qdot, qdd)
        got = Y(arm, q, qdot, qdot, qdd) @ theta
        np.testing.assert_allclose(got, tau, rtol=0, atol=1e-12 * max(1.0, float(jnp.max(jnp.abs(tau)))))
        # The rigid-body part at the arm's own parameters is the arm's, friction apart.
        friction = arm.friction_from(theta, qdot)
        np.testing.assert_allclose(arm.rigid_from(theta, q, qdot, qdd) + friction, tau, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ARMS)
def test_christoffel_coriolis_matrix_makes_mdot_minus_2c_skew(name):
    arm = ARMS[name]

    @jax.jit  # eagerly, each operation of the derivatives compiles on its own
    def parts(q, qdot):
        C = aj.coriolis_matrix(arm, q, qdot)
        Mdot = jax.jvp(arm.M, (q,), (qdot,))[1]
        # C qdot is the Coriolis and centrifugal part of n (friction and gravity off).
        return C, Mdot, arm.n(q, qdot) - arm.g(q) - arm.friction_from(arm.parameters(), qdot)

    for q, qdot, _, _ in _states(arm.n_joints, seed=1):
        C, Mdot, coriolis = parts(q, qdot)
        N = Mdot - 2 * C
        np.testing.assert_allclose(N, -N.T, rtol=0, atol=1e-12 * max(1.0, float(jnp.max(jnp.abs(Mdot)))))
        np.testing.assert_allclose(C @ qdot, coriolis, rtol=0, atol=1e-11)


def test_rr_coriolis_matrix_is_the_closed_form():
    arm = aj.RRArm()
    for q, qdot, _, _ in _states(2, seed=2):
        np.testing.assert_allclose(aj.coriolis_matrix(arm, q, qdot), arm.C(q, qdot), rtol=0, atol=1e-14)


def _sl(model, gains, adaptation):
    return aj.SlotineLi.matched(model, gains, jnp.zeros(model.n_joints), adaptation=adaptation)


def test_lyapunov_derivative_is_minus_s_kd_s(plant, model, gains, reference):
    """``V = 1/2 s^T M s + 1/2 theta_tilde^T Gamma^{-1} theta_tilde`` along the closed
    loop's vector field: ``V_dot = -s^T K_D s`` at any state and estimate when the
    plant is in the model's class (the RR arm with friction is)."""
    true = aj.RRArm(viscous=jnp.array([0.3, 0.2]), coulomb=jnp.array([0.5, 0.1]))
    gamma = jnp.linspace(0.5, 3.0, 9)
    ctrl = aj.SlotineLi.matched(model, gains, jnp.zeros(2), adaptation=gamma)
    theta = true.parameters()

    def V(t, y):
        q, qdot, theta_hat = y
        q_des, qdot_des, _ = reference(t)
        s = qdot - qdot_des - ctrl.lam * (q_des - q)
        err = theta_hat - theta
        return 0.5 * s @ true.M(q) @ s + 0.5 * jnp.sum(err**2 / gamma)

    for k, (q, qdot, _, _) in enumerate(_states(2, seed=3)):
        t = jnp.asarray(0.37 * k + 0.1)
        y = (q, qdot, model.parameters() * (1 + 0.1 * jnp.arange(9.0)))
        f = aj.closed_loop(t, y, true, ctrl, reference)[0]
        V_dot = jax.jvp(V, (t, y), (jnp.ones(()), f))[1]
        q_des, qdot_des, _ = reference(t)
        s = qdot - qdot_des - ctrl.lam * (q_des - q)
        np.testing.assert_allclose(V_dot, -jnp.sum(ctrl.k_d * s * s), rtol=1e-10)


@pytest.fixture(scope="module")
def run_sl(reference):
    integ = aj.Integrator(save_dt=1e-3)
    return jax.jit(lambda plant, ctrl, e0: aj.simulate(plant, ctrl, reference, e0=e0, t1=2.0, integrator=integ))


def test_without_adaptation_and_with_an_exact_model_it_is_computed_torque(plant, gains, reference, run_sl):
    """From a zero error, Slotine-Li's torque with ``Gamma = 0`` and an exact model is
    the inverse dynamics of the reference: FBL's (computed torque) with the same model."""
    sl = run_sl(plant, _sl(plant, gains, 0.0), jnp.zeros(2))
    fbl = run_sl(plant, aj.FBL(plant, gains), jnp.zeros(2))
    # Equal to the rounding that 2 s of closed-loop integration accumulates (1e-10 relative).
    np.testing.assert_allclose(sl.obs.tau, fbl.obs.tau, rtol=0, atol=1e-9 * float(jnp.max(jnp.abs(fbl.obs.tau))))
    assert float(sl.metrics.max_e) < 1e-9  # e = 0 up to RK4's error at 1 ms


def test_torque_is_the_passivity_law_from_an_error(plant, model, gains, reference, run_sl):
    """At t = 0 with an initial error: ``tau = M qdd_r + C qdot_r + g + K_D r`` from the
    model's closed forms, by hand."""
    e0 = jnp.array([0.05, -0.03])
    ctrl = _sl(model, gains, 0.0)
    sol = run_sl(plant, ctrl, e0)
    q_des, qdot_des, qdd_des = reference(jnp.asarray(0.0))
    q, qdot = q_des + e0, qdot_des
    e, edot = -e0, jnp.zeros(2)
    r = edot + ctrl.lam * e
    want = model.M(q) @ (qdd_des + ctrl.lam * edot) + model.C(q, qdot) @ (qdot_des + ctrl.lam * e) + model.g(q)
    np.testing.assert_allclose(sol.obs.tau[0], want + ctrl.k_d * r, rtol=1e-12)
    lam, k_d = matched_gains(model, gains, jnp.zeros(2))
    np.testing.assert_allclose(lam, np.sqrt(gains.kp), rtol=1e-12)  # kd = 2 sqrt(kp): a double root
    np.testing.assert_allclose(k_d, np.sqrt(gains.kp) * np.diag(model.M(jnp.zeros(2))), rtol=1e-12)


def test_adaptation_beats_the_fixed_model(plant, model, gains, run_sl):
    errors = [float(run_sl(plant, _sl(model, gains, g), jnp.zeros(2)).metrics.mean_e2) for g in (0.0, 1.0, 10.0)]
    assert errors[1] < 0.5 * errors[0] and errors[2] < 0.5 * errors[1]


@pytest.mark.slow
def test_adaptation_gain_gradient_matches_finite_differences(model, gains, reference):
    timed = aj.TimedPayload(aj.RRArm(), 2.0, 0.5, 1.0, 0.1)

    @jax.jit
    def cost(g):
        return aj.simulate(timed, _sl(model, gains, g), reference, t1=2.0).metrics.mean_e2

    x, h = 1.0, 1e-4
    grad = jax.grad(cost)(x)
    fd = (cost(x + h) - cost(x - h)) / (2 * h)
    assert float(grad) < 0
    np.testing.assert_allclose(float(grad), float(fd), rtol=1e-6)


def test_bad_values_are_refused(model, gains):
    with pytest.raises(ValueError, match="adaptation"):
        aj.SlotineLi(model, gains, jnp.ones(2), jnp.ones(2), -1.0)
    with pytest.raises(ValueError, match="lam"):
        aj.SlotineLi(model, gains, jnp.zeros(2), jnp.ones(2))
    with pytest.raises(aj.ConfigError, match="slotine_li"):
        aj.Experiment.from_dict({"run": {"controller": "slotine_li"}, "model": {"kind": "gp"}})
