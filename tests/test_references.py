import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import batched

import arfbl_jax as aj
from arfbl_jax.core._misc import sincos

pytestmark = pytest.mark.usefixtures("strict_promotion")


def test_derivatives_are_exact():
    ref = aj.SinusoidReference.random(jax.random.key(3))
    ts = jnp.linspace(0.0, 10.0, 57)
    pos = lambda t: ref(t)[0]
    vel = batched(jax.jacfwd(pos))(ts)
    acc = batched(jax.jacfwd(jax.jacfwd(pos)))(ts)
    _, v, a = batched(ref)(ts)
    np.testing.assert_allclose(v, vel, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a, acc, rtol=1e-12, atol=1e-12)


def test_random_frequencies_reproducible_and_in_range():
    refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(0), 500))
    assert refs.omega.shape == (500, 2, 3)
    assert refs.omega.min() >= np.pi and refs.omega.max() <= 3 * np.pi
    again = aj.SinusoidReference.random(jax.random.key(0))
    np.testing.assert_array_equal(again.omega, aj.SinusoidReference.random(jax.random.key(0)).omega)
    explicit = aj.SinusoidReference(np.asarray(again.omega), 0.25)
    np.testing.assert_array_equal(explicit(1.3)[0], again(1.3)[0])
    q = explicit(jnp.asarray(0.7))[0]
    np.testing.assert_allclose(q, 0.25 * np.sin(np.asarray(again.omega) * 0.7).sum(-1), rtol=1e-14)


def test_bad_shape_rejected():
    with pytest.raises(ValueError, match="omega"):
        aj.SinusoidReference(jnp.ones(3))


def test_per_joint_amplitude_and_home():
    omega = jax.random.uniform(jax.random.key(1), (7, 3), minval=1.0, maxval=4.0)
    amplitude, home = jnp.linspace(0.05, 0.2, 7), jnp.linspace(-1.0, 1.0, 7)
    ref = aj.SinusoidReference(omega, amplitude, home)
    t = jnp.asarray(0.9)
    np.testing.assert_allclose(ref(t)[0], home + amplitude * jnp.sin(omega * t).sum(-1), rtol=1e-14)
    pos = lambda t: ref(t)[0]
    np.testing.assert_allclose(ref(t)[2], jax.jit(jax.jacfwd(jax.jacfwd(pos)))(t), rtol=1e-12)
    with pytest.raises(ValueError, match="home must be a number or one per joint"):
        aj.SinusoidReference(omega, 0.1, jnp.zeros(2))


@pytest.mark.parametrize("dtype, limit", [(np.float64, 1e4), (np.float32, 200.0)])
def test_sincos_within_two_ulps(dtype, limit):
    """The closed loop's sines and cosines (:func:`arfbl_jax.core._misc.sincos`) against
    NumPy's in float64, over random angles and angles next to multiples of pi/2."""
    rng = np.random.default_rng(0)
    k = np.arange(-int(limit / 1.6), int(limit / 1.6))
    x = np.concatenate([rng.uniform(-limit, limit, 200_000), k * np.pi / 2 + rng.uniform(-1e-5, 1e-5, k.size)])
    x = x.astype(dtype)
    with jax.enable_x64(dtype == np.float64):
        s, c = jax.jit(sincos)(jnp.asarray(x))
        assert s.dtype == c.dtype == dtype
    for ours, exact in ((s, np.sin(x.astype(float))), (c, np.cos(x.astype(float)))):
        ulps = np.abs(np.asarray(ours, float) - exact) / np.spacing(np.abs(exact).astype(dtype)).astype(float)
        assert ulps.max() <= 2.0
    x = x[:100].astype(float)
    grad = jax.vmap(jax.grad(lambda x: sincos(x)[0] + 2 * sincos(x)[1]))(jnp.asarray(x))
    np.testing.assert_allclose(grad, np.cos(x) - 2 * np.sin(x), rtol=1e-14, atol=1e-15)


def test_loop_with_rotated_phasors_equals_loop_with_sines(plant, model, gains):
    """The fixed-step loop advances the reference's phasor by rotations; a plain RK4
    over :func:`arfbl_jax.closed_loop` with the phasor from NumPy's sines at every
    stage gives the same run.  ARFBL's equivalent treatment of the hard law (the one
    closed_loop evaluates at every stage), whose sliding surfaces use the reference's
    time derivative too."""
    ref = aj.SinusoidReference.random(jax.random.key(5))
    dt = 1e-3
    ctrl = aj.ARFBL(model, gains, k_rho=2000.0, sliding="equivalent").for_step(dt)
    sol = jax.jit(lambda: aj.simulate(plant, ctrl, ref, e0=0.05, t1=1.0, integrator=aj.Integrator(save_dt=dt)))()

    def field(t, y):
        phase = ref.omega.T * t
        return aj.closed_loop(t, y, plant, ctrl, ref, phase=(jnp.sin(phase), jnp.cos(phase)))[0]

    def step(y, k):
        t = k * dt
        add = lambda y, f, h: jax.tree.map(lambda a, b: a + h * b, y, f)
        k1 = field(t, y)
        k2 = field(t + dt / 2, add(y, k1, dt / 2))
        k3 = field(t + dt / 2, add(y, k2, dt / 2))
        k4 = field(t + dt, add(y, k3, dt))
        y = jax.tree.map(lambda a, b, c, d, e: a + dt / 6 * (b + 2 * c + 2 * d + e), y, k1, k2, k3, k4)
        return y, y

    q0, v0, _ = ref(jnp.asarray(0.0))
    _, (q, _, rho) = jax.jit(lambda: jax.lax.scan(step, (q0 + 0.05, v0, jnp.asarray(0.0)), jnp.arange(1000.0)))()
    assert float(jnp.ptp(rho)) > 1.0  # rho adapted: the switching law was exercised
    np.testing.assert_allclose(sol.obs.q[1:], q, rtol=0, atol=1e-10)
    np.testing.assert_allclose(sol.obs.rho[1:], rho, rtol=1e-10, atol=1e-10)


def test_gradient_through_rotated_phasors(plant, model, gains):
    """The loop's gradient with respect to the reference's frequencies against central
    differences (they enter through the rotations and each block's phasor)."""
    ref = aj.SinusoidReference.random(jax.random.key(2))
    ctrl = aj.ARFBL(model, gains, switching=aj.Switching("smooth", 0.1))

    def cost(scale):
        sol = aj.simulate(plant, ctrl, aj.SinusoidReference(ref.omega * scale), e0=0.05, t1=1.0)
        return jnp.mean(jnp.sum(sol.obs.e**2, -1))

    grad = float(jax.jit(jax.grad(cost))(1.0))
    f, h = jax.jit(cost), 1e-5
    fd = float((f(1.0 + h) - f(1.0 - h)) / (2 * h))
    assert abs(fd) > 0
    assert grad == pytest.approx(fd, rel=1e-5)


def _derivatives_agree(ref, ts):
    """qdot^d and qddot^d are the time derivatives of q^d and qdot^d (autodiff)."""
    for t in ts:
        t = jnp.asarray(t)
        q, qd, qdd = ref(t)
        np.testing.assert_allclose(jax.jacfwd(lambda s: ref(s)[0])(t), qd, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(jax.jacfwd(lambda s: ref(s)[1])(t), qdd, rtol=1e-10, atol=1e-9)


def test_min_jerk_moves_through_its_via_points_at_rest():
    via = jnp.array([[0.0, 0.1], [0.5, -0.3], [0.2, 0.4]])
    ref = aj.MinJerkReference(via, jnp.array([0.8, 1.2]))
    for t, point in ((0.0, 0), (0.8, 1), (2.0, 2), (3.0, 2)):
        q, qd, qdd = ref(jnp.asarray(t))
        np.testing.assert_allclose(q, via[point], atol=1e-15)
        np.testing.assert_allclose(qd, 0.0, atol=1e-12)
        np.testing.assert_allclose(qdd, 0.0, atol=1e-9)
    # Halfway through a move: half the way, at the profile's peak speed 15/8 delta/d.
    q, qd, _ = ref(jnp.asarray(0.4))
    np.testing.assert_allclose(q, (via[0] + via[1]) / 2, atol=1e-15)
    np.testing.assert_allclose(qd, 15 / 8 * (via[1] - via[0]) / 0.8, rtol=1e-12)
    _derivatives_agree(ref, (0.13, 0.55, 1.1, 1.77))
    with pytest.raises(ValueError, match="durations"):
        aj.MinJerkReference(via, jnp.array([1.0]))
    with pytest.raises(ValueError, match="durations must be > 0"):
        aj.MinJerkReference(via, jnp.array([1.0, 0.0]))


def test_sampled_reference_is_a_c2_interpolant(tmp_path):
    t = np.linspace(0.0, 2.0, 9)
    q = np.stack([np.sin(2 * t), 0.3 * t**2], -1)
    ref = aj.SampledReference.from_samples(t, q)
    for tk, qk in zip(t, q):
        np.testing.assert_allclose(ref(jnp.asarray(tk))[0], qk, atol=1e-14)
    for tk in t[1:-1]:  # continuous acceleration across every knot
        left, right = ref(jnp.asarray(tk - 1e-9))[2], ref(jnp.asarray(tk + 1e-9))[2]
        np.testing.assert_allclose(left, right, atol=1e-6)
    np.testing.assert_allclose(ref(jnp.asarray(0.0))[1], 0.0, atol=1e-14)  # clamped: at rest at the ends
    np.testing.assert_allclose(ref(jnp.asarray(5.0))[0], q[-1], atol=1e-14)  # held after the end
    _derivatives_agree(ref, (0.1, 0.77, 1.5, 1.93))
    # A smooth path is interpolated to the spline's accuracy inside.
    np.testing.assert_allclose(ref(jnp.asarray(1.1))[0][1], 0.3 * 1.1**2, atol=1e-3)
    path = tmp_path / "q.csv"
    np.savetxt(path, np.column_stack([t, q]), delimiter=",", header="t,q1,q2", comments="")
    from_file = aj.SampledReference.from_csv(path)
    np.testing.assert_array_equal(from_file.coefficients, ref.coefficients)
    path.write_text("t,q1\n0.0,1.0\n0.0,2.0\n")
    with pytest.raises(ValueError, match="strictly increasing"):
        aj.SampledReference.from_csv(path)


class _Hold(aj.AbstractReference):
    """A user's reference: hold one pose."""

    pose: jax.Array

    def __call__(self, t, phase=None):
        return self.pose, jnp.zeros_like(self.pose), jnp.zeros_like(self.pose)


def test_a_users_reference_runs_through_simulate(plant, gains):
    pose = jnp.array([0.3, -0.2])
    sol = aj.simulate(plant, aj.FBL(plant, gains), _Hold(pose), e0=0.05, t1=1.0)
    # The exact model's error obeys edd + kd edot + kp e = 0: critically damped, kp = 100.
    t, e0 = np.asarray(sol.ts), -0.05
    want = e0 * (1 + 10 * t) * np.exp(-10 * t)
    np.testing.assert_allclose(np.asarray(sol.obs.e)[:, 0], want, atol=1e-8)


def test_reference_kinds_from_settings(tmp_path):
    jerk = aj.Experiment.from_dict(
        {"reference": {"kind": "min_jerk", "via": [[0.0, 0.0], [0.4, 0.2]], "durations": [0.5]}}
    )
    ref = jerk.make_reference()
    assert isinstance(ref, aj.MinJerkReference)
    np.testing.assert_allclose(ref(jnp.asarray(0.7))[0], [0.4, 0.2])
    spec = aj.SweepSpec(
        sweep=aj.experiments._sweep.SweepSettings(trajectories=4),
        base=jerk.replace(reference={"via": None, "durations": None}),
    )
    sampler = spec.sampler()
    vias = [np.asarray(sampler.draw(i, "arfbl")[1].via) for i in range(2)]
    np.testing.assert_array_equal(vias[0][0], vias[1][0])  # the start stays
    assert not np.allclose(vias[0][1], vias[1][1]) and np.all(np.abs(vias[0][1]) <= 0.25)
    path = tmp_path / "q.csv"
    np.savetxt(path, [[0.0, 0.0, 0.0], [1.0, 0.3, 0.1]], delimiter=",", header="t,q1,q2", comments="")
    samples = aj.Experiment.from_dict({"reference": {"kind": "samples", "file": str(path)}})
    assert isinstance(samples.make_reference(), aj.SampledReference)
    for raw, key in (
        ({"kind": "samples"}, "reference.file"),
        ({"kind": "min_jerk", "via": [[0.0, 0.0]]}, "reference.via"),
        ({"via": [[0.0, 0.0], [1.0, 1.0]]}, "reference.via"),
        ({"kind": "samples", "file": str(tmp_path / "none.csv")}, "reference.file"),
    ):
        with pytest.raises(aj.ConfigError, match=key):
            aj.Experiment.from_dict({"reference": raw})
