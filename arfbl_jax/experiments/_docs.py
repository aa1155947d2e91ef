"""``docs/config.md``: the reference of every key of every file the command line reads,
generated from the settings classes (``python -m arfbl_jax.experiments._docs > docs/config.md``)."""

import dataclasses
from typing import Any

from ._experiment import Experiment
from ._schema import section_markdown
from ._sweep import SweepSpec
from ._tune import TuneSpec


def sections(cls) -> list[tuple[str, Any]]:
    """``(name, section class)`` of the sections of ``cls`` that are its own (a nested
    run is documented once, on its own)."""
    out = []
    for f in dataclasses.fields(cls):
        nested_run = dataclasses.is_dataclass(f.type) and all(
            dataclasses.is_dataclass(g.type) for g in dataclasses.fields(f.type)
        )
        if dataclasses.is_dataclass(f.type) and not nested_run:
            out.append((f.name, f.type))
    return out


def config_markdown() -> str:
    """``docs/config.md``: every key of every file the command line reads."""
    parts = [
        "# Configuration reference",
        "",
        "Generated from the settings classes (`python -m arfbl_jax.experiments._docs > docs/config.md`;",
        "a test keeps it current). Every key is optional. An unknown key, a wrong type or a",
        "value out of range is refused with a message naming the key.",
        "",
    ]
    base = "`[base.*]` holds a run's sections (`[base.controller]`, `[base.gains]`, ...), as above."
    for title, cls, intro in (
        ("`arfbl-jax simulate CONFIG.toml`: one run", Experiment, "The sections of a run (`arfbl_jax.Experiment`)."),
        ("`arfbl-jax sweep SPEC.toml`", SweepSpec, SweepSpec.__doc__.split("\n\n")[0] + " " + base),
        ("`arfbl-jax tune SPEC.toml`", TuneSpec, TuneSpec.__doc__.split("\n\n")[0] + " " + base),
    ):
        parts += [f"## {title}", "", " ".join(intro.split()), ""]
        for where, section in sections(cls):
            parts += section_markdown(section, where)
        parts += [line for line in getattr(cls, "schema_notes", "").strip().splitlines()] + [""]
    return "\n".join(parts).rstrip() + "\n"


if __name__ == "__main__":
    print(config_markdown(), end="")
