"""SerialArm: the RR closed form, Pinocchio on the shipped URDFs, energy, perturbations,
payloads and URDF errors."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ROUNDING, batched

import arfbl_jax as aj
from arfbl_jax import robots
from arfbl_jax._cli import main

ARMS = {name: robots.load(name) for name in robots.ROBOTS}
# The structural checks run on the first four joints (3-D offsets and axes in every
# direction), which compile in less than half the time of the whole arm; the whole
# arms are checked against Pinocchio.
PANDA4 = aj.SerialArm.from_urdf(robots.urdf_path("panda"), tip_link="panda_link4")
IIWA4 = aj.SerialArm.from_urdf(robots.urdf_path("iiwa14"), tip_link="iiwa_link_4")
PIN_TOLERANCE = 1e-10  # relative, as the two programs differ only in rounding
N_STATES = 100  # one batch size: each program compiles once for all the tests that call it


def random_states(arm, n, seed=0):
    """``n`` states within the joint limits (a box of +-pi and 3 rad/s where a joint
    has none), accelerations and torques."""
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(arm.lower), arm.lower, -np.pi)
    hi = np.where(np.isfinite(arm.upper), arm.upper, np.pi)
    v = np.where(np.isfinite(arm.velocity_limit), arm.velocity_limit, 3.0)
    N = arm.n_joints
    return (
        rng.uniform(lo, hi, (n, N)),
        rng.uniform(-v, v, (n, N)),
        rng.uniform(-5, 5, (n, N)),
        rng.uniform(-20, 20, (n, N)),
    )


@jax.jit
def dynamics_terms(arm, q, qd, qdd, tau):
    terms = lambda q, qd, qdd, tau: dict(
        M=arm.M(q),
        n=arm.n(q, qd),
        g=arm.g(q),
        id=arm.inverse_dynamics(q, qd, qdd),
        fd=arm.forward_dynamics(q, qd, tau),
    )
    return jax.vmap(terms)(q, qd, qdd, tau)


def pinocchio_model(name, arm, urdf_text=None):
    pin = pytest.importorskip("pinocchio")
    model = pin.buildModelFromXML(urdf_text or robots.urdf_path(name).read_text())
    locked = [model.getJointId(j) for j in model.names[1:] if j not in arm.joint_names]
    if locked:  # joints off the chain (the Panda's fingers), held at zero
        model = pin.buildReducedModel(model, locked, pin.neutral(model))
    model.gravity.linear = np.asarray(arm.gravity)
    return pin, model


def pinocchio_terms(pin, model, q, qd, qdd, tau):
    data = model.createData()
    out = {k: [] for k in ("M", "n", "g", "id", "fd")}
    for x, v, a, t in zip(q, qd, qdd, tau):
        # A continuous joint is (cos q, sin q) in Pinocchio's configuration.
        xp = np.concatenate(
            [[np.cos(xi), np.sin(xi)] if model.joints[i + 1].nq == 2 else [xi] for i, xi in enumerate(x)]
        )
        M = pin.crba(model, data, xp)
        out["M"].append(np.triu(M) + np.triu(M, 1).T)
        out["n"].append(pin.nonLinearEffects(model, data, xp, v).copy())
        out["g"].append(pin.computeGeneralizedGravity(model, data, xp).copy())
        out["id"].append(pin.rnea(model, data, xp, v, a).copy())
        out["fd"].append(pin.aba(model, data, xp, v, t).copy())
    return {k: np.stack(v) for k, v in out.items()}


def assert_relative(got, ref, rtol, what):
    for key in ref:
        g, r = np.asarray(got[key]), ref[key]
        scale = np.max(np.abs(r).reshape(len(r), -1), axis=1)
        err = np.max(np.abs(g - r).reshape(len(r), -1), axis=1) / scale
        assert err.max() < rtol, f"{what} {key}: relative error {err.max():.2e}"


@pytest.mark.parametrize("name", robots.ROBOTS)
def test_matches_pinocchio(name):
    arm = ARMS[name]
    states = random_states(arm, N_STATES)
    pin, model = pinocchio_model(name, arm)
    assert model.nv == arm.n_joints
    assert_relative(dynamics_terms(arm, *states), pinocchio_terms(pin, model, *states), PIN_TOLERANCE, name)


def test_rr_chain_equals_closed_form(strict_promotion):
    chain, closed = ARMS["rr"], aj.RRArm()
    q, qd, qdd, tau = (jnp.asarray(x) for x in random_states(chain, 50, seed=1))
    got = dynamics_terms(chain, q, qd, qdd, tau)
    ref = dynamics_terms(closed, q, qd, qdd, tau)
    for key in ref:
        np.testing.assert_allclose(got[key], ref[key], rtol=ROUNDING, atol=ROUNDING, err_msg=key)


@jax.jit
def power(arm, q, qd, tau):
    """``dE/dt`` along the dynamics, and the power ``qdot . tau`` put in."""

    def one(q, qd, tau):
        energy = lambda q, qd: arm.kinetic_energy(q, qd) + arm.potential_energy(q)
        return jax.jvp(energy, (q, qd), (qd, arm.forward_dynamics(q, qd, tau)))[1], qd @ tau

    return jax.vmap(one)(q, qd, tau)


def test_power_balance():
    """``dE/dt = qdot . tau`` along the dynamics without friction (equivalent to
    ``Mdot - 2C`` skew-symmetric)."""
    q, qd, _, tau = random_states(PANDA4, N_STATES, seed=2)
    dE, work = power(PANDA4, q, qd, tau)
    np.testing.assert_allclose(dE, work, rtol=1e-10, atol=1e-10 * np.abs(work).max())


@pytest.mark.slow
def test_panda_energy_is_conserved():
    """Unforced and frictionless, the Panda's energy is constant: RK4 at 0.25 ms over
    10 s keeps it to 1e-8 of the kinetic energy's scale."""
    arm = ARMS["panda"]
    q0, qd0, _, _ = random_states(arm, 1, seed=3)
    f = lambda y: jnp.concatenate([y[7:], arm.forward_dynamics(y[:7], y[7:], jnp.zeros(7))])
    energy = lambda y: arm.kinetic_energy(y[:7], y[7:]) + arm.potential_energy(y[:7])
    dt = 2.5e-4

    def step(y, _):
        k1 = f(y)
        k2 = f(y + dt / 2 * k1)
        k3 = f(y + dt / 2 * k2)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + f(y + dt * k3))
        return y, (energy(y), arm.kinetic_energy(y[:7], y[7:]))

    y0 = jnp.concatenate([q0[0], qd0[0]])
    E, kinetic = jax.jit(lambda y0: jax.lax.scan(step, y0, length=40_000)[1])(y0)
    scale = float(jnp.max(kinetic))
    assert scale > 1.0  # the arm swings: a drift test of a resting arm would prove nothing
    assert float(jnp.max(jnp.abs(E - energy(y0)))) < 1e-8 * scale


def test_friction_dissipates():
    arm = aj.SerialArm.from_urdf(
        robots.urdf_path("panda"), tip_link="panda_link4", viscous=np.full(4, 0.5), coulomb=np.full(4, 0.8)
    )
    q, qd, _, _ = random_states(arm, N_STATES, seed=4)
    P, _ = power(arm, q, qd, np.zeros_like(q))  # unforced: all power is friction's
    friction = jax.vmap(lambda v: v @ (0.5 * v + 0.8 * jnp.tanh(v / 1e-2)))(jnp.asarray(qd))
    np.testing.assert_allclose(P, -friction, rtol=1e-9, atol=1e-9)
    assert np.all(np.asarray(P) < 0)


def test_perturbations_stay_physical_and_vmap():
    arm = PANDA4
    keys = jax.random.split(jax.random.key(5), 64)
    arms = batched(lambda k: arm.random_perturbation(k, delta=0.3))(keys)
    for b in range(len(keys)):
        for i in range(arm.n_joints):
            aj.plants._inertia.check_inertial("perturbed", float(arms.mass[b, i]), np.asarray(arms.inertia[b, i]))
    q, qd, _, tau = (jnp.asarray(x) for x in random_states(arm, 64, seed=6))
    together = batched(lambda a, q, qd, tau: a.forward_dynamics(q, qd, tau))(arms, q, qd, tau)
    one = jax.tree.map(lambda x: x[7], arms)
    np.testing.assert_allclose(together[7], one.forward_dynamics(q[7], qd[7], tau[7]), rtol=1e-12)


def test_gradient_wrt_inertials_matches_finite_differences():
    arm = IIWA4
    q, qd, _, tau = (jnp.asarray(x[0]) for x in random_states(arm, 1, seed=7))
    f = jax.jit(lambda scale: jnp.sum(arm.scaled(mass=scale, size=1.0).forward_dynamics(q, qd, tau) ** 2))
    s0 = jnp.linspace(0.9, 1.1, arm.n_joints)
    grad = jax.jit(jax.grad(f))(s0)
    h = 1e-6
    fd = np.array([(f(s0.at[i].add(h)) - f(s0.at[i].add(-h))) / (2 * h) for i in range(arm.n_joints)])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max())


def test_forward_dynamics_derivatives_are_those_of_the_solve():
    """The forward dynamics' own JVP rule (an RNEA tangent solved with the factor) gives
    the derivatives of ``M(q)^{-1} (tau - n(q, qdot))`` differentiated as written, in
    every argument at once and in each alone (reverse mode, its transpose, is checked
    against finite differences by the inertial-gradient test)."""
    arm = PANDA4.with_friction(viscous=0.3, coulomb=0.2)
    q, qd, _, tau = (jnp.asarray(x[0]) for x in random_states(arm, 1, seed=8))
    plain = lambda a, q, qd, tau: jnp.linalg.solve(a.M(q), tau - a.n(q, qd))
    rule = lambda a, q, qd, tau: a.forward_dynamics(q, qd, tau)
    primals = (arm, q, qd, tau)
    rng = np.random.default_rng(9)
    # Directions: all arguments at once, then each alone (stacked, one program each).
    full = jax.tree.map(lambda x: rng.normal(size=jnp.shape(x)), primals)
    masks = np.vstack([np.ones(4), np.eye(4)])  # (direction, argument)
    tangents = tuple(
        jax.tree.map(lambda x, m=m: jnp.asarray(m.reshape(-1, *[1] * np.ndim(x)) * x), t) for m, t in zip(masks.T, full)
    )
    # An inertia tensor moves symmetrically (the RNEA and the CRBA read different entries).
    sym = lambda t: eqx.tree_at(
        lambda t: t[0].rotational_inertia, t, t[0].rotational_inertia + t[0].rotational_inertia.mT
    )
    tangents = sym(tangents)
    jvps = lambda f: batched(lambda t: jax.jvp(f, primals, t))(tangents)
    (y, dy), (y_ref, dy_ref) = jvps(rule), jvps(plain)
    np.testing.assert_allclose(y, y_ref, rtol=1e-12)
    np.testing.assert_allclose(dy, dy_ref, rtol=1e-9, atol=1e-12 * float(jnp.abs(dy_ref).max()))


def test_payload_matches_pinocchio():
    arm = ARMS["panda"]
    mass, com, inertia = 2.0, np.array([0.01, -0.02, 0.05]), np.diag([4e-3, 5e-3, 6e-3])
    loaded = arm.with_payload(mass, com, inertia)
    text = robots.urdf_path("panda").read_text()
    payload = f"""
  <joint name="payload_joint" type="fixed"><parent link="panda_hand"/><child link="payload"/></joint>
  <link name="payload"><inertial><origin xyz="{" ".join(map(str, com))}"/><mass value="{mass}"/>
    <inertia ixx="4e-3" ixy="0" ixz="0" iyy="5e-3" iyz="0" izz="6e-3"/></inertial></link>
</robot>"""
    text = text.replace("</robot>", payload)
    pin, model = pinocchio_model("panda", arm, text)
    states = random_states(arm, N_STATES, seed=8)
    assert_relative(dynamics_terms(loaded, *states), pinocchio_terms(pin, model, *states), PIN_TOLERANCE, "payload")


def test_tip_pose_is_the_hand():
    pin, model = pinocchio_model("panda", ARMS["panda"])
    data = model.createData()
    q = random_states(ARMS["panda"], 1, seed=9)[0][0]
    pin.framesForwardKinematics(model, data, q)
    hand = data.oMf[model.getFrameId("panda_hand")]
    R, p = ARMS["panda"].tip_pose(q)
    np.testing.assert_allclose(R, hand.rotation, atol=1e-12)
    np.testing.assert_allclose(p, hand.translation, atol=1e-12)


URDF_LINK = '<link name="{0}"><inertial><mass value="1"/><inertia ixx="{1}" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>'
URDF_JOINT = '<joint name="{0}" type="{1}"><parent link="{2}"/><child link="{3}"/><axis xyz="0 0 1"/></joint>'


def write_urdf(tmp_path, *parts):
    path = tmp_path / "arm.urdf"
    path.write_text('<robot name="t"><link name="base"/>' + "".join(parts) + "</robot>")
    return path


@pytest.mark.parametrize(
    "parts, tip, message",
    [
        (
            (URDF_LINK.format("a", 1), URDF_JOINT.format("j1", "floating", "base", "a")),
            None,
            "joint 'j1' on the chain is floating",
        ),
        (
            (URDF_LINK.format("a", 1), URDF_JOINT.format("j1", "planar", "base", "a")),
            None,
            "joint 'j1' on the chain is planar",
        ),
        (
            (
                URDF_LINK.format("a", 1),
                URDF_LINK.format("b", 1),
                URDF_JOINT.format("j1", "revolute", "base", "a"),
                URDF_JOINT.format("j2", "revolute", "a", "b"),
                URDF_JOINT.format("j3", "revolute", "base", "b"),
            ),
            None,
            "link 'b' is the child of joints 'j2' and 'j3'",
        ),
        (
            ('<link name="a"/>', URDF_JOINT.format("j1", "revolute", "base", "a")),
            None,
            "link 'a' (moved by joint 'j1') has no <inertial>",
        ),
        (
            (URDF_LINK.format("a", -1), URDF_JOINT.format("j1", "revolute", "base", "a")),
            None,
            "link 'a': inertia must be positive definite",
        ),
        (
            (URDF_LINK.format("a", 3), URDF_JOINT.format("j1", "revolute", "base", "a")),
            None,
            "link 'a': principal moments",
        ),
        (
            (
                URDF_LINK.format("a", 1),
                URDF_JOINT.format("j1", "revolute", "base", "a").replace("<axis", '<origin xyz="nan 0 0"/><axis'),
            ),
            None,
            "joint 'j1': <origin> must be finite numbers, got xyz [nan, 0.0, 0.0]",
        ),
        (
            (
                URDF_LINK.format("a", 1),
                URDF_JOINT.format("j1", "revolute", "base", "a").replace("<axis", '<origin rpy="0 inf 0"/><axis'),
            ),
            None,
            "joint 'j1': <origin> must be finite numbers, got xyz [0.0, 0.0, 0.0], rpy [0.0, inf, 0.0]",
        ),
        (
            (
                URDF_LINK.format("a", 1).replace("<mass", '<origin xyz="0 0 nan"/><mass'),
                URDF_JOINT.format("j1", "revolute", "base", "a"),
            ),
            None,
            "link 'a' <inertial>: <origin> must be finite numbers",
        ),
        (
            (URDF_LINK.format("a", "nan"), URDF_JOINT.format("j1", "revolute", "base", "a")),
            None,
            "link 'a': <mass> and <inertia> must be finite numbers",
        ),
        (
            (
                URDF_LINK.format("a", 1),
                URDF_JOINT.format("j1", "revolute", "base", "a").replace(
                    "<axis", '<limit lower="nan" upper="1" effort="1" velocity="1"/><axis'
                ),
            ),
            None,
            "joint 'j1': <limit lower> must be a number, got nan",
        ),
        (
            (
                URDF_LINK.format("a", 1),
                URDF_LINK.format("b", 1),
                URDF_JOINT.format("j1", "revolute", "base", "a"),
                URDF_JOINT.format("j2", "revolute", "base", "b"),
            ),
            None,
            "several leaves ['a', 'b']",
        ),
        (
            (URDF_LINK.format("a", 1), URDF_JOINT.format("j1", "revolute", "base", "a")),
            "hand",
            "tip_link 'hand' is not a link",
        ),
        (
            (URDF_LINK.format("a", 1), URDF_JOINT.format("j1", "fixed", "base", "a")),
            None,
            "has no revolute or prismatic joint",
        ),
    ],
)
def test_bad_urdf_is_refused(tmp_path, parts, tip, message):
    with pytest.raises(
        ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[").replace("]", r"\]")
    ):
        aj.SerialArm.from_urdf(write_urdf(tmp_path, *parts), tip_link=tip)


def test_branching_urdf_needs_a_tip(tmp_path):
    with pytest.raises(ValueError, match="several leaves.*panda_leftfinger.*panda_rightfinger"):
        aj.SerialArm.from_urdf(robots.urdf_path("panda"))
    path = tmp_path / "broken.urdf"
    path.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(ValueError, match="not a valid URDF"):
        aj.SerialArm.from_urdf(path)


def test_a_chain_beyond_the_joint_limit_is_refused_unless_allowed(tmp_path, capsys):
    """200 joints would compile for hours: refused (also at the command line, one line),
    unless the Python caller raises the limit."""
    names = ["base", *(f"l{i}" for i in range(200))]
    parts = [
        URDF_LINK.format(b, 1) + URDF_JOINT.format(f"j{i}", "revolute", a, b)
        for i, (a, b) in enumerate(zip(names, names[1:]))
    ]
    path = write_urdf(tmp_path, *parts)
    with pytest.raises(ValueError, match="has 200 moving joints, more than 32"):
        aj.SerialArm.from_urdf(path)
    assert aj.SerialArm.from_urdf(path, max_joints=200).n_joints == 200
    run = tmp_path / "run.toml"
    run.write_text(f'[plant]\nrobot = "urdf"\nurdf = "{path}"\n')
    assert main(["simulate", str(run), "--out", str(tmp_path / "x.nc")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "200 moving joints" in err and not (tmp_path / "x.nc").exists()


def test_rr_payload_is_the_chain_holding_it(strict_promotion):
    """The closed form's tip point mass (link 2's parameters combined) against the
    chain's barycentric payload at its tip frame."""
    chain, closed = ARMS["rr"].with_payload(1.3), aj.RRArm().with_payload(1.3)
    q, qd, qdd, tau = (jnp.asarray(x) for x in random_states(chain, 50, seed=3))
    got, ref = dynamics_terms(chain, q, qd, qdd, tau), dynamics_terms(closed, q, qd, qdd, tau)
    for key in ref:
        np.testing.assert_allclose(got[key], ref[key], rtol=ROUNDING, atol=ROUNDING, err_msg=key)
    assert not np.allclose(ref["M"], dynamics_terms(aj.RRArm(), q, qd, qdd, tau)["M"])
