"""One look for every figure: the package's matplotlib style sheet and a colour (and
dash) per controller, the same in every figure."""

import contextlib
import functools
import zlib
from pathlib import Path

STYLE = Path(__file__).with_name("arfbl.mplstyle")
ONE_COLUMN, TWO_COLUMNS = 3.5, 7.2  # [in], a paper's column widths

# Okabe and Ito's colour-blind-safe palette.
PALETTE = ("#0072B2", "#E69F00", "#000000", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442")
# The controllers and variants the package draws; any other label gets a palette colour
# from its name, the same wherever it is drawn.
_LOOKS = {
    "arfbl": ("#0072B2", "-"),
    "rfbl": ("#E69F00", "-"),
    "fbl": ("#000000", "-"),
    "smc": ("#009E73", "-"),
    "slotine_li": ("#CC79A7", "-"),
    "gprfbl": ("#56B4E9", "-"),
    "arfbl_leakage": ("#D55E00", "-"),
    "arfbl_layer": ("#009E73", "--"),
    "arfbl_gp": ("#0072B2", "--"),
    "arfbl_gp_variance": ("#0072B2", ":"),
    "reference": ("#000000", "--"),
}


def look(label: str) -> dict:
    """``color`` and ``linestyle`` of the controller (or run) ``label``: "ARFBL",
    "arfbl", "arfbl / gp50" and "ARFBL_gp" name controllers and variants."""
    key = label.strip().lower().replace(" / ", "_").replace(" ", "_")
    if key not in _LOOKS:
        base = key.split("_")[0]
        if key.startswith(("arfbl_gp", "rfbl_gp", "fbl_gp")) and base in _LOOKS:
            return {"color": _LOOKS[base][0], "linestyle": "--"}  # a GP model of a sweep: its controller, dashed
        return {"color": PALETTE[zlib.crc32(key.encode()) % len(PALETTE)], "linestyle": "-"}
    colour, dash = _LOOKS[key]
    return {"color": colour, "linestyle": dash}


def use_style() -> None:
    """Make the package's style matplotlib's for this process (a notebook's figures)."""
    import matplotlib.style

    matplotlib.style.use(STYLE)


@contextlib.contextmanager
def style():
    """The package's style while figures are made and saved."""
    import matplotlib.style

    with matplotlib.style.context(STYLE):
        yield


def styled(function):
    """``function`` run in :func:`style`."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        with style():
            return function(*args, **kwargs)

    return wrapper
