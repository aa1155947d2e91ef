"""Traced programs kept across processes.

JAX's persistent compilation cache (:mod:`._cache`) keeps XLA's compiled programs, but
every new process still traces and lowers the Python code to find the key, and for a
chain's closed loop that is most of a warm start.  :func:`persistent_jit` is
:func:`equinox.filter_jit` that also keeps the lowered program (``jax.export``) in the
cache folder's ``programs/``, under a key of everything the trace depends on: the
package's own source, the versions of the libraries it traces through, JAX's
settings, and the arguments' classes, static fields and array types.  A later process
calling with arguments of the same structure loads the program instead of tracing it;
both run the same program, so the numbers are the same bits.

A program is kept only when everything the trace reads is the package's: every class
in the arguments comes from ``arfbl_jax`` (a user's own class may change between
processes without the key knowing, so it is traced as usual), every static value is a
number, a string, ``None``, a class of the package's or one of its frozen settings, no
array is a tracer (under ``grad`` or ``vmap`` the call is an ordinary ``filter_jit``),
and the caller's ``keep`` agrees (a sweep's chunk builds its controller inside the
trace: a user's registered one is traced as usual).  A file that a static string names
(a URDF, a GP model, a policy) enters the key by its content.  The program is exported
for any number of devices and runs sharded as its arguments are.  A program that
cannot be exported (a host callback, from ``throw=True``'s checks) is traced each time,
as is one that fails to load.  An entry is a pickle, as trusted as the folder (JAX's
entries beside it are machine code).
"""

import dataclasses
import functools
import hashlib
import importlib.metadata
import os
import pickle
import re
import warnings
from pathlib import Path

import equinox as eqx
import jax
from jax import export

_PACKAGE = Path(__file__).resolve().parents[1]
_LIBRARIES = ("jax", "jaxlib", "equinox", "diffrax", "numpy", "gpjax", "optax", "jaxtyping")
_SETTINGS = (
    "jax_enable_x64",
    "jax_numpy_dtype_promotion",
    "jax_numpy_rank_promotion",
    "jax_default_matmul_precision",
    "jax_default_prng_impl",
)
_STATIC = (bool, int, float, complex, str, type(None))
_UNEXPORTABLE = ".unexportable"


@functools.cache
def _source_hash() -> str:
    digest = hashlib.sha256()
    # Every file: the robots' URDFs are read while a sweep's chunk is traced.
    for path in sorted(p for p in _PACKAGE.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
        digest.update(path.relative_to(_PACKAGE).as_posix().encode() + b"\0" + path.read_bytes())
    for name in _LIBRARIES:
        try:
            digest.update(f"{name}={importlib.metadata.version(name)}\0".encode())
        except importlib.metadata.PackageNotFoundError:
            digest.update(f"{name}=-\0".encode())
    return digest.hexdigest()


def _ours(cls: type) -> bool:
    return cls.__module__ in ("builtins", "collections") or cls.__module__.split(".")[0] == "arfbl_jax"


def _static_ok(x) -> bool:
    if type(x) in _STATIC or (isinstance(x, type) and _ours(x)):
        return True
    frozen = dataclasses.is_dataclass(x) and type(x).__dataclass_params__.frozen
    return frozen and _ours(type(x))


def _files_named(text: str) -> str:
    """The content digest of each file that a quoted string of ``text`` names."""
    digest = hashlib.sha256()
    for name in sorted(set(re.findall(r"'([^'\\]+)'", text))):
        if os.path.isfile(name):
            try:
                digest.update(name.encode() + b"\0" + Path(name).read_bytes())
            except OSError:
                digest.update(name.encode() + b"\0unreadable")
    return digest.hexdigest()


def _node_types_are_ours(treedef) -> bool:
    data = treedef.node_data()
    if data is not None and not _ours(data[0]):
        return False
    return all(_node_types_are_ours(child) for child in treedef.children())


def _key(fn, dynamic_def, leaves, static_def, static_leaves) -> str | None:
    """The program's key, or ``None`` where the trace may read something it cannot
    name (a class, a function or a container that is not the package's)."""
    statics = repr([(type(x).__name__, x) for x in static_leaves])
    text = f"{dynamic_def}\n{static_def}\n{statics}"
    if " at 0x" in text or "..." in text or "array(" in text:  # an address, an array's rounded repr
        return None
    if not (_node_types_are_ours(dynamic_def) and _node_types_are_ours(static_def)):
        return None
    parts = [
        f"{fn.__module__}.{fn.__qualname__}",
        _source_hash(),
        jax.default_backend(),
        *(str(getattr(jax.config, name, None)) for name in _SETTINGS),
        text,
        _files_named(text),
        ";".join(str(jax.typeof(x)) for x in leaves),
    ]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _folder() -> Path | None:
    where = jax.config.jax_compilation_cache_dir
    return None if not where else Path(where) / "programs"


def _load(path: Path):
    try:
        with path.open("rb") as f:
            blob, skeleton, others = pickle.load(f)
        return _runner(blob, jax.tree.structure(skeleton), others)
    except FileNotFoundError:
        return None
    except Exception as err:  # noqa: BLE001 - a damaged entry is traced again and replaced
        warnings.warn(f"program cache entry {path.name} unreadable ({type(err).__name__}); tracing again", stacklevel=3)
        return None


def _store(path: Path, data: bytes) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)  # whole or absent: a reader never sees half an entry
    except OSError as err:
        warnings.warn(f"program cache {path.parent}: {err}; the program is not kept", stacklevel=3)


def persistent_jit(fn, keep=None):
    """:func:`equinox.filter_jit` of ``fn`` (a function of this package), whose traced
    program is kept in the compilation cache's folder for later processes; ``keep(*args,
    **kwargs)``, if given, says whether a call's program may be (once per structure).
    ``call.text(*args, **kwargs)`` is the StableHLO of the program a call runs."""
    jitted = eqx.filter_jit(fn)
    programs = {}  # the arguments' structure -> the program, or None: traced each call

    def find(args, kwargs):
        """The kept program of a call and its array leaves, or ``None``."""
        folder = _folder()
        if folder is None:
            return None
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, dynamic_def = jax.tree.flatten(dynamic)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return None
        static_leaves, static_def = jax.tree.flatten(static)
        if not all(map(_static_ok, static_leaves)):
            return None
        settings = tuple(getattr(jax.config, name, None) for name in _SETTINGS)
        types = (*map(jax.typeof, leaves), *((type(x), x) for x in static_leaves))
        signature = (folder, settings, dynamic_def, static_def, *types)
        try:
            known = signature in programs
        except TypeError:  # a static value that cannot be hashed (a setting holding a dict)
            return None
        if not known:
            kept = keep is None or keep(*args, **kwargs)
            key = _key(fn, dynamic_def, leaves, static_def, static_leaves) if kept else None
            programs[signature] = None if key is None else _program(fn, key, folder, dynamic_def, leaves, static)
        return None if programs[signature] is None else (programs[signature], leaves)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        found = find(args, kwargs)
        return jitted(*args, **kwargs) if found is None else found[0](found[1])

    def text(*args, **kwargs):
        found = find(args, kwargs)
        return jitted.lower(*args, **kwargs).as_text() if found is None else found[0].text()

    call.text = text
    call.programs, call.jitted = programs, jitted  # what a test counts
    return call


def _program(fn, key, folder, dynamic_def, leaves, static):
    path = folder / key
    if (folder / (key + _UNEXPORTABLE)).exists():
        return None
    if (found := _load(path)) is not None:
        return found
    out = []  # the output's array structure and its other values, found while tracing

    def flat(*leaves):
        args, kwargs = eqx.combine(jax.tree.unflatten(dynamic_def, leaves), static)
        arrays, others = eqx.partition(fn(*args, **kwargs), eqx.is_array)
        arrays, out_def = jax.tree.flatten(arrays)
        out.append((out_def, others))
        return arrays

    try:
        # Shapes without shardings: a program for any number of devices.  Exported with
        # its arguments' shardings, the Panda's sweep chunk compiled 1.4x slower.
        avals = [jax.typeof(x) for x in leaves]
        abstract = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
        blob = export.export(jax.jit(flat))(*abstract).serialize()
    except NotImplementedError:  # a host callback (throw=True's checks): traced in every process
        _store(folder / (key + _UNEXPORTABLE), b"")
        return None
    except Exception:  # noqa: BLE001 - filter_jit traces it again: its own error, if it is one
        return None
    out_def, others = out[0]
    try:
        entry = pickle.dumps((blob, jax.tree.unflatten(out_def, [0] * out_def.num_leaves), others))
    except (pickle.PicklingError, TypeError, AttributeError):
        entry = None  # kept for this process only
    if entry is not None:
        _store(path, entry)
    return _runner(blob, out_def, others)


def _runner(blob, out_def, others):
    exported = export.deserialize(bytearray(blob))
    program = jax.jit(exported.call)

    def run(leaves):
        return eqx.combine(jax.tree.unflatten(out_def, program(*leaves)), others)

    run.text = exported.mlir_module
    return run
