"""The learned residual: a new policy is the base controller, its gradient through the
closed loop is the finite differences', and the base's adaptation runs on top."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ROUNDING

import arfbl_jax as aj

T1 = 0.05


def _cost(controller, plant, reference):
    sol = aj.simulate(plant, controller, reference, t1=T1, e0=jnp.array([0.01, -0.02]))
    return jnp.mean(jnp.sum(sol.obs.e**2, -1)), sol


def test_a_new_policy_is_the_base_controller(plant, reference, gains):
    model = aj.nominal_model(plant)
    policy = aj.ResidualPolicy(jax.random.key(0), 2)
    assert policy.n_parameters == 12 * 64 + 64 + 64 * 64 + 64 + 64 * 2 + 2  # 6 features a joint; thousands
    base = aj.ARFBL(model, gains, eps=0.01, sliding="pointwise")
    _, alone = _cost(base, plant, reference)
    _, composed = _cost(aj.WithResidual(base, policy, model), plant, reference)
    np.testing.assert_allclose(composed.obs.q, alone.obs.q, rtol=ROUNDING, atol=ROUNDING)
    np.testing.assert_allclose(composed.obs.rho, alone.obs.rho, rtol=ROUNDING, atol=ROUNDING)
    assert float(alone.obs.rho[-1]) > 0  # rho adapts, and the composition records it


def test_the_residual_gradient_is_the_finite_differences(plant, reference, gains):
    """Reverse mode through the closed loop (ARFBL's smoothed law, a short horizon) with
    respect to all ~5,000 weights, against central differences along a random direction;
    and the correction changes the run (the gradient is not of a dead branch)."""
    model = aj.nominal_model(plant)
    policy = aj.ResidualPolicy(jax.random.key(1), 2)
    leaves, tree = jax.tree.flatten(eqx.filter(policy.mlp, eqx.is_array))
    assert policy.n_parameters == sum(x.size for x in leaves)  # the MLP alone is trained
    keys = jax.random.split(jax.random.key(2), 2 * len(leaves))
    mlp = jax.tree.unflatten(tree, [x + 0.3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
    policy = eqx.tree_at(lambda p: p.mlp, policy, eqx.combine(mlp, policy.mlp))
    base = aj.ARFBL(model, gains, switching=aj.Switching("smooth", 0.3))

    @eqx.filter_jit
    def cost(mlp):
        return _cost(aj.WithResidual(base, eqx.tree_at(lambda p: p.mlp, policy, mlp), model), plant, reference)[0]

    params, static = eqx.partition(policy.mlp, eqx.is_array)
    value, grad = jax.value_and_grad(lambda p: cost(eqx.combine(p, static)))(params)
    direction = jax.tree.map(
        lambda x, k: jax.random.normal(k, x.shape), params, jax.tree.unflatten(tree, list(keys[: len(leaves)]))
    )
    norm = jnp.sqrt(sum(jnp.sum(d**2) for d in jax.tree.leaves(direction)))
    direction = jax.tree.map(lambda d: d / norm, direction)
    h = 1e-5
    shifted = lambda sign: cost(eqx.combine(jax.tree.map(lambda p, d: p + sign * h * d, params, direction), static))
    fd = (shifted(1.0) - shifted(-1.0)) / (2 * h)
    ad = sum(jnp.sum(g * d) for g, d in zip(jax.tree.leaves(grad), jax.tree.leaves(direction)))
    assert abs(float(ad)) > 1e-8 and abs(float(fd) / float(ad) - 1) < 1e-6, (float(fd), float(ad))
    without = _cost(base, plant, reference)[0]
    assert abs(float(value) / float(without) - 1) > 1e-3


def test_a_policy_saves_and_loads_to_itself(tmp_path):
    policy = aj.ResidualPolicy(jax.random.key(3), 7, width=16, depth=1, out_scale=5.0)
    leaves, tree = jax.tree.flatten(eqx.filter(policy.mlp, eqx.is_array))
    mlp = jax.tree.unflatten(tree, [x + 1.0 for x in leaves])
    policy = eqx.tree_at(lambda p: p.mlp, policy, eqx.combine(mlp, policy.mlp))
    path = aj.save_policy(tmp_path / "policy.eqx", policy)
    again = aj.load_policy(path)
    assert again.scales == policy.scales and again.out_scale == 5.0 and again.n_parameters == policy.n_parameters
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(policy)):
        np.testing.assert_array_equal(a, b)
    (tmp_path / "bad.eqx").write_bytes(b'{"n_joints": 2}\n')
    with pytest.raises(ValueError, match="bad.eqx: not a policy written by save_policy"):
        aj.load_policy(tmp_path / "bad.eqx")
    with pytest.raises(ValueError, match="missing.eqx: cannot read the policy"):
        aj.load_policy(tmp_path / "missing.eqx")


@pytest.mark.slow
def test_training_lowers_the_cost_on_draws_it_never_saw(tmp_path, capsys):
    """``arfbl-jax train --baselines``: 12 adam steps, each on 8 new draws (T = 0.5 s).
    The hard law's cost on the 8 check draws no step trained on falls (measured: 17 %),
    and so does the held-out draws' (32, another seed; measured 9 %); the evolution
    strategy gets 10x the trajectories, every simulated one counted; the policy written
    runs from a run's settings.  The spec's ``[learn]`` settings are read, a flag
    overrides one; every method is also judged in the ``[ood]`` scenario."""
    import json

    from arfbl_jax._cli import main

    spec = tmp_path / "learn.toml"
    spec.write_text(
        "[tune]\ntrain_trajectories = 8\ncheck_trajectories = 8\ntest_trajectories = 32\n"
        "[learn]\nsteps = 12\ncheck_every = 4\n[ood.heavy]\npayload_mass = 1.0\n[base.run]\nt1 = 0.5\n"
    )
    argv = ["train", str(spec), "--out", str(tmp_path / "out")]
    assert main([*argv, "--learning-rate", "3e-3", "--baselines"]) == 0
    assert "held-out cost" in capsys.readouterr().out
    ev = json.loads((tmp_path / "out" / "evaluation.json").read_text())
    assert sorted(ev["methods"]) == ["es", "gradient", "policy"]
    es, policy = ev["methods"]["es"], ev["methods"]["policy"]
    assert 10 * policy["trajectories"] <= es["trajectories"] < 11 * policy["trajectories"]  # one accounting
    assert policy["check_cost"] < 0.95 * policy["default_check_cost"], policy
    assert policy["cost"] < ev["default_cost"] and policy["failed"] == 0
    assert policy["trajectories"] == 8 + 12 * 8 + 3 * 8 and policy["iterations"] == 12 and policy["parameters"] == 5122
    log = (tmp_path / "out" / "train_log.csv").read_text().splitlines()
    assert len([row for row in log if row.startswith("policy,")]) == 12 and log[0].startswith("method,step,loss")
    run = tmp_path / "run.toml"
    run.write_text(f'[run]\nt1 = 0.5\n[residual]\npolicy = "{tmp_path / "out" / "policy.eqx"}"\n')
    assert main(["simulate", str(run), "--out", str(tmp_path / "run.nc")]) == 0
    for m in (ev["default"], *ev["methods"].values()):
        assert m["ood"]["heavy"]["draws"] == 32 and m["ood_worst"] == m["ood"]["heavy"]["worst"] > m["worst"]
    assert main([*argv, "--steps", "0"]) == 2
    assert "learn.steps: must be >= 1" in capsys.readouterr().err


def test_a_saved_policy_runs_from_the_settings_and_defines_a_store(tmp_path):
    """``[residual] policy`` wraps the run's controller: a new policy's run is the plain
    one; a policy of another arm is refused naming the key; the policy's weights, not
    its file's name, are part of a sweep store's identity."""
    path = aj.save_policy(tmp_path / "p.eqx", aj.ResidualPolicy(jax.random.key(0), 2))
    plain = {"run": {"t1": 0.05}, "switching": {"sliding": "pointwise"}}
    exp = aj.Experiment.from_dict({**plain, "residual": {"policy": str(path)}})
    ctrl = exp.build_controller(exp.make_plant(), exp.make_model(exp.make_arm()), exp.make_reference())
    assert isinstance(ctrl, aj.WithResidual)
    base = aj.Experiment.from_dict(plain)
    runs = [
        e.simulate(
            e.make_plant(),
            e.build_controller(e.make_plant(), e.make_model(e.make_arm()), e.make_reference()),
            e.make_reference(),
        )
        for e in (exp, base)
    ]
    np.testing.assert_allclose(runs[0].obs.q, runs[1].obs.q, rtol=ROUNDING, atol=ROUNDING)
    aj.save_policy(tmp_path / "seven.eqx", aj.ResidualPolicy(jax.random.key(0), 7))
    with pytest.raises(aj.ConfigError, match="residual.policy: .*seven.eqx is a policy of 7 joints, for an arm of 2"):
        aj.Experiment.from_dict({"residual": {"policy": str(tmp_path / "seven.eqx")}})
    with pytest.raises(aj.ConfigError, match="residual.policy: .*missing.eqx"):
        aj.Experiment.from_dict({"residual": {"policy": str(tmp_path / "missing.eqx")}})
    spec = lambda: aj.SweepSpec.from_dict({"base": {"residual": {"policy": str(path)}}})
    before = spec().hash()
    policy = aj.ResidualPolicy(jax.random.key(0), 2)
    aj.save_policy(path, eqx.tree_at(lambda p: p.mlp.layers[-1].bias, policy, policy.mlp.layers[-1].bias + 1.0))
    assert spec().hash() != before


def test_training_settings_are_checked_before_anything_runs():
    """An override of ``[learn]`` passes its settings' checks, naming the key."""
    spec = aj.TuneSpec()
    with pytest.raises(aj.ConfigError, match="learn.steps: must be >= 1"):
        aj.train_policy(spec, steps=0)
    with pytest.raises(aj.ConfigError, match=r"learn: unknown settings \['stpes'\]"):
        aj.train_policy(spec, stpes=3)
    with pytest.raises(aj.ConfigError, match="learn.es_sigma: must be > 0"):
        aj.evolve_policy(spec, es_sigma=0.0)


@pytest.mark.slow
@pytest.mark.parametrize("sampled", [False, True], ids=["continuous", "sampled"])
def test_a_gradient_window_cuts_derivatives_not_values(plant, reference, gains, sampled):
    """``Integrator(gradient_window=W)``: every value is the plain run's, bit for bit; the
    final state no longer depends on the initial error (its effect is cut at the first
    window's end), while a derivative within the last window survives.  Both loops:
    the continuous one and the 1 kHz sampled one (its filter and held torque cut too)."""
    model = aj.nominal_model(plant)
    ctrl = aj.ARFBL(model, gains, switching=aj.Switching("smooth", 0.3))
    loop = aj.Loop(control_dt=1e-3, velocity="filtered") if sampled else None
    plain, windowed = aj.Integrator(), aj.Integrator(gradient_window=0.02)

    def final(e0, integrator, kp=1.0):
        c = eqx.tree_at(lambda c: c.gains.kp, ctrl, kp * ctrl.gains.kp)
        sol = aj.simulate(plant, c, reference, t1=0.05, e0=e0, integrator=integrator, loop=loop)
        return sol.obs.q[-1], sol

    e0 = jnp.array([0.01, -0.02])
    a, b = final(e0, plain)[1], final(e0, windowed)[1]
    for x, y in zip(jax.tree.leaves(a.obs), jax.tree.leaves(b.obs)):
        np.testing.assert_array_equal(x, y)
    d_plain = jax.jit(jax.jacfwd(lambda e: final(e, plain)[0]))(e0)  # jitted: eagerly, op by op
    d_cut = jax.jit(jax.jacrev(lambda e: final(e, windowed)[0]))(e0)
    assert np.abs(d_plain).max() > 1e-3 and np.all(d_cut == 0)
    d_kp = jax.jit(jax.grad(lambda k: final(e0, windowed, k)[0][0]))(1.0)
    assert np.isfinite(d_kp) and d_kp != 0
    with pytest.raises(ValueError, match="gradient_window = 0.015 must be a whole multiple of save_dt"):
        aj.Integrator(gradient_window=0.015)


def test_a_surrogate_gradient_has_the_base_values_and_the_surrogate_derivatives(plant, gains):
    """``SurrogateGradient(ARFBL, FBL)``: ARFBL's torque (to rounding), FBL's derivative
    of the torque with respect to the errors (the robust term's derivative, of order
    rho / eps inside the boundary layer, taken as zero)."""
    model = aj.nominal_model(plant)
    arfbl = aj.ARFBL(model, gains, eps=0.01, switching=aj.Switching("smooth", 0.3))
    fbl = aj.FBL(model, gains)
    both = aj.SurrogateGradient(arfbl, fbl)
    q = jnp.array([0.3, -0.5])
    signals = lambda e: aj.Signals(
        jnp.asarray(0.1), q, jnp.array([0.2, 0.1]), q + e, jnp.array([0.1, 0.0]), jnp.array([1.0, -2.0]), e, e
    )
    rho, e = jnp.asarray(50.0), jnp.array([1e-3, -2e-3])  # ||z|| inside the layer
    tau, rate = both.torque(rho, signals(e))
    tau_a, rate_a = arfbl.torque(rho, signals(e))
    np.testing.assert_allclose(tau, tau_a, rtol=ROUNDING, atol=ROUNDING)
    assert rate is None and rate_a is None  # ARFBL's rate comes from response_rate, the base's
    jac = lambda c, state: jax.jacfwd(lambda e: c.torque(state, signals(e))[0])(e)
    np.testing.assert_allclose(jac(both, rho), jac(fbl, fbl.init_state(2)), rtol=1e-12)
    assert np.abs(jac(arfbl, rho) - jac(both, rho)).max() > 100 * np.abs(jac(both, rho)).max()


@pytest.mark.slow
def test_a_baseline_that_cannot_run_is_reported_and_the_policy_kept(tmp_path, capsys, monkeypatch):
    """The gradient tuner's refusal (an unusable gradient) is a result of ``train
    --baselines``: reported in evaluation.json and on stderr, the policy and the other
    baselines written, exit 0."""
    import json

    from arfbl_jax._cli import main
    from arfbl_jax.experiments import _tune

    def refuse(spec, **kwargs):
        raise _tune.TuneError("tune: the gradient at start 0 is unusable (a test)")

    monkeypatch.setattr(_tune, "tune", refuse)
    spec = tmp_path / "learn.toml"
    spec.write_text(
        "[tune]\ntrain_trajectories = 2\ncheck_trajectories = 2\ntest_trajectories = 2\n"
        "[learn]\nsteps = 1\nes_factor = 1.0\n[base.run]\nt1 = 0.05\n"
    )
    assert main(["train", str(spec), "--out", str(tmp_path / "out"), "--baselines"]) == 0
    ev = json.loads((tmp_path / "out" / "evaluation.json").read_text())
    assert ev["methods"]["gradient"] == {"error": "tune: the gradient at start 0 is unusable (a test)"}
    assert ev["methods"]["es"]["draws"] == 2 and (tmp_path / "out" / "policy.eqx").exists()
    assert "gradient: did not run" in capsys.readouterr().out
