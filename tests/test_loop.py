"""The sampled-data loop (arfbl_jax.Loop) against an independent NumPy zero-order-hold
loop, its limits (continuous loop, control_dt -> 0), saturation, friction, gradients
and bad settings."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy_hard_law import arm_matrices

import arfbl_jax as aj
from arfbl_jax import Loop

T1 = 0.5
K_RHO, EPS = 1000.0, 0.5


def _params(arm):
    names = ("m1", "m2", "l1", "l2", "lc1", "lc2", "I1", "I2")
    return {**{k: float(getattr(arm, k)) for k in names}, "g": float(arm.gravity)}


def numpy_zoh(plant, model, ref, gains, Q, *, h, substeps, t1, delay=0, limit=None, cutoff=None, friction=None):
    """ARFBL (hard law) as a sampled-data controller, from docs/conventions.md and the
    Loop docstring: NumPy dynamics, the controller once per period h, its torque held
    while RK4 takes ``substeps`` steps; rho by forward Euler with the backward
    difference of V.  Returns q and rho at every period."""
    P, Ph = _params(plant), _params(model)
    omega, A = np.asarray(ref.omega), float(ref.amplitude)
    kp, kd, Q = np.asarray(gains.kp), np.asarray(gains.kd), np.asarray(Q)

    def reference(t):
        s, c = np.sin(omega * t), np.cos(omega * t)
        return A * s.sum(1), A * (omega * c).sum(1), -A * (omega**2 * s).sum(1)

    def accel(q, v, tau):
        M, n = arm_matrices(P, q, v)
        if friction is not None:
            n = n + friction[0] * v + friction[1] * np.tanh(v / 1e-2)
        return np.linalg.solve(M, tau - n)

    q, v = reference(0.0)[0].copy(), reference(0.0)[1].copy()
    rho, V_prev = 0.0, 0.0
    q_prev, v_est = q - h * v, v.copy()
    held, qs, rhos = [], [], []
    n_periods = round(t1 / h)
    for k in range(n_periods + 1):
        t = k * h
        qs.append(q.copy())
        rhos.append(rho)
        if cutoff is None:
            v_est = v.copy()
        else:
            a = 1 - math.exp(-2 * math.pi * cutoff * h)
            v_est = v_est + a * ((q - q_prev) / h - v_est)
        q_prev = q.copy()
        qd, vd, ad = reference(t)
        e, ed = qd - q, vd - v_est
        xi = np.concatenate([e, ed])
        z = Q[2:] @ xi
        zn = np.linalg.norm(z)
        w = rho * z / max(zn, EPS)
        Mh, nh = arm_matrices(Ph, q, v_est)
        tau = Mh @ (ad + kp * e + kd * ed + w) + nh
        if limit is not None:
            tau = np.clip(tau, -limit, limit)
        V = xi @ Q @ xi
        V_dot = (V - V_prev) / h if k > 0 else 0.0
        V_prev = V
        rho = rho + h * K_RHO * float(V_dot >= 0) * float(zn >= EPS)
        if k == 0:
            held = [tau] * delay
        held.append(tau)
        applied = held.pop(0)
        dt = h / substeps
        for _ in range(substeps):  # classical RK4, torque held
            k1 = v, accel(q, v, applied)
            k2 = v + dt / 2 * k1[1], accel(q + dt / 2 * k1[0], v + dt / 2 * k1[1], applied)
            k3 = v + dt / 2 * k2[1], accel(q + dt / 2 * k2[0], v + dt / 2 * k2[1], applied)
            k4 = v + dt * k3[1], accel(q + dt * k3[0], v + dt * k3[1], applied)
            q = q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            v = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return np.array(qs), np.array(rhos)


@pytest.fixture(scope="module")
def setup():
    plant, ref = aj.RRArm(), aj.SinusoidReference.random(jax.random.key(0))
    model, gains = aj.nominal_model(plant), aj.Gains.default()
    return plant, model, ref, gains


@pytest.mark.parametrize(
    "kw",
    [
        dict(h=1e-3, substeps=1),
        dict(h=2e-3, substeps=4, delay=2, limit=20.0, cutoff=50.0, friction=(0.5, 0.3)),
        dict(h=4e-3, substeps=4, delay=1, cutoff=50.0, sample_dt=1e-3),  # a period spans 4 samples
    ],
    ids=["plain", "effects", "slow"],
)
def test_sampled_loop_matches_an_independent_numpy_zoh_loop(setup, kw):
    plant, model, ref, gains = setup
    kw = dict(kw)
    h, substeps = kw["h"], kw["substeps"]
    sample_dt = kw.pop("sample_dt", h)
    every = round(h / sample_dt)
    friction = kw.get("friction")
    if friction is not None:
        plant = eqx.tree_at(
            lambda a: (a.viscous, a.coulomb),
            plant,
            tuple(jnp.full(2, f) for f in friction),
            is_leaf=lambda x: x is None,
        )
    loop = Loop(
        control_dt=h,
        delay=kw.get("delay", 0),
        velocity="measured" if kw.get("cutoff") is None else "filtered",
        cutoff=kw.get("cutoff") or 100.0,
        torque_limit=kw.get("limit"),
    )
    ctrl = aj.ARFBL(model, gains, k_rho=K_RHO, eps=EPS)
    integ = aj.Integrator(dt=h / substeps, sample_dt=sample_dt, save_dt=sample_dt)
    sol = aj.simulate(plant, ctrl, ref, t1=T1, integrator=integ, loop=loop)
    q, rho = numpy_zoh(plant, model, ref, gains, gains.Q(), t1=T1, **kw)
    assert rho[-1] > 0  # the adaptation acted
    np.testing.assert_allclose(np.asarray(sol.obs.q)[::every], q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.obs.rho)[::every], rho, rtol=1e-12, atol=1e-9)
    if every > 1:  # between periods the torque is held and rho frozen
        tau = np.asarray(sol.obs.tau)[:-1].reshape(-1, every, 2)
        np.testing.assert_array_equal(tau, np.broadcast_to(tau[:, :1], tau.shape))
        np.testing.assert_array_equal(np.diff(np.asarray(sol.obs.rho)[:-1].reshape(-1, every), axis=1), 0.0)
    if "limit" in kw:
        assert np.all(np.abs(np.asarray(sol.obs.tau)) <= kw["limit"])
        assert np.any(np.abs(np.asarray(sol.obs.tau)) == kw["limit"])  # the limit binds


def test_zoh_error_tends_to_the_continuous_loop_at_first_order(setup):
    """FBL (no adaptive state): max |q_ZOH - q_continuous| over the run halves with
    the control period, as a zero-order hold's O(control_dt) error does."""
    plant, model, ref, gains = setup
    ctrl = aj.FBL(model, gains)
    dt = 1.25e-4
    integ = aj.Integrator(dt=dt, sample_dt=2e-3, save_dt=2e-3)
    cont = aj.simulate(plant, ctrl, ref, t1=T1, integrator=integ)
    errors = []
    for h in (2e-3, 1e-3, 5e-4, 2.5e-4):
        sol = aj.simulate(plant, ctrl, ref, t1=T1, integrator=integ, loop=Loop(control_dt=h))
        errors.append(float(jnp.abs(sol.obs.q - cont.obs.q).max()))
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    print("max |q_zoh - q_cont| [rad]:", errors, "observed orders:", rates.round(3))
    assert np.all(rates > 0.9) and np.all(rates < 1.1)


@pytest.mark.parametrize("law", ["hard", "smooth"])
def test_saturation_holds_at_every_sample(setup, law):
    plant, model, ref, gains = setup
    switching = aj.Switching(law)
    loop = Loop(control_dt=1e-3, torque_limit=jnp.array([30.0, 3.0]), switching=switching)
    ctrl = aj.ARFBL(model, gains, k_rho=5000.0, eps=0.05, switching=switching)
    sol = aj.simulate(plant, ctrl, ref, t1=T1, integrator=aj.Integrator(save_dt=1e-3), loop=loop, e0=0.2)
    tau = np.abs(np.asarray(sol.obs.tau))
    assert np.all(tau <= np.array([30.0, 3.0]))
    assert np.all(tau.max(0) > 0.95 * np.array([30.0, 3.0]))  # both limits are reached


def test_friction_dissipates_energy():
    """tau = 0 with viscous and Coulomb friction: the energy never increases."""
    arm = aj.RRArm(viscous=jnp.array([0.3, 0.2]), coulomb=jnp.array([0.5, 0.4]))

    def step(x, _):
        f = lambda x: jnp.concatenate([x[2:], arm.forward_dynamics(x[:2], x[2:], jnp.zeros(2))])
        k1 = f(x)
        k2 = f(x + 5e-4 * k1)
        k3 = f(x + 5e-4 * k2)
        k4 = f(x + 1e-3 * k3)
        x = x + 1e-3 / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x, arm.kinetic_energy(x[:2], x[2:]) + arm.potential_energy(x[:2])

    _, energy = jax.lax.scan(step, jnp.array([0.3, -0.5, 2.0, -3.0]), length=3000)
    drop = np.diff(np.asarray(energy))
    assert np.all(drop <= 1e-12) and energy[-1] < 0.5 * energy[0] + 0.5 * energy.min()


def test_continuous_loop_is_todays_program(setup):
    """The default loop, and an unreachable torque limit, change nothing: the two
    are different compiled programs (XLA fuses and contracts them differently), so
    they agree to rounding, not bit for bit."""
    plant, model, ref, gains = setup
    ctrl = aj.ARFBL(model, gains)
    base = aj.simulate(plant, ctrl, ref, t1=0.2)
    same = aj.simulate(plant, ctrl, ref, t1=0.2, loop=Loop(torque_limit=1e9))
    np.testing.assert_allclose(same.obs.q, base.obs.q, rtol=0, atol=1e-13)
    np.testing.assert_allclose(same.obs.rho, base.obs.rho, rtol=1e-13, atol=1e-13)


def test_gradient_through_the_sampled_loop_matches_finite_differences(setup):
    """Smoothed law and saturation, noisy positions (a fixed key), filtered velocity:
    d(mean ||e||^2)/d(k_rho, eps) by reverse mode against central differences."""
    plant, model, ref, gains = setup
    switching = aj.Switching("smooth", temperature=0.3, vdot_scale=30.0)
    loop = Loop(control_dt=1e-3, q_noise=1e-4, velocity="filtered", torque_limit=25.0, switching=switching)

    @jax.jit
    def cost(x):
        ctrl = aj.ARFBL(model, gains, k_rho=jnp.exp(x[0]), eps=jnp.exp(x[1]), switching=switching)
        sol = aj.simulate(plant, ctrl, ref, t1=0.3, loop=loop, key=jax.random.key(7), e0=0.05, throw=False)
        return sol.metrics.mean_e2

    # Outside the boundary layer's chattering regime: where the 1 ms loop chatters
    # (small eps, large k_rho) the cost is chaotic in the gains and no derivative is
    # meaningful.
    x = jnp.log(jnp.array([1000.0, 0.5]))
    grad = np.asarray(jax.grad(cost)(x))
    h = 1e-5
    fd = np.array([(cost(x.at[i].add(h)) - cost(x.at[i].add(-h))) / (2 * h) for i in range(2)])
    print("grad", grad, "fd", fd)
    assert np.all(np.abs(grad) > 0)
    np.testing.assert_allclose(grad, fd, rtol=1e-3)


def test_noise_is_reproducible_from_the_key(setup):
    plant, model, ref, gains = setup
    ctrl = aj.FBL(model, gains)
    run = lambda k, **kw: aj.simulate(
        plant, ctrl, ref, t1=0.1, loop=Loop(control_dt=1e-3, q_noise=1e-3, encoder_counts=2**14, **kw), key=k
    )
    a, b, c = run(jax.random.key(1)), run(jax.random.key(1)), run(jax.random.key(2))
    np.testing.assert_array_equal(a.obs.q, b.obs.q)
    assert not np.array_equal(a.obs.q, c.obs.q)


@pytest.mark.parametrize(
    "raw, match",
    [
        ({"loop": {"control_dt": 1.5e-3}}, "loop.control_dt = 0.0015 must be a whole multiple of integrator.dt"),
        (
            {"loop": {"control_dt": 1.5e-3}, "integrator": {"dt": 5e-4}},
            "or be a whole multiple of integrator.sample_dt",
        ),
        ({"loop": {"control_dt": 1e-3, "q_noise": -1e-4}}, "loop.q_noise: must be >= 0"),
        ({"loop": {"control_dt": 1e-3, "cutoff": 0.0}}, "loop.cutoff: must be > 0"),
        ({"loop": {"q_noise": 1e-4}}, "loop.q_noise: needs a sampled-data loop"),
        ({"loop": {"control_dt": 1e-3, "torque_limit": [1.0, 2.0, 3.0]}}, "loop.torque_limit: expected a number or 2"),
        ({"loop": {"control_dt": 1e-3, "velocity": "filtered", "qdot_noise": 0.1}}, "loop.qdot_noise"),
        ({"loop": {"control_dt": 1e-3}, "integrator": {"adaptive": True, "solver": "tsit5"}}, "fixed steps"),
    ],
)
def test_bad_loop_settings_are_refused(raw, match):
    with pytest.raises(aj.ConfigError, match=match):
        aj.Experiment.from_dict(raw)


def _loop_sweep(tmp_path):
    """A sweep over q_noise, control_dt (a static axis) and viscous friction: its spec
    and its store."""
    from arfbl_jax._cli import main

    spec = tmp_path / "loop.toml"
    spec.write_text(
        "[sweep]\ntrajectories = 16\nbatch = 4\ncontrollers = ['fbl']\n"
        "[grid]\nq_noise = [0.0, 1e-3]\ncontrol_dt = [1e-3, 2e-3]\nviscous = [0.0, 2.0]\n"
        "[base.loop]\ncontrol_dt = 1e-3\nvelocity = 'filtered'\n[base.run]\nt1 = 0.05\n"
    )
    assert main(["sweep", str(spec), "--out", str(tmp_path / "s")]) == 0
    return spec, tmp_path / "s"


def test_a_sweep_over_noise_level_control_rate_and_friction(tmp_path):
    """q_noise, control_dt (a static axis) and viscous friction as grid axes: each draw
    sees its own noise, the same for every level and rate (paired); level 0 is the
    noise-free loop, and a grid point is the single run with its settings."""
    spec, store = _loop_sweep(tmp_path)
    ds = aj.open_sweep(store)
    assert sorted(set(ds["control_dt"].values)) == [1e-3, 2e-3]
    quiet, noisy = (ds.where(ds["q_noise"] == v, drop=True) for v in (0.0, 1e-3))
    np.testing.assert_array_equal(quiet["omega"].values, noisy["omega"].values)
    assert np.all(noisy["tv_per_s"].values > 2 * quiet["tv_per_s"].values)  # noise reaches the torques
    # Trajectory 3: grid point (q_noise 0, control_dt 2 ms, viscous 2) of draw 0.
    assert (ds["q_noise"][3], ds["control_dt"][3], ds["viscous"][3]) == (0.0, 2e-3, 2.0)
    exp = aj.Experiment.from_dict(
        {
            "loop": {"control_dt": 2e-3, "velocity": "filtered"},
            "plant": {"viscous": 2.0},
            "run": {"t1": 0.05, "controller": "fbl"},
        }
    )
    _, ref, model = aj.SweepSpec.load(spec).sampler().draw(3, "arfbl")
    one = exp.simulate(exp.make_plant(), exp.make_controller(model), ref)
    np.testing.assert_allclose(ds["ss_rms"].values[3], one.metrics.ss_rms, rtol=1e-12)
    assert abs(ds["ss_rms"].values[3] / ds["ss_rms"].values[0] - 1) > 1e-3  # rate and friction act


@pytest.mark.slow  # its 7 figures take longer to draw than the sweep to run
def test_the_report_of_a_three_axis_grid(tmp_path):
    """The report at the command line: a heat map over the first two axes per value of
    the third, each axis alone, as PNG and PDF, and the static axis in the summary."""
    from arfbl_jax._cli import main

    _, store = _loop_sweep(tmp_path)
    assert main(["report", str(store), "--out", str(tmp_path / "r")]) == 0
    maps = sorted(p.name for p in (tmp_path / "r").glob("heatmap_*.png"))
    assert maps == ["heatmap_q_noise_control_dt_viscous=0.png", "heatmap_q_noise_control_dt_viscous=2.png"]
    axes = sorted(p.name for p in (tmp_path / "r").glob("axis_*.png"))
    assert axes == ["axis_control_dt.png", "axis_q_noise.png", "axis_viscous.png"]
    assert all((tmp_path / "r" / name).with_suffix(".pdf").stat().st_size > 1000 for name in [*axes, *maps])
    assert "| fbl | control_dt | 0.002 |" in (tmp_path / "r" / "summary.md").read_text()


def test_sampled_loop_on_a_chain():
    """The sampled path on a chain from URDF (the Panda's first three joints):
    noise, filtered velocity, saturation and friction run, and the limit holds."""
    exp = aj.Experiment.from_dict(
        {
            "plant": {
                "robot": "urdf",
                "urdf": str(aj.robots.urdf_path("panda")),
                "tip_link": "panda_link3",
                "viscous": 0.2,
                "coulomb": 0.1,
            },
            "loop": {"control_dt": 1e-3, "q_noise": 1e-4, "velocity": "filtered", "torque_limit": 40.0},
            "integrator": {"dt": 5e-4},
            "run": {"t1": 0.05},
        }
    )
    sol = exp.simulate(*exp.build(), throw=False)
    assert int(sol.status) == 0 and sol.obs.q.shape == (6, 3)
    assert np.all(np.abs(np.asarray(sol.obs.tau)) <= 40.0) and float(sol.metrics.ss_rms) < 0.01
