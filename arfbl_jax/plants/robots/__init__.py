"""Robots shipped with arfbl-jax, as :class:`arfbl_jax.SerialArm` models.

Each comes from a URDF file in this folder, whose header names the source of its
parameters; :func:`urdf_path` gives the file, to read or to copy as a template.
"""

import functools
import math
from importlib.resources import files
from pathlib import Path

from .._serial import SerialArm

ROBOTS = ("rr", "panda", "iiwa14")

# Poses that references are centred on: away from the joint limits and from
# singularities (the Panda's is Franka's "ready" pose).
HOME = {
    "rr": (0.0, 0.0),
    "panda": (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4),
    "iiwa14": (0.0, math.pi / 6, 0.0, -math.pi / 2, 0.0, math.pi / 3, 0.0),
}


def urdf_path(name: str) -> Path:
    """The shipped URDF file of robot ``name`` (one of :data:`ROBOTS`)."""
    if name not in ROBOTS:
        raise ValueError(f"unknown robot {name!r}; shipped: {list(ROBOTS)}")
    return Path(str(files(__package__) / f"{name}.urdf"))


def rr(**kwargs) -> SerialArm:
    """The paper's RR arm (Table I) as a serial chain, in the vertical x-y plane with
    gravity 9.8 m/s^2 along -y: the dynamics of :class:`arfbl_jax.RRArm`."""
    return SerialArm.from_urdf(urdf_path("rr"), **{"gravity": (0.0, -9.8, 0.0), **kwargs})


def panda(**kwargs) -> SerialArm:
    """The Franka Emika Panda (7 revolute joints) with its hand, fingers closed."""
    return SerialArm.from_urdf(urdf_path("panda"), tip_link="panda_hand", **kwargs)


def iiwa14(**kwargs) -> SerialArm:
    """The KUKA LBR iiwa 14 R820 (7 revolute joints), bare flange."""
    return SerialArm.from_urdf(urdf_path("iiwa14"), **kwargs)


def load(name: str, **kwargs) -> SerialArm:
    """The shipped robot ``name``."""
    if name not in ROBOTS:
        raise ValueError(f"unknown robot {name!r}; shipped: {list(ROBOTS)}")
    return {"rr": rr, "panda": panda, "iiwa14": iiwa14}[name](**kwargs)


@functools.lru_cache(maxsize=16)
def chain(robot: str, urdf: str | None = None, tip_link: str | None = None, gravity: float = 9.81) -> SerialArm:
    """The shipped robot ``robot``, or for ``robot = "urdf"`` the chain of the file
    ``urdf`` up to ``tip_link``; gravity ``gravity`` [m/s^2] along the base's -z.
    Cached: a configuration names the same arm many times."""
    g = (0.0, 0.0, -gravity)
    if robot == "urdf":
        return SerialArm.from_urdf(urdf, tip_link=tip_link, gravity=g)
    return load(robot, gravity=g)
