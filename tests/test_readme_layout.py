"""README.md's Layout section against the tree: every package, module and doc is listed, nothing listed is gone."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "service" / "primitex"


def _layout() -> list[str]:
    """The lines of the code block under '## Layout'."""
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^## Layout\n+```\n(.*?)^```", text, re.MULTILINE | re.DOTALL)
    assert m, "README.md has no '## Layout' section with a code block"
    return m.group(1).splitlines()


def _entries(lines: list[str], indent: int) -> list[str]:
    """The names listed at `indent` spaces (a folder ends in '/')."""
    pat = re.compile(rf"^ {{{indent}}}(\S+)")
    return [m.group(1) for line in lines if (m := pat.match(line))]


def _listed(folder: Path) -> list[str]:
    """What the layout must list of `folder`: its packages (as 'name/') and modules, not __init__.py."""
    packages = [f"{p.name}/" for p in folder.iterdir() if p.is_dir() and (p / "__init__.py").is_file()]
    modules = [p.name for p in folder.glob("*.py") if p.name != "__init__.py"]
    return sorted(packages + modules)


def test_every_top_level_package_and_module_is_listed() -> None:
    lines = _layout()
    listed = _entries(lines, 2)
    missing = [name for name in _listed(PACKAGE) if name not in listed]
    assert not missing, f"README.md's Layout does not list service/primitex/{', '.join(missing)}"
    gone = [name for name in listed if not (PACKAGE / name.rstrip("/")).exists()]
    assert not gone, f"README.md's Layout lists what service/primitex does not have: {gone}"


def test_the_gl_modules_are_listed() -> None:
    lines = _layout()
    listed = _entries(lines, 4)
    gl = _listed(PACKAGE / "gl")
    assert sorted(listed) == gl, f"README.md's Layout under gl/ lists {sorted(listed)}, the folder holds {gl}"


def test_the_top_level_folders_and_docs_are_listed() -> None:
    lines = _layout()
    for name in _entries(lines, 0):
        assert (ROOT / name.rstrip("/")).exists(), f"README.md's Layout lists {name}, which is not there"
    block = "\n".join(lines)
    docs = sorted(p.name for p in (ROOT / "docs").glob("*.md"))
    assert docs and all(d in block for d in docs), f"README.md's Layout should name every doc: {docs}"
