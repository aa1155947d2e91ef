"""A serial chain from a URDF file: the XML is read by ``urdf_parser_py`` (ROS's parser);
here the tree is checked, cut to one chain and its fixed parts merged."""

import contextlib
import math
from pathlib import Path

import numpy as np

from ._inertia import check_inertial, point_inertia, rpy_matrix

MOVABLE = ("revolute", "continuous", "prismatic")


@contextlib.contextmanager
def _quiet_parser():
    # urdf_parser_py writes a line to stderr for every tag it does not model (visual
    # materials, gazebo extensions): noise for a dynamics model.
    from urdf_parser_py.xml_reflection import core

    saved = core.on_error
    core.on_error = lambda message: None
    try:
        yield
    finally:
        core.on_error = saved


def _transform(origin, where: str) -> tuple[np.ndarray, np.ndarray]:
    if origin is None:
        return np.eye(3), np.zeros(3)
    xyz = np.asarray(origin.xyz if origin.xyz is not None else [0.0, 0.0, 0.0], dtype=float)
    rpy = np.asarray(origin.rpy if origin.rpy is not None else [0.0, 0.0, 0.0], dtype=float)
    if not (np.isfinite(xyz).all() and np.isfinite(rpy).all()):
        raise ValueError(f"{where}: <origin> must be finite numbers, got xyz {xyz.tolist()}, rpy {rpy.tolist()}")
    return rpy_matrix(rpy), xyz


def _compose(a, b):
    (Ra, pa), (Rb, pb) = a, b
    return Ra @ Rb, pa + Ra @ pb


def _link_inertial(link, where: str):
    """``(mass, com, inertia about the com)`` of a link, in its frame (zeros if none)."""
    inertial = link.inertial
    if inertial is None:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    R, c = _transform(inertial.origin, f"{where} <inertial>")
    I = np.zeros((3, 3)) if inertial.inertia is None else np.asarray(inertial.inertia.to_matrix(), dtype=float)
    m = float(inertial.mass or 0.0)
    if not (math.isfinite(m) and np.isfinite(I).all()):
        raise ValueError(f"{where}: <mass> and <inertia> must be finite numbers")
    return m, c, R @ I @ R.T


def _parse(path: Path):
    try:
        from urdf_parser_py.urdf import URDF
    except ImportError as err:  # pragma: no cover - a declared dependency
        raise ImportError("reading URDF needs urdf-parser-py (pip install urdf-parser-py)") from err
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read the URDF file ({err})") from None
    try:
        with _quiet_parser():
            return URDF.from_xml_string(text)
    except Exception as err:  # the parser raises bare lxml and assertion errors
        raise ValueError(f"{path}: not a valid URDF ({type(err).__name__}: {err})") from None


# The chain's recursions are unrolled over its joints, and the compile time grows
# faster than their count (docs/benchmarks.md, Serial chains).
MAX_JOINTS = 32


def chain_from_urdf(path, tip_link: str | None = None, max_joints: int = MAX_JOINTS) -> dict:
    """The constructor arguments of :class:`arfbl_jax.SerialArm` for the chain of
    ``path`` from its root link to ``tip_link``.

    Raises ``ValueError`` naming the joint or link for: a closed chain (a link with two
    parents), a floating or planar joint on the chain, several leaves and no
    ``tip_link``, a moving body without a positive mass and a positive-definite
    inertia, or more than ``max_joints`` moving joints.
    """
    path = Path(path)
    robot = _parse(path)
    links = {link.name: link for link in robot.links}
    parent_joint = {}
    children = {name: [] for name in links}
    for joint in robot.joints:
        for end in (joint.parent, joint.child):
            if end not in links:
                raise ValueError(f"{path}: joint {joint.name!r} names link {end!r}, which is not defined")
        if joint.child in parent_joint:
            raise ValueError(
                f"{path}: link {joint.child!r} is the child of joints {parent_joint[joint.child].name!r} and "
                f"{joint.name!r}: a closed chain, not a tree"
            )
        parent_joint[joint.child] = joint
        children[joint.parent].append(joint)
    roots = [name for name in links if name not in parent_joint]
    if len(roots) != 1:
        raise ValueError(f"{path}: a tree has one root link, found {roots or 'none (a closed chain)'}")
    root = roots[0]
    leaves = [name for name in links if not children[name]]
    if tip_link is None:
        if len(leaves) != 1:
            raise ValueError(f"{path}: the tree has several leaves {leaves}; choose the chain's end with tip_link")
        tip_link = leaves[0]
    if tip_link not in links:
        raise ValueError(f"{path}: tip_link {tip_link!r} is not a link of the URDF")

    on_chain = []  # the joints from the root to tip_link, root first
    name = tip_link
    while name != root:
        on_chain.append(parent_joint[name])
        name = parent_joint[name].parent
    on_chain.reverse()
    for joint in on_chain:
        if joint.type not in MOVABLE + ("fixed",):
            raise ValueError(
                f"{path}: joint {joint.name!r} on the chain is {joint.type}; a serial arm has revolute, "
                "continuous, prismatic and fixed joints only"
            )
    chain_ids = {id(j) for j in on_chain}
    moving = [j for j in on_chain if j.type in MOVABLE]
    if not moving:
        raise ValueError(f"{path}: the chain from {root!r} to {tip_link!r} has no revolute or prismatic joint")
    if len(moving) > max_joints:
        raise ValueError(
            f"{path}: the chain from {root!r} to {tip_link!r} has {len(moving)} moving joints, more than "
            f"{max_joints}, which would compile for many minutes (SerialArm.from_urdf(max_joints=...) allows more)"
        )

    # Each link belongs to the moving body of the last moving chain joint above it
    # (-1: the base); `frames` is its pose in that body's frame, with every joint
    # off the chain at zero.
    owner, frames = {root: -1}, {root: (np.eye(3), np.zeros(3))}
    joint_origins = []
    stack = [root]
    while stack:
        name = stack.pop()
        for joint in children[name]:
            pose = _compose(frames[name], _transform(joint.origin, f"{path}: joint {joint.name!r}"))
            if id(joint) in chain_ids and joint.type in MOVABLE:
                joint_origins.append(pose)
                owner[joint.child], frames[joint.child] = len(joint_origins) - 1, (np.eye(3), np.zeros(3))
            else:
                owner[joint.child], frames[joint.child] = owner[name], pose
            stack.append(joint.child)

    # Each moving body's mass, first moment and inertia about its origin: sums over
    # its links (barycentric parameters about one origin add).
    n = len(moving)
    bary = [[0.0, np.zeros(3), np.zeros((3, 3))] for _ in range(n)]
    for name, link in links.items():
        m, c, I = _link_inertial(link, f"{path}: link {name!r}")
        if m != 0:
            check_inertial(f"{path}: link {name!r}", m, I)
        k = owner[name]
        if k < 0 or link.inertial is None:
            continue
        R, p = frames[name]
        c = p + R @ c
        bary[k][0] += m
        bary[k][1] = bary[k][1] + m * c
        bary[k][2] = bary[k][2] + R @ I @ R.T + np.asarray(point_inertia(m, c))
    body = []
    for joint, (m, h, I_O) in zip(moving, bary):
        if m == 0 and links[joint.child].inertial is None:
            raise ValueError(f"{path}: link {joint.child!r} (moved by joint {joint.name!r}) has no <inertial>")
        c = h / m if m > 0 else np.zeros(3)
        I = I_O - np.asarray(point_inertia(m, c))
        check_inertial(f"{path}: link {joint.child!r} (moved by joint {joint.name!r}, with its fixed links)", m, I)
        body.append((m, c, I))

    def number(joint, tag, key, value):
        if math.isnan(float(value)):
            raise ValueError(f"{path}: joint {joint.name!r}: <{tag} {key}> must be a number, got {value}")
        return float(value)

    def limit(joint, key, default):
        value = None if joint.limit is None else getattr(joint.limit, key)
        if joint.type == "continuous" and key in ("lower", "upper"):
            return default
        return default if value is None else number(joint, "limit", key, value)

    def dynamics(joint, key):
        value = None if joint.dynamics is None else getattr(joint.dynamics, key)
        return 0.0 if value is None else number(joint, "dynamics", key, value)

    return dict(
        name=robot.name or path.stem,
        joint_names=[j.name for j in moving],
        joint_types=["prismatic" if j.type == "prismatic" else "revolute" for j in moving],
        origin_rotation=[E for E, _ in joint_origins],
        origin_translation=[r for _, r in joint_origins],
        axis=[np.asarray(j.axis if j.axis is not None else [1.0, 0.0, 0.0], dtype=float) for j in moving],
        mass=np.array([b[0] for b in body], dtype=float),
        com=np.stack([b[1] for b in body]),
        inertia=np.stack([b[2] for b in body]),
        lower=[limit(j, "lower", -math.inf) for j in moving],
        upper=[limit(j, "upper", math.inf) for j in moving],
        velocity_limit=[limit(j, "velocity", math.inf) for j in moving],
        effort_limit=[limit(j, "effort", math.inf) for j in moving],
        viscous=[dynamics(j, "damping") for j in moving],
        coulomb=[dynamics(j, "friction") for j in moving],
        tip_rotation=frames[tip_link][0],
        tip_translation=frames[tip_link][1],
    )
