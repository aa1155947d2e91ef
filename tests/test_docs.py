"""The reference site: every public name has its entry, and the site builds with
``--strict`` (a broken link, reference or docstring cross-reference fails it)."""

import re
import subprocess
import sys
from pathlib import Path

import arfbl_jax as aj

ROOT = Path(__file__).parent.parent


def test_every_public_name_is_in_the_api_reference():
    pages = "".join(p.read_text() for p in (ROOT / "docs" / "api").glob("*.md"))
    listed = set(re.findall(r"^::: arfbl_jax\.(\w+)$", pages, re.M))
    public = {n for n in dir(aj) if not n.startswith("_")} - {
        "controllers",
        "core",
        "experiments",
        "jax",
        "plants",
        "sim",
    }
    assert public - listed == set(), "public names without an API reference entry"
    assert listed - public == set(), "API reference entries that are not public names"


def test_the_site_builds_strictly(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={"NO_MKDOCS_2_WARNING": "1", "PATH": "", "HOME": str(tmp_path)},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    page = (tmp_path / "site" / "api" / "controllers" / "index.html").read_text()
    assert "arfbl_jax.ARFBL" in page and "k_rho" in page
    assert ":class:" not in page  # Sphinx roles made code spans (docs/sphinx_roles.py)
