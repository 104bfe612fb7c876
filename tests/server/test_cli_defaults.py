"""``t2mem-serve`` defaults: loopback, the bundled checkpoint, and intra-op threads that leave the
front-ends a core."""

from __future__ import annotations

import pytest

from t2mem_server import cli


@pytest.mark.parametrize("cores, expected", [(1, 1), (2, 1), (16, 15)])
def test_default_threads_leave_one_core(monkeypatch, cores, expected):
    monkeypatch.setattr(cli.os, "sched_getaffinity", lambda pid: set(range(cores)), raising=False)
    assert cli.default_threads() == expected


def test_defaults_bind_loopback_and_serve_the_bundled_checkpoint():
    args = cli.parse_args([])
    assert args.host == "127.0.0.1" and args.threads is None
    assert args.ckpt == cli.DEFAULT_CKPT and (cli.DEFAULT_CKPT / "config.json").is_file()
