"""Child processes that die with their parent, and a function run in one while the
parent works (``reproduce`` runs the chain's experiments beside the planar arm's)."""

import contextlib
import ctypes
import multiprocessing
import os
import signal

import jax

from ._cache import enable_compilation_cache


def cores() -> int:
    """The CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def die_with_parent() -> None:
    """Have the kernel kill this process when its parent dies (Linux): a child left
    running would go on writing (into a store its parent's locks no longer hold)."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() == 1:  # the parent died before the call
        os._exit(1)


def _background_main(fn, send, cache):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the parent, which stops this process
    die_with_parent()
    enable_compilation_cache("off" if cache is None else cache)
    try:
        send.send((True, fn()))
    except BaseException as err:  # the parent raises it
        send.send((False, err))


class Background:
    """``fn()`` (a picklable function of no arguments) run in a spawned process with
    this process's compilation cache; :meth:`result` waits for its value or raises
    its exception, :meth:`stop` ends it."""

    def __init__(self, fn):
        context = multiprocessing.get_context("spawn")  # no fork of a process that runs XLA
        self._receive, send = context.Pipe(duplex=False)
        self._process = context.Process(target=_background_main, args=(fn, send, jax.config.jax_compilation_cache_dir))
        self._process.start()
        send.close()

    def result(self):
        try:
            ok, value = self._receive.recv()
        except EOFError:
            self._process.join()
            raise RuntimeError(f"a worker process died (exit code {self._process.exitcode})") from None
        self._process.join()
        if not ok:
            raise value
        return value

    def stop(self) -> None:
        if self._process.is_alive():
            self._process.terminate()
        self._process.join()
