import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import batched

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


@pytest.mark.parametrize("kp, p, eps, dt", [(100.0, 1000.0, 0.5, 1e-3), (50.0, 10.0, 0.2, 2.5e-4)])
def test_rfbl_rho_limit_is_where_rk4_turns_unstable_in_the_layer(kp, p, eps, dt):
    """Inside the layer RFBL's closed loop is, per joint, ``edd = -kp e - kd ed - (rho /
    eps) z`` with ``z = Q_ev e + Q_vv ed``: one RK4 step of it has spectral radius at most
    1 just below the limit and above 1 just above it."""
    gains = aj.Gains.default(kp=kp, p=p)
    limit = float(aj.rfbl_rho_limit(gains, eps, dt))
    Q = np.asarray(gains.Q())
    kd, q_ev, q_vv = float(gains.kd[0]), Q[0, 2], Q[2, 2]

    def radius(rho):
        g = rho / eps
        A = dt * np.array([[0.0, 1.0], [-(kp + g * q_ev), -(kd + g * q_vv)]])
        step = sum(np.linalg.matrix_power(A, k) / math.factorial(k) for k in range(5))
        return max(abs(np.linalg.eigvals(step)))

    assert radius(0.995 * limit) <= 1 < radius(1.005 * limit)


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
    [
        ({"k_rho": -1.0}, "k_rho"),
        ({"eps": 0.0}, "eps"),
        ({"eps1": -0.1}, "eps1"),
        ({"relaxation": 0.0}, "relaxation"),
        ({"sliding": "exact"}, "sliding"),
        ({"decrease": "leakage"}, "decrease"),
        ({"sigma": -1.0}, "sigma"),
        ({"k_dec": -1.0}, "k_dec"),
        ({"gamma": 0.0}, "gamma"),
        ({"gamma": 1.5}, "gamma"),
        ({"rho_min": -1.0}, "rho_min"),
        ({"bounce_steps": -1.0}, "bounce_steps"),
        ({"stiff_limit": -1.0}, "stiff_limit"),
    ],
)
def test_arfbl_rejects_out_of_range(model, gains, kwargs, field):
    with pytest.raises(ValueError, match=field):
        aj.ARFBL(model, gains, **kwargs)
    with pytest.raises(ValueError, match="k must be > 0"):
        aj.SlidingMode(model, gains, k=0.0)


def test_switching_rejects_bad_values():
    with pytest.raises(ValueError, match="law"):
        aj.Switching("fuzzy")
    with pytest.raises(ValueError, match="temperature"):
        aj.Switching("smooth", 0.0)


def test_relaxation_is_half_the_integrators_step_unless_given(plant, model, gains, reference):
    """ARFBL's relaxation left unset is half the step of the integrator that runs it:
    at dt = 0.25 ms the equivalent treatment's run is that of relaxation = 0.125 ms,
    bit for bit."""
    integrator = aj.Integrator(dt=2.5e-4, save_dt=1e-2)
    run = jax.jit(lambda c: aj.simulate(plant, c, reference, t1=0.05, integrator=integrator).obs.rho)
    arfbl = lambda **kw: aj.ARFBL(model, gains, sliding="equivalent", **kw)
    np.testing.assert_array_equal(run(arfbl()), run(arfbl(relaxation=1.25e-4)))
    assert not np.array_equal(run(arfbl()), run(arfbl(relaxation=5e-4)))
    assert float(aj.ARFBL(model, gains).for_step(1e-3).relaxation) == 5e-4


def test_equivalent_rate_follows_the_sliding_faces(model, gains):
    ctrl = aj.ARFBL(model, gains, k_rho=1000.0, eps=0.5, relaxation=1e-3)
    f = lambda V_dot, z_norm, **terms: float(
        ctrl.rho_dot(
            0.0,
            jnp.asarray(V_dot),
            jnp.asarray(z_norm),
            aj.Surfaces(
                **{
                    "vdot_slope": -2.0,
                    "z_rate": 0.0,
                    "z_rate_slope": -1.0,
                    "vdot_rate": 0.0,
                    "z_rate_rate": 0.0,
                    **terms,
                }
            ),
        )
    )
    assert ctrl.uses_slopes
    assert f(5.0, 0.7) == 1000.0  # far below the V face, outside the layer: k_rho
    assert f(-5.0, 0.7) == 0.0  # above it: frozen
    # Above it and rising fast: still frozen, as eq. 15 says (a rate anticipating the
    # face, clipped at 0, pumped rho up where dV_dot/dt oscillates at the 1 ms step).
    assert f(-0.04, 0.7, vdot_rate=1e3) == 0.0
    assert f(5.0, 0.3, z_rate=50.0) == 0.0  # inside the layer: frozen, whatever z does
    # On the V face, rho grows at the rate that keeps V_dot there: -vdot_rate / slope.
    assert f(0.0, 0.7, vdot_rate=4.0) == pytest.approx(2.0)
    assert f(0.0, 0.7, vdot_rate=-4.0) == 0.0  # V_dot leaving downward: no growth
    # On the face ||z|| = eps with V_dot > 0: the rate that keeps d||z||/dt at 0.
    assert f(5.0, 0.5, z_rate_rate=3.0) == pytest.approx(3.0)
    # A face whose slope is not negative falls back to its indicator.
    assert f(1e-3, 0.7, vdot_slope=0.5) == 1000.0
    # The pointwise law and the smoothed law read the indicators only.
    assert not aj.ARFBL(model, gains, sliding="pointwise").uses_slopes
    assert not aj.ARFBL(model, gains, switching=aj.Switching("smooth")).uses_slopes


def _time_outside_by_steps(span, y0, v0, inner, outer, n=20_000):
    """The time above 0 of ``y'' = outer`` (``y > 0``), ``inner`` (else), and the
    number of crossings of 0, by small semi-implicit Euler steps, for arrays of cases."""
    h = span / n
    y, v = y0.copy(), v0.copy()
    above, crossings = np.zeros_like(y0), np.zeros_like(y0)
    for _ in range(n):
        v = v + h * np.where(y > 0, outer, inner)
        y_next = y + h * v
        crossed = (y > 0) != (y_next > 0)
        # the fraction of this step above 0, the crossing located linearly
        frac = np.where(crossed, np.where(y > 0, y, y_next) / (np.abs(y) + np.abs(y_next)), (y > 0) * 1.0)
        above, crossings, y = above + h * frac, crossings + crossed, y_next
    return above, crossings


def test_time_outside_solves_the_switched_parabola():
    """The hard law's z face within a step: ``||z||^2 - eps^2`` accelerates by
    ``outer`` outside the layer (where rho grows) and ``inner`` inside.  Up to the end
    of the first full bounce after the first crossing (the third crossing) the closed
    form gives the time spent outside over a 1 ms span, against small steps, for
    single crossings and excursions out and back; later bounces count at their mean
    fraction ``inner / (inner - outer)``, so that the result is off by less than one
    excursion (their phase is not resolved)."""
    from arfbl_jax.controllers._controllers import _Excursions

    _time_outside = lambda span, *a: _Excursions.of(*a).time_above(span)
    rng = np.random.default_rng(0)
    n = 300
    y0 = rng.uniform(-1e-3, 1e-3, n) * rng.choice([1.0, 1e-3], n)
    v0 = rng.uniform(-2.0, 2.0, n) * rng.choice([1.0, 1e-2], n)
    inner, outer = rng.uniform(-3e3, 3e3, n), rng.uniform(-3e3, 3e3, n)
    exact = np.asarray(batched(lambda *a: _time_outside(1e-3, *a))(*map(jnp.asarray, (y0, v0, inner, outer))))
    stepped, crossings = _time_outside_by_steps(1e-3, y0, v0, inner, outer)
    resolved = crossings <= 2
    # 0.5 % of the span: the steps locate a crossing to O(h)
    np.testing.assert_allclose(exact[resolved], stepped[resolved], atol=5e-6)
    assert np.all((exact >= 0) & (exact <= 1e-3))
    middle = (exact > 1e-5) & (exact < 0.99e-3)
    assert np.sum(resolved & middle & (crossings == 2)) > 10 and np.sum(~resolved) > 10  # both regimes seen
    # Many bounces: within one excursion out of the layer, 2 |v| / |outer| at the speed
    # of the first crossing (at most |v0| + |inner or outer| * span).
    excursion = 2 * (np.abs(v0) + 3e3 * 1e-3) / np.abs(outer)
    assert np.all(np.abs(exact - stepped)[~resolved] < excursion[~resolved] + 5e-6)
    fraction = float(_time_outside(1.0, jnp.asarray(1e-9), jnp.asarray(0.0), jnp.asarray(2e3), jnp.asarray(-6e3)))
    assert fraction == pytest.approx(0.25, rel=1e-3)


def test_a_fast_bounce_is_told_from_an_excursion():
    """The switched treatment follows the equivalent rate where ``||z||^2 - eps^2``
    bounces on 0 in cycles shorter than the span: ``2 v (1 / |outer| + 1 / inner)``
    at the speed ``v`` with which it crosses, from the state's start inside or out."""
    from arfbl_jax.controllers._controllers import _Excursions

    fast = lambda y0, v0, inner, outer, span: bool(
        _Excursions.of(*map(jnp.asarray, (y0, v0, inner, outer))).bounces_within(span)
    )
    assert fast(0.0, 0.3, 2e3, -6e3, 1e-3)  # a cycle of 0.4 ms
    assert not fast(0.0, 3.0, 2e3, -6e3, 1e-3)  # 4 ms
    assert fast(-1e-4, 0.0, 2e3, -6e3, 1e-3) and not fast(-1e-4, 0.0, 2e3, -6e3, 5e-4)  # crosses at 0.63: 0.84 ms
    assert fast(1e-4, 0.0, 2e3, -6e3, 2e-3) and not fast(1e-4, 0.0, 2e3, -6e3, 1e-3)  # crosses at 1.1: 1.46 ms
    assert not fast(0.0, 1e-3, -2e3, -6e3, 1e-3)  # no drift outward: an excursion, not a bounce
    assert not fast(0.0, 1e-3, 2e3, 6e3, 1e-3)  # growth does not push it back: no bounce


@pytest.mark.slow
def test_the_switched_plan_is_set_aside_where_the_layer_is_stiff(plant, model, gains, reference):
    """An unmodelled 2 kg payload drives rho to about 90, where the boundary layer's
    feedback (rate rho Q_vv / eps, about 4.5 per 1 ms step) makes the fixed step chatter
    on the face ||z|| = eps.  There the plan's local model, affine in time over the step,
    does not hold: planned regardless (stiff_limit out of reach), rho runs away; set
    aside, rho(1 s) is within 5 % of the 0.25 ms run (the 1 ms step's own error there)."""
    run = lambda dt, **kw: (
        aj.simulate(
            plant.with_payload(2.0),
            aj.ARFBL(model, gains, **kw),
            reference,
            t1=1.0,
            integrator=aj.Integrator(dt=dt, save_dt=1.0),
        ).metrics.final_rho
    )
    dt, eps = 1e-3, float(aj.ARFBL(model, gains).eps)
    fine = float(run(dt / 4))
    assert fine * float(gains.Q()[2, 2]) / eps * dt > 4  # the layer's rate, per step
    assert float(run(dt, sliding="switched")) == pytest.approx(fine, rel=0.05)
    assert float(run(dt, sliding="switched", stiff_limit=1e9)) > 2 * fine


@pytest.mark.slow
@pytest.mark.parametrize("kw", [dict(sigma=2.0), dict(k_dec=5.0, gamma=0.5)], ids=["leakage", "layer"])
def test_switched_decreasing_laws_follow_the_fine_step(plant, gains, reference, kw):
    """The laws in which rho decreases, with the switched treatment (the decay planned
    from its rate at each step's start): at 1 ms rho(T) within 0.2 % and q within 5e-4
    rad of the pointwise law at 0.1 ms, as the equivalent treatment is (a halved model,
    rho grows to about 55)."""
    model = plant.scaled(m1=0.5, m2=0.5, I1=0.5, I2=0.5)
    run = lambda sliding, dt: aj.simulate(
        plant,
        aj.ARFBL(model, gains, decrease=True, sliding=sliding, **kw),
        reference,
        t1=2.0,
        integrator=aj.Integrator(dt=dt, sample_dt=1e-3, save_dt=1e-2),
    )
    fine = run("pointwise", 1e-4)
    for sliding in ("switched", "equivalent"):
        sol = run(sliding, 1e-3)
        assert float(sol.obs.rho[-1]) == pytest.approx(float(fine.obs.rho[-1]), rel=2e-3)
        assert float(jnp.max(jnp.abs(sol.obs.q - fine.obs.q))) < 5e-4


def test_decreasing_laws_pointwise(model, gains):
    """The laws' right-hand sides, case by case (hard law): growth outside the layer
    while V_dot >= -eps1; the layer law's decay only inside gamma eps with V falling,
    and rho frozen in the band between."""
    kw = dict(k_rho=100.0, eps=1.0, eps1=0.1, rho_min=1.0)
    leak = aj.ARFBL(model, gains, decrease=True, sigma=2.0, **kw)
    layer = aj.ARFBL(model, gains, decrease=True, k_dec=3.0, gamma=0.5, **kw)
    rho = jnp.asarray(5.0)
    cases = {  # (V_dot, ||z||): (leakage, layer)
        (0.0, 2.0): (100.0 - 8.0, 100.0),  # outside, V not falling: growth
        (-1.0, 2.0): (-8.0, 0.0),  # outside, V falling
        (-1.0, 0.7): (-8.0, 0.0),  # in the band: frozen
        (-1.0, 0.3): (-8.0, -12.0),  # deep inside, V falling: decay
        (0.0, 0.3): (-8.0, 0.0),  # deep inside, V not falling
    }
    both = aj.ARFBL(model, gains, decrease=True, sigma=2.0, k_dec=3.0, gamma=0.5, **kw)
    for (V_dot, z), (want_leak, want_layer) in cases.items():
        args = (rho, jnp.asarray(V_dot), jnp.asarray(z))
        assert float(leak.rho_dot(*args)) == want_leak
        assert float(layer.rho_dot(*args)) == want_layer
        growth = float(aj.ARFBL(model, gains, **kw).rho_dot(*args))
        assert float(both.rho_dot(*args)) == want_leak + want_layer - growth  # the decays add


@pytest.fixture(scope="module")
def runs():
    @eqx.filter_jit
    def run(controller, t1=1.0):
        exp = aj.Experiment()
        plant, reference = exp.make_plant(), exp.make_reference()
        return aj.simulate(plant, controller, reference, t1=t1)

    return run


def test_decreasing_laws_at_rate_zero_are_the_papers(model, gains, runs):
    """Bit for bit, on the paper's hard law.  (Under the smoothed law XLA fuses the
    sigmoids with the zero decay term into other loops, whose vectorised exp rounds
    differently: equal to about 1e-15 only.)"""
    paper = runs(aj.ARFBL(model, gains))
    assert float(paper.metrics.final_rho) > 0
    for kw in ({"sigma": 0.0}, {"k_dec": 0.0, "sigma": 0.0, "gamma": 0.9}):
        other = runs(aj.ARFBL(model, gains, rho_min=0.5, decrease=True, **kw))
        np.testing.assert_array_equal(other.obs.q, paper.obs.q)
        np.testing.assert_array_equal(other.obs.rho, paper.obs.rho)


def test_leakage_decays_exponentially_when_tracking_is_exact(plant, gains, runs):
    """An exact model keeps xi = 0 inside the layer, where nothing grows: the leakage
    law is then rho_dot = -sigma (rho - rho_min), solved by an exponential."""
    ctrl = aj.ARFBL(plant, gains, decrease=True, sigma=2.0, rho_min=1.0, rho0=5.0)
    sol = runs(ctrl)
    want = 1.0 + 4.0 * np.exp(-2.0 * np.asarray(sol.ts))
    np.testing.assert_allclose(np.asarray(sol.obs.rho), want, rtol=1e-10)


def test_sliding_mode_gain_decides_whether_xi_reaches_the_layer(model, gains, runs):
    """A fixed gain above ||eta|| on the trajectory brings ||z|| into the boundary
    layer (experiment 1's setup); one far below does not.  One program: k is traced."""
    m = {k: runs(aj.SlidingMode(model, gains, k=k, eps=0.5), t1=4.0).metrics for k in (0.5, 50.0)}
    assert float(m[50.0].max_z_ss) < 0.5 < float(m[0.5].max_z_ss)
    assert float(m[50.0].ss_rms) < 0.2 * float(m[0.5].ss_rms)
    assert float(m[50.0].final_rho) == 50.0


def test_decreasing_laws_share_one_program(model, gains):
    """The rates are traced: leakage, the layer law and their sum are one program."""
    exp = aj.Experiment().replace(run={"t1": 0.1})
    plant, reference = exp.make_plant(), exp.make_reference()
    run = eqx.filter_jit(eqx.debug.assert_max_traces(lambda c: aj.simulate(plant, c, reference, t1=0.1), max_traces=1))
    for kw in ({"sigma": 1.0}, {"k_dec": 2.0, "gamma": 0.3}, {"sigma": 1.0, "k_dec": 2.0}):
        run(aj.ARFBL(model, gains, decrease=True, **kw))
