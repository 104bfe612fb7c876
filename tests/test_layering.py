"""The layout's arrows, checked on the source: which top-level packages each folder may import."""

from __future__ import annotations

from pathlib import Path

import pytest

from t2mem_loadtest.gpu_bundle import imported_modules

ROOT = Path(__file__).resolve().parents[1]
# Each folder is installed under its own import name (pyproject.toml's package-dir).
INSTALLED = {
    "client": "t2mem_client",
    "protos": "t2mem_protos",
    "server": "t2mem_server",
    "sessions": "t2mem_sessions",
    "evaluation": "t2mem_evaluation",
    "loadtest": "t2mem_loadtest",
    "t2mem": "t2mem",
}
# folder -> folders it must not import (DESIGN: arrows point one way), plus torch for the light ones
_AGAINST = {
    "client": {"server", "sessions", "t2mem", "evaluation", "loadtest"},
    "protos": {"client", "server", "sessions", "t2mem", "evaluation", "loadtest"},
    "server": {"client", "evaluation", "loadtest"},
    "sessions": {"client", "server", "evaluation", "loadtest"},
    "t2mem": {"client", "server", "sessions", "protos", "evaluation", "loadtest"},
}
FORBIDDEN = {
    folder: {INSTALLED[f] for f in against} | ({"torch"} if folder in ("client", "protos") else set())
    for folder, against in _AGAINST.items()
}
# The folders' own names are not import names: nothing may import them (they would load a second
# copy of a module under another name, or whatever else a robot stack installs under that name).
BARE = set(INSTALLED) - {"t2mem"}


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_no_import_against_the_arrows(folder):
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        if path.name.endswith("_test.py") or path.name.startswith("test_"):
            continue
        rel = path.relative_to(ROOT).as_posix()
        wrong = imported_modules(path) & FORBIDDEN[folder]
        if wrong:
            bad.append(f"{rel}: {sorted(wrong)}")
    assert not bad, "imports against the layout's arrows:\n" + "\n".join(bad)


def test_nothing_imports_a_folder_by_its_bare_name():
    bad = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0].startswith(".") or rel.parts[0] in ("build", "out"):
            continue
        wrong = imported_modules(path) & BARE
        if wrong:
            bad.append(f"{rel.as_posix()}: {sorted(wrong)}")
    assert not bad, "imports of bare folder names (use the installed t2mem_* names):\n" + "\n".join(bad)


def test_the_installed_names_cover_every_package_folder():
    """pyproject.toml lists every package folder under its installed name (a new sub-package that
    is left out would be missing from a wheel)."""
    import tomllib

    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapped = {name: Path(folder) for name, folder in tool["package-dir"].items()}
    assert {n: f.as_posix() for n, f in mapped.items() if n != "t2mem"} == {
        v: k for k, v in INSTALLED.items() if k != "t2mem"
    }
    expected = set()
    for folder, name in INSTALLED.items():
        for init in sorted((ROOT / folder).rglob("__init__.py")):
            sub = init.parent.relative_to(ROOT / folder).parts
            expected.add(".".join((name, *sub)))
    assert set(tool["packages"]) == expected
