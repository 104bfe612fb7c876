"""A ``t2mem-serve`` subprocess on free loopback ports, for demos, rollouts and tests.

    with LocalServer.start(ckpt) as server:        # ckpt None: the server's bundled checkpoint
        client = T2MemClient(server.address("grpc"))

The server is started with ``--grpc-port 0 --http-port 0 --ready-file F``; ``start`` returns once
the server has written ``F`` (JSON: its pid and bound addresses, written when it is ready). Its
output is kept (the last lines) for error messages. ``stop`` sends
SIGTERM (the server drains) and waits; a server that does not exit is killed. A server of this
environment is also told this process's pid (``--parent-pid``): if this process exits without
stopping it (killed, crashed), the server drains and exits by itself within a second.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

_POLL_S = 0.05


class LocalServerError(RuntimeError):
    """The server exited or did not become ready; the message ends with its last output lines."""


@dataclass
class LocalServer:
    process: subprocess.Popen[str]
    grpc_address: str  # host:port
    http_address: str  # http://host:port
    output: deque[str] = field(default_factory=lambda: deque(maxlen=200))
    openpi_port: int | None = None  # the openpi WebSocket port, when started with --openpi-port

    @classmethod
    def start(
        cls,
        ckpt: str | Path | None = None,
        args: Sequence[str] = (),
        timeout_s: float = 120.0,
        python: str | Path | None = None,
    ) -> LocalServer:
        """Start ``t2mem-serve`` (``python -m t2mem_server.cli``) with ``args`` and wait until it is
        ready. ``python``: the interpreter (default: this one; another checkout's environment
        serves that checkout's code). Unless ``args`` name ``--health-grace-s`` or ``python`` is given,
        the server stops taking calls as soon as it is stopped (``--health-grace-s 0``: no balancer
        to tell first); unless ``python`` is given, it exits once this process has
        (``--parent-pid``)."""
        with tempfile.TemporaryDirectory(prefix="t2mem-serve-") as tmp:
            ready_file = Path(tmp) / "ready.json"
            command = [str(python or sys.executable), "-u", "-m", "t2mem_server.cli"]
            command += ["--grpc-port", "0", "--http-port", "0"]
            command += ["--ready-file", str(ready_file)]
            if ckpt is not None:
                command += ["--ckpt", str(ckpt)]
            if python is None and "--health-grace-s" not in args:  # no balancer probes it: stop at once
                command += ["--health-grace-s", "0"]  # (another checkout's server may predate the flag)
            if python is None:  # it drains and exits once this process has, stopped or not
                command += ["--parent-pid", str(os.getpid())]
            command += list(args)
            process = subprocess.Popen(
                command,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                text=True,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
            output: deque[str] = deque(maxlen=200)
            threading.Thread(target=_pump, args=(process, output), daemon=True).start()
            deadline = time.monotonic() + timeout_s
            while not ready_file.exists():
                if process.poll() is not None:
                    time.sleep(_POLL_S)  # the last lines
                    raise LocalServerError(_report(f"exited with status {process.returncode}", output))
                if time.monotonic() > deadline:
                    _terminate(process)
                    raise LocalServerError(_report(f"not ready within {timeout_s:g} s", output))
                time.sleep(_POLL_S)
            info = json.loads(ready_file.read_text())
        grpc_address = _host_port(info["grpc"]["host"], info["grpc"]["port"])
        scheme = "https" if info["http"]["tls"] else "http"
        http_address = f"{scheme}://{_host_port(info['http']['host'], info['http']['port'])}"
        openpi = info.get("openpi")
        return cls(process, grpc_address, http_address, output, openpi["port"] if openpi else None)

    def address(self, transport: str) -> str:
        """The address a ``T2MemClient`` of ``transport`` ("grpc" or "http") connects to."""
        if transport == "grpc":
            return self.grpc_address
        if transport == "http":
            return self.http_address
        raise ValueError(f"transport: expected 'grpc' or 'http', got {transport!r}")

    def stop(self, timeout_s: float = 30.0) -> int:
        """SIGTERM, wait up to ``timeout_s`` (then kill); returns the exit status."""
        return _terminate(self.process, timeout_s)

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def _pump(process: subprocess.Popen[str], output: deque[str]) -> None:
    """Read the server's output until it closes, keeping the tail."""
    assert process.stdout is not None
    for line in process.stdout:
        output.append(line.rstrip("\n"))


def _host_port(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _terminate(process: subprocess.Popen[str], timeout_s: float = 30.0) -> int:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


def _report(what: str, output: deque[str]) -> str:
    tail = "\n".join(f"  {line}" for line in list(output)[-20:]) or "  (no output)"
    return f"t2mem-serve {what}; its last output:\n{tail}"
