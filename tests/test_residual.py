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
def test_training_lowers_the_cost_on_draws_it_never_saw():
    """12 adam steps, each on 8 new draws (T = 0.5 s): the hard law's cost on 8 check
    draws that no step trained on falls (measured: 17 %), and the accounting counts
    every simulated trajectory."""
    import tomllib

    spec = aj.TuneSpec.from_dict(
        tomllib.loads("[tune]\ntrain_trajectories = 8\ncheck_trajectories = 8\n[base.run]\nt1 = 0.5\n")
    )
    out = aj.train_policy(spec, steps=12, learning_rate=3e-3, check_every=4, progress=False)
    assert out["check_cost"] < 0.95 * out["default_check_cost"], out
    assert out["trajectories"] == 8 + 12 * 8 + 3 * 8
    checks = [r["check_cost"] for r in out["log"] if np.isfinite(r["check_cost"])]
    assert len(checks) == 3 and min(checks) == out["check_cost"]
