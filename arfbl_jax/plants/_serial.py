"""Rigid-body dynamics of any serial chain of revolute and prismatic joints.

:class:`SerialArm` implements :class:`arfbl_jax.AbstractModel` by the recursive
Newton-Euler algorithm (inverse dynamics, ``n``, ``g``), the composite-rigid-body
algorithm (``M``) and a Cholesky solve (forward dynamics), following Featherstone,
*Rigid Body Dynamics Algorithms* (2008), ch. 5-6, in 3-vector form.

The kinematics (joint origins and axes) are static: Python floats baked into the
trace, so that a product with one of their many zeros or ones costs nothing (URDF axes
are mostly a unit vector and origins mostly quarter turns).  The inertial and friction
parameters are array leaves: ``vmap`` runs perturbed arms and ``grad`` differentiates
with respect to them.  Every vector of the hot path is a list of three scalars, so that
under ``vmap`` XLA sees elementwise arithmetic over the batch and fuses it (as the RR
closed form does).
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ..core._misc import joint_friction, materialised, sincos
from ._dynamics import AbstractRigidBody
from ._inertia import check_inertial, point_inertia
from ._urdf import MAX_JOINTS, chain_from_urdf

# -- vectors of three scalars, with static coefficients --------------------------------
# A "scalar" here is a JAX scalar or the Python float 0.0; a product with a static 0.0
# is never traced.


def _is_zero(x) -> bool:
    return isinstance(x, float) and x == 0.0


def _add(*xs):
    terms = [x for x in xs if not _is_zero(x)]
    if not terms:
        return 0.0
    total = terms[0]
    for t in terms[1:]:
        total = total + t
    return total


def _mul(a, b):
    if _is_zero(a) or _is_zero(b):
        return 0.0
    return a * b


def _neg(x):
    return 0.0 if _is_zero(x) else -x


def _sub(a, b):
    return _add(a, _neg(b))


def _scaled(c: float, x):
    """``c x`` for a static ``c``."""
    if c == 0.0 or _is_zero(x):
        return 0.0
    if c == 1.0:
        return x
    if c == -1.0:
        return -x
    return c * x


def _vadd(*vs):
    return [_add(*(v[k] for v in vs)) for k in range(3)]


def _vscale(s, v):
    return [_mul(s, x) for x in v]


def _cross(a, b):
    return [
        _sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
        _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
        _sub(_mul(a[0], b[1]), _mul(a[1], b[0])),
    ]


def _barrier(*vectors):
    """``vectors`` unchanged, their traced entries behind one optimisation barrier.

    XLA's CPU fusion emits each output element of a fusion from its inputs, and it
    recomputes an elementwise value for every use that does not share its index: over a
    recursion through seven joints that is exponential (milliseconds per evaluation of
    a 7-joint RNEA).  A barrier per joint makes each joint's state an array that the
    next joint reads.
    """
    flat = [x for v in vectors for x in v]
    live = [i for i, x in enumerate(flat) if not _is_zero(x)]
    if live:
        # One stacked array: a barrier on a tuple of scalars does not stop the fusion.
        stacked = jax.lax.optimization_barrier(jnp.stack([flat[i] for i in live]))
        for k, i in enumerate(live):
            flat[i] = stacked[k]
    out, start = [], 0
    for v in vectors:
        out.append(flat[start : start + len(v)])
        start += len(v)
    return out


def _dot(a, b):
    return _add(*(_mul(x, y) for x, y in zip(a, b)))


def _smv(S: np.ndarray, v):
    """``S v`` for a static 3x3 ``S``."""
    return [_add(*(_scaled(float(S[i, j]), v[j]) for j in range(3))) for i in range(3)]


def _mv(A, v):
    """``A v`` for a 3x3 ``A`` given as rows of scalars."""
    return [_dot(row, v) for row in A]


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _clean(A: np.ndarray) -> np.ndarray:
    # cos(pi/2) = 6e-17 in floating point: a coefficient that small is a zero of the
    # URDF's intent, and dropping it keeps the trace sparse (error <= 1e-16 relative).
    A = np.array(A, dtype=float)
    A[np.abs(A) < 1e-15] = 0.0
    return A


def _freeze(A) -> tuple:
    return tuple(map(tuple, np.asarray(A, dtype=float).tolist())) if np.ndim(A) == 2 else tuple(map(float, A))


class _Joint:
    """The static geometry of one joint: rotation ``parent <- child`` at zero is
    ``E``; the child's origin in the parent frame at zero is ``r``; the unit ``axis``
    in the child frame.  The joint's rotation is ``E Rj(q)`` with
    ``Rj = A + cos(q) B + sin(q) C`` (Rodrigues: ``A = a a^T``, ``B = I - A``,
    ``C = [a]x``)."""

    def __init__(self, E, r, axis, prismatic):
        a = np.asarray(axis, dtype=float)
        self.E, self.r, self.axis, self.prismatic = _clean(E), _clean(r), _clean(a), prismatic
        self.A = _clean(np.outer(a, a))
        self.B = _clean(np.eye(3) - self.A)
        self.C = _clean(_skew(a))
        self.ET = self.E.T.copy()

    def to_child(self, cs, v):
        """A parent-frame vector in the child frame: ``Rj^T E^T v``."""
        w = _smv(self.ET, v)
        if cs is None:  # prismatic: no rotation
            return w
        c, s = cs
        return _vadd(_smv(self.A, w), _vscale(c, _smv(self.B, w)), _vscale(s, _smv(-self.C, w)))

    def to_parent(self, cs, v):
        """A child-frame vector in the parent frame: ``E Rj v``."""
        if cs is not None:
            c, s = cs
            v = _vadd(_smv(self.A, v), _vscale(c, _smv(self.B, v)), _vscale(s, _smv(self.C, v)))
        return _smv(self.E, v)

    def origin(self, q):
        """The child's origin in the parent frame."""
        if not self.prismatic:
            return [float(x) for x in self.r]
        return _vadd([float(x) for x in self.r], _vscale(q, [float(x) for x in self.E @ self.axis]))


class SerialArm(AbstractRigidBody):
    """A fixed-base serial chain of revolute and prismatic joints (paper eq. 1).

    Build one with :meth:`from_urdf` or :mod:`arfbl_jax.robots`.  Link ``i`` is the body
    moved by joint ``i``; its frame is the joint's child frame.  The inertial parameters
    are per link, in the link frame: ``mass``, centre of mass ``com`` and the inertia
    tensor about the centre of mass ``inertia``.  ``n`` includes the joints' friction,
    ``viscous * qdot + coulomb * tanh(qdot / coulomb_velocity)`` (zero by default; a URDF
    has none).  ``gravity`` is the gravitational acceleration in the base frame.

    The static fields (names, joint origins and axes, the tip frame) define the
    structure; changing them recompiles.  The array fields are leaves.
    """

    mass: Float[Array, " joint"]
    first_moment: Float[Array, "joint 3"]
    rotational_inertia: Float[Array, "joint 3 3"]
    viscous: Float[Array, " joint"]
    coulomb: Float[Array, " joint"]
    coulomb_velocity: Float[Array, ""]
    gravity: Float[Array, " 3"]
    joint_names: tuple[str, ...] = eqx.field(static=True)
    joint_types: tuple[str, ...] = eqx.field(static=True)
    origin_rotation: tuple = eqx.field(static=True)
    origin_translation: tuple = eqx.field(static=True)
    axis: tuple = eqx.field(static=True)
    tip_rotation: tuple = eqx.field(static=True)
    tip_translation: tuple = eqx.field(static=True)
    lower: tuple[float, ...] = eqx.field(static=True)
    upper: tuple[float, ...] = eqx.field(static=True)
    velocity_limit: tuple[float, ...] = eqx.field(static=True)
    effort_limit: tuple[float, ...] = eqx.field(static=True)
    name: str = eqx.field(static=True, default="arm")

    def __init__(
        self,
        *,
        joint_names,
        joint_types,
        origin_rotation,
        origin_translation,
        axis,
        mass,
        com,
        inertia,
        gravity=(0.0, 0.0, -9.81),
        viscous=None,
        coulomb=None,
        coulomb_velocity=1e-2,
        lower=None,
        upper=None,
        velocity_limit=None,
        effort_limit=None,
        tip_rotation=None,
        tip_translation=(0.0, 0.0, 0.0),
        name="arm",
    ):
        n = len(joint_names)
        if n == 0:
            raise ValueError("a SerialArm needs at least one revolute or prismatic joint")
        bad = [t for t in joint_types if t not in ("revolute", "prismatic")]
        if bad or len(joint_types) != n:
            raise ValueError(f"joint_types must be {n} of 'revolute' / 'prismatic', got {list(joint_types)}")
        inf = (math.inf,) * n
        self.joint_names = tuple(joint_names)
        self.joint_types = tuple(joint_types)
        self.origin_rotation = tuple(_freeze(_clean(R)) for R in origin_rotation)
        self.origin_translation = tuple(_freeze(_clean(r)) for r in origin_translation)
        axes = [np.asarray(a, dtype=float) for a in axis]
        for nm, a in zip(joint_names, axes):
            if not np.isfinite(a).all() or np.linalg.norm(a) == 0:
                raise ValueError(f"joint {nm!r}: axis must be a nonzero vector, got {a.tolist()}")
        self.axis = tuple(_freeze(_clean(a / np.linalg.norm(a))) for a in axes)
        self.tip_rotation = _freeze(_clean(np.eye(3) if tip_rotation is None else tip_rotation))
        self.tip_translation = _freeze(_clean(tip_translation))
        self.lower = tuple(map(float, lower)) if lower is not None else tuple(-x for x in inf)
        self.upper = tuple(map(float, upper)) if upper is not None else inf
        self.velocity_limit = tuple(map(float, velocity_limit)) if velocity_limit is not None else inf
        self.effort_limit = tuple(map(float, effort_limit)) if effort_limit is not None else inf
        self.mass = jnp.asarray(mass, dtype=float)
        com, inertia = jnp.asarray(com, dtype=float), jnp.asarray(inertia, dtype=float)
        self.first_moment = self.mass[..., None] * com
        self.rotational_inertia = inertia + point_inertia(self.mass, com)
        self.viscous = jnp.zeros(n) if viscous is None else jnp.asarray(viscous, dtype=float)
        self.coulomb = jnp.zeros(n) if coulomb is None else jnp.asarray(coulomb, dtype=float)
        self.coulomb_velocity = jnp.asarray(coulomb_velocity, dtype=float)
        self.gravity = jnp.asarray(gravity, dtype=float)
        self.name = name

    def __check_init__(self):
        n = self.n_joints
        shapes = {
            "mass": (n,),
            "first_moment": (n, 3),
            "rotational_inertia": (n, 3, 3),
            "viscous": (n,),
            "coulomb": (n,),
            "gravity": (3,),
        }
        for field, shape in shapes.items():
            got = getattr(self, field).shape
            if got[-len(shape) :] != shape:
                raise ValueError(f"SerialArm.{field} must have shape {shape} for {n} joints, got {got}")
        for field in ("lower", "upper", "velocity_limit", "effort_limit"):
            if len(getattr(self, field)) != n:
                raise ValueError(f"SerialArm.{field} must have {n} values, got {len(getattr(self, field))}")
        try:
            mass, inertia = np.asarray(self.mass), np.asarray(self.inertia)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            return  # traced (a perturbation under vmap): checked where it was built
        if mass.ndim == 1:
            for name, m, I in zip(self.joint_names, mass, inertia):
                check_inertial(f"the link of joint {name!r}", m, I)

    # -- structure -----------------------------------------------------------------

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def _joints(self) -> list[_Joint]:
        return [
            _Joint(np.array(E), np.array(r), np.array(a), t == "prismatic")
            for E, r, a, t in zip(self.origin_rotation, self.origin_translation, self.axis, self.joint_types)
        ]

    def _trig(self, q, joints):
        # Materialised, as the RR arm's trigonometry is (_dynamics._trig).
        sin, cos = materialised(*sincos(q))
        return [None if j.prismatic else (cos[i], sin[i]) for i, j in enumerate(joints)]

    @property
    def com(self) -> Float[Array, "joint 3"]:
        """Each link's centre of mass in its frame."""
        return self.first_moment / self.mass[..., None]

    @property
    def inertia(self) -> Float[Array, "joint 3 3"]:
        """Each link's inertia tensor about its centre of mass, in its frame."""
        return self.rotational_inertia - point_inertia(self.mass, self.com)

    def _barycentric(self, i):
        """Link ``i``'s ``(m, h, I_O)`` as a scalar and rows of scalars."""
        h, I = self.first_moment[i], self.rotational_inertia[i]
        return self.mass[i], [h[k] for k in range(3)], [[I[r, k] for k in range(3)] for r in range(3)]

    # -- algorithms ----------------------------------------------------------------

    def _rnea(self, q, qdot, qdd):
        """Recursive Newton-Euler: the joint torques for ``(q, qdot, qdd)``, without
        friction."""
        joints = self._joints()
        trig = self._trig(q, joints)
        g = [-self.gravity[k] for k in range(3)]
        w, dw, a = [0.0] * 3, [0.0] * 3, g  # base: at rest, accelerating against gravity
        forces = []
        for i, j in enumerate(joints):
            p = j.origin(q[i])
            a = j.to_child(trig[i], _vadd(a, _cross(dw, p), _cross(w, _cross(w, p))))
            w, dw = j.to_child(trig[i], w), j.to_child(trig[i], dw)
            axis = [float(x) for x in j.axis]
            sv, sa = _vscale(qdot[i], axis), _vscale(qdd[i], axis)
            if j.prismatic:
                a = _vadd(a, _vscale(2.0, _cross(w, sv)), sa)
            else:
                dw = _vadd(dw, _cross(w, sv), sa)
                w = _vadd(w, sv)
            a, w, dw = _barrier(a, w, dw)
            m, h, I_O = self._barycentric(i)
            f = _vadd(_vscale(m, a), _cross(dw, h), _cross(w, _cross(w, h)))
            n = _vadd(_mv(I_O, dw), _cross(w, _mv(I_O, w)), _cross(h, a))
            f, n = _barrier(f, n)
            forces.append((f, n))
        tau = [None] * len(joints)
        f_child = n_child = None
        for i in reversed(range(len(joints))):
            f, n = forces[i]
            if f_child is not None:
                jc = joints[i + 1]
                fp = jc.to_parent(trig[i + 1], f_child)
                n = _vadd(n, jc.to_parent(trig[i + 1], n_child), _cross(jc.origin(q[i + 1]), fp))
                f = _vadd(f, fp)
            axis = [float(x) for x in joints[i].axis]
            tau[i] = _dot(axis, f if joints[i].prismatic else n)
            f_child, n_child = _barrier(f, n)
        return tau

    def _crba(self, q):
        """Composite rigid bodies: the inertia matrix as rows of scalars."""
        joints = self._joints()
        trig = self._trig(q, joints)
        N = len(joints)
        bodies = [self._barycentric(i) for i in range(N)]
        composite = [None] * N
        for i in reversed(range(N)):
            m, h, I = bodies[i]
            if i + 1 < N:
                jc, (mc, hc, Ic) = joints[i + 1], composite[i + 1]
                p = jc.origin(q[i + 1])
                hr = jc.to_parent(trig[i + 1], hc)
                # R Ic R^T: rotate the columns, then the columns of the transpose.
                cols = [jc.to_parent(trig[i + 1], [Ic[r][k] for r in range(3)]) for k in range(3)]
                rot = [jc.to_parent(trig[i + 1], [cols[j][k] for j in range(3)]) for k in range(3)]
                # Shift to this origin: I - [p][h] - [h][p] - m [p]^2 (as p x (. x .) terms).
                ph = _dot(p, hr)
                pp = _dot(p, p)
                shift = [
                    [
                        _sub(
                            (_add(_mul(2.0, ph), _mul(mc, pp)) if r == k else 0.0),
                            _add(_mul(p[r], hr[k]), _mul(hr[r], p[k]), _mul(mc, _mul(p[r], p[k]))),
                        )
                        for k in range(3)
                    ]
                    for r in range(3)
                ]
                m = _add(m, mc)
                h = _vadd(h, hr, _vscale(mc, p))
                I = [[_add(I[r][k], rot[k][r], shift[r][k]) for k in range(3)] for r in range(3)]
                (m,), h, *I = _barrier([m], h, *I)
            composite[i] = (m, h, I)
        M = [[None] * N for _ in range(N)]
        for i in range(N):
            m, h, I = composite[i]
            axis = [float(x) for x in joints[i].axis]
            if joints[i].prismatic:
                f, n = _vscale(m, axis), _cross(h, axis)
            else:
                f, n = _cross(axis, h), _mv(I, axis)
            for k in range(i, -1, -1):
                if k < i:
                    jc = joints[k + 1]
                    fp = jc.to_parent(trig[k + 1], f)
                    n = _vadd(jc.to_parent(trig[k + 1], n), _cross(jc.origin(q[k + 1]), fp))
                    f, n = _barrier(fp, n)
                ak = [float(x) for x in joints[k].axis]
                M[k][i] = M[i][k] = _dot(ak, f if joints[k].prismatic else n)
        return M

    def _friction(self, qdot):
        return joint_friction(self.viscous, self.coulomb, self.coulomb_velocity, qdot)

    def _stack(self, xs, like):
        return jnp.stack([jnp.zeros_like(like) if _is_zero(x) else x for x in xs])

    def M(self, q):
        return jnp.stack([self._stack(row, q[0]) for row in self._crba(q)])

    def n(self, q, qdot):
        return self._stack(self._rnea(q, qdot, [0.0] * self.n_joints), q[0]) + self._friction(qdot)

    def g(self, q):
        zero = [0.0] * self.n_joints
        return self._stack(self._rnea(q, zero, zero), q[0])

    def inverse_dynamics(self, q, qdot, qdd):
        return self._stack(self._rnea(q, qdot, qdd), q[0]) + self._friction(qdot)

    def forward_dynamics(self, q, qdot, tau):
        return _forward_dynamics(self, q, qdot, tau)

    def _solve(self, factor, b):
        return self._stack(_substitute(*factor, [b[i] for i in range(self.n_joints)]), b[0])

    # -- kinematics and energy -----------------------------------------------------

    def link_poses(self, q) -> tuple[Float[Array, "joint 3 3"], Float[Array, "joint 3"]]:
        """Each link frame's rotation and origin in the base frame."""
        R, p = jnp.eye(3), jnp.zeros(3)
        Rs, ps = [], []
        for i, j in enumerate(self._joints()):
            p = p + R @ jnp.stack([jnp.asarray(x, dtype=float) for x in j.origin(q[i])])
            R = R @ j.E
            if not j.prismatic:
                R = R @ (j.A + jnp.cos(q[i]) * j.B + jnp.sin(q[i]) * j.C)
            Rs.append(R)
            ps.append(p)
        return jnp.stack(Rs), jnp.stack(ps)

    def tip_pose(self, q) -> tuple[Float[Array, "3 3"], Float[Array, " 3"]]:
        """The tip frame (the flange, where a payload is held) in the base frame."""
        Rs, ps = self.link_poses(q)
        return Rs[-1] @ np.array(self.tip_rotation), ps[-1] + Rs[-1] @ np.array(self.tip_translation)

    def skeleton(self, q) -> Float[Array, "point 3"]:
        """The base, each link frame's origin and the tip frame's, in the base frame."""
        _, ps = self.link_poses(q)
        return jnp.concatenate([jnp.zeros((1, 3)), ps, self.tip_pose(q)[1][None]])

    def kinetic_energy(self, q, qdot) -> Float[Array, ""]:
        return 0.5 * qdot @ self.M(q) @ qdot

    def potential_energy(self, q) -> Float[Array, ""]:
        Rs, ps = self.link_poses(q)
        com = ps + jnp.einsum("nij,nj->ni", Rs, self.com)
        return -jnp.sum(self.mass * (com @ self.gravity))

    # -- linear parametrisation ----------------------------------------------------

    def parameters(self) -> Float[Array, " param"]:
        """``theta``: per link ``m, h_x, h_y, h_z, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz``
        (mass, first moment ``m c`` and inertia about the link frame's origin: the
        barycentric parameters, in which the dynamics are linear), then every joint's
        viscous and every joint's Coulomb coefficient: ``12 N`` in all."""
        I = self.rotational_inertia
        upper = jnp.stack([I[:, 0, 0], I[:, 0, 1], I[:, 0, 2], I[:, 1, 1], I[:, 1, 2], I[:, 2, 2]], -1)
        links = jnp.concatenate([self.mass[:, None], self.first_moment, upper], -1)
        return jnp.concatenate([links.reshape(-1), self.viscous, self.coulomb])

    def _with(self, theta) -> "SerialArm":
        n = self.n_joints
        links = theta[: 10 * n].reshape(n, 10)
        xx, xy, xz, yy, yz, zz = (links[:, k] for k in range(4, 10))
        I = jnp.stack([jnp.stack([xx, xy, xz], -1), jnp.stack([xy, yy, yz], -1), jnp.stack([xz, yz, zz], -1)], -2)
        return eqx.tree_at(
            lambda a: (a.mass, a.first_moment, a.rotational_inertia, a.viscous, a.coulomb),
            self,
            (links[:, 0], links[:, 1:4], I, theta[10 * n : 11 * n], theta[11 * n :]),
        )

    def rigid_from(self, theta, q, qdot, qdd):
        return self._stack(self._with(theta)._rnea(q, qdot, qdd), q[0])

    def friction_from(self, theta, qdot):
        return self._with(theta)._friction(qdot)

    # -- variants ------------------------------------------------------------------

    def with_payload(self, mass, com=(0.0, 0.0, 0.0), inertia=None) -> "SerialArm":
        """This arm holding a rigid payload at its tip: ``mass`` [kg], its centre of mass
        ``com`` [m] and inertia ``inertia`` about it [kg m^2] in the tip frame (default: a
        point mass).  The payload joins the last link; differentiable in all three."""
        inertia = jnp.zeros((3, 3)) if inertia is None else jnp.asarray(inertia, dtype=float)
        Rt, rt = np.array(self.tip_rotation), np.array(self.tip_translation)
        m = jnp.asarray(mass, dtype=float)
        c = rt + Rt @ jnp.asarray(com, dtype=float)  # in the last link's frame
        I = Rt @ inertia @ Rt.T + point_inertia(m, c)
        # Barycentric parameters about one origin add.
        return eqx.tree_at(
            lambda a: (a.mass, a.first_moment, a.rotational_inertia),
            self,
            (self.mass.at[-1].add(m), self.first_moment.at[-1].add(m * c), self.rotational_inertia.at[-1].add(I)),
        )

    def with_friction(self, viscous, coulomb) -> "SerialArm":
        """This arm with joint friction ``viscous`` and ``coulomb`` (one or one per joint)
        added to the friction it has (its URDF's)."""
        return eqx.tree_at(
            lambda a: (a.viscous, a.coulomb),
            self,
            (self.viscous + jnp.asarray(viscous, dtype=float), self.coulomb + jnp.asarray(coulomb, dtype=float)),
        )

    def nominal(self, mass_factor=1.1, length_factor=0.95) -> "SerialArm":
        """The nominal model of experiment 1 for a chain: :meth:`scaled` with ``mass =
        mass_factor`` and ``size = length_factor``."""
        return self.scaled(mass=mass_factor, size=length_factor)

    def scaled(self, mass=1.0, size=1.0) -> "SerialArm":
        """Each link's density times ``mass`` and its size about its frame origin times
        ``size`` (per link or one for all): ``m' = a m``, ``c' = s c``, ``I' = a s^2 I``.
        The result is the image of a real rigid body under a similarity, so every
        inertia tensor stays positive definite and obeys the triangle inequality."""
        a = jnp.broadcast_to(jnp.asarray(mass, dtype=float), self.mass.shape)
        s = jnp.broadcast_to(jnp.asarray(size, dtype=float), self.mass.shape)
        return eqx.tree_at(
            lambda arm: (arm.mass, arm.first_moment, arm.rotational_inertia),
            self,
            (a * self.mass, (a * s)[:, None] * self.first_moment, (a * s**2)[:, None, None] * self.rotational_inertia),
        )

    def random_perturbation(self, key: PRNGKeyArray, delta=0.2) -> "SerialArm":
        """:meth:`scaled` with independent factors ``U[1 - delta, 1 + delta]`` per link
        for the mass and for the size."""
        factors = jax.random.uniform(key, (2, self.n_joints), minval=1.0 - delta, maxval=1.0 + delta)
        return self.scaled(mass=factors[0], size=factors[1])

    @classmethod
    def from_urdf(
        cls,
        path,
        *,
        tip_link: str | None = None,
        gravity=(0.0, 0.0, -9.81),
        max_joints: int = MAX_JOINTS,
        **kwargs,
    ) -> "SerialArm":
        """The chain of a URDF file from its root link to ``tip_link`` (default: the one
        leaf).  Fixed joints are merged into their parent; joints off the chain are
        locked at zero and their links merged into the chain.  A chain of more than
        ``max_joints`` moving joints is refused: its programs would compile for many
        minutes.  ``kwargs`` go to the constructor (``viscous``, ``coulomb``, ...)."""
        return cls(**{**chain_from_urdf(path, tip_link, max_joints), "gravity": gravity, **kwargs})


@eqx.filter_custom_jvp
def _forward_dynamics(arm: SerialArm, q, qdot, tau):
    return arm._solve(_cholesky(arm._crba(q)), tau - arm.n(q, qdot))


@_forward_dynamics.def_jvp
def _forward_dynamics_jvp(primals, tangents):
    # M(q) qdd + n(q, qdot) = tau, differentiated: M dqdd = dtau - d[M(q) a + n(q, qdot)]
    # at a = qdd held fixed, the tangent of the inverse dynamics (one RNEA's) solved with
    # the factor already made.  Differentiating the CRBA and the factorisation instead
    # is several times the program (the hard law's sliding treatment differentiates the
    # plant at every stage).
    arm, q, qdot, tau = primals
    d_arm, dq, dqdot, dtau = tangents
    factor = _cholesky(arm._crba(q))
    qdd = arm._solve(factor, tau - arm.n(q, qdot))
    rhs = jnp.zeros_like(qdd) if dtau is None else dtau
    if jax.tree.leaves((d_arm, dq, dqdot)):
        _, d_id = eqx.filter_jvp(
            lambda arm, q, qdot: arm.inverse_dynamics(q, qdot, qdd), (arm, q, qdot), (d_arm, dq, dqdot)
        )
        rhs = rhs if d_id is None else rhs - d_id
    return qdd, arm._solve(factor, rhs)


def _cholesky(A):
    """The factor ``L`` of ``A = L L^T`` for a symmetric positive-definite ``A`` (rows of
    scalars), unrolled, with the reciprocals of its diagonal."""
    n = len(A)
    L = [[0.0] * n for _ in range(n)]
    inv_diag = [None] * n
    for j in range(n):
        d = _add(A[j][j], *(_neg(_mul(L[j][k], L[j][k])) for k in range(j)))
        L[j][j] = jnp.sqrt(d)
        inv_diag[j] = 1.0 / L[j][j]
        for i in range(j + 1, n):
            s = _add(A[i][j], *(_neg(_mul(L[i][k], L[j][k])) for k in range(j)))
            L[i][j] = _mul(s, inv_diag[j])
        column = _barrier([L[i][j] for i in range(j, n)] + [inv_diag[j]])[0]
        for i in range(j, n):
            L[i][j] = column[i - j]
        inv_diag[j] = column[-1]
    return L, inv_diag


def _substitute(L, inv_diag, b):
    """``(L L^T)^{-1} b`` by forward and back substitution."""
    n = len(b)
    y = [None] * n
    for i in range(n):
        s = _add(b[i], *(_neg(_mul(L[i][k], y[k])) for k in range(i)))
        y[i] = _mul(s, inv_diag[i])
    # Each row of the back substitution reads every y: without the barrier XLA would
    # redo the forward substitution in each fusion that computes one.
    y = _barrier(y)[0]
    x = [None] * n
    for i in reversed(range(n)):
        s = _add(y[i], *(_neg(_mul(L[k][i], x[k])) for k in range(i + 1, n)))
        x[i] = _mul(s, inv_diag[i])
    return x
