import csv
import json
import tomllib

import pytest

import arfbl_jax as aj
from arfbl_jax._cli import main

SPEC = """
[tune]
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
    assert ev["parameters"]["tuned"] == {"k_rho": chosen["k_rho"], "eps": chosen["eps"]}
    assert min(losses) < losses[0]  # the training loss went down
    # The tuned fragment is a valid piece of a simulate configuration.
    fragment = tomllib.loads((tmp_path / "out" / "tuned.toml").read_text())
    exp = aj.Experiment.from_dict(fragment)
    assert exp.controller.k_rho == pytest.approx(ev["parameters"]["tuned"]["k_rho"])
    assert (tmp_path / "out" / "loss.png").read_bytes()[:4] == b"\x89PNG"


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
            "[tune]\nparameters = ['sigma']\n[grid]\nsigma = [1.0]\n[base.controller]\ndecrease = 'leakage'\n",
            "tune.parameters: sigma starts at base.controller.sigma = 0.0, outside its box",
        ),
        ("[grid]\nk_rho = [1.0]\neps = [-1.0]\n", "grid.eps"),
    ],
)
def test_bad_tune_specs(text, match):
    with pytest.raises(aj.ConfigError, match=match):
        aj.TuneSpec.from_dict(tomllib.loads(text))


# The Panda's first three joints (the rest locked, their links merged): a chain that
# takes the compact program of longer chains, at a fraction of a 7-joint compile.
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

    from arfbl_jax._tune import BatchCost, _costs_and_gradients

    spec = aj.TuneSpec.from_dict(tomllib.loads(text))
    cost = BatchCost.make(spec, 0, spec.tune.train_trajectories, "smooth")

    def value_and_grad(x):
        costs, per_draw = _costs_and_gradients(cost, ("k_rho", "eps"), x, mode)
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

    from arfbl_jax._tune import paired_ratio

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

    from arfbl_jax._tune import TuneSettings, _descend

    def grad_fn(x):
        u = float(x[0])
        costs = np.full(8, 1.0 + (u - 1.0) ** 2 + (0.5 if cliff and u > 0.5 else 0.0))
        grads = np.full((8, 1), 2.0 * (u - 1.0))
        if u > 0.5:
            grads[:3] = 1e6
        return costs, grads

    t = TuneSettings(learning_rate=0.2, steps=40, patience=40, max_log_gradient=10.0)
    log, best_x, _ = _descend(t, ["eps"], grad_fn, jnp.zeros(1), 0, False)
    past = [r for r in log if np.log(r["eps"]) > 0.5]
    assert past and all(r["screened"] == 3 for r in past)  # it did step past 0.5
    if cliff:
        assert float(best_x[0]) <= 0.5 and not any(r["accepted"] for r in past)
    else:
        assert float(best_x[0]) == pytest.approx(1.0, abs=0.05)


def test_an_interrupted_output_write_mixes_no_runs(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from arfbl_jax import _tune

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
