"""t2mem_server.auth in process: token files, token sets and fingerprints, refusal accounting (bounded
table, rate-limited log lines, backoff of the failing call only), the loopback rule."""

from __future__ import annotations

import asyncio
import hashlib
import logging

import pytest

from t2mem_server.auth import (
    FAILURE_REASONS,
    Authenticator,
    BackoffConfig,
    FailureTable,
    TokenError,
    TokenSet,
    TokenSource,
    fingerprint,
    is_loopback,
    parse_token_file,
    peer_address,
)
from t2mem_sessions.owners import Principal

OLD = "old-token-0123456789abcdef"
NEW = "new-token-fedcba9876543210"


class Recorder:
    """A FailureCounter that keeps what it was told (the real one is ServerMetrics, checked end to
    end in test_secure_default.py)."""

    def __init__(self) -> None:
        self.failures: list[tuple[str, str]] = []
        self.waiting: list[int] = []

    def count_auth_failure(self, frontend: str, reason: str) -> None:
        self.failures.append((frontend, reason))

    def set_auth_backoff_waiting(self, calls: int) -> None:
        self.waiting.append(calls)


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_token_file_lines_comments_and_duplicates():
    text = f"# rotated 2026-12\n\n  {OLD}   # robot fleet A\n{NEW}\n{OLD}\n   # trailing comment\n"
    assert parse_token_file(text, "t.txt") == TokenSet.of([OLD, NEW])


def test_a_token_marked_admin_is_an_admin_principal_and_others_are_not():
    text = f"{OLD} admin   # operators\n{NEW}\n{OLD}\n"
    tokens = parse_token_file(text, "t.txt")
    assert tokens == TokenSet.of([OLD, NEW], admins=[OLD])
    assert tokens.describe() == f"2 tokens (fingerprints {fingerprint(OLD)} admin, {fingerprint(NEW)})"
    auth = Authenticator(TokenSource.from_value(NEW, "--token"), tokens=tokens)
    assert auth.principal(f"Bearer {OLD}") == Principal(f"token:{fingerprint(OLD)}", admin=True)
    assert auth.principal(f"bearer {NEW}") == Principal(f"token:{fingerprint(NEW)}", admin=False)
    assert auth.principal(None) == Principal("none")


def test_tokens_given_one_principal_name_are_one_principal():
    """The way a robot's token rotates without losing its episodes."""
    third = "third-token-0123456789abcdef"
    text = f"{OLD} principal=robot-7\n{NEW} principal=robot-7 admin # new\n{third}\n"
    auth = Authenticator(TokenSource.from_value(NEW, "--token"), tokens=parse_token_file(text, "t.txt"))
    assert auth.principal(f"Bearer {OLD}") == Principal("robot-7")
    assert auth.principal(f"Bearer {NEW}") == Principal("robot-7", admin=True)
    assert auth.principal(f"Bearer {third}") == Principal(f"token:{fingerprint(third)}")
    rotated = parse_token_file(f"{OLD}\n{NEW} principal=token:{fingerprint(OLD)}\n", "t.txt")
    assert rotated.principal_of(fingerprint(NEW)) == Principal(f"token:{fingerprint(OLD)}")
    assert auth.tokens.describe() == (
        f"3 tokens (fingerprints {fingerprint(OLD)} principal=robot-7, {fingerprint(NEW)} admin "
        f"principal=robot-7, {fingerprint(third)})"
    )


def test_two_tokens_with_one_fingerprint_are_refused():
    a, b = "collide-00021911", "collide-00032584"  # found by a search over such names
    assert a != b and fingerprint(a) == fingerprint(b) == "6b12a79f"
    with pytest.raises(TokenError, match=r"^token file t.txt: expected tokens with distinct fingerprints, "
                       r"got two with fingerprint 6b12a79f \(replace one\)$"):  # fmt: skip
        parse_token_file(f"{a}\n{b}\n", "t.txt")


@pytest.mark.parametrize(
    "text, expected",
    [
        ("", "t.txt: expected at least one token line, got none"),
        ("# only a comment\n\n", "t.txt: expected at least one token line, got none"),
        (
            f"{OLD}\ntwo words\n",
            "t.txt line 2: expected one token, optionally followed by 'admin' and 'principal=NAME' "
            "(once each), then '# comment', got another word",
        ),
        (f"{OLD} admin admin\n", "t.txt line 1: expected one token, optionally followed by 'admin' and"),
        (
            f"{OLD} principal=a:b\n",
            "t.txt line 1: expected principal=NAME with NAME 1 to 48 of [A-Za-z0-9._-]",
        ),
        (f"{OLD} principal=none\n", "(not 'none') or token:<8 hex digits>, got 'principal=none'"),
        (f"{OLD} principal=\n", "t.txt line 1: expected principal=NAME"),
        (f"{OLD}\nbad\x01token\n", "t.txt line 2: expected visible ASCII characters without spaces"),
        ("tökén\n", "t.txt line 1: expected visible ASCII characters without spaces"),
    ],
)
def test_bad_token_files_name_the_line_never_the_token(text, expected):
    with pytest.raises(TokenError) as err:
        parse_token_file(text, "t.txt")
    assert expected in str(err.value)
    assert not any(line.strip() in str(err.value) for line in text.splitlines() if line.strip())


def test_a_token_from_the_command_line_is_checked():
    assert TokenSource.from_value(OLD, "--token").load().fingerprints == (fingerprint(OLD),)
    with pytest.raises(TokenError, match=r"\$T2MEM_TOKEN: expected visible ASCII characters"):
        TokenSource.from_value("has space", "$T2MEM_TOKEN")
    with pytest.raises(TokenError, match="expected a token, got an empty one"):
        TokenSource.from_value("", "--token")


def test_fingerprint_is_a_sha256_prefix_and_describe_shows_no_token():
    assert fingerprint(OLD) == hashlib.sha256(OLD.encode()).hexdigest()[:8]
    tokens = TokenSet.of([OLD, NEW])
    text = tokens.describe()
    assert text == f"2 tokens (fingerprints {fingerprint(OLD)}, {fingerprint(NEW)})"
    assert OLD not in text and NEW not in text
    assert TokenSet.of(["short"]).short() == (fingerprint("short"),)
    assert tokens.short() == ()


def test_verify_reasons_and_identity():
    auth = Authenticator(TokenSource.from_value(OLD, "--token"))
    assert auth.verify(f"Bearer {OLD}") is None
    assert auth.verify(f"bearer   {OLD} ") is None  # scheme is case-insensitive
    assert auth.verify(None) == "missing"
    assert auth.verify("  ") == "missing"
    assert auth.verify(f"Basic {OLD}") == "malformed"
    assert auth.verify("Bearer") == "malformed"
    assert auth.verify("Bearer " + OLD[:-1]) == "wrong_token"
    assert auth.verify("Bearer " + OLD + "x") == "wrong_token"
    assert auth.verify("Bearer \udcff") == "wrong_token"  # undecodable bytes: refused, not a crash
    assert {auth.verify(h) for h in (None, "Basic x", "Bearer y")} <= set(FAILURE_REASONS)
    assert Authenticator.identity(f"Bearer {OLD}") == f"token:{fingerprint(OLD)}"


def test_reload_swaps_the_whole_set_and_keeps_it_on_error(tmp_path):
    path = tmp_path / "tokens"
    path.write_text(OLD + "\n")
    auth = Authenticator(TokenSource.from_file(path))
    before = auth.tokens
    path.write_text(NEW + "\n")
    line = auth.reload()
    assert line == f"token file {path} reloaded: 1 token (fingerprint {fingerprint(NEW)})"
    assert auth.verify(f"Bearer {NEW}") is None and auth.verify(f"Bearer {OLD}") == "wrong_token"
    assert before.accepts(OLD)  # a set is immutable: one taken before the reload is unchanged
    path.write_text("# nothing yet\n")
    line = auth.reload()
    assert "expected at least one token line" in line and "still accepting the previous 1 token" in line
    assert auth.verify(f"Bearer {NEW}") is None
    path.unlink()
    assert "expected a readable UTF-8 file" in auth.reload()
    assert auth.verify(f"Bearer {NEW}") is None
    fixed = Authenticator(TokenSource.from_value(OLD, "--token"))
    assert "nothing to reload" in fixed.reload() and fixed.verify(f"Bearer {OLD}") is None


def test_a_missing_token_file_is_an_error_at_start(tmp_path):
    with pytest.raises(TokenError, match="expected a readable UTF-8 file"):
        Authenticator(TokenSource.from_file(tmp_path / "absent"))


@pytest.mark.parametrize(
    "peer, address",
    [
        ("ipv4:127.0.0.1:5555", "127.0.0.1"),
        ("ipv6:[::1]:5555", "::1"),
        ("10.1.2.3:80", "10.1.2.3"),
        ("[fe80::1]:80", "fe80::1"),
        ("unix:/tmp/sock", "unix:/tmp/sock"),
        ("unknown", "unknown"),
    ],
)
def test_peer_address_drops_the_source_port(peer, address):
    assert peer_address(peer) == address


def test_backoff_delays_grow_to_the_cap():
    config = BackoffConfig(free=3, base_s=0.1, max_s=2.0)
    assert [config.delay(n) for n in range(1, 10)] == [0, 0, 0, 0.1, 0.2, 0.4, 0.8, 1.6, 2.0]
    assert config.delay(10_000) == 2.0
    assert BackoffConfig(max_s=0).delay(100) == 0


def test_failure_table_is_bounded_and_logs_each_address_once_a_minute():
    clock = Clock()
    table = FailureTable(BackoffConfig(max_addresses=50, max_log_lines=1000), clock)
    lines = [table.record(f"10.0.{i // 256}.{i % 256}")[1] for i in range(500)]
    assert len(table) == 50  # least recently refused addresses forgotten
    assert all(line is not None for line in lines)  # each address: its first refusal is logged
    again = [table.record("10.0.1.243")[1] for _ in range(20)]  # one of the last 50
    assert again == [None] * 20
    clock.now += 61
    line = table.record("10.0.1.243")[1]
    assert line == "refused 21 calls from 10.0.1.243"  # the refusals since its last line


def test_refusal_lines_are_capped_in_all():
    clock = Clock()
    table = FailureTable(BackoffConfig(max_log_lines=5), clock)
    lines = [table.record(f"10.0.0.{i}")[1] for i in range(40)]
    assert sum(line is not None for line in lines) == 5
    clock.now += 61
    line = table.record("10.0.1.1")[1]
    assert line == "refused 1 call from 10.0.1.1 (35 refusals from other addresses not logged)"


def test_failures_are_forgotten_after_a_quiet_minute():
    clock = Clock()
    table = FailureTable(BackoffConfig(free=1, base_s=0.5, max_s=4.0), clock)
    assert [table.record("a")[0] for _ in range(4)] == [0, 0.5, 1.0, 2.0]
    clock.now += 61
    assert table.record("a")[0] == 0


def test_refusals_are_counted_logged_and_never_show_the_token(caplog):
    recorder = Recorder()
    auth = Authenticator(
        TokenSource.from_value(OLD, "--token"), counter=recorder, backoff=BackoffConfig(max_s=0)
    )
    presented = "Bearer guessed-" + OLD

    async def run() -> list[str]:
        codes = []
        for _ in range(3):
            reason = auth.verify(presented)
            err = await auth.refuse("http", "10.9.8.7:4242", reason)
            codes.append(err.code.label)
        return codes

    with caplog.at_level(logging.WARNING, logger="t2mem.auth"):
        assert asyncio.run(run()) == ["unauthenticated"] * 3
    assert recorder.failures == [("http", "wrong_token")] * 3
    lines = [r.getMessage() for r in caplog.records if r.name == "t2mem.auth"]
    assert lines == ["refused 1 call from 10.9.8.7 (last: http, wrong_token); tokens are not logged"]
    assert OLD not in caplog.text and "guessed" not in caplog.text


def test_refusal_accounting_errors_do_not_escape(caplog):
    class Broken(Recorder):
        def count_auth_failure(self, frontend: str, reason: str) -> None:
            raise RuntimeError("metrics backend down")

    auth = Authenticator(TokenSource.from_value(OLD, "--token"), counter=Broken())
    with caplog.at_level(logging.ERROR, logger="t2mem.auth"):
        err = asyncio.run(auth.refuse("grpc", "ipv4:1.2.3.4:5", "missing"))
    assert err.code.label == "unauthenticated"
    assert "auth failure accounting failed" in caplog.text


def test_backoff_holds_only_the_failing_calls():
    """Refused calls past the free ones wait on a sleep that never ends here; an accepted call from
    the same address is answered while they wait, and so are refusals past ``max_waiting``."""
    recorder = Recorder()
    release = asyncio.Event()
    slept: list[float] = []

    async def sleep(seconds: float) -> None:
        slept.append(seconds)
        await release.wait()

    auth = Authenticator(
        TokenSource.from_value(OLD, "--token"),
        counter=recorder,
        backoff=BackoffConfig(free=2, base_s=0.5, max_s=8.0, max_waiting=3),
        sleep=sleep,
    )

    async def good_call() -> str:
        assert auth.verify(f"Bearer {OLD}") is None
        return "served"

    async def run() -> None:
        bad = [
            asyncio.create_task(auth.refuse("grpc", "ipv4:127.0.0.1:40000", "wrong_token")) for _ in range(7)
        ]
        for _ in range(5):
            await asyncio.sleep(0)
        done = [t for t in bad if t.done()]
        assert len(done) == 4  # 2 free, 3 waiting (max_waiting), the 7th past the cap answered at once
        assert auth.waiting == 3 and slept == [0.5, 1.0, 2.0]
        assert await good_call() == "served"
        assert await asyncio.wait_for(good_call(), timeout=60) == "served"
        assert auth.waiting == 3 and not all(t.done() for t in bad)
        release.set()
        results = await asyncio.gather(*bad)
        assert {e.code.label for e in results} == {"unauthenticated"}
        assert auth.waiting == 0 and recorder.waiting[-1] == 0 and max(recorder.waiting) == 3

    asyncio.run(run())


def test_a_cancelled_waiting_call_leaves_no_count():
    auth = Authenticator(TokenSource.from_value(OLD, "--token"), backoff=BackoffConfig(free=0, max_s=60))

    async def run() -> None:
        task = asyncio.create_task(auth.refuse("http", "1.2.3.4:1", "missing"))
        await asyncio.sleep(0)
        assert auth.waiting == 1
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert auth.waiting == 0

    asyncio.run(run())


@pytest.mark.parametrize(
    "host, loopback",
    [
        ("127.0.0.1", True),
        ("127.3.4.5", True),
        ("::1", True),
        ("[::1]", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("::", False),
        ("10.0.0.1", False),
        ("no-such-host.invalid", False),
    ],
)
def test_loopback_rule(host, loopback):
    assert is_loopback(host) is loopback
