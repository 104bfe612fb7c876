"""Secure by default, against real ``t2mem-serve`` processes: a non-loopback bind needs a token or an
explicit opt-out, token files rotate on SIGHUP without a restart, refusals are counted with bounded
labels and backed off without slowing good clients, and calls that change an episode from outside
its robot loop leave audit lines.

"Non-loopback" servers bind 0.0.0.0 (every interface of this machine); the tests connect to them
through 127.0.0.1 only.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import re
import signal
import string
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import t2mem_pb2_grpc as pb_grpc
from t2mem_server import app, cli
from t2mem_server.auth import Authenticator, TokenSource, fingerprint

SERVE = Path(sys.executable).with_name("t2mem-serve")
OLD = "old-" + "a1" * 16
NEW = "new-" + "b2" * 16
OTHER = "other-" + "c3" * 16
SPARE = "spare-" + "d4" * 16
NO_TOKEN_ENV = {"T2MEM_TOKEN": "", "T2MEM_TOKEN_FILE": ""}
WAIT_S = 60.0  # deadline for a condition the server reaches by itself (not a timing assertion)


def via_loopback(server):
    """The same server, its addresses rewritten to 127.0.0.1 (it binds every interface)."""
    return dataclasses.replace(
        server,
        grpc_target=server.grpc_target.replace("0.0.0.0", "127.0.0.1"),
        http_url=server.http_url.replace("0.0.0.0", "127.0.0.1"),
    )


def bearer(token: str) -> dict[str, str]:
    return {"authorization": f"Bearer {token}"}


def wait_for(condition, what: str, server=None):
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(
        f"{what}: not reached within {WAIT_S:g} s" + (f"\n{server.output}" if server else "")
    )


def scrape(server, token: str) -> str:
    r = httpx.get(server.http_url + "/metrics", headers=bearer(token), timeout=30)
    assert r.status_code == 200, r.text
    return r.text


def series(text: str) -> set[str]:
    """Every sample's name and labels (the value dropped)."""
    return {line.rsplit(" ", 1)[0] for line in text.splitlines() if line and not line.startswith("#")}


# ---------------------------------------------------------------------------------------------
# The bind rule


def test_a_non_loopback_bind_without_a_token_is_refused():
    cmd = [str(SERVE), "--grpc-port", "0", "--http-port", "0", "--host", "0.0.0.0"]
    done = subprocess.run(
        cmd, capture_output=True, text=True, timeout=120, env={**os.environ, **NO_TOKEN_ENV}
    )
    assert done.returncode == 2, done
    message = done.stderr
    assert "--host 0.0.0.0 is not a loopback address and no token is set" in message
    assert "--token-file" in message and "--token" in message and "--allow-unauthenticated" in message
    assert "listening" not in done.stdout  # refused before binding anything


@pytest.mark.parametrize("host", ["::", "10.0.0.1", "no-such-host.invalid"])
def test_every_non_loopback_host_needs_a_token_or_the_opt_out(host, monkeypatch, capsys, tmp_path):
    for name in NO_TOKEN_ENV:
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(SystemExit) as exit_:
        cli.parse_args(["--host", host])
    assert exit_.value.code == 2
    assert f"--host {host} is not a loopback address" in capsys.readouterr().err
    assert cli.parse_args(["--host", host, "--allow-unauthenticated"]).token is None
    assert cli.parse_args(["--host", host, "--token", OLD]).token == OLD
    monkeypatch.setenv("T2MEM_TOKEN_FILE", str(tmp_path / "tokens"))
    assert cli.parse_args(["--host", host]).token_file == tmp_path / "tokens"


def test_a_bad_token_file_stops_the_start_before_the_model_loads(monkeypatch, capsys, tmp_path):
    for name in NO_TOKEN_ENV:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(app, "load", lambda *a, **k: pytest.fail("the model was loaded"))
    assert cli.main(["--host", "0.0.0.0", "--token-file", str(tmp_path / "absent")]) == 2
    assert f"token file {tmp_path / 'absent'}: expected a readable UTF-8 file" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.write_text("# no tokens yet\n")
    assert cli.main(["--host", "0.0.0.0", "--token-file", str(empty)]) == 2
    assert "expected at least one token line" in capsys.readouterr().err
    assert cli.main(["--token", "has space"]) == 2
    assert "--token: expected visible ASCII characters without spaces" in capsys.readouterr().err


def test_start_up_lines_name_fingerprints_only(tmp_path):
    tokens = tmp_path / "tokens"
    tokens.write_text(f"{OLD}\nshort\n")
    config = cli.server_config(["--token-file", str(tokens)])
    lines = app.security_lines(config.network.host, Authenticator(config.auth.source))
    assert lines[0] == (
        f"auth: 2 tokens (fingerprints {fingerprint(OLD)}, {fingerprint('short')}) from token file {tokens}; "
        "SIGHUP re-reads it"
    )
    assert lines[1].startswith(f"WARNING: token {fingerprint('short')} is short")
    assert not any(OLD in line or "short)" in line for line in lines)
    assert app.security_lines(
        cli.server_config(["--token", OLD]).network.host,
        Authenticator(TokenSource.from_value(OLD, "--token")),
    )[0].endswith("from --token (visible to ps and container inspection; --token-file is not)")
    assert app.security_lines(cli.server_config([]).network.host, None) == ["auth: no token (loopback only)"]


def test_allow_unauthenticated_serves_with_a_warning(serve, connect):
    server = serve("--host", "0.0.0.0", "--allow-unauthenticated", env=NO_TOKEN_ENV)
    try:
        assert "WARNING: --allow-unauthenticated: serving 0.0.0.0 (not loopback) without a token" in (
            server.output
        )
        assert re.search(r"grpc listening on 0\.0\.0\.0:\d+ \(insecure, no token\)", server.output)
        for frontend in ("grpc", "http"):
            c = connect(via_loopback(server), frontend)
            assert c.meta()["model_name"] == "tiny"
            c.reset(f"open-{frontend}")
            c.end(f"open-{frontend}")
            c.close()
    finally:
        assert server.terminate() == 0


# ---------------------------------------------------------------------------------------------
# One server with a token file, on every interface (reached through 127.0.0.1)


@dataclasses.dataclass
class TokenServer:
    server: object
    path: Path
    tokens: list[str]  # accepted now
    started: float


@dataclasses.dataclass
class StartedServer:
    """The parts of conftest's ServerProcess these tests use."""

    proc: subprocess.Popen
    grpc_target: str
    http_url: str
    lines: list[str]

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def terminate(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(WAIT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise


def start_with_sighup_while_loading(args: list[str]) -> StartedServer:
    """``t2mem-serve ARGS`` sent SIGHUP once it prints its model line (it is still loading: the
    front-ends start later); returns once it is ready."""
    cmd = [str(SERVE), "--grpc-port", "0", "--http-port", "0", "--threads", "1", *args]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, **NO_TOKEN_ENV}
    )
    lines: list[str] = []
    ready = threading.Event()

    def pump() -> None:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("t2mem-serve: model "):
                proc.send_signal(signal.SIGHUP)
            if line.strip() == "t2mem-serve: ready":
                ready.set()

    threading.Thread(target=pump, daemon=True).start()
    wait_for(lambda: ready.is_set() or proc.poll() is not None, "t2mem-serve ready")
    assert ready.is_set(), (
        f"t2mem-serve exited with {proc.poll()} after SIGHUP while loading:\n{''.join(lines)}"
    )
    out = "".join(lines)
    grpc_target = re.search(r"grpc listening on (\S+:\d+)", out).group(1)
    http_url = re.search(r"http listening on (https?://\S+:\d+)", out).group(1)
    return StartedServer(proc, grpc_target, http_url, lines)


@pytest.fixture(scope="module")
def token_server(checkpoint, tmp_path_factory):
    """On 0.0.0.0 with a token file; a SIGHUP while it loads neither stops it nor is lost."""
    path = tmp_path_factory.mktemp("auth") / "tokens"
    path.write_text(f"# fleet tokens\n{OLD} principal=cell-a  # robots of cell A\n{SPARE} admin\n")
    started = time.monotonic()
    args = [
        "--ckpt",
        str(checkpoint),
        "--host",
        "0.0.0.0",
        "--token-file",
        str(path),
        "--auth-backoff-max-s",
        "0",
    ]
    server = start_with_sighup_while_loading(args)
    try:
        wait_for(
            lambda: "reloaded: 2 tokens" in server.output, "the SIGHUP sent while loading acted on", server
        )
        yield TokenServer(via_loopback(server), path, [OLD, SPARE], started)
    finally:
        assert server.terminate() == 0
    for token in (OLD, SPARE, NEW, OTHER):
        assert token not in server.output


def test_token_file_rotates_on_sighup_without_a_restart(token_server, connect, call_error):
    local, tokens = token_server.server, token_server.path
    assert (
        f"auth: 2 tokens (fingerprints {fingerprint(OLD)} principal=cell-a, {fingerprint(SPARE)} admin) "
        f"from token file {tokens}" in local.output
    )
    for frontend in ("grpc", "http"):
        c = connect(local, frontend, token=OLD)
        c.reset(f"rot-{frontend}")
        c.close()

    # A call in flight across the rotation: its headers (and token) are in, its body waits.
    body = b"\x81\xaaepisode_id\xa8inflight"  # msgpack {"episode_id": "inflight"}
    more, sent_first = threading.Event(), threading.Event()
    reply: dict[str, httpx.Response | BaseException] = {}

    def chunks():
        yield body[:5]
        sent_first.set()  # httpx asks for more only once the headers and first bytes are out
        more.wait(WAIT_S)
        yield body[5:]

    def send() -> None:
        try:
            reply["r"] = httpx.post(
                local.http_url + "/v1/reset",
                content=chunks(),
                headers={**bearer(OLD), "content-type": "application/msgpack", "accept": "application/json"},
                timeout=WAIT_S,
            )
        except BaseException as err:  # reported by the assertion below
            reply["r"] = err

    sender = threading.Thread(target=send)
    sender.start()
    # A later request on another connection answered: the server has taken the first one's
    # headers (and checked its token) before this reply went out.
    assert sent_first.wait(WAIT_S)
    assert httpx.get(local.http_url + "/v1/metadata", headers=bearer(OLD), timeout=30).status_code == 200

    tokens.write_text(f"{NEW} principal=cell-a\n{OTHER} admin  # spare\n")  # cell A's episodes go on
    seen = len(local.lines)
    local.proc.send_signal(signal.SIGHUP)
    wait_for(lambda: any("reloaded" in line for line in local.lines[seen:]), "token file reloaded", local)
    token_server.tokens = [NEW, OTHER]
    reload_line = next(line for line in local.lines[seen:] if "reloaded" in line)
    assert f"2 tokens (fingerprints {fingerprint(NEW)} principal=cell-a, {fingerprint(OTHER)} admin)" in (
        reload_line
    )

    for frontend in ("grpc", "http"):
        for token in (OLD, SPARE):
            old = connect(local, frontend, token=token)
            with pytest.raises(call_error) as err:
                old.meta()
            assert err.value.code == "unauthenticated"
            old.close()
        for token in (NEW, OTHER):
            c = connect(local, frontend, token=token)
            assert c.meta()["model_name"] == "tiny"
            c.close()
        c = connect(local, frontend, token=NEW)
        c.end(f"rot-{frontend}")  # an episode begun under the old token goes on under the new one
        c.close()

    more.set()
    sender.join(WAIT_S)
    r = reply["r"]
    assert isinstance(r, httpx.Response), r
    assert r.status_code == 200, r.text
    assert r.json()["episode_id"] == "inflight" and r.json()["next_step"] == 0

    # A broken file on a later SIGHUP: the current tokens stay.
    tokens.write_text("two words\n")
    seen = len(local.lines)
    local.proc.send_signal(signal.SIGHUP)
    wait_for(lambda: any("still accepting" in line for line in local.lines[seen:]), "reload refused", local)
    assert connect(local, "http", token=NEW).meta()["model_name"] == "tiny"
    tokens.write_text(f"{NEW} principal=cell-a\n{OTHER} admin\n")


def test_audit_lines_name_fingerprints_never_tokens(token_server, connect):
    local = token_server.server
    first, second = token_server.tokens
    robot = connect(local, "grpc", token=first)
    operator = connect(local, "http", token=second)
    seen = len(local.lines)
    robot.reset("aud-1")
    operator.set_writes("aud-1", False)
    data = robot.snapshot("aud-1")["data"]
    operator.restore("aud-1", data)
    operator.end("aud-1")  # another client (same address, another token) ends the robot's episode
    robot.reset("aud-2")
    connect(local, "http", token=first).end("aud-2")  # the same client (address and token), over HTTP
    robot.close()
    operator.close()

    def audit_lines() -> list[str]:
        return [line for line in local.lines[seen:] if "t2mem.audit: audit " in line]

    wait_for(lambda: len(audit_lines()) >= 3, "three audit lines", local)
    time_ = r"time=\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z"
    peer = r'peer="127\.0\.0\.1:\d+"'
    lines = audit_lines()
    assert [re.search(r"call=(\w+)", line).group(1) for line in lines] == ["set_writes", "restore", "end"], (
        lines
    )
    op = f"identity=token:{fingerprint(second)} admin=true"  # the operator's token is an admin's
    assert re.search(rf'call=set_writes episode="aud-1" frontend=http {peer} {op} {time_}$', lines[0]), lines[
        0
    ]
    assert re.search(rf'call=restore episode="aud-1" frontend=http {peer} {op} {time_}$', lines[1]), lines[1]
    owner = f'reset_by="127.0.0.1"/token:{fingerprint(first)}'
    assert re.search(rf'call=end episode="aud-1" frontend=http {peer} {op} {owner} {time_}$', lines[2]), (
        lines[2]
    )
    assert not any("aud-2" in line for line in local.lines[seen:])
    assert first not in local.output and second not in local.output


def test_a_websocket_upgrade_without_a_token_is_refused(token_server):
    headers = {
        "connection": "Upgrade",
        "upgrade": "websocket",
        "sec-websocket-key": "dGhlIHNhbXBsZSBub25jZQ==",
        "sec-websocket-version": "13",
    }
    r = httpx.get(token_server.server.http_url + "/v1/act", headers=headers, timeout=30)
    assert r.status_code in (401, 403)  # 403: uvicorn's answer to a WebSocket closed before it opens


def test_the_image_entry_point_follows_the_bind_rule(monkeypatch, capsys):
    """The Dockerfile's ENTRYPOINT, run without a token, is refused; with a token file it is not."""
    dockerfile = Path(__file__).resolve().parents[2] / "Dockerfile"
    (entry,) = [line for line in dockerfile.read_text().splitlines() if line.startswith("ENTRYPOINT")]
    argv = json.loads(entry.removeprefix("ENTRYPOINT"))
    assert argv[0] == "t2mem-serve"
    for name in NO_TOKEN_ENV:
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(SystemExit) as exit_:
        cli.parse_args(argv[1:])
    assert exit_.value.code == 2 and "--allow-unauthenticated" in capsys.readouterr().err
    assert cli.parse_args([*argv[1:], "--token-file", "/run/secrets/t2mem/tokens"]).host == "0.0.0.0"


# ---------------------------------------------------------------------------------------------
# Refusals under a scan: bounded metrics, rate-limited log lines


def _random_word(rng: random.Random, n: int) -> str:
    return "".join(rng.choice(string.ascii_letters + string.digits + "-_.") for _ in range(n))


def _scan(server, rng: random.Random, n_http: int, n_grpc: int) -> dict[tuple[str, str], int]:
    """Random paths and methods with missing, malformed and random tokens; the refusals sent per
    (front-end, reason)."""
    sent: dict[tuple[str, str], int] = {}
    kinds = {
        "missing": lambda: {},
        "malformed": lambda: {"authorization": f"Basic {_random_word(rng, 12)}"},
        "wrong_token": lambda: bearer(_random_word(rng, rng.randint(1, 64))),
    }
    with httpx.Client(base_url=server.http_url, timeout=30) as http:
        for i in range(n_http):
            reason = list(kinds)[i % 3]
            depth = rng.randint(1, 4)
            path = "/" + "/".join(_random_word(rng, rng.randint(1, 24)) for _ in range(depth))
            if i % 7 == 0:
                path = "/v1/" + rng.choice(["act", "reset", "restore", "set_writes"])
            if i % 11 == 0:
                path = "/metrics"
            r = http.request(rng.choice(["GET", "POST"]), path, headers=kinds[reason]())
            assert r.status_code == 401, (path, r.status_code)
            sent[("http", reason)] = sent.get(("http", reason), 0) + 1
    with grpc.insecure_channel(server.grpc_target) as channel:
        stub = pb_grpc.PolicyServiceStub(channel)
        reflect = reflection_pb2_grpc.ServerReflectionStub(channel)
        for i in range(n_grpc):
            reason = list(kinds)[i % 3]
            md = tuple(kinds[reason]().items())
            with pytest.raises(grpc.RpcError) as err:
                if i % 5 == 0:
                    list(
                        reflect.ServerReflectionInfo(
                            iter([reflection_pb2.ServerReflectionRequest()]), metadata=md
                        )
                    )
                else:
                    stub.Reset(pb.ResetRequest(episode_id=_random_word(rng, 10)), metadata=md, timeout=30)
            assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
            sent[("grpc", reason)] = sent.get(("grpc", reason), 0) + 1
        # An unknown method is UNIMPLEMENTED and counts nowhere (its name is the client's text).
        unknown = channel.unary_unary(f"/t2mem.v1.PolicyService/{_random_word(rng, 16)}")
        with pytest.raises(grpc.RpcError) as err:
            unknown(b"", metadata=tuple(bearer(_random_word(rng, 20)).items()), timeout=30)
        assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED
    return sent


def test_a_scan_of_random_tokens_and_paths_keeps_metrics_bounded(token_server, metric_value):
    server, token = token_server.server, token_server.tokens[0]
    rng = random.Random(22)
    before = scrape(server, token)
    sent = _scan(server, rng, n_http=240, n_grpc=45)
    first = scrape(server, token)
    sent2 = _scan(server, rng, n_http=240, n_grpc=45)
    second = scrape(server, token)
    elapsed = time.monotonic() - token_server.started

    new_series = series(first) - series(before)
    assert all(s.startswith("t2mem_requests_total{") for s in new_series), new_series
    assert len(new_series) <= 2 * 12, new_series  # a fixed set per front-end, whatever was scanned
    grpc_calls = {re.search(r'call="([^"]*)"', s).group(1) for s in new_series if 'frontend="grpc"' in s}
    assert grpc_calls <= {"reset", "other"}, grpc_calls  # the call table's labels; reflection: other
    assert series(second) == series(first)  # a second scan adds no series at all
    assert len(second) - len(first) < 400  # only digits changed
    for (frontend, reason), n in sent.items():
        sample = f't2mem_auth_failures_total{{frontend="{frontend}",reason="{reason}"}}'
        assert metric_value(first, sample) - metric_value(before, sample) == n, sample
        assert metric_value(second, sample) - metric_value(first, sample) == sent2[(frontend, reason)], sample
    other = 't2mem_requests_total{call="other",code="unauthenticated",frontend="http"}'
    assert metric_value(second, other) > metric_value(first, other) > 0
    refusals = [line for line in server.lines if "t2mem.auth: refused" in line]
    assert 1 <= len(refusals) <= 2 + int(elapsed // 60), refusals  # one line per address per minute
    assert "from 127.0.0.1" in refusals[0] and "tokens are not logged" in refusals[0]


# ---------------------------------------------------------------------------------------------
# Backoff


def test_backoff_holds_failing_calls_not_good_clients(serve, connect, tmp_path, make_obs, metric_value):
    """Refused calls from 127.0.0.1 wait (up to 60 s here) while good calls from the same address are
    answered: the good calls finish while the server still reports refused calls waiting."""
    tokens = tmp_path / "tokens"
    tokens.write_text(OLD + "\n")
    server = serve("--token-file", str(tokens), "--auth-backoff-max-s", "60", env=NO_TOKEN_ENV)
    waiting = "t2mem_auth_backoff_waiting"
    try:
        bad_channel = grpc.insecure_channel(server.grpc_target)
        bad = pb_grpc.PolicyServiceStub(bad_channel)
        md = tuple(bearer("guess").items())
        futures = [
            bad.Metadata.future(pb.MetadataRequest(), metadata=md, timeout=WAIT_S * 3) for _ in range(16)
        ]
        wait_for(lambda: metric_value(scrape(server, OLD), waiting) >= 1, "refused calls waiting", server)

        for frontend in ("grpc", "http"):
            c = connect(server, frontend, token=OLD)
            c.reset(f"good-{frontend}")
            assert c.act(f"good-{frontend}", 0, make_obs(0))["actions"].shape == (64, 5)
            c.end(f"good-{frontend}")
            c.close()
        assert metric_value(scrape(server, OLD), waiting) >= 1  # still held while the good calls ran
        assert sum(f.done() for f in futures) < len(futures)

        for f in futures:
            f.cancel()
        wait_for(lambda: metric_value(scrape(server, OLD), waiting) == 0, "waiting calls released", server)
        bad_channel.close()
    finally:
        assert server.terminate() == 0
