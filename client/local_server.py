"""A ``t2mem-serve`` subprocess on free loopback ports, for demos, rollouts and tests.

    with LocalServer.start(ckpt) as server:        # ckpt None: the server's bundled checkpoint
        client = T2MemClient(server.address("grpc"))

The server is started with ``--grpc-port 0 --http-port 0``; the bound ports are read from its
``grpc listening on HOST:PORT`` / ``http listening on URL`` lines, and ``start`` returns after
its ``ready`` line. Its output is kept (the last lines) for error messages. ``stop`` sends
SIGTERM (the server drains) and waits; a server that does not exit is killed.
"""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

_GRPC_LINE = re.compile(r"grpc listening on (\S+)")
_HTTP_LINE = re.compile(r"http listening on (\S+)")
_READY_LINE = "t2mem-serve: ready"


class LocalServerError(RuntimeError):
    """The server exited or did not become ready; the message ends with its last output lines."""


@dataclass
class LocalServer:
    process: subprocess.Popen[str]
    grpc_address: str  # host:port
    http_address: str  # http://host:port
    output: deque[str] = field(default_factory=lambda: deque(maxlen=200))

    @classmethod
    def start(
        cls, ckpt: str | Path | None = None, args: Sequence[str] = (), timeout_s: float = 120.0
    ) -> LocalServer:
        """Start ``t2mem-serve`` (``python -m server.cli``) with ``args`` and wait until it is ready."""
        command = [sys.executable, "-u", "-m", "server.cli", "--grpc-port", "0", "--http-port", "0"]
        if ckpt is not None:
            command += ["--ckpt", str(ckpt)]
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
        lines: queue.Queue[str | None] = queue.Queue()
        started = threading.Event()
        threading.Thread(target=_pump, args=(process, output, lines, started), daemon=True).start()
        grpc_address = http_address = None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                _terminate(process)
                raise LocalServerError(_report(f"not ready within {timeout_s:g} s", output)) from None
            if line is None:
                process.wait()
                raise LocalServerError(_report(f"exited with status {process.returncode}", output))
            if m := _GRPC_LINE.search(line):
                grpc_address = m.group(1)
            elif m := _HTTP_LINE.search(line):
                http_address = m.group(1)
            elif line.strip() == _READY_LINE:
                started.set()
                break
        if grpc_address is None or http_address is None:
            _terminate(process)
            raise LocalServerError(_report("ready without printing both listening addresses", output))
        return cls(process, grpc_address, http_address, output)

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


def _pump(
    process: subprocess.Popen[str],
    output: deque[str],
    lines: queue.Queue[str | None],
    started: threading.Event,
) -> None:
    """Read the server's output until it closes: keep the tail; until ``started``, hand lines to ``start``."""
    assert process.stdout is not None
    for line in process.stdout:
        output.append(line.rstrip("\n"))
        if not started.is_set():
            lines.put(line)
    lines.put(None)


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
