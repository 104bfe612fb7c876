"""``t2mem-serve --fused-write``: the serving write's pin, from the flag or $T2MEM_FUSED_WRITE."""

from __future__ import annotations

import pytest

from t2mem_server import cli


def test_default_is_auto(monkeypatch):
    monkeypatch.delenv("T2MEM_FUSED_WRITE", raising=False)
    assert cli.parse_args([]).fused_write == "auto"


@pytest.mark.parametrize(("env", "mode"), [("0", "off"), ("1", "on"), ("auto", "auto")])
def test_environment_sets_the_default(monkeypatch, env, mode):
    monkeypatch.setenv("T2MEM_FUSED_WRITE", env)
    assert cli.parse_args([]).fused_write == mode


def test_flag_overrides_the_environment(monkeypatch):
    monkeypatch.setenv("T2MEM_FUSED_WRITE", "0")
    assert cli.parse_args(["--fused-write", "on"]).fused_write == "on"


def test_bad_values_name_their_source(monkeypatch, capsys):
    monkeypatch.delenv("T2MEM_FUSED_WRITE", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        cli.parse_args(["--fused-write", "fast"])
    assert exit_info.value.code == 2
    assert "--fused-write: expected one of 0, 1, auto" in capsys.readouterr().err
    monkeypatch.setenv("T2MEM_FUSED_WRITE", "yes")
    with pytest.raises(SystemExit):
        cli.parse_args([])
    assert "$T2MEM_FUSED_WRITE: expected one of 0, 1, auto" in capsys.readouterr().err
