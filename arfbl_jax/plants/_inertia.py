"""Rigid-body inertial helpers shared by the serial chains and the URDF reader:
rotations from URDF's roll-pitch-yaw, a point mass's inertia, and the physical checks
of a link's mass and inertia tensor."""

import math

import jax.numpy as jnp
import numpy as np


def rpy_matrix(rpy) -> np.ndarray:
    """URDF's fixed-axis roll-pitch-yaw: ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def point_inertia(m, c):
    """``-m [c]x^2``: the inertia about the origin of a point mass ``m`` at ``c``."""
    c = jnp.asarray(c)
    cc = jnp.sum(c * c, -1)[..., None, None]
    return jnp.asarray(m)[..., None, None] * (cc * jnp.eye(3) - c[..., :, None] * c[..., None, :])


def check_inertial(where: str, mass, inertia) -> None:
    """Raise ``ValueError`` naming ``where`` unless ``mass > 0`` and ``inertia`` is a
    symmetric positive-definite tensor obeying the triangle inequality (the
    principal moments of a real body: ``I_a + I_b >= I_c``)."""
    I = np.asarray(inertia, dtype=float)
    if not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"{where}: mass must be > 0, got {float(mass)}")
    if not np.all(np.isfinite(I)) or not np.allclose(I, I.T, rtol=1e-9, atol=1e-12):
        raise ValueError(f"{where}: inertia must be a finite symmetric 3x3 tensor, got {I.tolist()}")
    moments = np.linalg.eigvalsh(I)
    tol = 1e-9 * max(moments.max(), 1e-30)
    if moments.min() <= 0:
        raise ValueError(f"{where}: inertia must be positive definite, got principal moments {moments.tolist()}")
    if moments[0] + moments[1] < moments[2] - tol:
        raise ValueError(
            f"{where}: principal moments {moments.tolist()} violate the triangle inequality I_a + I_b >= I_c"
        )
