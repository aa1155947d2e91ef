import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import batched
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

import arfbl_jax as aj
from arfbl_jax.core._misc import pairwise_sum


@pytest.fixture(scope="module")
def gp(plant):
    data = aj.identification_data(jax.random.key(0), plant)
    fit = eqx.filter_jit(aj.fit_gp)(data, key=jax.random.key(1), n_restarts=4)
    return data, fit, aj.GPModel.from_fit(data, fit)


def test_identification_data_follows_the_reference_and_the_plant(plant):
    data = aj.identification_data(jax.random.key(3), plant, n_samples=50)
    assert data.X.shape == (50, 6) and data.y.shape == (50, 2)
    ref = aj.SinusoidReference.random(jax.random.split(jax.random.key(3))[0])
    q, qdot, qdd = ref(jnp.asarray(7.0))  # sample k = 7 is at t = 7 s
    np.testing.assert_allclose(data.X[7], np.concatenate([q, qdot, qdd]), rtol=1e-12)
    np.testing.assert_allclose(data.y[7], plant.inverse_dynamics(q, qdot, qdd), rtol=1e-12)
    noisy = aj.identification_data(jax.random.key(3), plant, noise_std=0.1)
    assert 0.05 < float(jnp.std(noisy.y - data.y)) < 0.2


@eqx.filter_jit  # one program: eagerly, each of the GP's operations compiles on its own
def _tau_hat_at(model, X):
    """The GP's torque at the rows ``(q, qdot, qdd)`` of ``X``."""
    n = model.n_joints
    return jax.vmap(lambda x: model.tau_hat(x[:n], x[n : 2 * n], x[2 * n :]))(X)


def test_posterior_mean_matches_scikit_learn(gp):
    """Same maths, independent code: with the fitted hyperparameters fixed, the
    posterior means of GPJax (through GPModel) and scikit-learn agree."""
    data, fit, model = gp
    X, y = np.asarray(data.X), np.asarray(data.y)
    tests = X[:10] + 0.05 * np.random.default_rng(0).standard_normal((10, 6))
    ours = np.asarray(_tau_hat_at(model, jnp.asarray(tests)))
    for j in range(2):
        kernel = ConstantKernel(float(fit.variance[j]), "fixed") * RBF(
            np.asarray(fit.lengthscale[j]), "fixed"
        ) + WhiteKernel(
            float(fit.noise_std[j]) ** 2 + 1e-6,
            "fixed",  # GPJax adds 1e-6 jitter
        )
        sk = GaussianProcessRegressor(kernel, optimizer=None, normalize_y=False).fit(X, y[:, j])
        np.testing.assert_allclose(ours[:, j], sk.predict(tests), rtol=1e-6, atol=1e-6 * np.abs(y[:, j]).max())


@pytest.mark.parametrize("n", [1, 2, 3, 7, 50, 64])
def test_pairwise_sum_is_the_sum_over_the_last_axis(n):
    """The GP's sums over its samples: every term counted once, for odd and even
    lengths, within pairwise summation's rounding of the exact sum."""
    rng = np.random.default_rng(n)
    x = rng.standard_normal((4, 3, n)) * rng.choice([1e-3, 1.0, 1e3], (4, 3, n))
    ours = np.asarray(jax.jit(pairwise_sum)(jnp.asarray(x)))
    exact = np.vectorize(lambda i, j: math.fsum(x[i, j]))(*np.indices((4, 3)))
    assert ours.shape == (4, 3)
    np.testing.assert_allclose(
        ours, exact, rtol=0, atol=math.ceil(math.log2(n) + 1) * 2.3e-16 * np.abs(x).sum(-1).max()
    )
    np.testing.assert_array_equal(jax.grad(lambda x: pairwise_sum(x).sum())(jnp.asarray(x)), np.ones_like(x))


def test_components_are_the_torque_model_at_fixed_points(gp):
    _, _, m = gp
    q, v, u = jnp.array([0.3, -0.2]), jnp.array([0.7, -1.1]), jnp.array([2.0, -3.0])
    zero = jnp.zeros(2)
    # Each component is a sum over the samples of weight x kernel factors, computed in
    # another order: rounding is relative to sum |weights| (the weights of an optimal
    # fit are large and cancel), not to the result.
    tol = dict(rtol=0, atol=1e-14 * float(jnp.abs(m.weights).sum()))
    g = m.tau_hat(q, zero, zero)
    np.testing.assert_allclose(m.g(q), g, **tol)
    np.testing.assert_allclose(m.n(q, v), m.tau_hat(q, v, zero), **tol)
    for j in range(2):
        e = zero.at[j].set(1.0)
        np.testing.assert_allclose(m.M(q)[:, j], m.tau_hat(q, zero, e) - g, **tol)
    np.testing.assert_allclose(m.inverse_dynamics(q, v, u), m.M(q) @ u + m.n(q, v), **tol)
    print("sum |weights| =", float(jnp.abs(m.weights).sum()))


def test_fit_is_good_and_restarts_matter(gp, plant):
    data, fit, model = gp
    assert np.all(np.asarray(fit.nmll) <= np.asarray(fit.restart_nmll).min(1) + 1e-12)
    q = aj.model_quality(model, plant, jax.random.key(9), n_refs=2)
    # Held-out torque error is a small fraction of the torque: a real fit, not the
    # "everything is noise" optimum.
    assert all(r < 0.1 * s for r, s in zip(q["torque_rmse"], q["torque_rms"]))
    assert q["M_positive_definite_fraction"] > 0.99


def test_fit_maps_over_data_sets(plant):
    keys = jax.random.split(jax.random.key(5), 3)
    datas = batched(lambda k: aj.identification_data(k, plant, n_samples=20))(keys)
    fits = eqx.filter_jit(lambda ds, ks: jax.lax.map(lambda dk: aj.fit_gp(dk[0], key=dk[1], n_restarts=2), (ds, ks)))(
        datas, keys
    )
    assert fits.nmll.shape == (3, 2)
    one = eqx.filter_jit(aj.fit_gp)(jax.tree.map(lambda x: x[1], datas), key=keys[1], n_restarts=2)
    np.testing.assert_allclose(fits.nmll[1], one.nmll, rtol=1e-8)


def test_nmll_is_gpjax_conjugate_mll(plant):
    """The fit's own NMLL is GPJax's for the same model (kernel, likelihood, jitter)."""
    import gpjax as gpx

    from arfbl_jax.plants._gp import _gp_model, _nmll

    data = aj.identification_data(jax.random.key(2), plant, n_samples=30)

    @jax.jit  # one program: eagerly, each of GPJax's operations compiles on its own
    def both(log_h):
        h = jnp.exp(log_h)
        ref = -gpx.objectives.conjugate_mll(_gp_model(h[:6], h[6], h[7]), gpx.Dataset(X=data.X, y=data.y[:, :1]))
        return _nmll(log_h, data.X, data.y[:, 0]), ref

    for log_h in jax.random.normal(jax.random.key(3), (4, 8)):
        ours, ref = both(log_h)
        assert float(ours) == pytest.approx(float(ref), rel=1e-9, abs=1e-9)


@pytest.mark.slow
def test_fit_reaches_scikit_learns_optimum_on_20_data_sets(plant):
    """Same kernel (ARD RBF x variance + noise, GPJax's 1e-6 jitter as scikit-learn's
    alpha), independent optimiser: on 20 experiment-2 data sets (50 samples) our
    L-BFGS fit converges and its NMLL is at most scikit-learn's L-BFGS-B optimum
    (9 starts, wide bounds) plus 1e-3 per sample."""
    keys = jax.random.split(jax.random.key(11), 20)
    datas = batched(lambda k: aj.identification_data(k, plant))(keys)
    fits = jax.jit(lambda ds, ks: jax.lax.map(lambda dk: aj.fit_gp(dk[0], key=dk[1]), (ds, ks)))(datas, keys)
    assert np.all(np.asarray(fits.grad_norm) < 1e-5)  # every best restart converged (gtol)
    gaps = []
    for i in range(20):
        X, Y = np.asarray(datas.X[i]), np.asarray(datas.y[i])
        for j in range(2):
            kernel = ConstantKernel(float(np.mean(Y[:, j] ** 2)), (1e-8, 1e8)) * RBF(
                np.std(X, 0), (1e-5, 1e5)
            ) + WhiteKernel(1e-2, (1e-12, 1e4))
            sk = GaussianProcessRegressor(kernel, alpha=1e-6, n_restarts_optimizer=8, random_state=i)
            with warnings.catch_warnings():  # lengthscales at their bound: irrelevant inputs
                warnings.simplefilter("ignore")
                sk.fit(X, Y[:, j])
            gaps.append(float(fits.nmll[i, j]) + sk.log_marginal_likelihood_value_)
    print("NMLL ours - scikit-learn's, per data set and joint:", np.round(gaps, 3))
    assert max(gaps) <= 1e-3 * 50


def test_gp_model_in_the_closed_loop_vmaps_and_differentiates(gp, plant, reference, gains):
    _, _, m = gp
    # With this model the fast mode of the smoothed law is resolved by the 1 ms step
    # from temperature ~0.3 (at 0.1 central differences of different steps disagree
    # in sign: the discrete loop chatters); see docs/conventions.md.
    ctrl = aj.ARFBL(m, gains, k_rho=500.0, switching=aj.Switching("smooth", 0.3))
    cost = lambda k: (
        aj.simulate(plant, eqx.tree_at(lambda c: c.k_rho, ctrl, k), reference, t1=0.5, e0=0.05).metrics.ss_rms
    )
    g = jax.jit(jax.grad(cost))(jnp.asarray(500.0))
    fd = (jax.jit(cost)(jnp.asarray(501.0)) - jax.jit(cost)(jnp.asarray(499.0))) / 2
    assert float(g) == pytest.approx(float(fd), rel=1e-3, abs=1e-12)


def test_posterior_std_is_gpjax_latent_std(gp, tmp_path):
    """Each joint's posterior standard deviation against GPJax's latent predictive
    distribution (which adds the jitter to the test point's prior variance), at held-out
    and training inputs, and far from the data; kept by a model file saved with its fit."""
    import gpjax as gpx

    from arfbl_jax.plants._gp import JITTER, _gp_model

    data, fit, model = gp
    x = jnp.concatenate([data.X[:5] + 0.05, data.X[5:8]])
    got = batched(lambda x: model.posterior_std(x[:2], x[2:4], x[4:]))(x)

    @jax.jit  # one program: eagerly, each of GPJax's operations compiles on its own
    def latent_variance(j):
        post = _gp_model(fit.lengthscale[j], fit.variance[j], fit.noise_std[j])
        y = jax.lax.dynamic_slice_in_dim(data.y, j, 1, axis=1)
        return post.predict(x, train_data=gpx.Dataset(X=data.X, y=y)).variance - JITTER

    for j in range(2):
        var = latent_variance(j)
        np.testing.assert_allclose(got[:, j] ** 2, var, rtol=1e-6, atol=1e-9 * float(fit.variance[j]))
    far = data.X[0] + 1e3  # beyond every lengthscale: the prior's standard deviation
    np.testing.assert_allclose(model.posterior_std(far[:2], far[2:4], far[4:]), np.sqrt(fit.variance), rtol=1e-12)
    model.save(tmp_path / "gp.npz", data, fit)
    np.testing.assert_array_equal(aj.GPModel.load(tmp_path / "gp.npz").cholesky, model.cholesky)
    without = tmp_path / "mean_only.npz"
    model.save(without)
    with pytest.raises(ValueError, match="GPRFBL: beta .* posterior covariance"):
        aj.GPRFBL(aj.GPModel.load(without), aj.Gains.default())


def test_variance_term_sets_rho_and_differentiates(gp, plant, reference, gains):
    """GPRFBL's rho is beta times the bound at the measured state; ARFBL with the term
    adds it to its adapted rho; d cost / d beta agrees with central differences."""
    _, _, m = gp
    ctrl = aj.GPRFBL(m, gains, beta=2.0)
    q, qdot, qdd = reference(jnp.asarray(0.3))
    t = jnp.asarray(0.3)
    sig = aj.Signals(t, q + 0.01, qdot, q, qdot, qdd, -0.01 * jnp.ones(2), jnp.zeros(2))
    u0 = qdd + gains.kp * sig.e
    bound = np.linalg.norm(np.linalg.inv(m.M(sig.q))) * np.linalg.norm(m.posterior_std(sig.q, qdot, u0))
    np.testing.assert_allclose(ctrl.rho(jnp.asarray(0.0), sig), 2.0 * bound, rtol=1e-12)
    both = aj.ARFBL(m, gains, beta=2.0)
    np.testing.assert_allclose(both.rho(jnp.asarray(3.0), sig), 3.0 + 2.0 * bound, rtol=1e-12)
    smooth = aj.Switching("smooth", 0.3)

    @jax.jit
    def cost(beta):
        c = aj.GPRFBL(m, gains, beta=beta, switching=smooth)
        return aj.simulate(plant, c, reference, t1=0.5, e0=0.05).metrics.ss_rms

    g = jax.grad(cost)(jnp.asarray(2.0))
    fd = (cost(jnp.asarray(2.0 + 1e-4)) - cost(jnp.asarray(2.0 - 1e-4))) / 2e-4
    assert abs(float(g)) > 1e-8
    assert float(g) == pytest.approx(float(fd), rel=1e-5)


def test_variance_term_needs_a_gp_model():
    with pytest.raises(aj.ConfigError, match="gprfbl: needs a GP model"):
        aj.Experiment.from_dict({"run": {"controller": "gprfbl"}, "controller": {"beta": 1.0}})
    zero = {"beta": 0.0}  # ARFBL's "none", not a GP-variance controller's
    with pytest.raises(aj.ConfigError, match=r"controller.beta: must be in \(0, inf\) for gprfbl"):
        aj.Experiment.from_dict({"run": {"controller": "gprfbl"}, "model": {"kind": "gp"}, "controller": zero})
    with pytest.raises(aj.ConfigError, match=r"base.controller.beta: must be in \(0, inf\) for gprfbl"):
        aj.SweepSpec.from_dict(
            {"sweep": {"controllers": ["gprfbl"], "models": ["gp"], "gp_samples": [10]}, "base": {"controller": zero}}
        )
    exp = aj.Experiment.from_dict({"controller": {"beta": 1.0}})  # ARFBL with the term, an analytic model
    with pytest.raises(ValueError, match="ARFBL: beta .* got RRArm"):
        exp.make_controller(exp.make_model(exp.make_arm()))
    with pytest.raises(ValueError, match="ARFBL: beta"):
        aj.ARFBL(aj.RRArm(), aj.Gains.default(), beta=1.0)


@pytest.mark.parametrize(
    "X, y, match",
    [
        (np.zeros((50, 5)), np.zeros((50, 2)), "shape"),
        (np.zeros((50, 6)), np.zeros((40, 2)), "shape"),
        (np.zeros((3, 6)), np.zeros((3, 2)), "at least"),
        (np.full((50, 6), np.nan), np.zeros((50, 2)), "finite"),
    ],
)
def test_bad_data_rejected(X, y, match):
    with pytest.raises(ValueError, match=match):
        aj.GPData(X, y)


def test_data_files(tmp_path, plant):
    data = aj.identification_data(jax.random.key(0), plant, n_samples=10)
    np.savez(tmp_path / "d.npz", X=np.asarray(data.X), y=np.asarray(data.y))
    np.testing.assert_array_equal(aj.GPData.load(tmp_path / "d.npz").y, data.y)
    table = np.concatenate([data.X, data.y], 1)
    np.savetxt(tmp_path / "d.csv", table, delimiter=",", header="q1,q2,qd1,qd2,qdd1,qdd2,tau1,tau2")
    np.testing.assert_allclose(aj.GPData.load(tmp_path / "d.csv").X, data.X, rtol=1e-15)
    np.savetxt(tmp_path / "bad.csv", table[:, :7], delimiter=",", header="x")
    with pytest.raises(ValueError, match="4N columns"):
        aj.GPData.load(tmp_path / "bad.csv")
    with pytest.raises(ValueError, match="not found"):
        aj.GPData.load(tmp_path / "missing.npz")


def test_model_file_round_trip_and_weights_used_as_given(tmp_path, gp):
    data, fit, model = gp
    model.save(tmp_path / "gp.npz", data, fit)
    loaded = aj.GPModel.load(tmp_path / "gp.npz")
    x = jnp.asarray(np.asarray(data.X[:8]) + 0.03)
    np.testing.assert_array_equal(_tau_hat_at(loaded, x), _tau_hat_at(model, x))
    # Weights from elsewhere (scikit-learn's alpha_, solved without jitter) are used
    # exactly: the loaded model predicts what scikit-learn predicts.
    X, y = np.asarray(data.X), np.asarray(data.y)
    alpha, sk = [], []
    for j in range(2):
        kernel = ConstantKernel(float(fit.variance[j]), "fixed") * RBF(np.asarray(fit.lengthscale[j]), "fixed")
        kernel = kernel + WhiteKernel(float(fit.noise_std[j]) ** 2 + 1e-3, "fixed")
        reg = GaussianProcessRegressor(kernel, optimizer=None).fit(X, y[:, j])
        alpha.append(reg.alpha_)
        sk.append(reg.predict(np.asarray(x)))
    np.savez(tmp_path / "sk.npz", X=X, lengthscale=fit.lengthscale, variance=fit.variance, alpha=np.stack(alpha, 1))
    given = aj.GPModel.load(tmp_path / "sk.npz")
    np.testing.assert_array_equal(given.alpha, np.stack(alpha))
    # Rounding of the sums is relative to sum |weights| (as above), here about 1e5.
    atol = 1e-14 * float(jnp.abs(given.weights).sum())
    np.testing.assert_allclose(_tau_hat_at(given, x), np.stack(sk, 1), rtol=0, atol=atol)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(alpha=None), "missing arrays \\['alpha'\\]"),
        (dict(lengthscale=np.ones((2, 5))), "lengthscale must have shape \\(2, 6\\)"),
        (dict(alpha=np.ones((9, 2))), "alpha must have shape \\(10, 2\\)"),
        (dict(variance=np.array([1.0, -1.0])), "variance must be > 0"),
        (dict(X=np.full((10, 6), np.inf)), "X must be finite"),
        (dict(X=np.zeros((10, 0))), "X is empty \\(shape \\(10, 0\\)\\)"),
        (dict(alpha=np.ones((10, 2), complex)), "alpha must hold real numbers, got complex128"),
        (dict(X=np.zeros((10, 6), "U3")), "X must hold real numbers"),
    ],
)
def test_bad_model_files_rejected(tmp_path, change, match):
    arrays = dict(X=np.zeros((10, 6)), lengthscale=np.ones((2, 6)), variance=np.ones(2), alpha=np.ones((10, 2)))
    arrays = {k: v for k, v in {**arrays, **change}.items() if v is not None}
    np.savez(tmp_path / "m.npz", **arrays)
    with pytest.raises(ValueError, match=match):
        aj.GPModel.load(tmp_path / "m.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a readable .npz"):
        aj.GPModel.load(tmp_path / "junk.npz")


def test_a_model_file_too_large_to_hold_is_refused_from_its_header(tmp_path):
    """A small file whose array would not fit in memory (zeros compress to nothing) is
    refused before anything is allocated."""
    import zipfile

    arrays = dict(X=np.zeros((10, 6)), lengthscale=np.ones((2, 6)), variance=np.ones(2), alpha=np.ones((10, 2)))
    huge = tmp_path / "bomb.npz"
    with zipfile.ZipFile(huge, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in arrays.items():
            if k != "X":
                z.writestr(f"{k}.npy", _npy_bytes(v))
        with z.open("X.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": (10**5, 10**4)})
            block = bytes(1 << 20)
            for _ in range(100):  # 100 MB of the declared 8 GB: enough to make the point
                f.write(block)
    assert huge.stat().st_size < 1 << 20
    with pytest.raises(ValueError, match=r"X has shape \(100000, 10000\), more than 1e\+08 values"):
        aj.GPModel.load(huge)


def _npy_bytes(a):
    import io

    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


@pytest.fixture(scope="module")
def panda_gp():
    """A GP of the Panda (7 joints: 21 inputs, 7 outputs) from 50 samples around its
    home pose, as `model.kind = "gp"` fits it."""
    exp = aj.Experiment.from_dict({"plant": {"robot": "panda"}, "model": {"kind": "gp"}, "gp": {"n_restarts": 2}})
    plant = exp.make_plant()
    model, data, fit = exp.make_gp()
    return exp, plant, model, data, fit


def test_chain_gp_components_and_held_out_quality(panda_gp):
    exp, plant, m, data, fit = panda_gp
    assert data.X.shape == (50, 21) and data.y.shape == (50, 7) and fit.lengthscale.shape == (7, 21)
    assert m.n_joints == 7
    k = jax.random.split(jax.random.key(4), 3)
    q = jnp.asarray(exp.home) + 0.1 * jax.random.normal(k[0], (7,))
    v, u, zero = jax.random.normal(k[1], (7,)), jax.random.normal(k[2], (7,)), jnp.zeros(7)
    tol = dict(rtol=0, atol=1e-14 * float(jnp.abs(m.weights).sum()))

    @eqx.filter_jit  # one program: eagerly, each of the GP's operations compiles on its own
    def components(m):
        g = m.tau_hat(q, zero, zero)
        columns = jax.vmap(lambda e: m.tau_hat(q, zero, e) - g, out_axes=1)(jnp.eye(7))
        pairs = [(m.g(q), g), (m.n(q, v), m.tau_hat(q, v, zero)), (m.M(q), columns)]
        return [*pairs, (m.inverse_dynamics(q, v, u), m.M(q) @ u + m.n(q, v))]

    for got, want in components(m):
        np.testing.assert_allclose(got, want, **tol)
    quality = aj.model_quality(m, plant, jax.random.key(9), n_refs=2, **exp.reference_distribution)
    ratio = np.array(quality["torque_rmse"]) / np.array(quality["torque_rms"])
    print("held-out torque RMSE / RMS per joint:", ratio.round(3), "M rel error", quality["M_rel_error"])
    # Better than predicting no torque on every joint, from 50 samples in 21 dimensions.
    assert np.all(ratio < 1.0) and ratio.mean() < 0.5


def test_chain_gp_files_round_trip(tmp_path, panda_gp):
    exp, _, model, data, fit = panda_gp
    model.save(tmp_path / "gp.npz", data, fit)
    loaded = aj.GPModel.load(tmp_path / "gp.npz")
    x = data.X[:5] + 0.01
    np.testing.assert_array_equal(_tau_hat_at(loaded, x), _tau_hat_at(model, x))
    table = np.concatenate([data.X, data.y], 1)
    np.savetxt(tmp_path / "d.csv", table, delimiter=",", header="28 columns")
    assert aj.GPData.load(tmp_path / "d.csv").y.shape == (50, 7)
    with pytest.raises(aj.ConfigError, match="gp.data_file: data of 7 joints for an arm of 2"):
        aj.Experiment.from_dict({"model": {"kind": "gp"}, "gp": {"data_file": str(tmp_path / "d.csv")}}).make_gp()
    with pytest.raises(aj.ConfigError, match="gp.model_file: a GP of 7 joints for an arm of 2"):
        aj.Experiment.from_dict({"model": {"kind": "gp"}, "gp": {"model_file": str(tmp_path / "gp.npz")}}).make_gp()
    with pytest.raises(ValueError, match="X must have shape \\(50, 21\\)"):
        aj.GPData(data.X[:, :20], data.y)


def test_gp_data_come_from_the_arm_before_the_pick_up():
    """With a payload picked up during the run, the GP is identified on the arm without
    it, as a robot is before its task (`arfbl-jax simulate` passes the timed plant)."""
    settings = {"model": {"kind": "gp"}, "gp": {"n_samples": 10, "n_restarts": 1}}
    exp = aj.Experiment.from_dict({**settings, "plant": {"payload_mass": 1.0, "payload_t_on": 0.1}})
    assert isinstance(exp.make_plant(), aj.TimedPayload)
    free = aj.Experiment.from_dict(settings)
    np.testing.assert_array_equal(exp.make_gp()[1].y, free.make_gp()[1].y)
