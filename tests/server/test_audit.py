"""t2mem_server.audit in process: which calls leave a line, what a line holds (never a token), and the
bounded memory of who reset each episode."""

from __future__ import annotations

import json
import logging
import re

import pytest

from t2mem_server.audit import AuditLog
from t2mem_server.auth import Authenticator, TokenSource, fingerprint
from t2mem_server.calls import CallContext

TOKEN_A = "token-a-0123456789abcdef"
TOKEN_B = "token-b-fedcba9876543210"
LINE = re.compile(
    r"audit call=(?P<call>\w+) episode=(?P<episode>\"(?:[^\"\\]|\\.)*\") frontend=(?P<frontend>\w+) "
    r"peer=(?P<peer>\"[^\"]*\") identity=(?P<identity>\S+)"
    r"(?: principal=(?P<principal>\S+))?(?P<admin> admin=true)?"
    r"(?: reset_by=(?P<reset_by>\S+))? "
    r"time=(?P<time>\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z)$"
)


Ctx = CallContext


def robot(port: int = 5000, token: str = TOKEN_A) -> Ctx:
    return Ctx("grpc", f"ipv4:10.0.0.5:{port}", f"Bearer {token}")


@pytest.fixture
def audit(tmp_path):
    path = tmp_path / "tokens"
    path.write_text(f"{TOKEN_A}\n{TOKEN_B}\n")
    return AuditLog(Authenticator(TokenSource.from_file(path)))


def lines(caplog) -> list[dict[str, str]]:
    out = []
    for record in caplog.records:
        if record.name == "t2mem.audit":
            m = LINE.match(record.getMessage())
            assert m, record.getMessage()
            out.append(m.groupdict())
    return out


def test_restore_and_set_writes_always_leave_a_line(audit, caplog):
    with caplog.at_level(logging.INFO, logger="t2mem.audit"):
        audit("reset", "ep-1", robot())
        audit("restore", "ep-1", robot())
        audit("set_writes", "ep-1", Ctx("http", "10.0.0.9:4444", f"Bearer {TOKEN_B}"))
    got = lines(caplog)
    assert [g["call"] for g in got] == ["restore", "set_writes"]
    assert got[0]["identity"] == f"token:{fingerprint(TOKEN_A)}"
    assert got[0]["peer"] == '"ipv4:10.0.0.5:5000"' and got[0]["frontend"] == "grpc"
    assert got[1]["identity"] == f"token:{fingerprint(TOKEN_B)}" and got[1]["frontend"] == "http"
    assert json.loads(got[1]["episode"]) == "ep-1"
    assert TOKEN_A not in caplog.text and TOKEN_B not in caplog.text


def test_a_line_names_a_named_principal_and_says_admin(tmp_path, caplog):
    path = tmp_path / "tokens"
    path.write_text(f"{TOKEN_A} principal=robot-7\n{TOKEN_B} admin  # operators\n")
    audit = AuditLog(Authenticator(TokenSource.from_file(path)))
    with caplog.at_level(logging.INFO, logger="t2mem.audit"):
        audit("reset", "ep", robot())
        audit("set_writes", "ep", robot(token=TOKEN_B))
        audit("end", "ep", robot(token=TOKEN_B))
        audit("restore", "ep", robot())
    got = lines(caplog)
    assert [(g["call"], g["identity"], g["principal"], g["admin"]) for g in got] == [
        ("set_writes", f"token:{fingerprint(TOKEN_B)}", None, " admin=true"),
        ("end", f"token:{fingerprint(TOKEN_B)}", None, " admin=true"),
        ("restore", f"token:{fingerprint(TOKEN_A)}", "robot-7", None),
    ]
    assert got[1]["reset_by"] == f'"10.0.0.5"/token:{fingerprint(TOKEN_A)}'


def test_end_by_the_resetting_client_is_quiet_and_by_another_is_not(audit, caplog):
    with caplog.at_level(logging.INFO, logger="t2mem.audit"):
        audit("reset", "mine", robot(5000))
        audit("end", "mine", robot(5001))  # same address and token, a new connection: same client
        audit("reset", "theirs", robot(5000))
        audit("end", "theirs", Ctx("http", "10.0.0.77:80", f"Bearer {TOKEN_A}"))  # another address
        audit("reset", "token", robot(5000))
        audit("end", "token", robot(5000, TOKEN_B))  # same address, another token
        audit("end", "never-reset", robot(5000))
    got = lines(caplog)
    assert [(g["call"], json.loads(g["episode"])) for g in got] == [
        ("end", "theirs"),
        ("end", "token"),
        ("end", "never-reset"),
    ]
    assert got[0]["reset_by"] == f'"10.0.0.5"/token:{fingerprint(TOKEN_A)}'
    assert got[1]["identity"] == f"token:{fingerprint(TOKEN_B)}"
    assert got[2]["reset_by"] == "unknown"


def test_an_end_forgets_the_owner(audit, caplog):
    with caplog.at_level(logging.INFO, logger="t2mem.audit"):
        audit("reset", "ep", robot())
        audit("end", "ep", robot())
        audit("end", "ep", robot())  # ended already: whoever ends it now is not the resetter
    assert [g["reset_by"] for g in lines(caplog)] == ["unknown"]


def test_episode_memory_is_bounded(caplog):
    audit = AuditLog(None, max_episodes=10)
    with caplog.at_level(logging.INFO, logger="t2mem.audit"):
        for i in range(1000):
            audit("reset", f"ep-{i}", robot())
        assert len(audit._reset_by) == 10
        audit("end", "ep-999", robot())  # remembered
        audit("end", "ep-0", robot())  # forgotten: logged as unknown
    got = lines(caplog)
    assert [(json.loads(g["episode"]), g["reset_by"], g["identity"]) for g in got] == [
        ("ep-0", "unknown", "none")
    ]
    with pytest.raises(ValueError, match="max_episodes: expected at least 1"):
        AuditLog(None, max_episodes=0)


def test_an_episode_id_cannot_forge_a_line(audit, caplog):
    evil = 'x" identity=token:00000000\naudit call=restore episode="y'
    with caplog.at_level(logging.INFO, logger="t2mem.audit"):
        audit("restore", evil, robot())
    (record,) = [r for r in caplog.records if r.name == "t2mem.audit"]
    assert "\n" not in record.getMessage()
    (got,) = lines(caplog)
    assert json.loads(got["episode"]) == evil and got["identity"] == f"token:{fingerprint(TOKEN_A)}"


def test_other_calls_leave_no_line(audit, caplog):
    with caplog.at_level(logging.INFO, logger="t2mem.audit"):
        audit("act", "ep", robot())
        audit("snapshot", "ep", robot())
    assert lines(caplog) == []


def test_a_failing_record_does_not_escape(audit, caplog):
    with caplog.at_level(logging.INFO, logger="t2mem.audit"):
        audit("restore", "ep", Ctx("grpc", None, None))  # type: ignore[arg-type]  # no peer: a bug upstream
    assert "audit: recording restore failed" in caplog.text
