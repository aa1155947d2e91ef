"""Files written whole or not at all: checked before any work, written to a temporary
name and renamed, with interrupts held off meanwhile; figures drawn lazily."""

import contextlib
import glob
import os
import shutil
import signal
import tempfile
import threading
from pathlib import Path

import xarray as xr


def _replaceable(path: Path) -> Path:
    # Writing is a rename onto the path: it would replace a device, a pipe or a link
    # itself with a regular file.
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise OSError(f"{path}: exists and is not a regular file; not replaced")
    return path


def check_writable(path: str | Path, *, folder: bool = False) -> Path:
    """Before any work: create the folder ``path`` (a file ``path``'s folder is made
    when the file is written, so a failed run leaves no empty folder) and check that a
    file can be written there; remove what a killed earlier write of the file ``path``
    left behind.  Raises ``OSError`` naming the path."""
    path = Path(path)
    if not folder and path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; expected the path of a file to write")
    if not folder:
        _replaceable(path)
    where = path if folder else path.parent
    probe = where
    while not folder and not probe.exists() and probe != probe.parent:
        probe = probe.parent  # the folder that the file's folders will be made in
    try:
        if folder:
            where.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=probe, prefix=".write-check.", suffix=".tmp")
    except OSError as err:
        raise OSError(f"{where}: cannot write there ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(tmp)
    if not folder and where.is_dir():
        for stale in where.glob(f".{glob.escape(path.name)}.*.tmp"):
            stale.unlink(missing_ok=True)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_MODE = 0o666 & ~_umask()  # what open() would give a new file; mkstemp gives 0600


@contextlib.contextmanager
def _interrupts_deferred():
    """Ctrl-C during a write takes effect when the write is done: an interrupt inside
    HDF5 (netCDF) can leave its lock held and hang the process."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda *_: caught.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def atomic_write(path: str | Path, write, *, name=None) -> Path:
    """Call ``write(tmp_path)`` and move the result to ``path`` only if it succeeded
    (to ``name(tmp_path)`` instead, if given: a name made from the content), with the
    mode the umask gives.  Ctrl-C waits for the end of the write.  Returns the path."""
    path = _replaceable(Path(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    with _interrupts_deferred():
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            write(tmp)
            final = path if name is None else name(Path(tmp))
            os.chmod(tmp, _MODE)
            os.replace(tmp, final)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return final


def write_text(path: str | Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def to_netcdf(ds: xr.Dataset, tmp: str | Path, path: str | Path) -> None:
    """``ds.to_netcdf(tmp)`` on the way to ``path``; a failure of the netCDF library (a
    full disk, ...) is an ``OSError`` naming ``path``."""
    try:
        ds.to_netcdf(tmp, engine="netcdf4")
    except (RuntimeError, OSError) as err:
        free = shutil.disk_usage(Path(tmp).parent).free
        if free < ds.nbytes + 2**20:  # the library reports a full disk as "Permission denied"
            raise OSError(f"{path}: cannot write netCDF: the disk is full ({free / 2**20:.3g} MiB free)") from None
        raise OSError(f"{path}: cannot write netCDF ({err})") from None


def write_netcdf(ds: xr.Dataset, path: str | Path) -> None:
    atomic_write(path, lambda tmp: to_netcdf(ds, tmp, path))


def new_figure(**kw):
    """A ``matplotlib.figure.Figure(**kw)``; matplotlib is imported here, the first time
    a figure is drawn, as most commands draw none and it takes half a second."""
    from matplotlib.figure import Figure

    return Figure(**kw)


def render_figure(fig, dpi: int = 100, pdf: bool = True) -> dict[str, bytes]:
    """A ``matplotlib.figure.Figure`` drawn as PNG and, with ``pdf``, as PDF: the files'
    contents by suffix."""
    import io

    import matplotlib

    from ._style import style

    def draw(**kw):
        buffer = io.BytesIO()
        fig.savefig(buffer, bbox_inches=box, **kw)
        return buffer.getvalue()

    with style():
        # Laid out and measured once, at the PNG's dpi, for both formats: each savefig
        # would otherwise run the layout engine and measure every text for the tight
        # box again, which costs more than drawing.
        engine, screen = fig.get_layout_engine(), fig.dpi
        try:
            fig.set_dpi(dpi)
            fig.draw_without_rendering()
            box = fig.get_tightbbox().padded(matplotlib.rcParams["savefig.pad_inches"])
            fig.set_layout_engine(None)  # laid out: savefig neither lays out nor draws to measure
            drawn = {".png": draw(format="png", dpi=dpi)}
            if pdf:
                drawn[".pdf"] = draw(format="pdf")
        finally:
            fig.set_layout_engine(engine)
            fig.set_dpi(screen)
    return drawn


def write_figure(formats: dict[str, bytes], path: str | Path) -> None:
    """What :func:`render_figure` drew, at ``path`` with each suffix, each written atomically."""
    for suffix, data in formats.items():
        atomic_write(Path(path).with_suffix(suffix), lambda tmp: Path(tmp).write_bytes(data))


def save_figure(fig, path: str | Path, dpi: int = 100, pdf: bool = True) -> None:
    """A ``matplotlib.figure.Figure`` as PNG at ``path`` and, with ``pdf``, as PDF
    beside it (for a paper), each written atomically."""
    write_figure(render_figure(fig, dpi, pdf), path)
