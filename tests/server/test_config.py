"""One composition root: ``t2mem-serve``'s command line and environment become one frozen
``ServerConfig`` in one place (``t2mem_server.cli.server_config``), and the parsed command line
goes no further than that builder."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

import t2mem_server
from t2mem_server import cli
from t2mem_server.config import ServerConfig

SERVER = Path(t2mem_server.__file__).resolve().parent
NO_TOKEN_ENV = ("T2MEM_TOKEN", "T2MEM_TOKEN_FILE", "T2MEM_FUSED_WRITE")
KEY = b"a-secret-snapshot-key-for-tests"
# cli.py's functions that read the parsed command line: the config builder
BUILDER = {"parse_args", "_check_flags", "_environment_defaults", "_check_exposure", "token_source"}
BUILDER |= {"server_config", "_sessions", "_network", "_record"}
OWN_COMMANDS = {"cli.py", "deploy.py", "fleet.py", "replay.py"}  # commands: serve, deploy, fleet, replay


@pytest.fixture(autouse=True)
def no_token_environment(monkeypatch):
    for name in NO_TOKEN_ENV:
        monkeypatch.delenv(name, raising=False)


def test_flags_land_in_their_parts(tmp_path):
    key = tmp_path / "key"
    key.write_bytes(KEY + b"\n")
    config = cli.server_config(
        [
            "--max-batch", "4", "--max-queue-delay-ms", "2.5", "--max-sessions", "3", "--host-mb", "8",
            "--return-wait-ms", "7",
            "--idle-ttl-s", "30", "--snapshot-key-file", str(key), "--grpc-port", "0",
            "--openpi-port", "0", "--max-request-mb", "2", "--threads", "3", "--fused-write", "off",
            "--store", "redis://127.0.0.1:1/0", "--store-every", "4", "--profile-dir", str(tmp_path),
        ]
    )  # fmt: skip
    assert (config.engine.max_batch, config.engine.max_queue_delay_ms) == (4, 2.5)
    assert config.engine.return_wait_ms == 7.0 and cli.server_config([]).engine.return_wait_ms == 20.0
    sessions = config.sessions
    assert (sessions.max_sessions, sessions.host_bytes, sessions.idle_ttl_s) == (3, 8 << 20, 30.0)
    assert sessions.snapshot_key == KEY  # read by the builder, surrounding whitespace stripped
    assert (config.network.grpc_port, config.network.openpi_port, config.network.max_request_bytes) == (
        0, 0, 2 << 20,
    )  # fmt: skip
    assert (config.model.threads, config.model.fused_write) == (3, "off")
    assert config.fleet.store == "redis://127.0.0.1:1/0" and config.fleet.replication.every == 4
    assert config.fleet.replica_id  # host-pid by default
    assert config.profile.directory == tmp_path and config.auth.source is None


def test_the_environment_is_read_by_the_builder(monkeypatch, tmp_path):
    monkeypatch.setenv("T2MEM_TOKEN", "a-long-token-from-the-environment")
    monkeypatch.setenv("T2MEM_FUSED_WRITE", "1")
    config = cli.server_config([])
    assert config.auth.source.origin == "$T2MEM_TOKEN" and config.model.fused_write == "on"
    tokens = tmp_path / "tokens"
    monkeypatch.setenv("T2MEM_TOKEN_FILE", str(tokens))
    assert cli.server_config([]).auth.source.path == tokens  # a file before a value
    assert cli.server_config([]).model.threads == cli.default_threads()


def test_the_config_is_frozen_all_the_way_down():
    config = cli.server_config([])
    for part in (config, *(getattr(config, f.name) for f in dataclasses.fields(ServerConfig))):
        if part is None:
            continue
        assert dataclasses.is_dataclass(part) and part.__dataclass_params__.frozen, type(part).__name__
        name = dataclasses.fields(part)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(part, name, getattr(part, name))


def test_values_no_server_can_start_with_are_refused_by_the_builder(tmp_path):
    with pytest.raises(ValueError, match="max_batch: expected >= 1, got 0"):
        cli.server_config(["--max-batch", "0"])
    with pytest.raises(ValueError, match="return_wait_ms: expected >= 0, got -1.0"):
        cli.server_config(["--return-wait-ms", "-1"])
    short = tmp_path / "short"
    short.write_bytes(b"short")
    with pytest.raises(ValueError, match="^session budget: snapshot_key_file: expected a key of at least 16"):
        cli.server_config(["--snapshot-key-file", str(short)])
    with pytest.raises(ValueError, match="--token: expected visible ASCII characters"):
        cli.server_config(["--token", "has space"])


def test_drain_times_below_zero_exit_2_naming_the_flag(capsys):
    for flag in ("--grace-s", "--health-grace-s"):
        for value in ("-1", "nan"):
            with pytest.raises(SystemExit) as stop:
                cli.server_config([flag, value])
            assert stop.value.code == 2
            assert f"{flag}: expected a number >= 0, got {value}" in capsys.readouterr().err


def test_the_health_grace_is_one_second_unless_set():
    assert cli.server_config([]).network.health_grace_s == 1.0  # a balancer's probe sees the drain
    assert cli.server_config(["--health-grace-s", "0"]).network.health_grace_s == 0.0


def _annotations(node: ast.FunctionDef) -> list[str]:
    args = [*node.args.args, *node.args.kwonlyargs]
    return [ast.unparse(a.annotation) for a in args if a.annotation is not None] + (
        [ast.unparse(node.returns)] if node.returns is not None else []
    )


def test_the_parsed_command_line_stays_in_the_config_builder():
    tree = ast.parse((SERVER / "cli.py").read_text())
    takers = {
        node.name
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef) and any("Namespace" in a for a in _annotations(node))
    }
    assert takers <= BUILDER and "main" not in takers, takers
    for path in sorted(SERVER.glob("*.py")):
        if path.name not in OWN_COMMANDS:
            assert "argparse" not in path.read_text(), path.name
