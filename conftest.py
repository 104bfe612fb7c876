"""The fast test tier: ``make test-fast`` runs ``pytest -m "not slow"`` (under a minute).

A test is slow when it starts a server process (it uses one of ``SLOW_FIXTURES``) or sits in one
of ``SLOW_PATHS`` (MuJoCo episodes, training runs, benchmarks, live servers); ``make test`` runs
every test either way.
"""

from __future__ import annotations

import pytest

SLOW_FIXTURES = frozenset({"serve", "server", "live_server", "make_client", "fleet"})
SLOW_PATHS = (
    "tests/evaluation/",
    "tests/loadtest/",
    "tests/client/tasks/",
    "tests/client/test_live_",
    "tests/client/test_rollout",
    "t2mem/train/",
    "tests/server/test_secure_default.py",  # starts servers of its own
)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: starts servers or runs episodes (left out of make test-fast)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    root = config.rootpath
    for item in items:
        path = item.path.relative_to(root).as_posix() if item.path.is_relative_to(root) else str(item.path)
        fixtures = set(getattr(item, "fixturenames", ()))
        if fixtures & SLOW_FIXTURES or path.startswith(SLOW_PATHS):
            item.add_marker(pytest.mark.slow)
