"""Black-box inverse-dynamics model: one exact GP per joint torque (GPJax 1.0), and
the dynamics components derived from its posterior mean (paper section IV, V-B).

    g_hat(q)     = tau_hat(q, 0, 0)
    M_hat(q) e_j = tau_hat(q, 0, e_j) - g_hat(q)      (a unit step in qdd)
    n_hat(q, v)  = tau_hat(q, v, 0)

Everything is generic in the number of joints N: the inputs are ``(q, qdot, qdd)``
(3N numbers), one GP per joint torque (N outputs).
"""

import math
import zipfile
from pathlib import Path
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg
import numpy as np
import optax
from jaxtyping import Array, Float, Int, PRNGKeyArray

from ..core._files import atomic_write
from ..core._misc import pairwise_sum, solve, sum_terms
from ..core._programs import persistent_jit
from ..core._references import SinusoidReference
from ._dynamics import AbstractModel

MIN_SAMPLES = 5


MAX_ELEMENTS = 10**8  # per array of a GP file: 800 MB of float64, far beyond a GP's


def _load_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The real arrays ``keys`` of the ``.npz`` file ``path``, as floats; ``ValueError``
    naming the file and what is wrong.  Each array's header (shape, type) is read and
    checked before its data: a small file may hold an array that does not fit in
    memory."""
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a readable .npz file (not a zip archive)")
    try:
        with zipfile.ZipFile(path) as archive:
            names = {n.removesuffix(".npy") for n in archive.namelist()}
            missing = [k for k in keys if k not in names]
            if missing:
                raise ValueError(f"{path}: missing arrays {missing} (found {sorted(names)})")
            for k in keys:
                with archive.open(f"{k}.npy") as member:
                    version = np.lib.format.read_magic(member)
                    if version not in ((1, 0), (2, 0)):
                        raise ValueError(f"{path}: {k} is in .npy format {version}, not 1.0 or 2.0")
                    read = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shape, _, dtype = read(member)
                if dtype.kind not in "iuf":
                    raise ValueError(f"{path}: {k} must hold real numbers, got {dtype} values")
                if math.prod(shape) > MAX_ELEMENTS:
                    raise ValueError(f"{path}: {k} has shape {shape}, more than {MAX_ELEMENTS:.0e} values")
                if 0 in shape:
                    raise ValueError(f"{path}: {k} is empty (shape {shape})")
        with np.load(path, allow_pickle=False) as f:
            return {k: np.asarray(f[k], dtype=float) for k in keys}
    except (OSError, EOFError, TypeError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a readable .npz file ({err})") from None


class GPData(eqx.Module):
    """Identification data: inputs ``X = (q, qdot, qdd)`` (N joints: 3N columns) and
    torques ``y`` (N columns)."""

    X: Float[Array, "sample 3*joint"] = eqx.field(converter=jnp.asarray)
    y: Float[Array, "sample joint"] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        X, y = self.X, self.y
        if y.ndim != 2 or y.shape[1] < 1:
            raise ValueError(f"GP data: y must have shape (samples, joints) (one torque per joint), got {y.shape}")
        n = y.shape[1]
        if X.shape != (y.shape[0], 3 * n):
            raise ValueError(
                f"GP data: X must have shape ({y.shape[0]}, {3 * n}) = (q, qdot, qdd) of {n} joints, got {X.shape}"
            )
        if X.shape[0] < MIN_SAMPLES:
            raise ValueError(f"GP data: need at least {MIN_SAMPLES} samples, got {X.shape[0]}")
        try:
            finite = bool(jnp.all(jnp.isfinite(X)) and jnp.all(jnp.isfinite(y)))
        except jax.errors.ConcretizationTypeError:
            return  # traced (vmapped data sets): checked when concrete
        if not finite:
            raise ValueError("GP data: X and y must be finite (found NaN or inf)")

    @classmethod
    def load(cls, path: str | Path) -> "GPData":
        """From ``.npz`` (arrays ``X``, ``y``) or ``.csv`` (one header line, then 4N
        columns for N joints: q1..qN, qd1..qdN, qdd1..qddN, tau1..tauN)."""
        path = Path(path)
        if not path.exists():
            raise ValueError(f"GP data file not found: {path}")
        if path.suffix == ".npz":
            arrays = _load_npz(path, ("X", "y"))
            return cls(arrays["X"], arrays["y"])
        if path.suffix == ".csv":
            try:
                table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
            except ValueError as err:
                raise ValueError(f"{path}: not a numeric CSV: {err}") from None
            n, rest = divmod(table.shape[1], 4)
            if rest or n == 0:
                raise ValueError(
                    f"{path}: expected 4N columns for N joints (q, qd, qdd, tau; 8 for the RR arm), "
                    f"got {table.shape[1]}"
                )
            return cls(table[:, : 3 * n], table[:, 3 * n :])
        raise ValueError(f"GP data file must be .npz or .csv, got {path.name}")


def identification_data(
    key: PRNGKeyArray,
    plant: AbstractModel,
    *,
    n_samples: int = 50,
    rate: float = 1.0,
    amplitude=0.25,
    n_terms: int = 3,
    omega_min: float = math.pi,
    omega_max: float = 3 * math.pi,
    home=None,
    noise_std: float = 0.0,
) -> GPData:
    """One reference-type trajectory of the plant's joints (its own random frequencies
    in ``[omega_min, omega_max]``, around ``home``) sampled at ``t_k = k / rate``,
    ``k = 0..n_samples-1``; torques from the plant's inverse dynamics, plus optional
    Gaussian noise (docs/conventions.md, experiment 2)."""
    k_ref, k_noise = jax.random.split(key)
    ref = SinusoidReference.random(
        k_ref,
        n_joints=plant.n_joints,
        n_terms=n_terms,
        amplitude=amplitude,
        omega_min=omega_min,
        omega_max=omega_max,
        home=home,
    )
    ts = jnp.arange(n_samples, dtype=float) / rate
    q, qdot, qdd = jax.vmap(ref)(ts)
    y = jax.vmap(plant.inverse_dynamics)(q, qdot, qdd)
    y = y + noise_std * jax.random.normal(k_noise, y.shape)
    return GPData(jnp.concatenate([q, qdot, qdd], -1), y)


class GPFit(eqx.Module):
    """Fitted hyperparameters per joint GP (best of the restarts), with how the best
    restart's L-BFGS run ended."""

    lengthscale: Float[Array, "joint 3*joint"]
    variance: Float[Array, " joint"]
    noise_std: Float[Array, " joint"]
    nmll: Float[Array, " joint"]  # final negative log marginal likelihood of the best
    restart_nmll: Float[Array, "joint restart"]
    grad_norm: Float[Array, " joint"]  # ||d NMLL / d log(hyperparameters)|| at the best
    iterations: Int[Array, " joint"]  # L-BFGS iterations of the best restart


_MODEL_SHAPES = {"X": ("s", "3n"), "lengthscale": ("n", "3n"), "variance": ("n",), "alpha": ("s", "n")}
JITTER = 1e-6  # GPJax's default, added to the kernel matrix's diagonal (a noise floor)


def _gp_model(lengthscale, variance, noise_std):
    import gpjax as gpx  # here: it takes a second to import, and only the fit needs it

    kernel = gpx.kernels.RBF(lengthscale=lengthscale, variance=variance)
    prior = gpx.gps.Prior(mean_function=gpx.mean_functions.Zero(), kernel=kernel, jitter=JITTER)
    return prior * gpx.likelihoods.Gaussian(obs_stddev=noise_std)


def _sigma(X, lengthscale, variance, noise_std):
    """``variance K(X, X) + (noise_std^2 + jitter) I``: the matrix the fit factors."""
    d = (X[:, None, :] - X[None, :, :]) / lengthscale
    return variance * jnp.exp(-0.5 * jnp.sum(d**2, -1)) + (noise_std**2 + JITTER) * jnp.eye(X.shape[0])


def _nmll(log_hyper, X, y):
    """The negative log marginal likelihood of the model of :func:`_gp_model` (equal to
    GPJax's ``conjugate_mll``, tests/test_gp.py) as a function of ``log(lengthscale_1..D,
    variance, noise_std)`` (D inputs), written out: GPJax's objective is the same value
    at many times the cost per evaluation of value and gradient."""
    h, d = jnp.exp(log_hyper), X.shape[1]
    L = jnp.linalg.cholesky(_sigma(X, h[:d], h[d], h[d + 1]))
    a = jax.scipy.linalg.solve_triangular(L, y, lower=True)
    return 0.5 * jnp.dot(a, a) + jnp.sum(jnp.log(jnp.diag(L))) + 0.5 * X.shape[0] * math.log(2 * math.pi)


def _lbfgs(loss, x0, max_iters, gtol):
    """Minimise ``loss`` from ``x0`` with optax's L-BFGS (zoom line search) until the
    gradient norm is below ``gtol`` or ``max_iters`` iterations."""
    optim = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    def step(carry):
        x, state = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = optim.update(grad, state, x, value=value, grad=grad, value_fn=loss)
        return optax.apply_updates(x, updates), state

    def going(carry):
        count = optax.tree_utils.tree_get(carry[1], "count")
        grad = optax.tree_utils.tree_get(carry[1], "grad")
        return (count == 0) | ((count < max_iters) & (optax.tree_utils.tree_norm(grad) >= gtol))

    x, state = jax.lax.while_loop(going, step, (x0, optim.init(x0)))
    value, grad = jax.value_and_grad(loss)(x)
    return x, value, optax.tree_utils.tree_norm(grad), optax.tree_utils.tree_get(state, "count")


def _fit_one(X, y, key, n_restarts, max_iters, gtol):
    """One joint's GP: L-BFGS on the NMLL in log hyperparameters from ``n_restarts``
    starts, the best kept."""
    d = X.shape[1]
    x_scale = jnp.maximum(jnp.std(X, 0), 1e-3)
    y_power = jnp.mean(y**2)
    # The first start is the data's scales: lengthscales = input stds, variance =
    # mean(y^2), noise std = 1 % of rms(y).  The others draw lengthscales log-uniform in
    # [0.1, 10] input stds, the variance in [0.3, 3] mean(y^2) and the noise std in
    # [1e-6, 0.3] rms(y): they span the "interpolating", "signal" and "all noise" basins.
    log_scale = jnp.concatenate([jnp.log(x_scale), jnp.log(y_power)[None], 0.5 * jnp.log(y_power)[None]])
    lo = jnp.log(jnp.array([0.1] * d + [0.3, 1e-6]))
    hi = jnp.log(jnp.array([10.0] * d + [3.0, 0.3]))
    x0 = log_scale + jax.random.uniform(key, (n_restarts, d + 2), minval=lo, maxval=hi)
    x0 = x0.at[0].set(log_scale + jnp.log(jnp.array([1.0] * (d + 1) + [0.01])))
    # lax.map, not vmap: batched while loops of this line search hang XLA's CPU
    # runtime (jax 0.10.2) from about 20 batch members on.
    x, nmll, grad_norm, count = jax.lax.map(lambda x0: _lbfgs(lambda x: _nmll(x, X, y), x0, max_iters, gtol), x0)
    nmll = jnp.where(jnp.isfinite(nmll), nmll, jnp.inf)
    best = jnp.argmin(nmll)
    h = jnp.exp(x[best])
    return h[:d], h[d], h[d + 1], nmll[best], nmll, grad_norm[best], count[best]


def fit_gp(
    data: GPData,
    *,
    key: PRNGKeyArray,
    n_restarts: int = 8,
    max_iters: int = 300,
    gtol: float = 1e-5,
) -> GPFit:
    """Maximise each joint GP's log marginal likelihood with L-BFGS (optax) from
    ``n_restarts`` initial hyperparameters and keep the best.  Each run stops when the
    gradient of the NMLL with respect to the log hyperparameters has norm below
    ``gtol``, or after ``max_iters`` iterations; ``GPFit.grad_norm`` says which.  The
    best runs converge in 40-130 iterations; runs from poor starts (near-singular
    kernel matrices) are the ones that meet ``max_iters``.

    Pure and jittable.  Over many data sets use ``jax.lax.map``, not ``vmap`` (see
    ``_fit_one``)."""
    keys = jax.random.split(key, data.y.shape[1])
    fit = lambda yk: _fit_one(data.X, yk[0], yk[1], n_restarts, max_iters, gtol)
    ell, var, noise, nmll, all_nmll, grad_norm, count = jax.lax.map(fit, (data.y.T, keys))
    return GPFit(ell, var, noise, nmll, all_nmll, grad_norm, count)


class GPModel(AbstractModel):
    """The GP posterior mean as a model: ``tau_hat`` and the components above.

    Defined by the training inputs ``X``, each joint's RBF ``lengthscale`` and
    ``variance``, and its representer weights ``alpha = Sigma^{-1} y``, so that
    ``tau_hat_j(x) = variance_j sum_n alpha_jn k_j(x, X_n)``.  Built from a fit
    (:meth:`from_fit`), or from a file (:meth:`load`) with the weights used exactly as
    given.  Everything that does not depend on the state is computed once, here: the
    weights scaled by the variance, and the kernel factors of the velocity and
    acceleration inputs at the fixed points ``qdot = 0`` and ``qdd in {0, e_1 .. e_N}``.
    The RBF kernel factorises over input dimensions, so one evaluation of the ``q``
    factor serves ``g_hat``, ``M_hat`` and ``n_hat``.

    ``cholesky`` (the lower Cholesky factor of ``Sigma`` per joint; ``None`` when the
    noise level is not known) gives :meth:`posterior_std`.
    """

    float32_safe: ClassVar[bool] = False  # see GP_IN_FLOAT32 in _simulate.py
    X: Float[Array, "sample 3*joint"]
    lengthscale: Float[Array, "joint 3*joint"]
    variance: Float[Array, " joint"]
    alpha: Float[Array, "joint sample"]
    inv_ell: Float[Array, "joint 3*joint"]
    weights: Float[Array, "joint sample"]  # variance * alpha
    k_v0: Float[Array, "joint sample"]  # velocity factor at qdot = 0
    k_a0: Float[Array, "joint sample"]  # acceleration factor at qdd = 0
    dk_a: Float[Array, "joint column sample"]  # acceleration factor at qdd = e_column, less k_a0
    cholesky: Float[Array, "joint sample sample"] | None

    def __init__(self, X, lengthscale, variance, alpha, noise_std=None):
        self.X, self.lengthscale, self.variance, self.alpha = X, lengthscale, variance, alpha
        if noise_std is None:
            self.cholesky = None
        else:
            factor = lambda ell, var, noise: jnp.linalg.cholesky(_sigma(X, ell, var, noise))
            self.cholesky = jax.vmap(factor)(lengthscale, variance, jnp.asarray(noise_std))
        self.inv_ell = 1.0 / lengthscale
        self.weights = variance[:, None] * alpha
        n = self.n_joints
        self.k_v0 = _factor(jnp.zeros(n), X[:, n : 2 * n], self.inv_ell[:, n : 2 * n])
        self.k_a0 = _factor(jnp.zeros(n), X[:, 2 * n :], self.inv_ell[:, 2 * n :])
        steps = jax.vmap(lambda a: _factor(a, X[:, 2 * n :], self.inv_ell[:, 2 * n :]), out_axes=1)(jnp.eye(n))
        self.dk_a = steps - self.k_a0[:, None, :]

    @property
    def n_joints(self) -> int:
        return self.X.shape[1] // 3

    @classmethod
    def from_fit(cls, data: GPData, fit: GPFit) -> "GPModel":
        """The posterior mean of the fitted GPs (GPJax's representer weights, with the
        fit's jitter)."""
        return _posterior_mean(cls, data, fit)

    def save(self, path: str | Path, data: GPData | None = None, fit: GPFit | None = None) -> None:
        """Write ``.npz``: ``X``, ``lengthscale``, ``variance``, ``alpha`` (sample x
        joint), and, given the data and fit, ``y``, ``noise_std`` and ``nmll`` for the
        record (:meth:`load` reads only the first four)."""
        arrays = dict(X=self.X, lengthscale=self.lengthscale, variance=self.variance, alpha=self.alpha.T)
        if data is not None:
            arrays["y"] = data.y
        if fit is not None:
            arrays.update(noise_std=fit.noise_std, nmll=fit.nmll)

        def write(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})

        atomic_write(path, write)

    @classmethod
    def load(cls, path: str | Path) -> "GPModel":
        """A GP posterior mean from ``.npz`` with arrays ``X`` (sample x 3N: q, qdot,
        qdd of N joints), ``lengthscale`` (joint x 3N), ``variance`` (joint) and
        ``alpha`` (sample x joint, the representer weights ``Sigma^{-1} y``), as :meth:`save` writes them;
        the weights are used as given, without re-solving.  With ``noise_std`` (joint),
        as :meth:`save` writes it given the fit, the model has :meth:`posterior_std`."""
        path = Path(path)
        if path.suffix != ".npz":
            raise ValueError(f"GP model file must be .npz, got {path.name}")
        if not path.is_file():
            raise ValueError(f"GP model file not found: {path}")
        arrays = _load_npz(path, tuple(_MODEL_SHAPES))
        dims = {"s": arrays["X"].shape[0] if arrays["X"].ndim == 2 else -1}
        dims["n"] = arrays["variance"].shape[0] if arrays["variance"].ndim == 1 else -1
        dims["3n"] = 3 * dims["n"]
        for key, shape in _MODEL_SHAPES.items():
            want = tuple(dims[d] for d in shape)
            if arrays[key].shape != want:
                raise ValueError(f"{path}: {key} must have shape {want}, got {arrays[key].shape}")
            if not np.all(np.isfinite(arrays[key])):
                raise ValueError(f"{path}: {key} must be finite (found NaN or inf)")
        for key in ("lengthscale", "variance"):
            if not np.all(arrays[key] > 0):
                raise ValueError(f"{path}: {key} must be > 0")
        a = {k: jnp.asarray(v) for k, v in arrays.items()}
        with np.load(path, allow_pickle=False) as f:
            noise = np.asarray(f["noise_std"], dtype=float) if "noise_std" in f else None
        if noise is not None and (noise.shape != (dims["n"],) or not np.all(np.isfinite(noise)) or np.any(noise < 0)):
            raise ValueError(f"{path}: noise_std must be {dims['n']} finite values >= 0, got {noise.tolist()}")
        return cls(a["X"], a["lengthscale"], a["variance"], a["alpha"].T, noise)

    def posterior_std(self, q, qdot, qdd) -> Float[Array, " joint"]:
        """Each joint torque's posterior standard deviation (of the latent function,
        without the noise): ``sqrt(variance - |L^{-1} k|^2)``, ``k`` the kernel column
        and ``L L^T = Sigma``.  The difference loses the digits that ``Sigma``'s
        condition number takes: a triangular solve keeps them, an explicit ``Sigma^{-1}``
        does not (relative errors of 1e-1 against 1e-6 at a condition number of 1e9)."""
        if self.cholesky is None:
            raise ValueError("GPModel.posterior_std: the model has no posterior covariance (no noise_std)")
        k = self.variance[:, None] * _factor(jnp.concatenate([q, qdot, qdd]), self.X, self.inv_ell)
        # One solve per joint, not a vmap over joints: vmapped over trajectories too, a
        # factor batched over joints is broadcast to every trajectory (a copy of 20 kB
        # each); unbatched, the trajectories become one solve's right-hand sides.
        solve_j = lambda j: jax.scipy.linalg.solve_triangular(self.cholesky[j], k[j], lower=True)
        v = jnp.stack([solve_j(j) for j in range(self.n_joints)])
        var = self.variance - pairwise_sum(v * v)
        # Rounding can make a tiny variance negative; a floor keeps sqrt differentiable.
        return jnp.sqrt(jnp.maximum(var, 1e-12 * self.variance))

    def tau_hat(self, q, qdot, qdd) -> Float[Array, " joint"]:
        """The raw posterior mean of the torques."""
        x = jnp.concatenate([q, qdot, qdd])
        return pairwise_sum(self.weights * _factor(x, self.X, self.inv_ell))

    def _q_weights(self, q):
        n = self.n_joints
        return self.weights * _factor(q, self.X[:, :n], self.inv_ell[:, :n])

    def _v_factor(self, qdot):
        n = self.n_joints
        return _factor(qdot, self.X[:, n : 2 * n], self.inv_ell[:, n : 2 * n])

    def M(self, q):
        wq = self._q_weights(q) * self.k_v0
        return pairwise_sum(wq[:, None, :] * self.dk_a)  # (joint i, column j) = tau_hat_i(q, 0, e_j) - g_hat_i(q)

    def n(self, q, qdot):
        return pairwise_sum(self._q_weights(q) * self._v_factor(qdot) * self.k_a0)

    def g(self, q):
        return pairwise_sum(self._q_weights(q) * self.k_v0 * self.k_a0)

    def inverse_dynamics(self, q, qdot, u):
        # M_hat u + n_hat with one evaluation of the q factor.
        wq = self._q_weights(q)
        step = sum_terms(u[j] * self.dk_a[:, j] for j in range(u.shape[0]))
        return pairwise_sum(wq * (self.k_v0 * step + self._v_factor(qdot) * self.k_a0))

    def forward_dynamics(self, q, qdot, tau):
        return solve(self.M(q), tau - self.n(q, qdot))


# Jitted: GPJax's conditioning and the model's factors, run eagerly, are hundreds of
# small programs; as one program they take a fraction of that, compile included.
@persistent_jit
def _posterior_mean(cls, data: GPData, fit: GPFit) -> "GPModel":
    from gpjax import Dataset

    def alpha(y, ell, var, noise):
        return _gp_model(ell, var, noise).condition(Dataset(X=data.X, y=y[:, None])).representer_weights[:, 0]

    hyper = (data.y, fit.lengthscale, fit.variance, fit.noise_std)
    alphas = jax.vmap(alpha, in_axes=(1, 0, 0, 0))(*hyper)
    return cls(data.X, fit.lengthscale, fit.variance, alphas, fit.noise_std)


def _factor(x, X, inv_ell):
    """``exp(-0.5 sum_d ((x_d - X_nd) / ell_jd)^2)`` for every joint ``j`` and sample
    ``n``: shape (joint, sample)."""
    d = (x[None, None, :] - X[None, :, :]) * inv_ell[:, None, :]
    return jnp.exp(-0.5 * sum_terms(d[..., k] ** 2 for k in range(x.shape[0])))


def fit_diagnostics(data: GPData, fit: GPFit, model: "GPModel") -> dict:
    """Per joint: the condition number of ``Sigma = variance K + (noise_std^2 + jitter)
    I`` and the relative residual ``||Sigma alpha - y|| / ||y||`` of the representer
    weights ``alpha`` the model uses (a measured error of the Cholesky solve)."""
    y = np.asarray(data.y)
    out = {"condition_number": [], "weights_relative_residual": []}
    for j in range(y.shape[1]):
        sigma = np.asarray(_sigma(data.X, fit.lengthscale[j], fit.variance[j], fit.noise_std[j]))
        alpha = np.asarray(model.alpha[j])
        out["condition_number"].append(float(np.linalg.cond(sigma)))
        out["weights_relative_residual"].append(
            float(np.linalg.norm(sigma @ alpha - y[:, j]) / np.linalg.norm(y[:, j]))
        )
    return out


def model_quality(
    model: GPModel, plant: AbstractModel, key: PRNGKeyArray, *, n_refs=4, t1=10.0, dt=0.01, **reference
) -> dict:
    """Errors of the GP model on held-out states along fresh reference trajectories
    (``SinusoidReference.random`` with the keywords ``reference``: amplitude, home,
    n_terms, omega_min, omega_max): torque RMSE per joint, relative errors of
    ``M_hat``, ``n_hat``, ``g_hat``, and the fraction of states where ``M_hat`` is
    symmetric positive definite."""
    q = _quality(model, plant, key, n_refs, t1, dt, reference)
    return {k: np.asarray(q[k]).tolist() for k in _QUALITY}  # in this order (a pytree's dict is sorted)


_QUALITY = (
    "torque_rmse",
    "torque_rms",
    "M_rel_error",
    "n_rel_error",
    "g_rel_error",
    "M_symmetric_fraction",
    "M_positive_definite_fraction",
    "M_hat_min_eigenvalue",
    "n_states",
)


@persistent_jit  # one program: run eagerly, each of the dynamics' operations compiles on its own
def _quality(model, plant, key, n_refs, t1, dt, reference) -> dict:
    n = plant.n_joints
    keys = jax.random.split(key, n_refs)
    refs = jax.vmap(lambda k: SinusoidReference.random(k, n_joints=n, **reference))(keys)
    ts = jnp.arange(0.0, t1 + dt / 2, dt)
    q, qdot, qdd = jax.vmap(lambda r: jax.vmap(r)(ts))(refs)
    q, qdot, qdd = (x.reshape(-1, n) for x in (q, qdot, qdd))
    tau = jax.vmap(plant.inverse_dynamics)(q, qdot, qdd)
    tau_hat = jax.vmap(model.tau_hat)(q, qdot, qdd)
    M, M_hat = jax.vmap(plant.M)(q), jax.vmap(model.M)(q)
    n, n_hat = jax.vmap(plant.n)(q, qdot), jax.vmap(model.n)(q, qdot)
    g, g_hat = jax.vmap(plant.g)(q), jax.vmap(model.g)(q)
    rel = lambda a, b: (
        jnp.sqrt(jnp.mean(jnp.sum((a - b) ** 2, axis=tuple(range(1, a.ndim)))))
        / jnp.sqrt(jnp.mean(jnp.sum(b**2, axis=tuple(range(1, b.ndim)))))
    )
    sym = jnp.max(jnp.abs(M_hat - jnp.swapaxes(M_hat, 1, 2)), (1, 2)) <= 1e-6 * jnp.abs(M_hat).max()
    eig_min = jnp.linalg.eigvalsh(0.5 * (M_hat + jnp.swapaxes(M_hat, 1, 2)))[:, 0]
    return {
        "torque_rmse": jnp.sqrt(jnp.mean((tau_hat - tau) ** 2, 0)),
        "torque_rms": jnp.sqrt(jnp.mean(tau**2, 0)),
        "M_rel_error": rel(M_hat, M),
        "n_rel_error": rel(n_hat, n),
        "g_rel_error": rel(g_hat, g),
        "M_symmetric_fraction": jnp.mean(sym),
        "M_positive_definite_fraction": jnp.mean(eig_min > 0),
        "M_hat_min_eigenvalue": eig_min.min(),
        "n_states": q.shape[0],
    }
