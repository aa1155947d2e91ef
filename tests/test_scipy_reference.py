"""The package's ARFBL against an independent SciPy simulation of the hard law."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy_hard_law import HardARFBL

import arfbl_jax as aj

pytestmark = pytest.mark.usefixtures("strict_promotion")

T1 = 1.0
TS = np.arange(0, int(T1 / 1e-2) + 1) * 1e-2


def _params(arm):
    names = ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2")
    return {**{k: float(getattr(arm, k)) for k in names}, "g": float(arm.gravity)}


def _scipy(plant, model, ref, gains, e0=0.0, max_step=np.inf):
    """The SciPy solution of the hard law at TS: (states, rho, segments)."""
    law = HardARFBL(
        _params(plant),
        _params(model),
        ref.omega,
        float(ref.amplitude),
        100.0,
        20.0,
        gains.Q(),
        1000.0,
        0.5,
        0.0,
        max_step=max_step,
    )
    qd0, vd0, _ = law.ref(0.0)
    return law.simulate(np.concatenate([np.asarray(qd0) + e0, vd0]), T1, TS)


def _cases(plant, reference):
    # Model masses and inertias halved: rho grows to ~66 through growing and sliding
    # phases on both faces.  The nominal model with e0 = 0.1: rho grows for 0.65 ms
    # only, less than one step.  A perturbed Monte-Carlo draw with its own reference.
    k_model, k_ref = jax.random.split(jax.random.key(100))
    return {
        "halved": (plant.scaled(m1=0.5, m2=0.5, I1=0.5, I2=0.5), reference, 0.0),
        "nominal-e0": (aj.nominal_model(plant), reference, 0.1),
        "draw": (aj.random_perturbation(k_model, plant, 0.2), aj.SinusoidReference.random(k_ref), 0.0),
    }


@pytest.fixture(scope="module", params=["halved", "nominal-e0", "draw"])
def case(request, plant, reference, gains):
    model, ref, e0 = _cases(plant, reference)[request.param]
    x, rho, segments = _scipy(plant, model, ref, gains, e0)
    return model, ref, e0, x, rho, segments, request.param


@eqx.filter_jit
def _simulate(plant, controller, reference, e0):
    return aj.simulate(plant, controller, reference, e0=e0, t1=T1)


def _errors(plant, controller, case):
    model, ref, e0, x, rho, *_ = case
    sol = _simulate(plant, controller, ref, jnp.asarray(e0))  # an array: one compilation
    np.testing.assert_allclose(sol.ts, TS, atol=1e-12)
    q_err = np.max(np.abs(np.asarray(sol.obs.q) - x[:, :2]))
    return q_err, abs(float(sol.obs.rho[-1]) / rho[-1] - 1)


def test_fixed_step_hard_law_matches_scipy(plant, gains, case):
    model, *_, x, rho, segments, _ = case
    assert segments >= 3 and np.all(np.isfinite(x))  # grows, then stops: at least 3 segments
    assert rho[-1] > 0.5  # the adaptation really happened
    equivalent = _errors(plant, aj.ARFBL(model, gains, sliding="equivalent"), case)
    switched = _errors(plant, aj.ARFBL(model, gains), case)  # the default
    pointwise = _errors(plant, aj.ARFBL(model, gains, sliding="pointwise"), case)
    print("q error, rho(T) relative error: equivalent", equivalent, "switched", switched, "pointwise", pointwise)
    # The sliding treatments at 1 ms: within 2e-4 rad and 1 % of rho(T).
    assert equivalent[0] < 2e-4 and equivalent[1] < 0.01
    assert switched[0] < 2e-4 and switched[1] < 0.01
    # The pointwise law stays within 1e-3 rad; its rho(T) is off by 4-53 % here.
    assert pointwise[0] < 1e-3
    assert equivalent[1] < pointwise[1]


def test_smoothed_law_converges_to_scipy_hard_law(plant, gains, case):
    model, ref, e0, x, rho, _, name = case
    if name != "halved":
        pytest.skip("one case shows the convergence")
    errors = []
    for temperature in (0.3, 0.1, 0.03):
        ctrl = aj.ARFBL(model, gains, switching=aj.Switching("smooth", temperature))
        sol = aj.simulate(
            plant,
            ctrl,
            ref,
            t1=T1,
            integrator=aj.Integrator(adaptive=True, rtol=1e-7, atol=1e-9),
        )
        assert int(sol.status) == 0
        errors.append(
            (
                np.max(np.abs(np.asarray(sol.obs.q) - x[:, :2])),
                abs(float(sol.obs.rho[-1]) - rho[-1]) / rho[-1],
            )
        )
    q_err, rho_err = np.array(errors).T
    print("q error", q_err, "rho rel error", rho_err)
    assert np.all(np.diff(q_err) < 0) and np.all(np.diff(rho_err) < 0)
    assert q_err[-1] < 1e-3


# The solver's largest step for the Monte-Carlo draws: an excursion out of the layer or
# a bounce on its face shorter than a step would be missed (1e-4 and 2.5e-5 s give the
# same rho(T) to 1e-5 on a draw of 3e4 switches; without it, that draw misses 0.5 %).
FINE = 1e-4


@pytest.fixture(scope="module")
def draw_p100(plant):
    """A Monte-Carlo draw of experiment 1 under p = 100: rho grows for 1.2 ms, slides for
    12 ms, then grows in one excursion outside the layer of 0.39 ms, shorter than a 1 ms
    step; the SciPy solution."""
    gains = aj.Gains.default(p=100.0)
    model, ref, _ = _cases(plant, None)["draw"]
    x, rho, _ = _scipy(plant, model, ref, gains, max_step=FINE)
    return gains, model, ref, x, rho


def _errors_at(plant, controller, ref, x, rho, dt):
    sol = aj.simulate(plant, controller, ref, t1=T1, integrator=aj.Integrator(dt=dt, sample_dt=1e-3, save_dt=1e-2))
    return np.max(np.abs(np.asarray(sol.obs.q) - x[:, :2])), abs(float(sol.obs.rho[-1]) / rho[-1] - 1)


@pytest.mark.slow
def test_the_hard_law_converges_to_scipy_as_the_step_shrinks(plant, draw_p100):
    """The pointwise law, which switches exactly at each stage, converges to the
    independent reference as dt shrinks (so the reference is the limit), by about the
    step's ratio each time: 5.9e-4, 5.5e-5 and 6.5e-6 rad, rho(T) 11 %, 1.0 % and
    0.12 % off at dt = 100, 25 and 6.25 us."""
    gains, model, ref, x, rho = draw_p100
    ctrl = aj.ARFBL(model, gains, sliding="pointwise")
    errors = np.array([_errors_at(plant, ctrl, ref, x, rho, dt) for dt in (1e-4, 2.5e-5, 6.25e-6)])
    print("q error, rho(T) relative error", errors)
    assert np.all(errors[1:] < errors[:-1] / 4), errors
    assert errors[-1, 0] < 2e-5 and errors[-1, 1] < 5e-3


@pytest.mark.slow
def test_the_switched_treatment_plans_a_sub_step_excursion(plant, draw_p100):
    """The last excursion out of the layer (0.39 ms) is shorter than a step: the
    switched treatment plans it within the step; the equivalent treatment's reaching
    law lands softly on the face ``||z|| = eps`` that the exact solution crosses, and
    gets +0.23 of the excursion's +0.39 in rho."""
    gains, model, ref, x, rho = draw_p100
    switched = _errors_at(plant, aj.ARFBL(model, gains, sliding="switched"), ref, x, rho, 1e-3)
    equivalent = _errors_at(plant, aj.ARFBL(model, gains, sliding="equivalent"), ref, x, rho, 1e-3)
    print("q error, rho(T) relative error: switched", switched, "equivalent", equivalent)
    assert switched[0] < 2e-4 and switched[1] < 0.01
    assert equivalent[1] > 0.05


@pytest.fixture(scope="module", params=[1000.0, 100.0], ids=["p1000", "p100"])
def monte_carlo(request, plant):
    """A dozen draws of experiment 1's Monte-Carlo distribution (models perturbed by
    U[0.8, 1.2], random references), zero initial error, and the SciPy solution of each."""
    gains = aj.Gains.default(p=request.param)
    draws = []
    for seed in range(100, 112):
        k_model, k_ref = jax.random.split(jax.random.key(seed))
        model, ref = aj.random_perturbation(k_model, plant, 0.2), aj.SinusoidReference.random(k_ref)
        x, rho, _ = _scipy(plant, model, ref, gains, max_step=FINE)
        draws.append((seed, model, ref, x, rho))
    return gains, draws


def _draw_errors(plant, gains, draws, sliding):
    return {
        seed: _errors(plant, aj.ARFBL(model, gains, sliding=sliding), (model, ref, 0.0, x, rho))
        for seed, model, ref, x, rho in draws
    }


@pytest.mark.slow
def test_the_switched_treatment_meets_the_target_on_monte_carlo_draws(plant, monte_carlo):
    gains, draws = monte_carlo
    errors = _draw_errors(plant, gains, draws, "switched")
    print("q error, rho(T) relative error by seed:", errors)
    assert all(q < 2e-4 and r < 0.01 for q, r in errors.values()), errors


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="the equivalent treatment lands softly on the face ||z|| = eps, where the exact solution "
    "crosses it: with p = 100 it misses sub-step excursions on most draws",
)
def test_the_equivalent_treatment_meets_the_target_on_monte_carlo_draws(plant, monte_carlo):
    gains, draws = monte_carlo
    errors = _draw_errors(plant, gains, draws, "equivalent")
    print("q error, rho(T) relative error by seed:", errors)
    assert all(q < 2e-4 and r < 0.01 for q, r in errors.values()), errors


@pytest.mark.slow
def test_where_the_state_bounces_fast_both_treatments_follow_its_average(plant, gains):
    """The nominal model and the second reference of ``test_vmap_equals_loop``: the
    exact solution bounces on the face ``||z|| = eps`` in periods far shorter than a
    step (about 15,000 switches in 1 s); the equivalent treatment's rate is their
    average, and the switched treatment follows it there (rho(T) about 0.01 % off for
    both)."""
    model = aj.nominal_model(plant)
    ref = aj.SinusoidReference.random(jax.random.split(jax.random.key(7), 3)[1])
    x, rho, segments = _scipy(plant, model, ref, gains, max_step=FINE)
    assert segments > 5000
    for sliding in ("equivalent", "switched"):
        q_err, rho_err = _errors(plant, aj.ARFBL(model, gains, sliding=sliding), (model, ref, 0.0, x, rho))
        print(sliding, "q error", q_err, "rho(T) relative error", rho_err)
        assert q_err < 2e-4 and rho_err < 1e-3
