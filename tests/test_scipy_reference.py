"""The package's ARFBL against an independent SciPy simulation of the hard law."""

import numpy as np
import pytest
from scipy_hard_law import HardARFBL

import arfbl_jax as aj

pytestmark = pytest.mark.usefixtures("strict_promotion")

T1 = 1.0


def _params(arm):
    names = ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2")
    return {**{k: float(getattr(arm, k)) for k in names}, "g": float(arm.gravity)}


@pytest.fixture(scope="module")
def case(plant, reference, gains):
    # Model masses and inertias halved: rho must grow to ~66 through growing and
    # sliding phases, which exercises every mode of the hard law.
    model = plant.scaled(m1=0.5, m2=0.5, I1=0.5, I2=0.5)
    ref = HardARFBL(
        _params(plant),
        _params(model),
        reference.omega,
        float(reference.amplitude),
        100.0,
        20.0,
        gains.Q(),
        1000.0,
        0.5,
        0.0,
    )
    ts = np.arange(0, int(T1 / 1e-2) + 1) * 1e-2
    qd0, vd0, _ = ref.ref(0.0)
    x, rho, segments = ref.simulate(np.concatenate([qd0, vd0]), T1, ts)
    return model, ts, x, rho, segments


def test_fixed_step_hard_law_matches_scipy(plant, reference, gains, case):
    model, ts, x, rho, segments = case
    assert segments > 3 and np.all(np.isfinite(x))
    assert rho[-1] > 30  # the adaptation really happened
    sol = aj.simulate(plant, aj.ARFBL(model, gains), reference, t1=T1)
    np.testing.assert_allclose(sol.ts, ts, atol=1e-12)
    assert np.max(np.abs(np.asarray(sol.obs.q) - x[:, :2])) < 1e-3
    assert np.max(np.abs(np.asarray(sol.obs.rho) - rho)) < 0.02 * rho[-1]


def test_smoothed_law_converges_to_scipy_hard_law(plant, reference, gains, case):
    model, ts, x, rho, _ = case
    errors = []
    for temperature in (0.3, 0.1, 0.03):
        ctrl = aj.ARFBL(model, gains, switching=aj.Switching("smooth", temperature))
        sol = aj.simulate(
            plant,
            ctrl,
            reference,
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
