"""JAX's persistent compilation cache, in a folder of the user's.

A compiled program is stored under a key of its lowered text, the jax and jaxlib
versions, XLA's flags and the machine's devices; a new process running the same
program on the same machine loads it instead of compiling it again.  Tracing and
lowering give that key, so they are done in each process, except for the package's
own programs, whose lowered text is kept beside them (:mod:`._programs`).
"""

import os
import warnings
from pathlib import Path

import jax
from jax.experimental.compilation_cache import compilation_cache

CACHE_ENV = "ARFBL_JAX_CACHE_DIR"
_OFF = ("", "off")


def cache_dir() -> Path | None:
    """The folder the cache lives in: ``$ARFBL_JAX_CACHE_DIR`` (empty or ``off``: no
    cache), else the one JAX was given (``JAX_COMPILATION_CACHE_DIR``), else
    ``$XDG_CACHE_HOME/arfbl-jax/xla``, else ``~/.cache/arfbl-jax/xla``."""
    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    if jax.config.jax_compilation_cache_dir:
        return Path(jax.config.jax_compilation_cache_dir)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "arfbl-jax" / "xla"


def enable_compilation_cache(path: str | Path | None = None) -> Path | None:
    """Store compiled programs in ``path`` (default :func:`cache_dir`; ``""`` or
    ``"off"``: store none) and load them from there in later processes, and the
    package's own programs traced as well, so that a later process neither traces nor
    compiles them (``programs/`` in the folder); call it before the first program
    compiles.  The command line calls it for every command.

    **Returns** the folder in use, or ``None`` when the cache is off.  A folder that
    cannot be created or written is a warning, and the process compiles without a
    cache; an unreadable entry is compiled again (JAX warns).

    Every program is stored, however quickly it compiles (JAX's threshold is set to
    0).  The folder grows with every new program; deleting it is always safe.
    """
    folder = cache_dir() if path is None else None if str(path).strip().lower() in _OFF else Path(path).expanduser()
    current = jax.config.jax_compilation_cache_dir
    if folder is not None:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            probe = folder / f".probe-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as err:
            warnings.warn(f"compilation cache {folder}: {err}; compiling without a cache", stacklevel=2)
            folder = None
    new = None if folder is None else str(folder)
    if folder is not None:  # small programs too: a warm start loads them faster than XLA compiles them
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if new != current:
        compilation_cache.reset_cache()  # JAX opens the folder once: let it open the new one
        jax.config.update("jax_compilation_cache_dir", new)
    return folder
