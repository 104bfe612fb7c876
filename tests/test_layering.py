"""The layout's arrows, checked on the source: which top-level packages each folder may import."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# folder -> top-level project packages it must not import (DESIGN: arrows point one way)
FORBIDDEN = {
    "client": {"server", "sessions", "t2mem", "evaluation", "loadtest", "torch"},
    "protos": {"client", "server", "sessions", "t2mem", "evaluation", "loadtest", "torch"},
    "server": {"client", "evaluation", "loadtest"},
    "sessions": {"client", "server", "evaluation", "loadtest"},
    "t2mem": {"client", "server", "sessions", "protos", "evaluation", "loadtest"},
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_no_import_against_the_arrows(folder):
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        if path.name.endswith("_test.py") or path.name.startswith("test_"):
            continue
        rel = path.relative_to(ROOT).as_posix()
        wrong = _imports(path) & FORBIDDEN[folder]
        if wrong:
            bad.append(f"{rel}: {sorted(wrong)}")
    assert not bad, "imports against the layout's arrows:\n" + "\n".join(bad)
