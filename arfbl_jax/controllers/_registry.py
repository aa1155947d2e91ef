"""The controller registry: the names a configuration file can refer to.

A controller is registered with a factory and its parameters' declarations
(:class:`Param`: default, range, doc); the package's own controllers are registered the
same way.  Settings, sweeps, tuning, the report and the generated docs read the registry;
nothing else lists the names.
"""

import contextlib
import contextvars
import importlib
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

# The parameters of the experiment itself (gains, initial error, the draws' amplitude
# and perturbation, noise, friction, payload): every controller has them, so no
# controller may declare one of these names.
EXPERIMENT_PARAMS = (
    "kp",
    "kd",
    "p",
    "temperature",
    "e0",
    "amplitude",
    "delta",
    "q_noise",
    "viscous",
    "coulomb",
    "payload_mass",
    "t_on",
    "t_off",
)

# What the experiment can hand a factory besides (model, gains, params), by name: a
# registration's `needs` says which it takes (passed as keywords).
CONTEXT = {
    "switching": "the `arfbl_jax.Switching` of [switching] (its temperature traced)",
    "sliding": "[switching] sliding: `equivalent`, `switched` or `pointwise`",
    "relaxation": "[switching] relaxation, or integrator.dt / 2 [s]",
    "rho0": "[run] rho0: the initial rho [rad/s^2]",
    "home": "the reference's home pose (zeros for the RR arm) [rad]",
    "bounds": "RFBL's `arfbl_jax.RobustBounds` for the plant, model, reference and horizon",
}
# The model kinds a controller may need (`model`): any, a GP with its posterior
# variance, or a rigid body linear in its parameters.
MODELS = ("any", "gp", "rigid_body")
ENTRY_POINTS = "arfbl_jax.controllers"


@dataclass(frozen=True)
class Param:
    """A controller parameter: a number that sweeps vary, tuners search and the
    ``[controller]`` section sets; traced, so a new value never recompiles.

    The allowed values are ``low <= v <= high`` (``low < v`` if ``low_open``); ``box``
    is the tuners' search box (default ``(low, high)``; it must be finite, and positive
    for a search in log space).  ``static_zero``: a value of 0 that the settings give
    (not a sweep axis) is known while tracing, so that the factory can leave the term
    it sizes out of the program (ARFBL's ``beta``).  ``needs_gp``: a value above 0
    needs a GP model with its posterior variance (ARFBL's ``beta`` again)."""

    default: float
    low: float
    high: float
    doc: str = ""
    low_open: bool = False
    box: tuple[float, float] | None = None
    static_zero: bool = False
    needs_gp: bool = False

    def allowed(self) -> str:
        lo = f"({self.low:g}" if self.low_open else f"[{self.low:g}"
        return f"in {lo}, {self.high:g}{')' if math.isinf(self.high) else ']'}"

    def admits(self, v: float) -> bool:
        return (v > self.low if self.low_open else v >= self.low) and v <= self.high

    @property
    def search_box(self) -> tuple[float, float]:
        return self.box if self.box is not None else (self.low, self.high)


@dataclass(frozen=True)
class Option:
    """A static choice of a controller (a law's variant, a margin): set in
    ``[controller]``, fixed for a run; not a sweep axis.  ``choices`` (strings) or the
    range of a number, as for :class:`Param`."""

    default: Any
    doc: str = ""
    choices: tuple[str, ...] = ()
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False

    def allowed(self) -> str:
        if self.choices:
            return "one of " + ", ".join(self.choices)
        return Param(self.default, self.low, self.high, low_open=self.low_open).allowed()

    def admits(self, v) -> bool:
        if self.choices:
            return v in self.choices
        return Param(self.default, self.low, self.high, low_open=self.low_open).admits(v)


@dataclass(frozen=True)
class ControllerEntry:
    """A registered controller: ``factory(model, gains, params, **context)`` returns it,
    with ``params`` a mapping of each declared parameter and option to its value and
    ``context`` the items of :data:`CONTEXT` named in ``needs``."""

    name: str
    factory: Callable = field(compare=False)
    params: Mapping[str, Param] = field(default_factory=dict)
    options: Mapping[str, Option] = field(default_factory=dict)
    needs: tuple[str, ...] = ()
    model: str = "any"
    doc: str = ""

    def build(self, model, gains, params: Mapping, **context):
        """The factory's controller; ``context`` holds the items of ``needs``."""
        return self.factory(model, gains, params, **context)


_REGISTRY: dict[str, ControllerEntry] = {}


def register_controller(
    name: str,
    factory: Callable,
    params: Mapping[str, Param] | None = None,
    *,
    options: Mapping[str, Option] | None = None,
    needs: tuple[str, ...] = (),
    model: str = "any",
    doc: str = "",
) -> ControllerEntry:
    """Make the controller ``name`` available everywhere a built-in one is: ``[run]
    controller``, ``[sweep] controllers``, the tuner and the report, with its
    parameters as ``[controller]`` keys, sweep axes and tunable coordinates.

    **Arguments**: ``factory(model, gains, params)`` returns an
    :class:`arfbl_jax.AbstractController`, given the controller's model (``[model]``),
    its :class:`arfbl_jax.Gains` (``[gains]``) and a mapping from each declared name to
    its value (parameters traced).  ``params`` declares the parameters
    (:class:`Param`), ``options`` the static choices (:class:`Option`); ``needs``
    names items of the experiment the factory also takes, as keywords (:data:`CONTEXT`);
    ``model`` is ``"any"``, ``"gp"`` (needs a GP's posterior variance) or
    ``"rigid_body"`` (a model linear in its parameters, not a GP).

    **Raises** ``ValueError`` naming the controller for a name already registered, a
    parameter without a finite range around its default, or an unknown need.
    """
    if not (isinstance(name, str) and name.isidentifier()):
        raise ValueError(f"register_controller: the name must be an identifier, got {name!r}")
    if name in _REGISTRY:
        raise ValueError(f"register_controller: a controller {name!r} is already registered")
    if not callable(factory):
        raise ValueError(f"register_controller {name!r}: factory must be callable, got {type(factory).__name__}")
    params, options = dict(params or {}), dict(options or {})
    for key, p in params.items():
        if not isinstance(p, Param):
            raise ValueError(f"register_controller {name!r}: parameter {key!r} must be an arfbl_jax.Param")
        if not all(isinstance(x, int | float) and not math.isnan(x) for x in (p.default, p.low, p.high)):
            raise ValueError(f"register_controller {name!r}: parameter {key!r} needs a default, low and high")
        if not p.low < p.high or not p.admits(p.default) or not math.isfinite(p.default):
            raise ValueError(
                f"register_controller {name!r}: parameter {key!r}'s default {p.default} is not {p.allowed()}"
            )
    for key in (*params, *options):
        if not key.isidentifier() or key in EXPERIMENT_PARAMS:
            raise ValueError(
                f"register_controller {name!r}: {key!r} is not a free parameter name (an identifier, and "
                f"none of {', '.join(EXPERIMENT_PARAMS)})"
            )
    if set(params) & set(options):
        raise ValueError(f"register_controller {name!r}: {sorted(set(params) & set(options))[0]!r} declared twice")
    unknown = [n for n in needs if n not in CONTEXT]
    if unknown:
        raise ValueError(f"register_controller {name!r}: unknown need {unknown[0]!r}; known: {', '.join(CONTEXT)}")
    if model not in MODELS:
        raise ValueError(f"register_controller {name!r}: model must be one of {', '.join(MODELS)}, got {model!r}")
    entry = ControllerEntry(name, factory, params, options, tuple(needs), model, doc)
    _REGISTRY[name] = entry
    return entry


def controller_entry(name: str) -> ControllerEntry:
    """The registration of ``name``; ``KeyError`` naming the registered ones."""
    load_entry_points()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown controller {name!r}; registered: {', '.join(_REGISTRY)}") from None


def registered_controllers() -> dict[str, ControllerEntry]:
    """Every registered controller, in the order of registration."""
    load_entry_points()
    return dict(_REGISTRY)


def unregister_controller(name: str) -> None:
    """Remove ``name`` from the registry (tests, notebooks that redefine a controller)."""
    _REGISTRY.pop(name, None)


_entry_points_loaded = False


def load_entry_points() -> None:
    """Import the modules of installed packages that register controllers through the
    entry-point group ``arfbl_jax.controllers`` (once)."""
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in metadata.entry_points(group=ENTRY_POINTS):
        ep.load()


_SPEC_FOLDER: contextvars.ContextVar[Path | None] = contextvars.ContextVar("spec_folder", default=None)


@contextlib.contextmanager
def spec_folder(folder: str | Path):
    """While a spec file is read: its folder, where its plugins are looked for first."""
    token = _SPEC_FOLDER.set(Path(folder))
    try:
        yield
    finally:
        _SPEC_FOLDER.reset(token)


def load_plugins(modules: tuple[str, ...]) -> None:
    """Import each module of ``modules`` (it registers controllers), found in the folder
    of the spec file being read first, then on ``sys.path``.  ``ImportError`` names the
    module."""
    folder = _SPEC_FOLDER.get()
    for module in modules:
        if folder is not None and (Path(folder) / f"{module}.py").is_file() and str(folder) not in sys.path:
            sys.path.insert(0, str(folder))
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ImportError(f"run.plugins: cannot import {module!r}: {err}") from None
