import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_tree_allclose, batched

import arfbl_jax as aj

pytestmark = pytest.mark.usefixtures("strict_promotion")

# Temperature 0.1 is resolved by the 1 ms RK4 step; far sharper and the discrete
# map chatters, its derivative is then meaningless (see docs/conventions.md).
SMOOTH = aj.Switching("smooth", 0.1)


def test_fbl_with_exact_model_tracks(plant, reference, gains):
    sol = jax.jit(aj.simulate)(plant, aj.FBL(plant, gains), reference)
    assert int(sol.status) == 0
    assert float(sol.metrics.max_e) < 1e-6
    assert np.max(np.linalg.norm(sol.obs.e, axis=-1)) < 1e-6
    assert np.ptp(np.asarray(sol.obs.q_des)) > 0.5  # a real trajectory was tracked


class Traces:
    n = 0  # hashed by identity: one static value for every controller that shares it


class CountedFBL(aj.AbstractController):
    """FBL that counts how often it is traced (a Python side effect runs only then)."""

    model: aj.AbstractModel
    gains: aj.Gains
    traces: Traces = eqx.field(static=True)

    def init_state(self, n_joints):
        return ()

    def torque(self, state, s):
        self.traces.n += 1
        u = s.qdd_des + self.gains.kp * s.e + self.gains.kd * s.edot
        return self.model.inverse_dynamics(s.q, s.qdot, u), ()


def test_simulate_batch_compiles_once_and_equals_simulate(plant, model, gains):
    traces = Traces()
    refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(3), 3))
    run = lambda ctrl, refs, **kw: aj.simulate_batch(plant, ctrl, refs, t1=0.2, **kw)
    sol = run(CountedFBL(model, gains, traces), refs)
    n = traces.n
    assert n > 0 and sol.obs.q.shape[0] == 3 and np.all(np.asarray(sol.status) == 0)
    # New gains, new references, the same structure: nothing traced again.
    other = aj.Gains.default(kp=400.0)
    refs2 = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(4), 3))
    sol2 = run(CountedFBL(model, other, traces), refs2)
    assert traces.n == n
    one = aj.simulate(plant, CountedFBL(model, other, Traces()), jax.tree.map(lambda x: x[1], refs2), t1=0.2)
    assert_tree_allclose(jax.tree.map(lambda x: x[1], sol2), one, rtol=1e-12, atol=1e-12)
    # A batch of controllers and of initial errors, the reference shared.
    ctrls = jax.vmap(lambda kp: CountedFBL(model, aj.Gains.default(kp=kp), traces))(jnp.array([50.0, 200.0]))
    e0 = jnp.array([[0.01, 0.0], [0.0, -0.02]])
    ref = jax.tree.map(lambda x: x[0], refs)
    both = run(ctrls, ref, batched=("controller", "e0"), e0=e0)
    np.testing.assert_allclose(both.obs.e[:, 0], -e0, atol=1e-12)  # e = q^d - q
    with pytest.raises(ValueError, match="batched: names among"):
        run(ctrls, ref, batched=("gains",))


def test_metrics_match_definitions(plant, model, reference, gains):
    """The streamed metrics against the definitions of docs/conventions.md applied to the
    full 1 ms record."""
    integ = aj.Integrator(save_dt=1e-3)
    ctrl = aj.ARFBL(model, gains)
    sol = jax.jit(lambda c: aj.simulate(plant, c, reference, t1=2.0, integrator=integ))(ctrl)
    t = np.asarray(sol.ts)
    assert t.shape == (2001,) and t[-1] == pytest.approx(2.0)
    e = np.linalg.norm(np.asarray(sol.obs.e), axis=-1)
    tau = np.asarray(sol.obs.tau)
    m = sol.metrics
    assert float(m.ss_rms) == pytest.approx(np.sqrt(np.mean(e[t >= 1.0 - 1e-12] ** 2)), rel=1e-12)
    assert np.sum(t >= 1.0 - 1e-12) == 1001
    assert float(m.max_e) == pytest.approx(e.max(), rel=1e-12)
    np.testing.assert_allclose(m.peak_tau, np.abs(tau).max(0), rtol=1e-12)
    assert float(m.tv_per_s) == pytest.approx(np.abs(np.diff(tau, axis=0)).sum() / 2.0, rel=1e-10)
    assert float(m.final_rho) == float(sol.obs.rho[-1]) > 0
    ss = t >= 1.0 - 1e-12
    assert float(m.mean_rho_ss) == pytest.approx(np.mean(np.asarray(sol.obs.rho)[ss]), rel=1e-12)
    assert float(m.max_z_ss) == pytest.approx(np.max(np.asarray(sol.obs.z_norm)[ss]), rel=1e-12)
    assert float(m.mean_e2) == pytest.approx(np.mean(e**2), rel=1e-12)
    assert float(m.mean_tau2) == pytest.approx(np.mean(np.sum(tau**2, -1)), rel=1e-12)
    q4 = t >= 1.5 - 1e-12
    assert float(m.rho_q3) == float(np.asarray(sol.obs.rho)[np.argmax(q4)])
    assert float(m.max_z_q4) == pytest.approx(np.max(np.asarray(sol.obs.z_norm)[q4]), rel=1e-12)
    # The streamed (e, tau) come from the solver's first stage: check them against a
    # direct evaluation of the closed loop on the saved states.
    qdot = batched(reference)(sol.ts)[1] - sol.obs.edot
    stepped = ctrl.for_step(integ.dt)
    direct = batched(lambda t, q, v, r: aj.closed_loop(t, (q, v, r), plant, stepped, reference)[1])(
        sol.ts, sol.obs.q, qdot, sol.obs.rho
    )
    np.testing.assert_allclose(direct.tau, sol.obs.tau, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(direct.V_dot, sol.obs.V_dot, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("sliding", ["equivalent", "switched"])
def test_vmap_equals_loop(plant, model, gains, sliding):
    """A batch and single runs round differently; where the state bounces on the face
    ``||z|| = eps`` (the second and third trajectories), a treatment that amplified the
    difference would show it here."""
    refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(7), 3))
    k_rho = jnp.array([500.0, 1000.0, 2000.0])
    run = lambda r, k: aj.simulate(plant, aj.ARFBL(model, gains, k_rho=k, sliding=sliding), r, t1=1.0)
    together = batched(run)(refs, k_rho)
    single = jax.jit(run)
    for i in range(3):
        one = single(jax.tree.map(lambda x: x[i], refs), k_rho[i])
        assert_tree_allclose(jax.tree.map(lambda x: x[i], together), one, rtol=1e-12, atol=1e-12)


def test_no_recompilation_when_values_change(plant, model, reference, gains):
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(ctrl, ref, e0):
        return aj.simulate(plant, ctrl, ref, e0=e0, t1=0.1).metrics.ss_rms

    for k_rho, eps, eps1, temp, kp, seed, e0 in [
        (1000.0, 0.5, 0.0, 1e-2, 100.0, 0, 0.0),
        (300.0, 0.2, 0.1, 3e-3, 50.0, 1, 0.05),
    ]:
        ctrl = aj.ARFBL(
            model,
            aj.Gains.default(kp=kp),
            k_rho=k_rho,
            eps=eps,
            eps1=eps1,
            switching=aj.Switching("smooth", temp),
        )
        run(ctrl, aj.SinusoidReference.random(jax.random.key(seed)), jnp.asarray(e0))


def test_gradient_matches_finite_differences(plant, model, reference, gains):
    def cost(params):
        k_rho, eps = params
        ctrl = aj.ARFBL(model, gains, k_rho=k_rho, eps=eps, switching=SMOOTH)
        sol = aj.simulate(plant, ctrl, reference, e0=0.05, t1=2.0)
        return jnp.mean(jnp.sum(sol.obs.e**2, -1))

    x = jnp.array([1000.0, 0.5])
    grad = jax.jit(jax.grad(cost))(x)
    f = jax.jit(cost)
    for i, h in enumerate([1.0, 5e-4]):
        dx = jnp.zeros(2).at[i].set(h)
        fd = (f(x + dx) - f(x - dx)) / (2 * h)
        assert abs(float(fd)) > 0
        assert float(grad[i]) == pytest.approx(float(fd), rel=1e-3)


def test_adaptive_agrees_with_fixed_step_on_smooth_law(plant, model, reference, gains):
    ctrl = aj.ARFBL(model, gains, switching=SMOOTH)
    fixed = aj.simulate(plant, ctrl, reference, t1=2.0)
    adaptive = aj.simulate(plant, ctrl, reference, t1=2.0, integrator=aj.Integrator(adaptive=True))
    assert int(adaptive.status) == 0
    np.testing.assert_allclose(adaptive.obs.q, fixed.obs.q, atol=1e-6)
    np.testing.assert_allclose(adaptive.obs.rho, fixed.obs.rho, rtol=1e-3, atol=1e-3)


def test_integrator_rejects_incommensurate_grids():
    with pytest.raises(ValueError, match="save_dt"):
        aj.Integrator(save_dt=1.5e-3)
    with pytest.raises(ValueError, match="dt"):
        aj.Integrator(dt=-1e-3)
    with pytest.raises(ValueError, match="precision"):
        aj.Integrator(precision="float16")


def test_float32_runs_in_single_precision(plant, model, reference, gains):
    """precision="float32": every operation of the closed loop is float32 (the inputs
    cast once, the solution cast back to float64), and the trajectory is float64's to
    float32's accuracy."""
    ctrl = aj.ARFBL(model, gains, switching=SMOOTH)

    def run(precision):
        integ = aj.Integrator(precision=precision)
        return lambda c: aj.simulate(plant, c, reference, t1=1.0, integrator=integ)

    program = str(jax.make_jaxpr(run("float32"))(ctrl))
    wide = [
        line.strip()
        for line in program.splitlines()
        if " = " in line and "f64" in line.split(" = ")[0] and "convert_element_type" not in line.split(" = ")[1]
    ]
    assert wide == [], wide[:3]
    single, double = jax.jit(run("float32"))(ctrl), jax.jit(run("float64"))(ctrl)
    assert single.obs.q.dtype == double.obs.q.dtype == jnp.float64
    gap = float(jnp.max(jnp.abs(single.obs.q - double.obs.q)))
    assert 1e-12 < gap < 1e-5  # float32's rounding, not float64's, and no more
    np.testing.assert_allclose(single.obs.rho, double.obs.rho, rtol=1e-4, atol=1e-4)


def test_float32_refuses_gp_models(plant, reference, gains):
    X = jax.random.normal(jax.random.key(0), (5, 6))
    gp = aj.GPModel(X, jnp.ones((2, 6)), jnp.ones(2), jnp.ones((2, 5)))
    with pytest.raises(ValueError, match="float32.*GP model"):
        aj.simulate(plant, aj.ARFBL(gp, gains), reference, t1=0.1, integrator=aj.Integrator(precision="float32"))
    with pytest.raises(aj.ConfigError, match="integrator.precision = float32.*GP model"):
        aj.Experiment.from_dict({"model": {"kind": "gp"}, "integrator": {"precision": "float32"}})


def test_status_names_what_went_wrong(plant, model, reference, gains):
    ctrl = aj.ARFBL(model, gains, switching=SMOOTH)
    run = jax.jit(lambda threshold: aj.simulate(plant, ctrl, reference, t1=0.05, divergence_threshold=threshold))
    assert int(run(1.0).status) == aj.Status.SUCCESS
    with pytest.raises(Exception, match="diverged"):  # the threshold is traced: the same program raises
        run(1e-12)
    exhausted = aj.Integrator(adaptive=True, max_steps=4)
    sol = jax.jit(lambda c: aj.simulate(plant, c, reference, t1=0.05, integrator=exhausted, throw=False))(ctrl)
    assert int(sol.status) == aj.Status.SOLVER_FAILURE  # not labelled non-finite


def test_fine_steps_run_in_a_loop(plant, model, reference, gains):
    """Several RK4 steps per sample are a loop: the program does not grow with
    sample_dt / dt, and it computes what one step per sample computes."""
    ctrl = aj.ARFBL(model, gains, switching=SMOOTH)

    def run(dt, sample_dt=1e-3):
        integrator = aj.Integrator(dt=dt, sample_dt=sample_dt)
        return lambda c: aj.simulate(plant, c, reference, t1=0.05, integrator=integrator, throw=False)

    def program_size(dt):
        return len(str(jax.make_jaxpr(run(dt))(ctrl)))

    assert program_size(1e-3 / 100) < 1.01 * program_size(1e-3 / 8)  # a loop
    looped = jax.jit(run(5e-4))(ctrl)  # 2 steps per sample
    one_per_sample = jax.jit(run(5e-4, sample_dt=5e-4))(ctrl)
    assert_tree_allclose(looped.obs, one_per_sample.obs, rtol=1e-12, atol=1e-12)


def test_a_tableau_whose_stages_read_several_before_is_unrolled(plant, model, reference, gains):
    """Tsit5's stages read all the stages before them: its fixed steps are unrolled,
    continuous and sampled, and agree with RK4's to the methods' error at 1 ms on the
    smoothed law (9e-8 rad, 1e-4 N m; a stage lost or misplaced would be orders more);
    the observation is the first stage's."""
    import diffrax

    ctrl = aj.ARFBL(model, gains, switching=SMOOTH)
    for loop in (None, aj.Loop(control_dt=1e-3)):
        runs = [
            jax.jit(
                lambda c, solver=solver: aj.simulate(
                    plant, c, reference, t1=0.05, loop=loop, integrator=aj.Integrator(solver=solver)
                )
            )(ctrl)
            for solver in (None, diffrax.Tsit5())
        ]
        np.testing.assert_allclose(runs[1].obs.q, runs[0].obs.q, rtol=0, atol=1e-6)
        np.testing.assert_allclose(runs[1].obs.tau, runs[0].obs.tau, rtol=0, atol=1e-3)
        np.testing.assert_allclose(runs[1].obs.e[0], runs[0].obs.e[0], rtol=0, atol=1e-15)


def test_sliding_surfaces_match_finite_differences(monkeypatch, plant, model, reference, gains):
    """The terms that locate the hard law's sliding surfaces (the rho direction by its
    own JVP, the flow direction by a linearisation) against central differences of the
    closed loop's observation, at a state off the boundary layer (||z|| > eps)."""
    ctrl = aj.ARFBL(model, gains).for_step(1e-3)
    seen = []
    rho_dot = aj.ARFBL.rho_dot
    monkeypatch.setattr(aj.ARFBL, "rho_dot", lambda self, *a: seen.append(a[-1]) or rho_dot(self, *a))
    t, q, qdot, rho = 0.3, jnp.array([0.2, -0.4]), jnp.array([0.5, 1.5]), 4.0
    (_, qdd, _), _ = aj.closed_loop(t, (q, qdot, jnp.asarray(rho)), plant, ctrl, reference)

    def at(h_flow, h_rho):
        """(V_dot, ||z||, the surfaces) a step h_flow along the flow, h_rho along rho."""
        y = (q + h_flow * qdot, qdot + h_flow * qdd, jnp.asarray(rho + h_rho))
        _, obs = aj.closed_loop(t + h_flow, y, plant, ctrl, reference)
        return float(obs.V_dot), float(obs.z_norm), seen[-1]

    v_dot, z_norm, surfaces = at(0.0, 0.0)
    assert z_norm > ctrl.eps and abs(float(surfaces.vdot_slope)) > 0
    h = 1e-6
    diff = lambda f: (f(h) - f(-h)) / (2 * h)
    expected = {
        "vdot_slope": diff(lambda s: at(0.0, s)[0]),
        "z_rate": diff(lambda s: at(s, 0.0)[1]),
        "z_rate_slope": diff(lambda s: float(at(0.0, s)[2].z_rate)),
        "vdot_rate": diff(lambda s: at(s, 0.0)[0]),
        "z_rate_rate": diff(lambda s: float(at(s, 0.0)[2].z_rate)),
    }
    for name, value in expected.items():
        assert float(getattr(surfaces, name)) == pytest.approx(value, rel=1e-5, abs=1e-8), name


def test_initial_rho(plant, model, reference, gains):
    sol = jax.jit(lambda r0: aj.simulate(plant, aj.ARFBL(model, gains, rho0=r0), reference, t1=0.1))(5.0)
    rho = np.asarray(sol.obs.rho)
    assert rho[0] == 5.0 and np.all(np.diff(rho) >= 0)  # eq. 15 never decreases rho
    with pytest.raises(ValueError, match="rho0"):
        aj.ARFBL(model, gains, rho0=-1.0)
