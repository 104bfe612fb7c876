"""Test tiers: ``make test-fast`` runs ``pytest -m "not slow"`` on two workers (under a minute);
``make test`` runs everything, the tests not marked ``serial`` on two workers (pytest-xdist, one
file per worker at a time), then the ``serial`` ones alone.

A test is slow when it starts a server process (it uses one of ``SLOW_FIXTURES``), sits in one
of ``SLOW_PATHS`` (MuJoCo episodes, training runs, benchmarks, live servers), or is marked
``slow`` itself (it starts a Python process of its own: a kernel build, a CLI). A test is serial
when it sits in one of ``SERIAL_PATHS``: a fleet of processes restarted under load, which must
not share the two cores with another worker's tests.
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


SERIAL_PATHS = ("tests/fleet/",)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: starts servers or runs episodes (left out of make test-fast)")
    config.addinivalue_line("markers", "serial: runs alone, after the parallel part of make test")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    root = config.rootpath
    for item in items:
        path = item.path.relative_to(root).as_posix() if item.path.is_relative_to(root) else str(item.path)
        fixtures = set(getattr(item, "fixturenames", ()))
        if fixtures & SLOW_FIXTURES or path.startswith(SLOW_PATHS + SERIAL_PATHS):
            item.add_marker(pytest.mark.slow)
        if path.startswith(SERIAL_PATHS):
            item.add_marker(pytest.mark.serial)
