"""The host tier's memory: reusable per-episode buffers carved from a few large chunks.

A buffer is one flat ``[numel]`` tensor in the canonical layout (see ``t2mem_sessions.spec``) plus its
four field blocks ``[L,...]`` and a byte view for spill-file I/O. Buffers are allocated chunk by chunk on
first need, never freed before ``close``, and reused (most recently released first), so a move
to host memory does not pay for fresh page faults after warm-up.

When the device is CUDA the chunks are pinned. PyTorch's pinned allocator rounds every request up
to a power of two (a 36.35 MiB state would take 64 MiB), so pinned chunks are power-of-two sized
and hold several episodes each; ``plan_chunks`` says how many fit a byte budget.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from t2mem.memory import FastState
from t2mem_sessions.errors import InvalidArgument
from t2mem_sessions.spec import StateSpec

CHUNK_TARGET_BYTES = 1 << 30


@dataclass(frozen=True)
class HostBuffer:
    """One episode's host copy: ``flat [numel]``, its field ``blocks`` ``[L,...]`` and a ``bytes`` view."""

    flat: torch.Tensor
    blocks: FastState
    bytes: memoryview


def plan_chunks(episode_bytes: int, budget_bytes: int, *, pinned: bool) -> list[int]:
    """Episodes per chunk for the largest number of buffers whose chunks fit ``budget_bytes``.

    Unpinned chunks are exact multiples of ``episode_bytes`` (about ``CHUNK_TARGET_BYTES`` each).
    Pinned chunks are powers of two (no rounding waste), the largest that fit what is left.
    """
    if pinned:
        return _pinned_chunks(episode_bytes, budget_bytes)
    total = budget_bytes // episode_bytes
    per_chunk = max(1, CHUNK_TARGET_BYTES // episode_bytes)
    return [per_chunk] * (total // per_chunk) + ([total % per_chunk] if total % per_chunk else [])


def _pinned_chunks(episode_bytes: int, budget_bytes: int) -> list[int]:
    largest = max(CHUNK_TARGET_BYTES, 1 << (episode_bytes - 1).bit_length())
    chunks, left = [], budget_bytes
    while left >= episode_bytes:
        size = min(largest, 1 << (left.bit_length() - 1))  # largest power of two <= left
        if size < episode_bytes:
            break
        chunks.append(size // episode_bytes)
        left -= size
    return chunks


class HostPool:
    """Up to ``sum(chunks)`` reusable host buffers for states of ``spec`` (pinned when ``pinned``)."""

    def __init__(self, spec: StateSpec, chunks: list[int], *, pinned: bool) -> None:
        self.spec = spec
        self.pinned = pinned
        self.capacity = sum(chunks)
        self._pending_chunks = list(chunks)
        self._chunks: list[torch.Tensor] = []
        self._chunk_episodes: list[int] = []
        self._carving = 0  # index of the chunk new buffers are carved from
        self._carved = 0  # buffers carved from that chunk so far
        self._free: list[HostBuffer] = []
        self._in_use = 0

    @property
    def in_use(self) -> int:
        return self._in_use

    @property
    def allocated_bytes(self) -> int:
        """Host memory reserved so far (grows chunk by chunk, up to the plan)."""
        return sum(chunk.numel() * chunk.element_size() for chunk in self._chunks)

    def acquire(self) -> HostBuffer:
        """A free buffer (content unspecified). The caller guarantees ``in_use < capacity``."""
        buffer = self._free.pop() if self._free else self._carve()
        self._in_use += 1
        return buffer

    def release(self, buffer: HostBuffer) -> None:
        self._in_use -= 1
        self._free.append(buffer)

    def preallocate(self) -> None:
        """Allocate and touch every chunk now (startup), so no page is faulted in on a hot path."""
        while self._pending_chunks:
            self._allocate_chunk()
        for chunk in self._chunks:
            chunk.zero_()

    def close(self) -> None:
        self._free.clear()
        self._chunks.clear()
        self._chunk_episodes.clear()
        self._pending_chunks.clear()

    def _carve(self) -> HostBuffer:
        """The next never-used buffer: from the chunk being carved, else the next (allocated if needed)."""
        if self._carving < len(self._chunks) and self._carved == self._chunk_episodes[self._carving]:
            self._carving, self._carved = self._carving + 1, 0
        if self._carving == len(self._chunks):
            if not self._pending_chunks:
                raise InvalidArgument("host buffers", f"at most {self.capacity} in use", self._in_use + 1)
            self._allocate_chunk()
        numel = self.spec.numel
        flat = self._chunks[self._carving][self._carved * numel : (self._carved + 1) * numel]
        self._carved += 1
        return _buffer(self.spec, flat)

    def _allocate_chunk(self) -> None:
        episodes = self._pending_chunks.pop(0)
        numel = episodes * self.spec.numel
        if self.pinned:  # the power of two the plan chose: episodes * nbytes lies in (size / 2, size]
            numel = (1 << (episodes * self.spec.nbytes - 1).bit_length()) // self.spec.itemsize
        self._chunks.append(torch.empty(numel, dtype=self.spec.dtype, pin_memory=self.pinned))
        self._chunk_episodes.append(episodes)


def _buffer(spec: StateSpec, flat: torch.Tensor) -> HostBuffer:
    return HostBuffer(
        flat=flat, blocks=spec.flat_blocks(flat), bytes=memoryview(flat.view(torch.uint8).numpy())
    )
