import csv
import json
import tomllib

import pytest

import arfbl_jax as aj
from arfbl_jax._cli import main

SPEC = """
[tune]
method = ["gradient", "cmaes", "random", "bayes"]
budget = 30  # 2 iterations of 4 candidates on 3 draws
population = 4
train_trajectories = 3
check_trajectories = 4  # as many as test_trajectories: one compiled hard-law batch serves both
test_trajectories = 4
steps = 5
learning_rate = 0.3
tv_weight = 1e-7
starts = [{k_rho = 3000.0}]

[grid]
k_rho = [300.0, 3000.0]
eps = [0.1, 0.5]

[base.run]
t1 = 0.5
"""


@pytest.mark.slow
def test_tune_improves_and_writes_everything(tmp_path):
    spec = tmp_path / "tune.toml"
    spec.write_text(SPEC)
    assert main(["tune", str(spec), "--out", str(tmp_path / "out")]) == 0
    ev = json.loads((tmp_path / "out" / "evaluation.json").read_text())
    for key in ("default_cost", "grid_best_cost", "tuned_cost", "grid_trajectories", "tune_trajectories"):
        assert key in ev
    assert ev["tuned_vs_grid_best"] == pytest.approx(ev["tuned_cost"] / ev["grid_best_cost"], rel=1e-12)
    assert ev["tuned_vs_grid_best_se"] >= 0
    with open(tmp_path / "out" / "loss.csv") as f:
        losses = [float(row["loss"]) for row in csv.DictReader(f)]
    # Two starts of at most 5 steps on 3 draws, then each start's result with the hard
    # law on 4 draws (the 3, then 1 more).
    assert ev["grid_trajectories"] == 4 * 3 and len(losses) <= 2 * 5
    assert ev["tune_trajectories"] == 3 * len(losses) + 2 * 4
    starts = ev["starts"]
    assert [s["start"] for s in starts] == [0, 1]
    chosen = min(starts, key=lambda s: s["hard_cost"])
    tuned = ev["parameters"]["gradient 0"]
    assert tuned == pytest.approx({"k_rho": chosen["k_rho"], "eps": chosen["eps"]}, rel=1e-14)
    assert ev["methods"]["gradient"]["runs"][0]["cost"] == ev["tuned_cost"]
    assert min(losses) < losses[0]  # the training loss went down
    # The tuned fragment is a valid piece of a simulate configuration.
    fragment = tomllib.loads((tmp_path / "out" / "tuned.toml").read_text())
    exp = aj.Experiment.from_dict(fragment)
    assert exp.controller.value("arfbl", "k_rho") == tuned["k_rho"]
    assert (tmp_path / "out" / "loss.png").read_bytes()[:4] == b"\x89PNG"
    _check_black_box_runs(aj.TuneSpec.from_dict(tomllib.loads(SPEC)), ev, tmp_path / "out")


def _check_black_box_runs(spec, ev, out):
    """Each black-box run's reported training objective is its tuned point's,
    recomputed; the tuners that try the defaults first end no worse than them; every
    trajectory is counted; the held-out reduction is the defaults' cost over the
    tuner's; the best so far never rises."""
    import jax.numpy as jnp
    import numpy as np

    from arfbl_jax.experiments._tune import BatchCost, _costs, aggregate

    t = spec.tune
    assert set(ev["methods"]) == {"gradient", "cmaes", "random", "bayes"}
    train = BatchCost.make(spec, t.seed, t.check_trajectories, "hard")  # the first 3 are the training draws
    first = lambda c: np.asarray(c)[: t.train_trajectories]
    objective = lambda p: float(aggregate(t, first(_costs(train, {k: jnp.asarray(v) for k, v in p.items()})[0])))
    default = objective(spec.defaults())
    for method, m in ev["methods"].items():
        (run,) = m["runs"]
        assert m["reduction"] == pytest.approx(ev["default_cost"] / run["cost"], rel=1e-12)
        if method != "gradient":
            assert run["iterations"] == 2 and run["trajectories"] == 2 * 4 * 3 <= t.budget
            assert run["train_objective"] == pytest.approx(objective(run["parameters"]), rel=1e-9)
        if method in ("random", "bayes"):
            assert run["train_objective"] <= default * (1 + 1e-9)
    with open(out / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    for method in ev["methods"]:
        best = [float(r["train_objective"]) for r in rows if r["method"] == method]
        assert best and best == sorted(best, reverse=True)
    assert (out / "progress.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "text, match",
    [
        ("[tune]\nparameters = ['gain']\n[grid]\ngain = [1.0]\n", "tune.parameters"),
        ("[tune]\nstepz = 3\n", "tune.stepz"),
        ("[tune]\ncheck_trajectories = 8\n[grid]\nk_rho = [1.0]\neps = [1.0]\n", "tune.check_trajectories"),
        ("[tune]\nmode = 'sideways'\n[grid]\nk_rho = [1.0]\neps = [1.0]\n", "tune.mode"),
        ("[grid]\nk_rho = [1.0]\n", "grid"),
        ("[tune]\ntest_trajectories = 1\n[grid]\nk_rho = [1.0]\neps = [1.0]\n", "tune.test_trajectories"),
        ("[tune]\nstarts = [{gain = 1.0}]\n[grid]\nk_rho = [1.0]\neps = [1.0]\n", r"tune.starts\[0\]"),
        ("[tune]\nstarts = [{k_rho = -1.0}]\n[grid]\nk_rho = [1.0]\neps = [1.0]\n", r"tune.starts\[0\].k_rho"),
        ("[tune]\neffort_weight = -1.0\n[grid]\nk_rho = [1.0]\neps = [1.0]\n", "tune.effort_weight"),
        ("[tune]\nlearning_rate = inf\n[grid]\nk_rho = [1.0]\neps = [1.0]\n", "tune.learning_rate"),
        (
            "[tune]\nparameters = ['sigma']\n[grid]\nsigma = [1.0]\n[base.controller]\ndecrease = 'leakage'\n"
            "sigma = 5000.0\n",
            "tune.parameters: sigma starts at base.controller.sigma = 5000.0, outside its box",
        ),
        (
            "[tune]\nparameters = ['adaptation']\n[grid]\nadaptation = [1.0]\n",
            "tune.parameters: a non-empty list of distinct names from kp, kd, p, k_rho",
        ),
        ("[grid]\nk_rho = [1.0]\neps = [-1.0]\n", "grid.eps"),
        ("[random]\nk_rho = {uniform = [1.0, 2.0]}\n", "random.k_rho: k_rho is tuned"),
        ("[random]\npayload_mass = {uniform = [-1.0, 1.0]}\n", "random.payload_mass"),
        ("[random]\npayload_mass = [0.0, 1.0]\n", r"random.payload_mass: expected \{uniform"),
        ("[ood.heavy]\nk_rho = 5.0\n", "ood.heavy.k_rho: k_rho is tuned"),
        ("[ood.heavy]\ngain = 5.0\n", "ood.heavy.gain: not a parameter of a draw"),
        ("[ood.heavy]\npayload_mass = -1.0\n", "ood.heavy.payload_mass: must be"),
        ("[ood.heavy]\npayload_mass = 'a lot'\n", "ood.heavy.payload_mass"),
        ("[ood]\nheavy = 3.0\n", "ood.heavy: a table"),
        ("[ood.heavy]\n", "ood.heavy: a table of fixed values"),
        ("[learn]\nsteps = 0\n", "learn.steps"),
        ("[learn]\nsurrogate = 'pd'\n", "learn.surrogate: unknown controller 'pd'"),
        ("[learn]\nwindow = 0.015\n", "learn.window = 0.015: integrator: gradient_window = 0.015 must be"),
        ("[learn]\nwidht = 8\n", "learn.widht"),
        ("learn = 3\n", r"\[learn\] must be a table"),
    ],
)
def test_bad_tune_specs(text, match):
    with pytest.raises(aj.ConfigError, match=match):
        aj.TuneSpec.from_dict(tomllib.loads(text))


# The Panda's first three joints (the rest locked, their links merged): a chain from
# URDF through the same program as the Panda's, at a fraction of a 7-joint compile.
PANDA3 = f"""
[tune]
train_trajectories = 2
tv_weight = 1e-7

[grid]
k_rho = [300.0]
eps = [0.1]

[base.plant]
robot = "urdf"
urdf = "{aj.robots.urdf_path("panda")}"
tip_link = "panda_link3"
viscous = 0.1

[base.run]
t1 = 0.1
"""


@pytest.mark.slow
@pytest.mark.parametrize("text, mode", [(SPEC, "forward"), (PANDA3, "forward")], ids=["rr", "panda3"])
def test_tuning_gradient_matches_central_differences(text, mode):
    """The gradient tune() steps on (for the RR arm the same compiled program as the
    end-to-end test's), of the batch cost in log parameters, against central
    differences of the costs it returns; on a chain through its compact loop."""
    import jax.numpy as jnp
    import numpy as np

    from arfbl_jax.experiments._tune import BatchCost, _costs_and_gradients

    spec = aj.TuneSpec.from_dict(tomllib.loads(text))
    cost = BatchCost.make(spec, 0, spec.tune.train_trajectories, "smooth")

    def value_and_grad(x):
        costs, per_draw = _costs_and_gradients(cost, spec.space(), x, mode)
        return float(jnp.mean(costs)), np.asarray(per_draw).mean(0)

    x = jnp.log(jnp.array([2000.0, 0.3]))
    _, grad = value_and_grad(x)
    h = 1e-4
    fd = np.array(
        [(value_and_grad(x.at[i].add(h))[0] - value_and_grad(x.at[i].add(-h))[0]) / (2 * h) for i in range(2)]
    )
    assert np.all(np.abs(grad) > 0)
    np.testing.assert_allclose(grad, fd, rtol=1e-3)


def test_paired_ratio_standard_error_matches_resampling():
    """The delta-method standard error of mean(a) / mean(b) on paired draws against the
    spread of the ratio over many independent sets of draws."""
    import numpy as np

    from arfbl_jax.experiments._tune import paired_ratio

    rng = np.random.default_rng(0)

    def draws(n):  # per-draw costs sharing most of their spread, as two gains on the same draws
        common = rng.lognormal(0.0, 0.5, n)
        return 1.03 * common * rng.lognormal(0.0, 0.05, n), common

    ratios = [paired_ratio(*draws(256))[0] for _ in range(2000)]
    ses = [paired_ratio(*draws(256))[1] for _ in range(200)]
    assert np.mean(ses) == pytest.approx(np.std(ratios), rel=0.1)
    assert np.mean(ratios) == pytest.approx(1.03 * np.exp(0.05**2 / 2), rel=1e-3)
    # Identical costs up to a factor: the ratio is exact.
    assert paired_ratio([2.0, 4.0, 6.0], [1.0, 2.0, 3.0]) == (2.0, 0.0)


@pytest.mark.parametrize("cliff", [False, True])
def test_descent_takes_steps_with_many_screened_draws_only_if_the_loss_fell(cliff):
    """Past u = 0.5 (u = log eps), 3 of 8 draws' gradients blow up: more than
    max_screened_fraction allows.  Without a cliff the batch loss keeps falling there
    and the descent goes on to the minimum at u = 1; with one (every draw's cost jumps
    past 0.5) those steps are undone and the best point stays before it."""
    import jax.numpy as jnp
    import numpy as np

    from arfbl_jax.experiments._tune import Space, TuneSettings, _descend

    def grad_fn(x):
        u = float(x[0])
        costs = np.full(8, 1.0 + (u - 1.0) ** 2 + (0.5 if cliff and u > 0.5 else 0.0))
        grads = np.full((8, 1), 2.0 * (u - 1.0))
        if u > 0.5:
            grads[:3] = 1e6
        return costs, grads

    t = TuneSettings(learning_rate=0.2, steps=40, patience=40, max_log_gradient=10.0)
    space = Space(names=("eps",), sizes=(1,), log=(True,), lo=(1e-3,), hi=(10.0,))
    log, best_x, _ = _descend(t, space, grad_fn, jnp.zeros(1), 0, False)
    past = [r for r in log if np.log(r["eps"]) > 0.5]
    assert past and all(r["screened"] == 3 for r in past)  # it did step past 0.5
    if cliff:
        assert float(best_x[0]) <= 0.5 and not any(r["accepted"] for r in past)
    else:
        assert float(best_x[0]) == pytest.approx(1.0, abs=0.05)


def test_an_interrupted_output_write_mixes_no_runs(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from arfbl_jax.experiments import _tune

    outputs = {"tuned.toml": "new\n", "loss.csv": "new\n", "evaluation.json": "{}\n", "evaluation.md": "new\n"}
    for name in (*outputs, "loss.png"):
        (tmp_path / name).write_text("last run's")
    written = []

    def dying(path, text):
        if written:
            raise KeyboardInterrupt
        written.append(path.name)
        path.write_text(text)

    monkeypatch.setattr(_tune, "write_text", dying)
    with pytest.raises(KeyboardInterrupt):
        _tune._write_outputs(tmp_path, outputs, Figure())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tuned.toml"]
    assert (tmp_path / "tuned.toml").read_text() == "new\n"


@pytest.mark.slow
def test_grid_store_of_more_draws_gives_the_grid_of_these(tmp_path):
    three = aj.TuneSpec.from_dict(tomllib.loads(SPEC))
    two = aj.TuneSpec.from_dict(tomllib.loads(SPEC.replace("train_trajectories = 3", "train_trajectories = 2")))
    reused = (aj.grid_search(three, tmp_path / "store"), aj.grid_search(two, tmp_path / "store"))[1]
    fresh = aj.grid_search(two, tmp_path / "fresh")
    assert reused["trajectories"] == fresh["trajectories"] == 8
    assert reused["costs"] == fresh["costs"] and reused["best"] == fresh["best"]


def test_search_space_maps_values_both_ways():
    import numpy as np

    spec = aj.TuneSpec.from_dict(
        tomllib.loads(
            "[tune]\nparameters = ['kp', 'k_rho', 'eps1']\nlinear = ['eps1']\n"
            "[tune.bounds]\neps1 = [0.0, 2.0]\nkp = [10.0, 1000.0]\n[base.gains]\nkp = [50.0, 200.0]\n"
        )
    )
    space = spec.space()
    assert space.labels == ("kp[0]", "kp[1]", "k_rho", "eps1") and space.dimension == 4
    x = space.coordinates(spec.defaults())
    np.testing.assert_allclose(x, [np.log(50.0), np.log(200.0), np.log(1000.0), 0.001 / 0.2], rtol=1e-15)
    values = space.values(x)
    np.testing.assert_allclose(values["kp"], [50.0, 200.0], rtol=1e-15)
    assert float(values["eps1"]) == pytest.approx(0.001, rel=1e-15)
    np.testing.assert_allclose(space.from_native(space.native(x)), x, rtol=1e-15)
    lo, hi = space.bounds()
    np.testing.assert_allclose(space.native(lo), [10.0, 10.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(space.native(hi), [1000.0, 1000.0, 1e6, 2.0], rtol=1e-14)


def test_cvar_and_its_gradient_weights():
    import jax
    import jax.numpy as jnp
    import numpy as np

    from arfbl_jax.experiments._tune import TuneSettings, _draw_weights, aggregate

    costs = np.random.default_rng(1).lognormal(size=10)
    t = TuneSettings(objective="cvar", cvar_alpha=0.25)  # the worst ceil(2.5) = 3
    assert aggregate(t, costs) == pytest.approx(np.sort(costs)[-3:].mean(), rel=1e-15)
    assert float(aggregate(t, jnp.asarray(costs))) == pytest.approx(aggregate(t, costs), rel=1e-15)
    # The weights the per-draw gradients are averaged with are CVaR's gradient.
    grad = jax.grad(lambda c: aggregate(t, c))(jnp.asarray(costs))
    w = _draw_weights(t, costs)
    np.testing.assert_allclose(np.asarray(grad), w / w.sum(), rtol=1e-15)
    assert aggregate(TuneSettings(objective="cvar", cvar_alpha=1.0), costs) == pytest.approx(costs.mean())
    assert np.isnan(aggregate(t, np.append(costs, np.nan)))  # a failed draw is not averaged away


@pytest.mark.parametrize(
    "text, match",
    [
        ("[tune]\n[tune.bounds]\nkp = [1.0, 10.0]\n", "tune.bounds.kp: bounds for a tuned parameter"),
        ("[tune]\n[tune.bounds]\neps = [0.0, 1.0]\n", "tune.bounds.eps:.*log: 0 < lower"),
        ("[tune]\n[tune.bounds]\neps = [1.0, 0.5]\n", "tune.bounds.eps"),
        ("[tune]\nlinear = ['kp']\n", "tune.linear"),
        ("[tune]\nmethod = ['cmaes']\nbudget = 10\n", "tune.budget: at least population x train_trajectories = 128"),
        ("[tune]\nmethod = 'annealing'\n", "tune.method"),
        ("[tune]\nmethod = []\n", "tune.method: name at least one tuner"),
        ("[tune]\ntorque_weight = 1.0\n", "tune.torque_limit: needed"),
        ("[tune]\ntorque_weight = 1.0\ntorque_limit = [1.0, 2.0, 3.0]\n", "tune.torque_limit: a number or 2"),
        ("[tune]\ncvar_alpha = 0.0\n", "tune.cvar_alpha"),
        ("[tune]\nparameters = ['kp']\nstarts = [{kp = [1.0, 2.0, 3.0]}]\n", r"tune.starts\[0\].kp: a number or 2"),
        ("[tune]\nparameters = ['kp']\n[grid]\nkp = [1.0]\n", "scalar parameters only"),
        ("[tune]\n[tune.bounds]\neps = [0.01, 0.1]\n", "eps starts at base.controller.eps = 0.5, outside"),
    ],
)
def test_bad_tuner_specs(text, match):
    with pytest.raises(aj.ConfigError, match=match):
        aj.TuneSpec.from_dict(tomllib.loads(text))


PER_JOINT = """
[tune]
parameters = ["kp", "kd", "k_rho", "eps"]
train_trajectories = 3
objective = "cvar"
cvar_alpha = 0.5
tv_weight = 1e-7
torque_weight = 1.0
torque_limit = [1.0, 1.0]
layer_weight = 1e-2

[base.run]
t1 = 0.3
"""


@pytest.mark.slow
def test_per_joint_cvar_gradient_with_penalties_matches_reverse_mode_and_differences():
    """The gradient of the CVaR objective with both penalties active, in 6 coordinates:
    forward mode's per-draw gradients weighted as the descent weights them, reverse
    mode's gradient of the objective, and central differences of the objective agree."""
    import jax.numpy as jnp
    import numpy as np

    from arfbl_jax.experiments._tune import BatchCost, _costs, _costs_and_gradients, _draw_weights, aggregate

    spec = aj.TuneSpec.from_dict(tomllib.loads(PER_JOINT))
    space, t = spec.space(), spec.tune
    cost = BatchCost.make(spec, 0, t.train_trajectories, "smooth")
    x = jnp.log(jnp.array([150.0, 60.0, 18.0, 9.0, 2000.0, 0.3]))
    costs, per_draw = map(np.asarray, _costs_and_gradients(cost, space, x, "forward"))
    assert np.all(costs > 1.0)  # tracking costs ~1e-4: the torque penalty (1 N m limits) is on
    w = _draw_weights(t, costs)
    forward = (w[:, None] * per_draw).sum(0) / w.sum()
    _, reverse = _costs_and_gradients(cost, space, x, "reverse")
    objective = lambda x: float(aggregate(t, np.asarray(_costs(cost, space.values(x))[0])))
    h = 1e-5
    fd = np.array([(objective(x.at[i].add(h)) - objective(x.at[i].add(-h))) / (2 * h) for i in range(6)])
    np.testing.assert_allclose(forward, np.asarray(reverse)[0], rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(forward, fd, rtol=2e-4, atol=1e-10)
    assert np.all(np.abs(forward) > 0)


def test_random_axes_and_ood_scenarios_are_a_sweeps_draws(tmp_path):
    """A tuning's draws with ``[random]`` axes and an ``[ood]`` scenario are the sweep's
    of the same spec, trajectory for trajectory: the drawn payload, picked up at 0.1 s,
    reaches the plant (before, the tuners' plant was the arm the GP is identified on,
    without its timed payload), and the scenario fixes it for every draw."""
    import jax.numpy as jnp
    import numpy as np

    from arfbl_jax.experiments._tune import BatchCost, _costs

    text = (
        "[tune]\ntest_trajectories = 3\n[random]\npayload_mass = {uniform = [0.5, 1.5]}\n[ood.heavy]\npayload_mass = 3.0\n"
        "[base.plant]\npayload_mass = 1.0\npayload_t_on = 0.1\npayload_t_off = 0.25\n[base.run]\nt1 = 0.3\n"
        # The draws, not the law, are checked: the pointwise hard law compiles faster.
        '[base.switching]\nsliding = "pointwise"\n'
    )
    spec = aj.TuneSpec.from_dict(tomllib.loads(text))
    values = {k: jnp.asarray(v) for k, v in spec.defaults().items()}
    tracking = {}
    for name, overrides in {"held-out": (), "heavy": spec.ood[0][1]}.items():
        cost = BatchCost.make(spec, 1, 3, "hard", overrides)
        tracking[name] = np.asarray(_costs(cost, values)[2])
        sweep = spec.draws(1, law="hard", trajectories=3, overrides=overrides)
        aj.run_sweep(sweep, tmp_path / name, progress=False)
        ds = aj.open_sweep(tmp_path / name)
        np.testing.assert_allclose(np.asarray(cost.axes["payload_mass"]), ds["payload_mass"].values, rtol=1e-15)
        np.testing.assert_allclose(tracking[name], ds["mean_e2"].values, rtol=1e-9)
    assert np.all(np.asarray(BatchCost.make(spec, 1, 3, "hard", spec.ood[0][1]).axes["payload_mass"]) == 3.0)
    assert tracking["heavy"].mean() > 10 * tracking["held-out"].mean()  # the 3 kg payload reaches the plant
