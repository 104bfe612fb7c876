"""Small functions in ``server/``: none longer than 40 lines, but the declarative tables listed here."""

from __future__ import annotations

import ast
from pathlib import Path

import t2mem_server

SERVER = Path(t2mem_server.__file__).resolve().parent
MAX_LINES = 40
# (file, function): a function whose body is one literal (a table, a document), with why.
DECLARATIVE = {
    ("deploy.py", "kubernetes"): "the Kubernetes manifests: one literal of the store, replicas, Envoy",
}


def _functions(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.lineno, node.end_lineno - node.lineno + 1


def test_no_function_is_longer_than_the_limit():
    long = [
        f"{path.name}:{line} {name} ({lines} lines)"
        for path in sorted(SERVER.glob("*.py"))
        for name, line, lines in _functions(path)
        if lines > MAX_LINES and (path.name, name) not in DECLARATIVE
    ]
    assert not long, "functions over 40 lines (split them, or list a declarative table):\n" + "\n".join(long)


def test_the_declarative_tables_exist_and_are_long():
    """An entry that no longer names a long function is dropped from the list."""
    found = {(p.name, name): lines for p in SERVER.glob("*.py") for name, _, lines in _functions(p)}
    for key in DECLARATIVE:
        assert found.get(key, 0) > MAX_LINES, key


def test_the_engine_reads_in_one_screen():
    assert len((SERVER / "engine.py").read_text().splitlines()) <= 300
