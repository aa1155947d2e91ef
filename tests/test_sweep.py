import dataclasses
import math
import os
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import GP_SPEC, SPEC, _records, _spec

import arfbl_jax as aj
from arfbl_jax._cli import main


def test_layout_and_pairing(reference_run):
    ds = reference_run
    assert ds.sizes["trajectory"] == 12 and ds.attrs["complete"] == 1
    np.testing.assert_array_equal(ds["trajectory"].values, np.arange(12))
    ctrl = ds["controller"].values.astype(str)
    assert list(ctrl[:4]) == ["arfbl", "fbl", "arfbl", "fbl"]
    # i = 2j + s; grid point j % 2, draw j // 2: the two controllers of one (j) share
    # the reference, and both grid points of one draw share it too.
    om = ds["omega"].values
    np.testing.assert_array_equal(om[0], om[1])
    np.testing.assert_array_equal(om[0], om[2])
    assert not np.array_equal(om[0], om[4])
    np.testing.assert_array_equal(ds["k_rho"].values[:4], [500, 500, 2000, 2000])
    assert np.all((ds["eps"].values >= 0.3) & (ds["eps"].values <= 0.7))
    assert np.all(ds["status"].values == 0)
    # The layout is stored: i = 2 (2 g + r) + v for variant v, grid point g, draw r.
    i = ds["trajectory"].values
    np.testing.assert_array_equal(ds["variant"].values, i % 2)
    np.testing.assert_array_equal(ds["grid_point"].values, (i // 2) % 2)
    np.testing.assert_array_equal(ds["draw"].values, i // 4)
    # One trajectory against a direct simulation.
    i = 2  # arfbl, grid point 1 (k_rho = 2000), draw 0
    import jax

    key = jax.random.fold_in(jax.random.key(0), 0)
    k_ref, k_model = jax.random.split(jax.random.fold_in(key, 1))
    ref = aj.SinusoidReference(aj.SinusoidReference.random(k_ref).omega, 0.25)
    plant = aj.RRArm()
    model = aj.random_perturbation(k_model, plant, 0.2)
    ctrl = aj.ARFBL(model, aj.Gains.default(), k_rho=2000.0, eps=float(ds["eps"][i]), sliding="pointwise")
    sol = aj.simulate(plant, ctrl, ref, t1=0.3)
    assert float(ds["ss_rms"][i]) == pytest.approx(float(sol.metrics.ss_rms), rel=1e-10)


def test_chunk_size_does_not_change_results(tmp_path, reference_run):
    # Chunks [0, 12) and [0, 3), [3, 6), ... instead of [0, 5), [5, 10), [10, 12): other
    # chunks, the same programs of batch 4, the same numbers to the last bit.  Then a
    # store resumed with another chunk size: [0, 5) and [5, 12).
    for chunk in (12, 3):
        aj.run_sweep(aj.SweepSpec.load(_spec(tmp_path)), tmp_path / f"c{chunk}", chunk_size=chunk, progress=False)
    spec = aj.SweepSpec.load(_spec(tmp_path))
    aj.run_sweep(spec, tmp_path / "resumed", trajectories=5, progress=False)
    aj.run_sweep(spec, tmp_path / "resumed", chunk_size=7, progress=False)
    for store in ("c12", "c3", "resumed"):
        other = aj.open_sweep(tmp_path / store)
        for k, v in _records(reference_run).items():
            np.testing.assert_array_equal(_records(other)[k], v, err_msg=f"{store}: {k}")


def test_strays_and_overlapping_chunks_are_refused(tmp_path, reference_store):
    store = tmp_path / "store"
    shutil.copytree(reference_store, store)
    first = sorted((store / "chunks").glob("*.nc"))[0]
    shutil.copy(first, first.with_name(first.stem + " (copy).nc"))
    for call in (lambda: aj.open_sweep(store), lambda: aj.run_sweep(aj.SweepSpec.load(_spec(tmp_path)), store)):
        with pytest.raises(aj.SweepError, match=r"\(copy\).nc: not a chunk of this store"):
            call()
    first.with_name(first.stem + " (copy).nc").unlink()
    # The same trajectories twice (a second writer with another chunk size): refused.
    shutil.copy(first, first.with_name("000000003-000000008." + first.name.split(".")[1] + ".nc"))
    with pytest.raises(aj.SweepError, match="hold the same trajectories"):
        aj.open_sweep(store)


def test_chunks_from_elsewhere_are_refused_and_simulated_again(tmp_path, reference_store, reference_run, capsys):
    """A chunk copied over another's name, or one from a store of another seed under the
    right name, passes its checksum: open and report refuse it, naming the file, and a
    resume simulates it again."""
    store = tmp_path / "store"
    shutil.copytree(reference_store, store)
    first, second, _ = sorted((store / "chunks").glob("*.nc"))
    copy = second.with_name(second.name.split(".")[0] + "." + first.name.split(".", 1)[1])
    second.unlink()
    shutil.copy(first, copy)
    with pytest.raises(aj.SweepError, match=f"{copy.name} holds trajectories 0-5, not those of its name"):
        aj.open_sweep(store)
    assert main(["report", str(store), "--out", str(tmp_path / "report")]) == 2
    assert f"{copy.name} holds trajectories 0-5" in capsys.readouterr().err
    other = tmp_path / "other"  # another seed: the same trajectories of other draws
    spec = aj.SweepSpec.load(_spec(tmp_path))
    aj.run_sweep(
        dataclasses.replace(spec, sweep=dataclasses.replace(spec.sweep, seed=1)), other, trajectories=5, progress=False
    )
    (theirs,) = (other / "chunks").glob("*.nc")
    copy.unlink()
    first.unlink()
    shutil.copy(theirs, store / "chunks" / theirs.name)
    with pytest.raises(aj.SweepError, match=f"{theirs.name} made by another spec"):
        aj.open_sweep(store)
    assert main(["sweep", str(_spec(tmp_path)), "--out", str(store)]) == 0
    assert "made by another spec (hash" in capsys.readouterr().err
    for k, v in _records(reference_run).items():
        np.testing.assert_array_equal(_records(aj.open_sweep(store))[k], v, err_msg=k)


def test_a_second_writer_is_refused_at_once(tmp_path, reference_store):
    """While a writer holds a store, a second writer of its shard, or one of another
    layout (chunk size, shard count), is refused naming the first; shards of one
    layout share the store; a writer that ended holds nothing."""
    from arfbl_jax.experiments._sweep import _writing

    store = tmp_path / "store"
    shutil.copytree(reference_store, store)
    spec = aj.SweepSpec.load(_spec(tmp_path))
    with _writing(store, [0], 1, 5):
        with pytest.raises(aj.SweepError, match=f"shard 0/1 is being written by pid {os.getpid()} on "):
            aj.run_sweep(spec, store, progress=False)
        with pytest.raises(aj.SweepError, match="in 1 shard.s. of 5 trajectories a chunk: this run's chunks would"):
            aj.run_sweep(spec, store, chunk_size=7, progress=False)
    with _writing(store, [1], 2, 5):
        assert aj.run_sweep(spec, store, shard=(0, 2), progress=False)["simulated"] == 0
    assert aj.run_sweep(spec, store, chunk_size=7, progress=False)["simulated"] == 0


def test_a_store_whose_chunks_cannot_be_written_is_refused_before_simulating(tmp_path, reference_store, monkeypatch):
    """``chunks/`` read-only (here: every file made there refused, as for root on a
    read-only mount): the resume fails at once, naming the folder, and simulates nothing."""
    import tempfile

    from arfbl_jax.core import _files
    from arfbl_jax.experiments import _sweep

    store = tmp_path / "store"
    shutil.copytree(reference_store, store)
    for p in sorted((store / "chunks").glob("*.nc"))[1:]:
        p.unlink()
    mkstemp = tempfile.mkstemp

    def refused(*args, dir=None, **kwargs):
        if Path(dir).name == "chunks":
            raise PermissionError(13, "Permission denied")
        return mkstemp(*args, dir=dir, **kwargs)

    monkeypatch.setattr(_files.tempfile, "mkstemp", refused)
    monkeypatch.setattr(_sweep, "_run", lambda *a: pytest.fail("simulated into a folder it cannot write"))
    with pytest.raises(OSError, match=f"{store / 'chunks'}: cannot write there \\(Permission denied\\)"):
        aj.run_sweep(aj.SweepSpec.load(_spec(tmp_path)), store, progress=False)


def test_broken_stores_name_the_problem(tmp_path):
    spec = aj.SweepSpec.load(_spec(tmp_path))
    (tmp_path / "s").mkdir()
    for text, fault in (
        ("{ not json", "Expecting"),
        ('{"hash": "0", "spec": {"sweep": {}}}', "its spec lacks grid, random"),
    ):
        (tmp_path / "s" / "spec.json").write_text(text)
        for call in (lambda: aj.open_sweep(tmp_path / "s"), lambda: aj.run_sweep(spec, tmp_path / "s")):
            with pytest.raises(aj.SweepError, match=f"spec.json: not a sweep store's spec \\({fault}"):
                call()
    with pytest.raises(aj.ConfigError, match="--trajectories: must be in"):
        aj.run_sweep(spec, tmp_path / "t", trajectories=10**12)
    assert not (tmp_path / "t").exists()


def test_changed_spec_is_refused(tmp_path, capsys):
    store = tmp_path / "store"
    assert main(["sweep", str(_spec(tmp_path)), "--out", str(store), "--trajectories", "2"]) == 0
    changed = SPEC.replace("k_rho = [500.0, 2000.0]", "k_rho = [500.0, 3000.0]")
    assert main(["sweep", str(_spec(tmp_path, changed, "b.toml")), "--out", str(store)]) == 2
    assert "different spec" in capsys.readouterr().err
    assert aj.open_sweep(store).sizes["trajectory"] == 2


def test_failures_are_flagged_not_averaged(tmp_path):
    # A violent controller: k_rho huge with a tiny boundary layer and a bad model
    # diverges for some draws; every such trajectory must carry a non-zero status.
    text = SPEC.replace('controllers = ["arfbl", "fbl"]', 'controllers = ["fbl"]').replace(
        "t1 = 0.3", "t1 = 0.3\ndivergence_threshold = 0.001"
    )
    assert main(["sweep", str(_spec(tmp_path, text)), "--out", str(tmp_path / "s")]) == 0
    ds = aj.open_sweep(tmp_path / "s")
    flagged = ds["status"].values == aj.Status.DIVERGED
    assert flagged.any() and np.all(ds["max_e"].values[flagged] > 0.001)
    rows = aj.report(tmp_path / "s", tmp_path / "rep")
    row = next(r for r in rows if r["axis"] == "all")
    assert row["n_diverged"] == flagged.sum() and row["n_ok"] == (~flagged).sum()
    ok = ds["max_e"].values[~flagged]
    if ok.size:
        assert row["max_e_p50"] == pytest.approx(np.percentile(ok, 50))
    assert (tmp_path / "rep" / "summary.csv").exists() and (tmp_path / "rep" / "distributions.png").exists()


@pytest.mark.parametrize(
    "text, match",
    [
        ("[sweep]\ntrajectoires = 3\n", "sweep.trajectoires"),
        ("[grid]\ngain = [1.0]\n", "grid.gain"),
        ("[random]\nk_rho = {normal = [1.0, 2.0]}\n", "random.k_rho"),
        ("[sweep]\ncontrollers = ['pid']\n", "sweep.controllers"),
        ("[sweep]\ncontrollers = ['gprfbl']\n", "sweep.controllers = gprfbl: needs a GP model"),
        (
            "[sweep]\ncontrollers = ['slotine_li']\nmodels = ['gp']\ngp_samples = [10]\n",
            "slotine_li: needs a model linear in its parameters",
        ),
        ("[sweep]\nmodels = ['gp']\n[base.integrator]\nprecision = 'float32'\n", "precision = float32: a GP model"),
        # A parameter that needs a GP model (ARFBL's beta), set or as an axis, with the base model.
        ("[base.controller]\nbeta = 1.0\n", "base.controller.beta: arfbl's beta above 0 needs a GP model"),
        ("[grid]\nbeta = [0.0, 1.0]\n", "base.controller.beta: arfbl's beta above 0 needs a GP model"),
        ("[base.controller]\neps = -1.0\n", "controller.eps"),
        # Axis values pass the check of the setting they override.
        ("[grid]\nkd = [-20.0]\n", "grid.kd: must be > 0"),
        ("[grid]\nk_rho = [1000.0, -1000.0]\n", "grid.k_rho"),
        ("[grid]\ndelta = [1.5]\n", "grid.delta: must be in"),
        ("[grid]\ntemperature = [0.0]\n", "grid.temperature"),
        ("[grid]\ncontrol_dt = [1e-3, 1.5e-3]\n", "grid.control_dt = 0.0015: loop.control_dt"),
        ("[grid]\nviscous = [-1.0]\n", "grid.viscous: must be >= 0"),
        ("[random]\nk_rho = {uniform = [-10.0, 10.0]}\n", "random.k_rho: must be in \\(0, inf\\)"),
        ("[random]\namplitude = {uniform = [0.1]}\n", "random.amplitude"),
        ("[base.run]\ndivergence_threshold = -1.0\n", "run.divergence_threshold"),
        ("[sweep]\nseed = 12345678901234567890\n", "sweep.seed: must be in"),
        ("[base.reference]\nseed = -1\n", "reference.seed"),
        ("[sweep]\ntrajectories = 1000000000000\n", "sweep.trajectories: must be in"),
        ("[grid]\nk_rho = [1000.0, nan]\n", "grid.k_rho: a value is NaN"),
        # Sizes refused before anything is allocated, compiled or written.
        ("[sweep]\nbatch = 100000000\n", "sweep.batch = 100000000: a batch takes about .* GiB, more than half"),
        ("[base.reference]\nn_terms = 10000000\n", "reference.n_terms: must be in \\[1, 1000\\]"),
    ],
)
def test_bad_specs(text, match):
    import tomllib

    with pytest.raises(aj.ConfigError, match=match):
        aj.SweepSpec.from_dict(tomllib.loads(text))


def test_a_long_grid_axis_is_checked_at_its_ends(monkeypatch):
    """A grid of 10^6 values is read without checking each value as a setting of its
    own (an interval's ends decide), so a sweep of it starts in seconds."""
    calls = []
    check = aj.Experiment.check_param
    monkeypatch.setattr(aj.Experiment, "check_param", lambda self, *a: calls.append(a) or check(self, *a))
    spec = aj.SweepSpec.from_dict({"grid": {"k_rho": list(np.linspace(100.0, 5000.0, 10**6))}})
    spec.hash(), spec.sampler()
    assert len(calls) <= 16, len(calls)
    assert spec.n_grid == 10**6


def test_shipped_specs_are_valid():
    sweeps = Path(__file__).parent.parent / "sweeps"
    for name in ("exp1_monte_carlo", "gain_grid", "calibration", "gp_data_sets", "real_loop", "payload"):
        aj.SweepSpec.load(sweeps / f"{name}.toml")
    spec = aj.TuneSpec.load(sweeps / "tune_default.toml")
    # The budget: at most a tenth of the grid's trajectories, in the worst case (every
    # start runs all its steps; each start's result checked on the hard law).
    t = spec.tune
    starts = 1 + len(spec.starts)
    budget = starts * (t.steps * t.train_trajectories + t.check_trajectories)
    grid = math.prod(len(a.values) for a in spec.grid) * t.train_trajectories
    assert budget * 10 <= grid, (budget, grid)


def test_rfbl_in_a_sweep_is_the_single_run(tmp_path):
    """RFBL's bounds in a sweep come from the experiment's own bounds grid, so a drawn
    trajectory equals a single run of the same draw."""
    text = SPEC.replace('["arfbl", "fbl"]', '["rfbl"]').replace("trajectories = 12", "trajectories = 2")
    text += "[base.bounds]\nq = 31\nq_coarse = 9\nqdot = 3\n"
    spec = aj.SweepSpec.from_dict(__import__("tomllib").loads(text))
    aj.run_sweep(spec, tmp_path / "s", progress=False)
    ds = aj.open_sweep(tmp_path / "s")
    sampler = spec.sampler()
    params, ref, model = sampler.draw(1, "arfbl")
    exp = spec.base
    bounds = exp.make_bounds(sampler.plant, model, ref)
    sol = exp.simulate(sampler.plant, exp.make_controller(model, params, kind="rfbl", bounds=bounds), ref, params)
    assert float(ds["final_rho"][1]) == pytest.approx(float(sol.metrics.final_rho), rel=1e-9)
    assert float(ds["ss_rms"][1]) == pytest.approx(float(sol.metrics.ss_rms), rel=1e-6)


@pytest.mark.slow
def test_baselines_in_a_sweep_are_the_single_runs(tmp_path):
    """Slotine-Li with the drawn (perturbed) model, and the GP-variance term with each
    draw's own GP, alone and under ARFBL: vmapped over the draws, each equals its
    single run."""
    import tomllib

    from arfbl_jax.experiments._sweep import _fit_chunk

    text = SPEC.replace('["arfbl", "fbl"]', '["slotine_li"]').replace("trajectories = 12", "trajectories = 2")
    spec = aj.SweepSpec.from_dict(tomllib.loads(text.replace("[grid]\nk_rho = [500.0, 2000.0]\n", "")))
    aj.run_sweep(spec, tmp_path / "sl", progress=False)
    gp_text = GP_SPEC.replace('["arfbl", "fbl"]', '["gprfbl", "arfbl"]').replace("[10, 20]", "[10]")
    gp_text = gp_text.replace("trajectories = 12", "trajectories = 2") + "[base.controller]\nbeta = 2.0\n"
    gp_spec = aj.SweepSpec.from_dict(tomllib.loads(gp_text))
    aj.run_sweep(gp_spec, tmp_path / "gp", progress=False)
    for sp, store, kind, i in (
        (spec, "sl", "slotine_li", 1),
        (gp_spec, "gp", "gprfbl", 0),
        (gp_spec, "gp", "arfbl", 1),
    ):
        ds = aj.open_sweep(tmp_path / store)
        sampler = sp.sampler()
        params, ref, model = sampler.draw(i, "arfbl")
        if store == "gp":  # the sweep's fit, by its program (a fit elsewhere rounds differently)
            model = jax.tree.map(lambda x: x[0], _fit_chunk(sampler, 10, jnp.zeros(2, int))[0])
        exp = sp.base
        sol = exp.simulate(sampler.plant, exp.make_controller(model, params, kind=kind), ref, params)
        assert str(ds["controller"].values[i]) == kind and int(ds["status"][i]) == 0, kind
        assert float(ds["ss_rms"][i]) == pytest.approx(float(sol.metrics.ss_rms), rel=1e-6)
        assert float(ds["final_rho"][i]) == pytest.approx(float(sol.metrics.final_rho), rel=1e-6, abs=1e-12)


@pytest.mark.slow
def test_gp_data_size_axis(tmp_path):
    """Each draw's GP is fitted to its own data set, shared by the controllers of
    that draw, and equals a GP built by hand from the documented key derivation."""
    spec = aj.SweepSpec.load(_spec(tmp_path, GP_SPEC))
    aj.run_sweep(spec, tmp_path / "s", progress=False)
    ds = aj.open_sweep(tmp_path / "s")
    n, nmll = ds["gp_samples"].values, ds["gp_nmll"].values
    # i = 4 r + 2 m + c: controller c, size m, draw r.
    np.testing.assert_array_equal(n, [10, 10, 20, 20] * 3)
    assert list(ds["model"].values.astype(str)) == ["gp"] * 12
    np.testing.assert_array_equal(nmll[0::2], nmll[1::2])  # FBL and ARFBL share the fit
    assert len(set(nmll[0::2].tolist())) == 6  # each (draw, size) its own
    # Draw 1, 20 samples, FBL (trajectory 7) rebuilt with the public API.
    plant = spec.base.make_plant()
    key = jax.random.fold_in(jax.random.key(3), 1)
    ref = aj.SinusoidReference.random(jax.random.split(jax.random.fold_in(key, 1))[0])
    k_data, k_fit = jax.random.split(jax.random.fold_in(key, 2))
    data = aj.identification_data(k_data, plant, n_samples=20)
    fit = aj.fit_gp(data, key=k_fit, n_restarts=2)
    sol = aj.simulate(plant, aj.FBL(aj.GPModel.from_fit(data, fit), aj.Gains.default()), ref, t1=0.3)
    # Another compiled program rounds differently, and L-BFGS carries that along its
    # path until it stops at the gradient tolerance (1e-5): equal to that tolerance.
    assert np.all(np.asarray(fit.grad_norm) < 1e-5)
    assert float(jnp.sum(fit.nmll)) == pytest.approx(nmll[7], rel=1e-9)
    assert float(sol.metrics.ss_rms) == pytest.approx(ds["ss_rms"].values[7], rel=1e-5)
    gp = aj.claim_rows(ds, "fbl")
    assert gp[0]["pairs"] == 6 and {r["value"] for r in gp if r["axis"] == "model"} == {"gp10", "gp20"}
    # The paired-difference figure: a panel per claim with a headline, its title the table's fraction.
    from arfbl_jax.experiments._report import _claims_figure

    titles = [ax.get_title() for ax in _claims_figure(ds, "fbl").axes if ax.get_visible()]
    headlined = [c for c in aj.CLAIMS if c.partner == "fbl" and c.headline]
    assert titles == [
        f"claim {c.number}: holds on {gp[0][f'claim{c.number}_fraction']:.0%} of 6 pairs" for c in headlined
    ]
    # Resumed with another chunk size: chunk [3, 6) starts inside draw 0 and reaches
    # into draw 1, then [6, 12).  The same records to the last bit (fits and runs in
    # the same programs of batch 2).
    aj.run_sweep(spec, tmp_path / "r", trajectories=3, chunk_size=6, progress=False)
    aj.run_sweep(spec, tmp_path / "r", chunk_size=6, progress=False)
    names = sorted(p.name.split(".")[0] for p in (tmp_path / "r" / "chunks").glob("*.nc"))
    assert names == ["000000000-000000003", "000000003-000000006", "000000006-000000012"]
    resumed = aj.open_sweep(tmp_path / "r")
    np.testing.assert_array_equal(resumed["trajectory"].values, np.arange(12))
    for k in ("ss_rms", "gp_nmll", "tv_per_s", "final_rho"):
        np.testing.assert_array_equal(resumed[k].values, ds[k].values)


def test_report_plots_each_grid_axis_and_few_heat_maps(reference_run):
    """Each grid axis gets its plot of every metric against its values, labelled with
    its unit; heat maps over the first two axes are one per value of the others while
    those have few values with data, else one pooled map (a 2 x 2 x 200 grid of few
    trajectories made 200 maps, 192 empty)."""
    from arfbl_jax.experiments._report import _axis, _heatmaps, axis_label
    from arfbl_jax.experiments._sweep import Axis

    fig = _axis(reference_run, Axis("k_rho", (500.0, 2000.0)))
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert panels[0].get_xlabel() == "k_rho [rad/s^3]" and panels[0].get_ylabel() == "ss_rms [rad]"
    assert [line.get_label() for line in panels[0].get_lines()] == ["arfbl", "fbl"]
    # Each controller in its colour, the same in every figure; the package's style sheet.
    assert [line.get_color() for line in panels[0].get_lines()] == [aj.look("arfbl")["color"], aj.look("FBL")["color"]]
    assert panels[0].xaxis.label.get_fontsize() == 9 and not panels[0].spines["top"].get_visible()
    rho = next(ax for ax in panels if ax.get_ylabel().startswith("final_rho"))
    assert [line.get_label() for line in rho.get_lines()] == ["arfbl", "fbl"]  # FBL's rho is 0, not NaN
    # A controller that records no rho (its rho metrics NaN): no empty rho panels.
    from arfbl_jax.experiments._report import _distributions

    no_rho = reference_run.copy()
    for m in ("final_rho", "mean_rho_ss", "rho_q3"):
        no_rho[m] = no_rho[m] * np.nan
    titles = [ax.get_title() for ax in _distributions(no_rho).axes if ax.get_visible()]
    assert "ss_rms" in titles and not {"final_rho", "mean_rho_ss", "rho_q3"} & set(titles)
    assert not any("rho" in ax.get_ylabel() for ax in _axis(no_rho, Axis("k_rho", (500.0, 2000.0))).axes)
    assert axis_label("k_rho") == "k_rho [rad/s^3]" and axis_label("control_dt") == "control_dt [s]"
    k_rho = Axis("k_rho", (500.0, 2000.0))
    eps = Axis("eps", tuple(sorted(set(reference_run["eps"].values.tolist()))))
    few = _heatmaps(reference_run, (k_rho, eps, Axis("draw", (0.0, 1.0, 99.0))))
    assert sorted(few) == ["heatmap_k_rho_eps_draw=0.png", "heatmap_k_rho_eps_draw=1.png"]  # draw 99 has none
    many = _heatmaps(reference_run, (k_rho, eps, Axis("trajectory", tuple(map(float, range(12))))))
    assert list(many) == ["heatmap_k_rho_eps.png"]


def test_report_with_every_pair_failed(tmp_path, reference_run):
    """Claims 3-6 on a GP store in which every pair has a failed member: no pair to
    decide them on, said so (an IndexError before)."""
    import json

    from arfbl_jax.experiments._report import _claims_figure, _claims_markdown

    ds = reference_run.copy()
    spec = json.loads(ds.attrs["spec"])
    spec["sweep"].update(models=["gp"], gp_samples=[10])
    ds.attrs["spec"] = json.dumps(spec)
    ds["model"] = ("trajectory", np.full(ds.sizes["trajectory"], "gp"))
    ds["status"] = ("trajectory", np.where(ds["controller"].values.astype(str) == "fbl", 3, 0))
    rows = aj.claim_rows(ds, "fbl")
    assert rows == [{"axis": "all", "value": "", "pairs": 0, "excluded_pairs": 6}]
    assert "No pair to decide them on: in all 6 a member failed." in _claims_markdown(rows, "fbl")
    assert _claims_figure(ds, "fbl") is None  # no empty panels


@pytest.mark.slow
def test_chain_sweep_and_report(tmp_path):
    """A sweep of a chain (the Panda's first three joints; notebook 04 sweeps all
    seven of the iiwa's): perturbed arms and references per draw, RFBL with bounds
    estimated per draw, per-joint metrics, a report with a column per joint."""
    text = f"""
[sweep]
trajectories = 8
batch = 4
controllers = ["fbl", "rfbl"]
perturbation_delta = 0.05

[base.plant]
robot = "urdf"
urdf = "{aj.robots.urdf_path("panda")}"
tip_link = "panda_link3"
payload_mass = 0.5

[base.run]
t1 = 0.02
"""
    assert main(["sweep", str(_spec(tmp_path, text)), "--out", str(tmp_path / "s")]) == 0
    ds = aj.open_sweep(tmp_path / "s")
    assert ds.sizes["joint"] == 3 and ds["omega"].shape == (8, 3, 3) and ds["ss_rms_joint"].shape == (8, 3)
    assert np.all(ds["status"].values == 0)
    fbl, rfbl = (ds.where(ds["controller"] == k, drop=True) for k in ("fbl", "rfbl"))
    assert len(np.unique(fbl["ss_rms"].values)) == 4  # every draw its own arm and reference
    np.testing.assert_array_equal(fbl["omega"].values, rfbl["omega"].values)  # paired draws
    assert np.all(rfbl["final_rho"].values > 0) and len(np.unique(rfbl["final_rho"].values)) == 4  # bounds per draw
    np.testing.assert_allclose(np.sqrt(np.sum(ds["ss_rms_joint"].values ** 2, -1)), ds["ss_rms"].values, rtol=1e-12)
    rows = aj.report(tmp_path / "s", tmp_path / "rep")
    assert [r["n_ok"] for r in rows if r["axis"] == "all"] == [4, 4]
    assert (tmp_path / "rep" / "joints.png").exists()
