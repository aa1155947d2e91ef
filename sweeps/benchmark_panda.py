"""Throughput of the ARFBL closed loop on the Franka Panda (7 joints; hard law,
pointwise; fixed 1 ms RK4, float64), with the dynamics computed four ways in the same
process:

- ``panda_arfbl_jax``: :class:`arfbl_jax.SerialArm` (static kinematics, scalarised
  RNEA / CRBA, unrolled Cholesky) in :func:`arfbl_jax.simulate`;
- ``panda_frax``: frax 0.1.0's dynamics (mass matrix, nonlinear bias, Cholesky
  solve) in the same closed loop;
- ``panda_naive``: the same algorithms written naively, with generic 6x6 spatial
  transforms and inertias under ``vmap``;
- ``panda_pinocchio_loop``: Pinocchio's C++ RNEA (controller) and ABA (plant) called
  per trajectory and stage from a Python RK4 loop.

``panda_arfbl_jax_switched`` is the package's default treatment of the hard law, which
plans rho over each step (``sliding = "switched"``).
``panda_arfbl_jax_sliding`` is the equivalent treatment (``sliding = "equivalent"``), and
``panda_arfbl_jax_sliding_plain_jvp`` the same with the arm's forward dynamics
differentiated by JAX through the CRBA and the Cholesky factorisation instead of the
package's rule.  A
short horizon (``T`` below) keeps the run within minutes; the figures are simulated
seconds per wall-clock second (rate does not depend on ``T``) and closed-loop
evaluations (4 per RK4 step) per second.  Compile time is reported separately.  The
last line printed is one JSON object.

    python sweeps/benchmark_panda.py            # B = 1024, 4096
    python sweeps/benchmark_panda.py --quick    # B = 64
"""

import argparse
import json
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import arfbl_jax as aj
from arfbl_jax import robots
from arfbl_jax.plants._dynamics import AbstractModel
from arfbl_jax.plants._serial import _cholesky

DT, K_RHO, EPS = 1e-3, 1000.0, 0.5
G = 9.81  # frax's gravity is fixed at 9.81 along -z


class FraxModel(AbstractModel):
    """frax's dynamics behind the package's model interface."""

    robot: object = eqx.field(static=True)

    @property
    def n_joints(self):
        return self.robot.num_joints

    def M(self, q):
        return self.robot.mass_matrix(q)

    def n(self, q, qdot):
        return self.robot.nonlinear_bias(q, qdot)

    def g(self, q):
        return self.robot.gravity_vector(q)

    def inverse_dynamics(self, q, qdot, qdd):
        return self.M(q) @ qdd + self.n(q, qdot)

    def forward_dynamics(self, q, qdot, tau):
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(self.M(q)), tau - self.n(q, qdot))


class PlainJVPArm(AbstractModel):
    """The arm with its forward dynamics differentiated through the CRBA and the
    Cholesky factorisation, as JAX does without the package's rule (one RNEA tangent
    and a solve with the factor already made)."""

    arm: aj.SerialArm

    @property
    def n_joints(self):
        return self.arm.n_joints

    def M(self, q):
        return self.arm.M(q)

    def n(self, q, qdot):
        return self.arm.n(q, qdot)

    def g(self, q):
        return self.arm.g(q)

    def inverse_dynamics(self, q, qdot, qdd):
        return self.arm.inverse_dynamics(q, qdot, qdd)

    def forward_dynamics(self, q, qdot, tau):
        return self.arm._solve(_cholesky(self.arm._crba(q)), tau - self.arm.n(q, qdot))


def _motion_transform(R, p):
    """The 6x6 transform of motion vectors (angular; linear) from parent to child."""
    RT = R.T
    px = jnp.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
    return jnp.block([[RT, jnp.zeros((3, 3))], [-RT @ px, RT]])


class NaiveArm(AbstractModel):
    """RNEA and CRBA with generic 6x6 spatial algebra (Featherstone's textbook form),
    every transform and inertia a dense matrix: the baseline an implementation without
    the package's structure would be."""

    arm: aj.SerialArm

    @property
    def n_joints(self):
        return self.arm.n_joints

    def _transforms(self, q):
        Xs, S = [], jnp.concatenate([jnp.asarray(self.arm.axis), jnp.zeros((self.arm.n_joints, 3))], 1)
        for i in range(self.arm.n_joints):
            a = jnp.asarray(self.arm.axis[i])
            ax = jnp.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
            Rj = jnp.eye(3) + jnp.sin(q[i]) * ax + (1 - jnp.cos(q[i])) * ax @ ax
            Xs.append(
                _motion_transform(
                    jnp.asarray(self.arm.origin_rotation[i]) @ Rj, jnp.asarray(self.arm.origin_translation[i])
                )
            )
        return Xs, S

    def _inertias(self):
        out = []
        for i in range(self.arm.n_joints):
            m, h, I = self.arm.mass[i], self.arm.first_moment[i], self.arm.rotational_inertia[i]
            hx = jnp.array([[0.0, -h[2], h[1]], [h[2], 0.0, -h[0]], [-h[1], h[0], 0.0]])
            out.append(jnp.block([[I, hx], [hx.T, m * jnp.eye(3)]]))
        return out

    def _rnea(self, q, qdot, qdd):
        Xs, S = self._transforms(q)
        Is = self._inertias()
        cross = lambda v: jnp.block([[_skew(v[:3]), jnp.zeros((3, 3))], [_skew(v[3:]), _skew(v[:3])]])
        v = jnp.zeros(6)
        a = jnp.concatenate([jnp.zeros(3), -self.arm.gravity])
        fs = []
        N = self.arm.n_joints
        for i in range(N):
            v = Xs[i] @ v + S[i] * qdot[i]
            a = Xs[i] @ a + S[i] * qdd[i] + cross(v) @ (S[i] * qdot[i])
            fs.append(Is[i] @ a - cross(v).T @ (Is[i] @ v))
        tau = [None] * N
        for i in reversed(range(N)):
            tau[i] = S[i] @ fs[i]
            if i > 0:
                fs[i - 1] = fs[i - 1] + Xs[i].T @ fs[i]
        return jnp.stack(tau)

    def M(self, q):
        Xs, S = self._transforms(q)
        Ic = self._inertias()
        N = self.arm.n_joints
        for i in reversed(range(1, N)):
            Ic[i - 1] = Ic[i - 1] + Xs[i].T @ Ic[i] @ Xs[i]
        M = jnp.zeros((N, N))
        for i in range(N):
            f = Ic[i] @ S[i]
            M = M.at[i, i].set(S[i] @ f)
            j = i
            while j > 0:
                f = Xs[j].T @ f
                j -= 1
                M = M.at[i, j].set(S[j] @ f).at[j, i].set(S[j] @ f)
        return M

    def n(self, q, qdot):
        return self._rnea(q, qdot, jnp.zeros_like(q))

    def g(self, q):
        return self._rnea(q, jnp.zeros_like(q), jnp.zeros_like(q))

    def inverse_dynamics(self, q, qdot, qdd):
        return self._rnea(q, qdot, qdd)

    def forward_dynamics(self, q, qdot, tau):
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(self.M(q)), tau - self.n(q, qdot))


def _skew(v):
    return jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _frax_panda(tmp):
    """frax's Manipulator for the same URDF (fingers fixed: frax takes pure chains)."""
    import frax.core.manipulator

    text = robots.urdf_path("panda").read_text().replace('type="prismatic"', 'type="fixed"')
    path = tmp / "panda_fixed_fingers.urdf"
    path.write_text(text)
    return frax.core.manipulator.Manipulator(str(path))


def pinocchio_loop(T, n_traj, ref_batch, home, gains, Q):
    """ARFBL (hard law, pointwise) on the Panda: Pinocchio's RNEA for the controller's
    model, ABA for the plant, per trajectory, from a Python RK4 loop."""
    import pinocchio as pin

    text = robots.urdf_path("panda").read_text()
    full = pin.buildModelFromXML(text)
    locked = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    plant = pin.buildReducedModel(full, locked, pin.neutral(full))
    model = pin.buildReducedModel(full, locked, pin.neutral(full))
    for i in range(1, model.njoints):  # the controller's model: masses x1.1, sizes x0.95
        Y = model.inertias[i]
        model.inertias[i] = pin.Inertia(1.1 * Y.mass, 0.95 * Y.lever, 1.1 * 0.95**2 * Y.inertia)
    for m in (plant, model):
        m.gravity.linear = np.array([0.0, 0.0, -G])
    dp, dm = plant.createData(), model.createData()
    kp, kd = np.asarray(gains.kp), np.asarray(gains.kd)
    Q21, Q22 = np.asarray(Q[7:, :7]), np.asarray(Q[7:, 7:])
    Q11, Q12 = np.asarray(Q[:7, :7]), np.asarray(Q[:7, 7:])
    steps = round(T / DT)
    start = time.perf_counter()
    for b in range(n_traj):
        omega, A = np.asarray(ref_batch.omega[b]), 0.1

        def reference(t):
            s, c = np.sin(omega * t), np.cos(omega * t)
            return home + A * s.sum(1), A * (omega * c).sum(1), -A * (omega**2 * s).sum(1)

        def field(t, q, qd, rho):
            qdes, qddes, qdddes = reference(t)
            e, ed = qdes - q, qddes - qd
            z = Q21 @ e + Q22 @ ed
            zn = np.linalg.norm(z)
            u = qdddes + kp * e + kd * ed + rho * z / max(zn, EPS)
            tau = pin.rnea(model, dm, q, qd, u)
            qdd = pin.aba(plant, dp, q, qd, tau)
            r = qdddes - qdd
            vdot = 2 * (e @ (Q11 @ ed + Q12 @ r) + ed @ (Q21 @ ed + Q22 @ r))
            return qd, qdd, K_RHO * float(vdot >= 0 and zn >= EPS)

        q, qd = reference(0.0)[:2]
        rho = 0.0
        for k in range(steps):
            t = k * DT
            k1 = field(t, q, qd, rho)
            k2 = field(t + DT / 2, q + DT / 2 * k1[0], qd + DT / 2 * k1[1], rho + DT / 2 * k1[2])
            k3 = field(t + DT / 2, q + DT / 2 * k2[0], qd + DT / 2 * k2[1], rho + DT / 2 * k2[2])
            k4 = field(t + DT, q + DT * k3[0], qd + DT * k3[1], rho + DT * k3[2])
            q = q + DT / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            qd = qd + DT / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            rho = rho + DT / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
    return (time.perf_counter() - start) / n_traj, q


def main():
    import tempfile
    from pathlib import Path

    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="B = 64 and a shorter horizon (smoke run)")
    args = parser.parse_args()
    batches = [64] if args.quick else [1024, 4096]
    T = 0.05 if args.quick else 0.25
    arm = robots.panda(gravity=(0.0, 0.0, -G))
    known = arm.scaled(mass=1.1, size=0.95)
    gains = aj.Gains.default(7)
    Q = gains.Q()
    home = jnp.asarray(robots.HOME["panda"])
    integrator = aj.Integrator(save_dt=T)
    frax_robot = _frax_panda(Path(tempfile.mkdtemp()))
    frax_plant = FraxModel(frax_robot)
    q_test = home + 0.1
    print(
        "frax vs SerialArm on the same URDF: max |M| difference "
        f"{float(jnp.max(jnp.abs(frax_plant.M(q_test) - arm.M(q_test)))):.2e}"
    )
    variants = {
        "panda_arfbl_jax": (arm, known, "pointwise"),
        "panda_arfbl_jax_sliding": (arm, known, "equivalent"),
        "panda_arfbl_jax_sliding_plain_jvp": (PlainJVPArm(arm), PlainJVPArm(known), "equivalent"),
        "panda_arfbl_jax_switched": (arm, known, "switched"),
        "panda_naive": (NaiveArm(arm), NaiveArm(known), "pointwise"),
        "panda_frax": (frax_plant, None, "pointwise"),
    }
    print(f"device: {jax.devices()[0].device_kind}; T = {T} s, dt = {DT} s, float64")
    print(f"{'B':>6} {'method':>24} {'compile [s]':>12} {'run [s]':>9} {'sim-s/s':>9} {'evals/s':>10}")
    results, compile_s = {}, {}
    for B in batches:
        refs = jax.vmap(lambda k: aj.SinusoidReference.random(k, n_joints=7, amplitude=0.1, home=home))(
            jax.random.split(jax.random.key(1), B)
        )
        for name, (plant, model, sliding) in variants.items():
            if name == "panda_frax":
                # frax takes one inertial set; the model is frax's own arm (no error).
                model = plant
            ctrl = aj.ARFBL(model, gains, k_rho=K_RHO, eps=EPS, sliding=sliding)
            sim = jax.jit(jax.vmap(lambda r: aj.simulate(plant, ctrl, r, t1=T, integrator=integrator).metrics.ss_rms))
            t0 = time.perf_counter()
            low = sim.lower(refs).compile()
            t1 = time.perf_counter()
            jax.block_until_ready(low(refs))
            t2 = time.perf_counter()
            run = t2 - t1
            compile_s[name] = t1 - t0
            results[(B, name)] = B * T / run
            print(f"{B:>6} {name:>24} {t1 - t0:>12.1f} {run:>9.2f} {B * T / run:>9.1f} {4 * B * T / DT / run:>10.3g}")
    n_pin = 2 if args.quick else 8
    t_pin, _ = pinocchio_loop(T, n_pin, refs, np.asarray(home), gains, Q)
    results[(1, "panda_pinocchio_loop")] = T / t_pin
    print(
        f"{1:>6} {'panda_pinocchio_loop':>24} {0.0:>12.1f} {t_pin:>9.2f} {T / t_pin:>9.1f} {4 * T / DT / t_pin:>10.3g}"
    )
    B = batches[-1]
    summary = {"B": B, "T": T}
    for name in variants:
        summary[name] = results[(B, name)]
    summary["panda_pinocchio_loop"] = results[(1, "panda_pinocchio_loop")]
    summary["vs_pinocchio_loop"] = summary["panda_arfbl_jax"] / summary["panda_pinocchio_loop"]
    summary["vs_frax"] = summary["panda_arfbl_jax"] / summary["panda_frax"]
    summary["vs_naive"] = summary["panda_arfbl_jax"] / summary["panda_naive"]
    summary["compile_s_panda_arfbl_jax"] = compile_s["panda_arfbl_jax"]
    summary["compile_s_panda_arfbl_jax_sliding"] = compile_s["panda_arfbl_jax_sliding"]
    summary["compile_s_panda_arfbl_jax_sliding_plain_jvp"] = compile_s["panda_arfbl_jax_sliding_plain_jvp"]
    summary["sliding_vs_pointwise"] = summary["panda_arfbl_jax_sliding"] / summary["panda_arfbl_jax"]
    summary["sliding_vs_plain_jvp"] = summary["panda_arfbl_jax_sliding"] / summary["panda_arfbl_jax_sliding_plain_jvp"]
    summary["compile_s_panda_arfbl_jax_switched"] = compile_s["panda_arfbl_jax_switched"]
    summary["switched_vs_sliding"] = summary["panda_arfbl_jax_switched"] / summary["panda_arfbl_jax_sliding"]
    print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in summary.items()}))


if __name__ == "__main__":
    main()
