"""The profiling hook: a torch profiler trace over a window of batches (``--profile-dir``).

The engine's worker thread owns the profiler: ``start`` when the worker starts, ``step`` after
every batch, ``stop`` when it exits. The first ``skip`` batches are not recorded, the next one
warms the profiler up, the ``batches`` after it are recorded, then the trace is written as
Chrome trace JSON (``<dir>/t2mem-trace-<pid>.json``; open it in chrome://tracing or Perfetto).
A server that stops inside the window writes what it recorded. The engine labels its regions
(``t2mem.prepare``, ``t2mem.act``, ``t2mem.observe``, ``t2mem.write``, ``t2mem.control``) with
``region``: a ``record_function`` while a profiler records, else nothing.
While profiling, stage timings synchronize the device (see ``t2mem.timing``).
"""

from __future__ import annotations

import os
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any

import torch
from torch.autograd.profiler import record_function
from torch.profiler import ProfilerActivity, profile, schedule


def region(name: str) -> AbstractContextManager[Any]:
    """A ``record_function`` region while a torch profiler records (``--profile-dir`` or one
    around the process), else nothing: entering one costs a dozen Python calls per region."""
    return record_function(name) if torch.autograd.profiler._is_profiler_enabled else _NO_REGION


_NO_REGION = nullcontext()


class TraceWindow:
    def __init__(self, directory: str | os.PathLike[str], *, skip: int = 2, batches: int = 20) -> None:
        if skip < 0 or batches < 1:
            raise ValueError(f"profile window: expected skip >= 0 and batches >= 1, got {skip}, {batches}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / f"t2mem-trace-{os.getpid()}.json"
        activities = [ProfilerActivity.CPU]
        if torch.cuda.is_available():
            activities.append(ProfilerActivity.CUDA)
        self._profile = profile(
            activities=activities,
            schedule=schedule(skip_first=skip, wait=0, warmup=1, active=batches, repeat=1),
            on_trace_ready=self._write,
            record_shapes=True,
        )
        self._running = False

    def start(self) -> None:
        self._profile.start()
        self._running = True

    def step(self) -> None:
        if self._running:
            self._profile.step()

    def stop(self) -> None:
        if self._running:
            self._running = False
            self._profile.stop()

    def _write(self, prof: profile) -> None:
        prof.export_chrome_trace(str(self.path))
        print(f"t2mem-serve: profiler trace written to {self.path}", flush=True)
