"""``LocalServer``: a server it started does not outlive the process that started it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from t2mem_server.cli import server_config

# A launcher that starts a server, says its pid, then dies without stopping it.
_LAUNCHER = textwrap.dedent(
    """
    import json, os, signal, sys
    from t2mem_client.local_server import LocalServer
    server = LocalServer.start(sys.argv[1], ["--threads", "1"])
    print(json.dumps({"server": server.process.pid, "launcher": os.getpid()}), flush=True)
    sys.stdin.readline()  # until the test has looked at the server
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def _gone(pid: int) -> bool:
    """Exited: no such process, or a zombie nobody has reaped yet."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True
    return "\nState:\tZ" in status


def test_a_server_exits_by_itself_once_its_launcher_is_killed(tiny_ckpt: Path):
    launcher = subprocess.Popen(
        [sys.executable, "-c", _LAUNCHER, str(tiny_ckpt)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert launcher.stdout is not None and launcher.stdin is not None
    pids = json.loads(launcher.stdout.readline())
    server = pids["server"]
    try:
        cmdline = Path(f"/proc/{server}/cmdline").read_bytes().split(b"\0")
        assert b"--parent-pid" in cmdline and str(pids["launcher"]).encode() in cmdline
        assert not _gone(server)
        launcher.stdin.write("\n")
        launcher.stdin.flush()
        assert launcher.wait(30) == -signal.SIGKILL  # the launcher died without stopping it
        deadline = time.monotonic() + 60  # a liveness bound, not a speed target: it polls each 0.5 s
        while not _gone(server) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _gone(server), f"server {server} still running after its launcher was killed"
    finally:
        if not _gone(server):
            os.kill(server, signal.SIGKILL)


@pytest.mark.parametrize("pid", ["self", "0"])
def test_a_parent_pid_that_is_not_the_parent_is_refused(pid: str, capsys):
    value = str(os.getpid()) if pid == "self" else pid  # this process is the server's parent, not itself
    with pytest.raises(SystemExit) as stop:
        server_config(["--parent-pid", value])
    assert stop.value.code == 2
    expected = f"--parent-pid: expected this process's parent ({os.getppid()}), got {value}"
    assert expected in capsys.readouterr().err
