"""The documentation site: `mkdocs build --strict` passes (no broken link, no missing page, no
docstring that mkdocstrings cannot parse), the architecture page stays short, and the API
reference documents every name that `jaxerode` and `fitting` export."""

import ast
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The public submodules that __all__ names: they have pages of their own (docs/api/<name>.md).
SUBMODULES = {"bodies", "laws", "levelset", "meshes", "outputs", "rigid", "scene", "simulate", "timestep"}


def _all(path: str) -> list[str]:
    """A module's ``__all__``, read without importing it."""
    with open(os.path.join(ROOT, path)) as f:
        for node in ast.parse(f.read()).body:
            if isinstance(node, ast.Assign) and any(
                getattr(t, "id", None) == "__all__" for t in node.targets
            ):
                return list(ast.literal_eval(node.value))
    raise AssertionError(f"{path} has no __all__")


def _documented(page: str, package: str) -> list[str]:
    """The names ``::: package.NAME`` documents on ``docs/api/<page>``."""
    with open(os.path.join(ROOT, "docs", "api", page)) as f:
        return re.findall(rf"^::: {re.escape(package)}\.(\w+)\s*$", f.read(), flags=re.MULTILINE)


def test_mkdocs_build_strict(tmp_path):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "site" / "api" / "jaxerode" / "index.html").is_file()


def test_architecture_page_is_short():
    size = os.path.getsize(os.path.join(ROOT, "docs", "architecture.md"))
    assert size < 16 * 1024, f"docs/architecture.md is {size} bytes; history goes to CHANGELOG.md"


@pytest.mark.parametrize(
    ("module", "page", "package", "skip"),
    [
        ("jaxerode/__init__.py", "jaxerode.md", "jaxerode", SUBMODULES),
        ("fitting/__init__.py", "fitting.md", "fitting", set()),
    ],
)
def test_api_reference_documents_every_export(module, page, package, skip):
    exported = set(_all(module)) - skip
    documented = _documented(page, package)
    assert len(documented) == len(set(documented)), f"docs/api/{page} documents a name twice"
    assert set(documented) == exported, (
        f"docs/api/{page}: missing {sorted(exported - set(documented))}, "
        f"not exported {sorted(set(documented) - exported)}"
    )
    for name in SUBMODULES if package == "jaxerode" else ():
        assert os.path.isfile(os.path.join(ROOT, "docs", "api", f"{name}.md")), name
