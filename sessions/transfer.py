"""Tier moves: copies of one episode's state between device slots and host buffers.

A move copies four field blocks ``[L,...]`` (one episode, the store's dtype, bit-exact). Buffers
are named by keys (``slot_key(slot)``, ``host_key(buffer)``); ``Transfers`` remembers, per key, the
last event that touched it, so every later use of that buffer waits for exactly that and nothing
else.

On CUDA the copies go on one dedicated copy stream with ``non_blocking=True`` (the host buffers are
pinned) and return at once; one event is recorded per move and kept for both its source and its
destination key. A consumer waits for the event it needs and no more:

* ``ready_on_stream(key)``: the calling thread's current stream waits (``wait_event``), the host
  does not; before a batch gathers a slot, a reset overwrites it, a snapshot reads it.
* ``ready_on_host(key)``: the host waits (``event.synchronize()``); before the CPU reads or writes
  a host buffer (spill-file write and read).
* ``copy`` itself: the copy stream waits for the last event of both its keys, so a source is
  never overwritten, and a destination never read, before an earlier copy or use of it finished.
* ``used(key)``: records what the current stream has enqueued on the buffer so far (a request's
  compute, at the end of its ``use``), so a later move of that slot waits for that work only,
  not for every batch queued after it.

Every new event is recorded after waiting for the key's previous one, so the last event of a key
implies all earlier ones; an event found complete is dropped, and ``synchronize`` drops all.

Elsewhere (CPU, or any device that is not CUDA) the same calls copy synchronously on the calling
thread, and the waits do nothing: no stream, no event.
"""

from __future__ import annotations

import threading
from collections.abc import Hashable
from contextlib import AbstractContextManager
from typing import Any, Protocol

import numpy as np
import torch

from t2mem.memory import FastState
from t2mem_sessions.host import HostBuffer

Key = Hashable


def slot_key(slot: int) -> Key:
    """The key of device slot ``slot``."""
    return ("slot", slot)


def host_key(buffer: HostBuffer) -> Key:
    """The key of a host buffer (its address: stable for the life of the host pool)."""
    return ("host", buffer.flat.data_ptr())


class Backend(Protocol):
    """What ``Transfers`` needs from CUDA: streams, events, the current stream, a stream context."""

    def new_stream(self) -> Any: ...

    def new_event(self) -> Any: ...

    def current_stream(self) -> Any: ...

    def on_stream(self, stream: Any) -> AbstractContextManager[Any]: ...


class CudaBackend:
    """``Backend`` on ``torch.cuda`` for one device."""

    def __init__(self, device: torch.device) -> None:
        self.device = device

    def new_stream(self) -> torch.cuda.Stream:
        return torch.cuda.Stream(self.device)

    def new_event(self) -> torch.cuda.Event:
        return torch.cuda.Event()

    def current_stream(self) -> torch.cuda.Stream:
        return torch.cuda.current_stream(self.device)

    def on_stream(self, stream: torch.cuda.Stream) -> AbstractContextManager[Any]:
        return torch.cuda.stream(stream)


class Transfers:
    """The copy stream and the pending events of one store's tier moves (thread-safe).

    Args:
        device: the slot pool's device; CUDA moves are asynchronous, any other device's synchronous.
        backend: streams and events to use instead of ``torch.cuda`` (forces the asynchronous path).
    """

    def __init__(self, device: torch.device, *, backend: Backend | None = None) -> None:
        if backend is None and device.type == "cuda":
            backend = CudaBackend(device)
        self._backend = backend
        self._stream = backend.new_stream() if backend is not None else None
        self._pending: dict[Key, Any] = {}  # key -> the last event that touched its buffer
        self._lock = threading.Lock()

    @property
    def asynchronous(self) -> bool:
        """True on CUDA: copies return before they finish and consumers wait on events."""
        return self._backend is not None

    @property
    def stream(self) -> Any:
        """The copy stream (None when synchronous)."""
        return self._stream

    def pending(self, key: Key) -> Any:
        """The event a use of ``key``'s buffer must wait for, or None (nothing outstanding)."""
        with self._lock:
            return self._pending.get(key)

    def pending_count(self) -> int:
        with self._lock:
            return len(self._pending)

    def copy(self, dst: FastState, src: FastState, *, dst_key: Key, src_key: Key) -> None:
        """``dst <- src`` for four field blocks ``[L,...]`` (same shapes and dtype, bit-exact).

        Synchronous: returns when the copy is complete. Asynchronous: enqueued on the copy stream
        after the last event of both keys, returns at once; both keys then wait for it.
        """
        if self._backend is None:
            copy_blocks(dst, src, non_blocking=False)
            return
        stream = self._stream
        for key in (src_key, dst_key):
            self._wait_on(stream, key)
        with self._backend.on_stream(stream):
            copy_blocks(dst, src, non_blocking=True)
        self._record(stream, (src_key, dst_key))

    def ready_on_stream(self, key: Key) -> None:
        """Work the calling thread enqueues on its current stream from now on sees ``key``'s
        buffer as the last copy left it. The host does not wait."""
        if self._backend is not None:
            self._wait_on(self._backend.current_stream(), key)

    def ready_on_host(self, key: Key) -> None:
        """Returns when every copy touching ``key``'s buffer has finished (the CPU may use it)."""
        if self._backend is None:
            return
        with self._lock:
            event = self._pending.pop(key, None)
        if event is not None and not event.query():
            event.synchronize()

    def used(self, key: Key) -> None:
        """The current stream's work on ``key``'s buffer so far must finish before a later copy
        touches it (called when a request releases a slot)."""
        if self._backend is None:
            return
        current = self._backend.current_stream()
        self._wait_on(current, key)
        self._record(current, (key,))

    def synchronize(self) -> None:
        """Wait for every pending event and forget them all."""
        with self._lock:
            events = list({id(e): e for e in self._pending.values()}.values())
            self._pending.clear()
        for event in events:
            event.synchronize()

    def _wait_on(self, stream: Any, key: Key) -> None:
        """``stream`` waits for ``key``'s last event; a completed one is dropped instead."""
        with self._lock:
            event = self._pending.get(key)
            if event is not None and event.query():
                del self._pending[key]
                event = None
        if event is not None:
            stream.wait_event(event)

    def _record(self, stream: Any, keys: tuple[Key, ...]) -> None:
        event = self._backend.new_event()
        event.record(stream)
        with self._lock:
            for key in keys:
                self._pending[key] = event


def copy_blocks(dst: FastState, src: FastState, *, non_blocking: bool) -> None:
    """Copy four field blocks. CPU to CPU goes through NumPy: a plain single-threaded memcpy per row
    that opens no OpenMP region, so it neither stalls on nor disturbs the threads running inference."""
    for d, s in zip(dst, src):
        if d.device.type == "cpu" and s.device.type == "cpu":
            np.copyto(d.view(torch.uint8).numpy(), s.view(torch.uint8).numpy())
        else:
            d.copy_(s, non_blocking=non_blocking)
