"""A controller written outside the package, through every entry point: simulate, the
sampled loop, float32, the command line (simulate with plugins, sweep with its own
parameter as a grid axis, tune, report); and registrations that must be refused."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from helpers import batched

import arfbl_jax as aj
from arfbl_jax._cli import main


class PDGravity(aj.AbstractController):
    """PD plus gravity compensation with the model's gravity torques: no state."""

    model: aj.AbstractModel
    gains: aj.Gains
    scale: jax.Array = eqx.field(converter=jnp.asarray)

    def init_state(self, n_joints):
        return ()

    def torque(self, state, s):
        return self.model.g(s.q) + self.scale * (self.gains.kp * s.e + self.gains.kd * s.edot), ()


class IntegralPD(aj.AbstractController):
    """PID with the error's integral as the state: its rate is e."""

    gains: aj.Gains
    ki: jax.Array = eqx.field(converter=jnp.asarray)

    def init_state(self, n_joints):
        return jnp.zeros(n_joints)

    def torque(self, integral, s):
        return self.gains.kp * s.e + self.gains.kd * s.edot + self.ki * integral, s.e

    def diagnostics(self, integral, s, tau, response):
        return {"integral_norm": jnp.sqrt(jnp.sum(integral**2))}


class KinkedPD(aj.AbstractController):
    """PD plus ``20 x``, with a state ``x = c (t - t_k)^+`` (a kink at ``t_k``): its
    rate is ``c`` after ``t_k``.  ``mode``: ``"planned"``, the state planned over each
    step in closed form; ``"sampled"``, the integrator's stages sample the rate;
    ``"clock"``, ``x`` read from the time (the state unused): a torque with a kink in
    time, which small steps integrate to O(h^2)."""

    gains: aj.Gains
    c: jax.Array = eqx.field(converter=jnp.asarray)
    mode: str = eqx.field(default="sampled", static=True)
    t_k: float = 0.1234567

    def init_state(self, n_joints):
        return jnp.zeros(n_joints)

    def torque(self, x, s):
        if self.mode == "clock":
            x = self.c * jnp.maximum(s.t - self.t_k, 0.0)
        tau = self.gains.kp * s.e + self.gains.kd * s.edot + 20.0 * x
        return tau, jnp.where(s.t > self.t_k, self.c, 0.0)

    def diagnostics(self, x, s, tau, response):
        return {"_t": s.t}

    @property
    def plans_steps(self):
        return self.mode == "planned"

    def plan_step(self, x, diagnostics, slopes, dt, offsets):
        a = self.t_k - diagnostics["_t"]  # the kink's time after the step's start
        g = lambda u: jnp.maximum(u - a, 0.0)  # (tau - a)^+, with antiderivatives g^2/2, g^3/6
        at = lambda tau: x + self.c * (g(tau) - g(0.0))
        times = jnp.append(offsets, dt)
        integral = self.c * ((g(dt) ** 2 - g(0.0) ** 2) / 2 - dt * g(0.0))
        moment = self.c * ((g(dt) ** 3 - g(0.0) ** 3) / 6 - dt * g(0.0) ** 2 / 2 - dt**2 / 2 * g(0.0))
        states = jax.vmap(at)(times)
        return aj.StepPlan(states[:-1], states[-1], integral, moment)


def test_a_planned_state_is_integrated_through_its_kinks(plant, gains, reference):
    """A user's state with a kink inside a 1 ms step, against the kink read from the
    clock at 10 us: planned in closed form, the 1 ms run is 1.7e-7 rad off, closer
    than RK4 at 1 ms integrates the same kink read from the clock (8.3e-7); sampling
    the rate at the stages is 4.9e-4 rad off.  The plan's vector state takes the
    loop's general path."""
    c = jnp.array([40.0, -25.0])
    run = lambda ctrl, dt: aj.simulate(plant, ctrl, reference, t1=0.2, integrator=aj.Integrator(dt=dt, save_dt=1e-2))
    fine = run(KinkedPD(gains, c, "clock"), 1e-5)
    err = lambda mode: float(jnp.max(jnp.abs(run(KinkedPD(gains, c, mode), 1e-3).obs.q - fine.obs.q)))
    planned, sampled, clock = err("planned"), err("sampled"), err("clock")
    print("q error at 1 ms: planned", planned, "sampled", sampled, "clock", clock)
    assert planned < clock / 2 and sampled > 1000 * planned


class SetAside(KinkedPD):
    def plan_step(self, x, diagnostics, slopes, dt, offsets):
        return super().plan_step(x, diagnostics, slopes, dt, offsets)._replace(planned=jnp.asarray(True))


def test_a_plan_set_aside_needs_slopes(plant, gains, reference):
    """Where a plan does not hold, the stages follow the response rate with its Slopes:
    a controller without them is told so, by name."""
    with pytest.raises(ValueError, match="SetAside.*uses_slopes"):
        aj.simulate(plant, SetAside(gains, jnp.zeros(2), "planned"), reference, t1=0.01)


# A module of the user's, next to their spec: it registers the controller defined above
# (tests/ is on sys.path).
PLUGIN = """
import arfbl_jax as aj
from test_extending import PDGravity

aj.register_controller(
    "pd_plugin",
    lambda model, gains, p: PDGravity(model, gains, p["scale"]),
    {"scale": aj.Param(1.0, 0.0, 10.0, "the PD term's scale", low_open=True)},
    doc="PD plus gravity compensation",
)
"""


@pytest.fixture(scope="module")
def registered():
    entry = aj.register_controller(
        "pd_gravity_test",
        lambda model, gains, p: PDGravity(model, gains, p["scale"]),
        {"scale": aj.Param(1.0, 0.0, 10.0, "the PD term's scale", low_open=True)},
    )
    yield entry
    aj.unregister_controller("pd_gravity_test")


@pytest.fixture(scope="module")
def run():
    return eqx.filter_jit(lambda plant, ctrl, ref, loop=None: aj.simulate(plant, ctrl, ref, t1=0.5, loop=loop))


def test_user_controller_runs_and_is_what_it_says(plant, model, gains, reference, run):
    ctrl = PDGravity(model, gains, 1.0)
    sol = run(plant, ctrl, reference)
    assert int(sol.status) == 0 and float(sol.metrics.ss_rms) < 0.2
    # The recorded torque is the law's at the recorded state (the reference's qdot^d
    # minus edot is the state's velocity).
    qdot = batched(reference)(sol.ts)[1] - sol.obs.edot
    want = batched(lambda q, e, ed: model.g(q) + gains.kp * e + gains.kd * ed)(sol.obs.q, sol.obs.e, sol.obs.edot)
    np.testing.assert_allclose(sol.obs.tau, want, rtol=1e-12, atol=1e-12)
    assert np.all(np.isfinite(qdot))
    # No rho, no ||z||: the metrics that read them are NaN, the others are not.
    assert sol.obs.diagnostics == {} and np.isnan(float(sol.metrics.final_rho))
    assert np.isnan(float(sol.metrics.max_z_ss)) and np.isfinite(float(sol.metrics.tv_per_s))
    # A stronger PD term tracks better: the law acts.
    assert float(run(plant, PDGravity(model, gains, 4.0), reference).metrics.ss_rms) < float(sol.metrics.ss_rms)


def test_user_state_and_diagnostics_in_both_loops(plant, gains, reference, run):
    ctrl = IntegralPD(gains, 50.0)
    cont = run(plant, ctrl, reference)
    integral = np.asarray(cont.obs.integral_norm)
    # The state integrates e: its norm at the end against the trapezoid of the saved e.
    e = np.asarray(cont.obs.e)
    trapz = np.sqrt(np.sum(np.trapezoid(e, np.asarray(cont.ts), axis=0) ** 2))
    assert integral[0] == 0.0 and integral[-1] == pytest.approx(trapz, rel=0.05)
    sampled = run(plant, ctrl, reference, aj.Loop(control_dt=1e-3))
    assert int(sampled.status) == 0
    np.testing.assert_allclose(sampled.obs.integral_norm, integral, rtol=0.05, atol=1e-4)
    f32 = aj.simulate(plant, ctrl, reference, t1=0.5, integrator=aj.Integrator(precision="float32"))
    np.testing.assert_allclose(f32.obs.q, cont.obs.q, atol=1e-4)


def test_registered_controller_builds_from_settings(registered, model):
    exp = aj.Experiment.from_dict({"run": {"controller": "pd_gravity_test"}, "controller": {"scale": 2.5}})
    ctrl = exp.make_controller(model)
    assert isinstance(ctrl, PDGravity) and float(ctrl.scale) == 2.5
    assert float(exp.make_params().scale) == 2.5
    with pytest.raises(aj.ConfigError, match=r"controller.scale: must be in \(0, 10\]"):
        aj.Experiment.from_dict({"run": {"controller": "pd_gravity_test"}, "controller": {"scale": 20.0}})
    with pytest.raises(aj.ConfigError, match="unknown key controller.scal;"):
        aj.Experiment.from_dict({"controller": {"scal": 2.0}})
    with pytest.raises(aj.ConfigError, match="run.controller: unknown controller 'pd_gravity'"):
        aj.Experiment.from_dict({"run": {"controller": "pd_gravity"}})


def test_bad_registrations_are_refused(registered):
    factory = lambda model, gains, p: PDGravity(model, gains, 1.0)
    with pytest.raises(ValueError, match="'pd_gravity_test' is already registered"):
        aj.register_controller("pd_gravity_test", factory)
    with pytest.raises(ValueError, match="'nobox'.*parameter 'k' needs a default, low and high"):
        aj.register_controller("nobox", factory, {"k": aj.Param(1.0, None, None)})
    with pytest.raises(ValueError, match="'outside'.*default 20.0 is not in \\[0, 10\\]"):
        aj.register_controller("outside", factory, {"k": aj.Param(20.0, 0.0, 10.0)})
    with pytest.raises(ValueError, match="'clash'.*'kp' is not a free parameter name"):
        aj.register_controller("clash", factory, {"kp": aj.Param(1.0, 0.0, 10.0)})
    with pytest.raises(ValueError, match="'needy'.*unknown need 'plant'"):
        aj.register_controller("needy", factory, needs=("plant",))
    assert {"nobox", "outside", "clash", "needy"}.isdisjoint(aj.registered_controllers())
    aj.register_controller("not_a_controller", lambda model, gains, p: "tau = 0")
    try:
        exp = aj.Experiment.from_dict({"run": {"controller": "not_a_controller"}})
        with pytest.raises(ValueError, match="'not_a_controller': its factory returned str"):
            exp.make_controller(aj.RRArm())
    finally:
        aj.unregister_controller("not_a_controller")


@pytest.mark.slow
def test_plugin_controller_through_the_command_line(tmp_path, capsys):
    (tmp_path / "my_controllers.py").write_text(PLUGIN)
    head = '[run]\nplugins = ["my_controllers"]\ncontroller = "pd_plugin"\nt1 = 0.3\n[controller]\nscale = 2.0\n'
    (tmp_path / "run.toml").write_text(head)
    assert main(["simulate", str(tmp_path / "run.toml"), "--out", str(tmp_path / "run.nc")]) == 0
    assert xr.open_dataset(tmp_path / "run.nc").attrs["config_controller_scale"] == 2.0
    assert main(["controllers", "--plugins", "my_controllers"]) == 0
    assert "pd_plugin: PD plus gravity compensation" in capsys.readouterr().out

    sweep = textwrap.dedent("""
        [sweep]
        trajectories = 16
        batch = 8
        controllers = ["pd_plugin", "fbl"]
        perturbation_delta = 0.2
        [grid]
        scale = [0.5, 2.0]
        [base.run]
        plugins = ["my_controllers"]
        t1 = 0.3
    """)
    (tmp_path / "sweep.toml").write_text(sweep)
    assert main(["sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "store")]) == 0
    ds = aj.open_sweep(tmp_path / "store")
    pd = ds["controller"].values.astype(str) == "pd_plugin"
    assert pd.sum() == 8 and set(ds["scale"].values[pd]) == {0.5, 2.0}
    # The stronger PD term tracks better on the same draws.
    weak, strong = (ds["ss_rms"].values[pd & (ds["scale"].values == s)] for s in (0.5, 2.0))
    assert np.all(strong < weak)
    assert main(["report", str(tmp_path / "store"), "--out", str(tmp_path / "report")]) == 0
    assert "pd_plugin" in (tmp_path / "report" / "summary.md").read_text()
    # Another process, elsewhere: the report imports the plugin from where the sweep did
    # (its own import of test_extending comes from PYTHONPATH).
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    cli = [sys.executable, "-m", "arfbl_jax._cli", "report", str(tmp_path / "store"), "--out", "report"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    done = subprocess.run(cli, cwd=elsewhere, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "pd_plugin" in (elsewhere / "report" / "summary.md").read_text()

    tune = textwrap.dedent("""
        [tune]
        parameters = ["scale"]
        linear = ["scale"]  # its box [0, 10] starts at 0: not a log-space box
        method = ["gradient", "random"]
        budget = 8
        population = 4
        train_trajectories = 2
        check_trajectories = 2
        test_trajectories = 4
        steps = 3
        [base.run]
        plugins = ["my_controllers"]
        controller = "pd_plugin"
        t1 = 0.3
    """)
    (tmp_path / "tune.toml").write_text(tune)
    assert main(["tune", str(tmp_path / "tune.toml"), "--out", str(tmp_path / "tuned")]) == 0
    ev = json.loads((tmp_path / "tuned" / "evaluation.json").read_text())
    assert set(ev["methods"]) == {"gradient", "random"}
    assert "scale" in ev["parameters"]["gradient 0"]
