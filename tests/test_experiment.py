import dataclasses
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import arfbl_jax as aj
from arfbl_jax.experiments._docs import config_markdown

ROOT = Path(__file__).parent.parent


@pytest.mark.parametrize(
    "text, key",
    [
        ("[run]\ncontroler = 'fbl'\n", "run.controler"),
        ("[gainz]\nkp = 1.0\n", "gainz"),
        ("[controller]\nk_rho = 'big'\n", "controller.k_rho"),
        ("[controller]\neps = -0.5\n", "controller.eps"),
        ("[controller]\nsigma = -1.0\n", "controller.sigma: must be in"),
        ("[controller]\ngamma = 0.0\n", "controller.gamma: must be in"),
        ("[controller]\ndecrease = 'fast'\n", "controller.decrease"),
        ("[plant]\npayload_mass = 1.0\npayload_t_on = 3.0\npayload_t_off = 2.0\n", "plant.payload_t_off: must be >="),
        ("[plant]\npayload_t_on = 3.0\n", "plant.payload_t_on: needs a payload"),
        ("[run]\ncontroller = 'pid'\n", "run.controller"),
        ("[run]\ndivergence_threshold = nan\n", "run.divergence_threshold"),
        ("[integrator]\nadaptive = 1\n", "integrator.adaptive"),
        ("[integrator]\nadaptive = true\n", "integrator.solver"),
        ("[run]\ne0 = [0.1, 0.2, 0.3]\n", "run.e0"),
        ("[reference]\nomega = [[1.0, 2.0]]\n", "reference.omega"),
        ("[reference]\nomega = [[1.0, -2.0], [1.0, 2.0]]\n", "reference.omega"),
        ("[integrator]\nsave_dt = 0.0015\n", "save_dt"),
        ("[model]\ndelta = 1.5\n", "model.delta"),
        ("[bounds]\nq = 1\n", "bounds.q"),
        ("gains = 3\n", "[gains]"),
        ("[model]\nm1 = 8.0\n", "model.m1"),
        ("[model]\nkind = 'given'\nI2 = 0.0\n", "model.I2"),
        ("[gp]\nmodel_file = 'a.npz'\ndata_file = 'b.npz'\n", "gp.model_file"),
    ],
)
def test_bad_settings_name_the_key(text, key):
    with pytest.raises(aj.ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        aj.Experiment.from_dict(tomllib.loads(text))


def test_settings_are_checked_at_construction_too():
    with pytest.raises(aj.ConfigError, match="gains.kp"):
        aj.Experiment(gains=dataclasses.replace(aj.Experiment().gains, kp=-1.0))
    assert aj.Experiment().gains == aj.Experiment.from_dict({"gains": {"kp": 100}}).gains  # 100 -> 100.0


def test_given_model_parameters(plant):
    exp = aj.Experiment.from_dict({"model": {"kind": "given", "m1": 8.5, "lc2": 0.04}})
    model = exp.make_model(plant)
    assert float(model.m1) == 8.5 and float(model.lc2) == 0.04
    assert all(float(getattr(model, k)) == float(getattr(plant, k)) for k in ("m2", "l1", "l2", "lc1", "I1", "I2"))


def test_toml_round_trip():
    exp = aj.Experiment.from_dict(
        tomllib.loads(
            "[run]\ne0 = [0.01, -0.02]\ndivergence_threshold = inf\n[reference]\nomega = [[3.5, 5.0], [4.0, 6.0]]\n"
        )
    )
    assert aj.Experiment.from_dict(tomllib.loads(exp.to_toml())) == exp
    assert exp.run.e0 == (0.01, -0.02) and exp.run.divergence_threshold == float("inf")


def test_example_config_documents_the_defaults():
    assert aj.Experiment.load(ROOT / "sweeps" / "example_run.toml") == aj.Experiment()


def test_config_reference_is_current():
    # docs/config.md is generated from the settings classes.
    assert (ROOT / "docs" / "config.md").read_text() == config_markdown()


def test_controller_factory(plant, model):
    exp = aj.Experiment()
    ctrl = exp.make_controller(model, exp.make_params(kp=49.0))
    # kd not given: critical damping, 2 sqrt(kp), also when kp comes from Params.
    np.testing.assert_allclose(ctrl.gains.kd, [14.0, 14.0])
    assert isinstance(ctrl, aj.ARFBL) and float(ctrl.k_rho) == 1000.0
    assert isinstance(exp.make_controller(model, kind="fbl"), aj.FBL)
    with pytest.raises(ValueError, match="bounds"):
        exp.make_controller(model, kind="rfbl")
    fixed_kd = aj.Experiment.from_dict({"gains": {"kd": 30.0}})
    np.testing.assert_allclose(fixed_kd.make_controller(model, fixed_kd.make_params(kp=49.0)).gains.kd, [30.0, 30.0])


def test_params_are_traced_values():
    p = aj.Experiment().make_params(e0=(0.1, 0.2))
    # The controllers' parameters stay NumPy unless traced (a known 0 selects a program).
    assert isinstance(p.e0, jnp.ndarray) and p.e0.dtype == jnp.float64
    assert isinstance(p.k_rho, np.ndarray) and p.k_rho.dtype == np.float64
    assert p.kd is None


def test_sample_step_from_toml():
    exp = aj.Experiment.from_dict({"integrator": {"dt": 5e-4, "sample_dt": 2e-3, "save_dt": 2e-2}})
    assert exp.make_integrator().sample_dt == 2e-3 and exp.make_integrator().dt == 5e-4
    with pytest.raises(aj.ConfigError, match="sample_dt"):
        aj.Experiment.from_dict({"integrator": {"dt": 3e-4}})  # 1 ms is no whole number of steps


@pytest.mark.parametrize(
    "raw, match",
    [
        ({"plant": {"robot": "panda", "m1": 3.0}}, "plant.m1: a parameter of the RR arm"),
        ({"plant": {"payload_com": [0.0, 0.0, 0.1]}}, "plant.payload_com: needs a serial-chain robot"),
        ({"plant": {"robot": "panda"}, "reference": {"amplitude": 0.5}}, "joint 'panda_joint2' would leave its limits"),
        ({"plant": {"robot": "urdf"}}, "plant.urdf: give a URDF file exactly when"),
        ({"plant": {"robot": "urdf", "urdf": "/nonexistent.urdf"}}, "plant.urdf: .*cannot read the URDF file"),
        ({"plant": {"robot": "panda"}, "gains": {"kp": [1.0, 2.0]}}, "gains.kp: expected a number or 7 values"),
        ({"plant": {"robot": "iiwa14"}, "model": {"kind": "scaled"}}, "model.kind: 'scaled' needs plant.robot = 'rr'"),
        ({"plant": {"robot": "panda", "payload_com": [0.0, 0.1]}}, "plant.payload_com: expected 3 values"),
        (
            {"gains": {"kp": 10**400}},
            r"gains.kp: expected number or list of \(number\), got 100000000000... \(401 char",
        ),
        ({"run": {"t1": -(10**400)}}, r"run.t1: -10000000000... \(402 characters\) is beyond a float"),
        ({"run": {"t1": 1e300}}, r"run.t1 / integrator.dt = 1e\+303 steps; at most 2\^31 - 1"),
        ({"integrator": {"dt": 1e-300, "sample_dt": 1e-3}}, "run.t1 / integrator.dt = 1e\\+301 steps"),
        (
            {"run": {"t1": 2e6}, "integrator": {"save_dt": 1e-3}},
            r"run.t1 = 2000000.0: the saved series of one run take",
        ),
    ],
)
def test_chain_settings_are_checked(raw, match):
    with pytest.raises(aj.ConfigError, match=match):
        aj.Experiment.from_dict(raw)


def test_chain_experiment_builds_the_unknown_payload_into_the_plant_only():
    exp = aj.Experiment.from_dict(
        {
            "plant": {"robot": "panda", "payload_mass": 0.5, "payload_com": [0.0, 0.0, 0.1], "viscous": 0.2},
            "model": {"kind": "nominal"},
            "gains": {"kp": [100.0, 100.0, 100.0, 100.0, 50.0, 50.0, 50.0]},
        }
    )
    plant, arm = exp.make_plant(), exp.make_arm()
    model = exp.make_model(arm)
    assert float(plant.mass[-1]) == pytest.approx(float(arm.mass[-1]) + 0.5)
    assert float(model.mass[-1]) == pytest.approx(1.1 * float(arm.mass[-1]))
    np.testing.assert_array_equal(plant.viscous, np.full(7, 0.2))
    np.testing.assert_array_equal(model.viscous, np.zeros(7))
    controller = exp.make_controller(model)
    np.testing.assert_array_equal(controller.gains.kp, [100.0] * 4 + [50.0] * 3)
    ref = exp.make_reference()
    np.testing.assert_allclose(ref(jnp.asarray(0.0))[0], aj.robots.HOME["panda"], atol=1e-15)


def test_sliding_mode_from_settings():
    exp = aj.Experiment.from_dict({"run": {"controller": "smc"}, "controller": {"k_smc": 30.0, "eps": 0.2}})
    ctrl = exp.build()[1]
    assert isinstance(ctrl, aj.SlidingMode) and float(ctrl.k) == 30.0 and float(ctrl.eps) == 0.2
    assert float(exp.make_controller(ctrl.model, exp.make_params(k_smc=5.0)).k) == 5.0
    with pytest.raises(aj.ConfigError, match="controller.k_smc"):
        aj.Experiment.from_dict({"controller": {"k_smc": 0.0}})
