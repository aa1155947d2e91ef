"""An independent reference for the paper's hard ARFBL law: NumPy dynamics written
from docs/conventions.md and SciPy ``solve_ivp`` integrating the closed loop as the switched
system it is (rho frozen / growing / sliding on V_dot = -eps1), with switching times
found by events.  Nothing here reuses the package's vector field."""

import math

import numpy as np
from scipy.integrate import solve_ivp

FROZEN, GROWING, SLIDING = "frozen", "growing", "sliding"


def _arm_terms(p, q, v):
    """``M(q)`` as ``(M11, M12, M22)`` and ``n(q, v) = C(q, v) v + g(q)``, in floats."""
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    M11 = (
        p["I1"]
        + p["m1"] * p["lc1"] ** 2
        + p["I2"]
        + p["m2"] * (p["l1"] ** 2 + p["lc2"] ** 2 + 2 * p["l1"] * p["lc2"] * c2)
    )
    M12 = p["I2"] + p["m2"] * (p["lc2"] ** 2 + p["l1"] * p["lc2"] * c2)
    M22 = p["I2"] + p["m2"] * p["lc2"] ** 2
    h = -p["m2"] * p["l1"] * p["lc2"] * s2
    g2 = p["m2"] * p["lc2"] * p["g"] * math.cos(q[0] + q[1])
    g1 = (p["m1"] * p["lc1"] + p["m2"] * p["l1"]) * p["g"] * math.cos(q[0]) + g2
    # C = [[h v2, h (v1 + v2)], [-h v1, 0]]
    return (M11, M12, M22), (h * v[1] * v[0] + h * (v[0] + v[1]) * v[1] + g1, -h * v[0] * v[0] + g2)


def arm_matrices(p, q, v):
    """``M(q)`` and ``n(q, v)`` as NumPy arrays."""
    (M11, M12, M22), n = _arm_terms(p, q, v)
    return np.array([[M11, M12], [M12, M22]]), np.array(n)


class HardARFBL:
    def __init__(self, plant, model, omega, A, kp, kd, Q, k_rho, eps, eps1, max_step=np.inf):
        """``max_step`` [s]: the solver's largest step; a switch there and back within
        one step (an excursion out of the layer shorter than it, a bounce) is missed."""
        self.plant, self.model = plant, model
        self.kp, self.kd = kp, kd
        self._Q = np.asarray(Q, float).tolist()
        self._Q_entries = [(i, j, Qij) for i, row in enumerate(self._Q) for j, Qij in enumerate(row) if Qij != 0.0]
        self._omega = np.atleast_2d(omega).tolist()
        self._A = np.broadcast_to(np.asarray(A, float), (len(self._omega),)).tolist()
        self.k_rho, self.eps, self.eps1 = k_rho, eps, eps1
        self.max_step = max_step

    def ref(self, t):
        """``(q^d, qdot^d, qddot^d)`` at ``t``, each a list of floats, a joint each."""
        out = ([], [], [])
        for A, omegas in zip(self._A, self._omega):
            s = [math.sin(w * t) for w in omegas]
            c = [math.cos(w * t) for w in omegas]
            out[0].append(A * sum(s))
            out[1].append(A * sum(w * ci for w, ci in zip(omegas, c)))
            out[2].append(-A * sum(w * w * si for w, si in zip(omegas, s)))
        return out

    def loop(self, t, x, rho):
        """(xdot, ||z||, V_dot) with the robust term of size rho (plain floats: the
        solver calls this some 10^5 times per second simulated)."""
        q, v = (float(x[0]), float(x[1])), (float(x[2]), float(x[3]))
        qd, vd, ad = self.ref(t)
        e = (qd[0] - q[0], qd[1] - q[1])
        ed = (vd[0] - v[0], vd[1] - v[1])
        xi = (*e, *ed)
        Q = self._Q
        z = tuple(sum(Q[2 + i][j] * xi[j] for j in range(4)) for i in range(2))
        zn = math.hypot(*z)
        scale = rho / max(zn, self.eps)
        u = tuple(ad[i] + self.kp * e[i] + self.kd * ed[i] + scale * z[i] for i in range(2))
        (m11, m12, m22), (nh1, nh2) = _arm_terms(self.model, q, v)
        tau = (m11 * u[0] + m12 * u[1] + nh1, m12 * u[0] + m22 * u[1] + nh2)
        (M11, M12, M22), (n1, n2) = _arm_terms(self.plant, q, v)
        r1, r2 = tau[0] - n1, tau[1] - n2
        det = M11 * M22 - M12 * M12
        qdd = ((M22 * r1 - M12 * r2) / det, (M11 * r2 - M12 * r1) / det)
        xi_dot = (*ed, ad[0] - qdd[0], ad[1] - qdd[1])
        vdot = 2 * sum(xi[i] * Qij * xi_dot[j] for i, j, Qij in self._Q_entries)
        return np.array([v[0], v[1], qdd[0], qdd[1]]), zn, vdot

    def rho_star(self, t, x):
        """The rho at which V_dot = -eps1 (V_dot is affine in rho)."""
        a = self.loop(t, x, 0.0)[2]
        b = self.loop(t, x, 1.0)[2] - a
        return (-self.eps1 - a) / b

    def rho_star_rate(self, t, x, h=1e-6):
        f = self.loop(t, x, self.rho_star(t, x))[0]
        return (self.rho_star(t + h, x + h * f) - self.rho_star(t - h, x - h * f)) / (2 * h)

    def _mode_at(self, t, x, rho):
        _, zn, vdot = self.loop(t, x, rho)
        if zn < self.eps * (1 - 1e-9) or vdot + self.eps1 < -1e-7:
            return FROZEN
        if vdot + self.eps1 > 1e-7:  # rho below rho*: it must catch up
            return GROWING
        rate = self.rho_star_rate(t, x)  # on the surface V_dot = -eps1
        if rate <= 0:
            return FROZEN
        return SLIDING if rate < self.k_rho else GROWING

    def simulate(self, x0, t1, ts, rtol=1e-10, atol=1e-12, max_segments=100_000):
        """Piecewise integration; returns (states at ts, rho at ts, number of segments)."""
        t, x, rho, mode = 0.0, np.asarray(x0, float), 0.0, None
        out_x, out_rho = np.full((len(ts), 4), np.nan), np.full(len(ts), np.nan)
        segments = 0
        while t < t1 - 1e-12:
            mode = self._mode_at(t, x, rho) if mode is None else mode
            segments += 1
            if segments > max_segments:
                raise RuntimeError("too many switches")
            rho_of = self._rho_of(mode, rho)
            events = self._events(mode, rho_of)

            def rhs(t, y, rho_of=rho_of, mode=mode):
                r = rho_of(t, y[:4], y[4])
                dx = self.loop(t, y[:4], r)[0]
                return np.concatenate([dx, [self.k_rho if mode == GROWING else 0.0]])

            mask = ts >= t - 1e-12
            sol = solve_ivp(
                rhs,
                (t, t1),
                np.concatenate([x, [rho]]),
                method="DOP853",
                rtol=rtol,
                atol=atol,
                events=events,
                t_eval=ts[mask],
                dense_output=False,
                max_step=self.max_step,
            )
            sol_t, sol_y = np.asarray(sol.t), np.asarray(sol.y).reshape(5, -1)
            idx = np.nonzero(mask)[0][: sol_t.size]
            out_x[idx] = sol_y[:4].T
            out_rho[idx] = [rho_of(tt, yy[:4], yy[4]) for tt, yy in zip(sol_t, sol_y.T)]
            if sol.status == 1:  # an event: the segment ends at the event
                fired = [i for i, te in enumerate(sol.t_events) if te.size]
                t, y = sol.t_events[fired[0]][0], sol.y_events[fired[0]][0]
            else:
                t, y = sol_t[-1], sol_y[:, -1]
            x, rho = y[:4], rho_of(t, y[:4], y[4])
            if sol.status == 1:  # decide the next mode just after the event
                mode = self._next_mode(mode, fired, t, x, rho)
                # step a hair past the switching surface so the same event does not refire
                t_next = min(t + 1e-9, t1)
                dx = self.loop(t, x, rho)[0]
                x = x + (t_next - t) * dx
                rho = rho + (t_next - t) * (self.k_rho if mode == GROWING else 0.0)
                t = t_next
        return out_x, out_rho, segments

    def _rho_of(self, mode, rho):
        if mode == SLIDING:
            return lambda t, x, r: self.rho_star(t, x)
        return lambda t, x, r: r

    def _events(self, mode, rho_of):
        def z_event(t, y):
            return self.loop(t, y[:4], rho_of(t, y[:4], y[4]))[1] - self.eps

        def vdot_event(t, y):
            return self.loop(t, y[:4], y[4])[2] + self.eps1

        def rate_event(t, y):
            return self.rho_star_rate(t, y[:4])

        def rate_fast_event(t, y):
            return self.rho_star_rate(t, y[:4]) - self.k_rho

        for f in (z_event, vdot_event, rate_event, rate_fast_event):
            f.terminal = True
        if mode == FROZEN:
            z_event.direction, vdot_event.direction = 1, 1
            return [z_event, vdot_event]
        if mode == GROWING:
            z_event.direction, vdot_event.direction = -1, -1
            return [z_event, vdot_event]
        z_event.direction, rate_event.direction, rate_fast_event.direction = -1, -1, 1
        return [z_event, rate_event, rate_fast_event]

    def _next_mode(self, mode, fired, t, x, rho):
        if mode == SLIDING and 2 in fired:
            return GROWING
        if mode == SLIDING and 1 in fired:  # rho*'s rate fell through 0: rho stops (it may not fall)
            return FROZEN
        if mode in (GROWING, SLIDING) and 0 in fired:
            return FROZEN
        return self._mode_at(t, x, rho)
