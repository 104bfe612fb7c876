"""A fleet replica's restore from a base and a write log: the recorded writes run again.

The store holds, per episode, a base (a full snapshot, or a reset record: the state is W0) and
the write records of the steps after it (``t2mem_sessions.writelog``). ``WriteReplay.rebuild``
decodes the base, then applies each record in order: the step's write, if it wrote, from the
recorded bindings K, V by the kernel path the record names (``t2mem.kernels.dispatch``), and the
step's protocol data (next step, cached reply, write flag). It checks that the records follow one
another (each one's step the next) and that the result is finite.

Bit for bit. A write is a deterministic function of (state, W0, K, V, ρ, adaptive flag) *for one
kernel*: the fused C kernel and the torch form agree only to FP32 rounding (different summation
orders). Both are batch-invariant (a row written in a batch of B gets the bits it gets alone;
``tests/fleet/test_write_log.py``), so replaying a record at B = 1 by the recorded path
reproduces the original bits. A record names its path; a replica that cannot run it (no fused
kernel on this machine) replays by the torch form and counts it (``other_kernel``): the state then
agrees to rounding, not bit for bit. The torch path replays on the model's device, the fused one
on the CPU.

The records carry a writer digest (``writer_digest``: W0, ρ and the adaptive flag): a replica
whose model writes differently refuses them, as a snapshot of another config is refused.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Iterable, Sequence

import blake3
import torch

from t2mem.kernels import cpu_write, dispatch
from t2mem.memory import FastState
from t2mem.policy import T2MemPolicy
from t2mem.runtime import usable_cpus
from t2mem_sessions import StateSpec
from t2mem_sessions.errors import InvalidSnapshot
from t2mem_sessions.snapshot import ReplyCheck, Snapshot, decode_snapshot
from t2mem_sessions.writelog import FORMAT as RECORD_FORMAT
from t2mem_sessions.writelog import decode_record, record_format


def writer_digest(init: Sequence[FastState], rho: torch.Tensor, adaptive: bool) -> str:
    """32 hex digits of BLAKE3 over W0 (every field, FP32 bytes), ρ [L] and the adaptive flag:
    what a write depends on besides its state and bindings."""
    mac = blake3.blake3(b"t2mem.write/1\n" + (b"adaptive\n" if adaptive else b"beta=1\n"))
    mac.update(rho.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    for w0 in init:
        for t in w0:
            mac.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return mac.hexdigest()[:32]


def record_mib(spec: StateSpec, tokens: int) -> float:
    """MiB of one step's bindings K and V (every layer): the bulk of a write record."""
    return 2 * spec.layers * spec.heads * tokens * spec.head_dim * spec.itemsize / (1 << 20)


class WriteReplay:
    """The policy's write, as a replay of records (W0 and ρ copied at construction).

    ``threads``: the fused kernel's worker threads for a replay (default: every CPU this process
    may run on, ``usable_cpus``). A restore is rare and stands between a failover and the
    episode's next Act, so it may take the cores the serving threads leave; the kernel's tasks
    are whole (layer, episode, head) writes, so the bits do not depend on the count. The torch
    path replays with torch's intra-op threads."""

    def __init__(self, policy: T2MemPolicy, threads: int | None = None) -> None:
        if threads is not None and threads < 1:
            raise ValueError(f"threads: expected >= 1, got {threads}")
        self.threads = usable_cpus() if threads is None else threads
        self.device = policy.device
        self.adaptive = policy.cfg.memory.adaptive
        rho = torch.stack([m.rho.detach() for m in policy.interface.memory]).float()
        init = [w0.map(lambda t: t.detach().clone()) for w0 in policy.init_states()]
        self.writer = writer_digest(init, rho, self.adaptive)
        self._rho = {d: rho.to(d) for d in {torch.device("cpu"), self.device}}
        self._init = {d: [w0.map(lambda t, d=d: t.to(d)) for w0 in init] for d in self._rho}
        self._tokens = policy.cfg.memory.num_tokens
        self.fused_here = cpu_write.available()
        self.other_kernel = 0  # records replayed by another path than the recorded one

    def fresh(self) -> list[FastState]:
        """W0, one copy per layer (fields [1,...], CPU): the state a reset record stands for."""
        return [w0.map(torch.clone) for w0 in self._init[torch.device("cpu")]]

    def apply(
        self, states: list[FastState], keys: Sequence[torch.Tensor], values: Sequence[torch.Tensor], path: str
    ) -> list[FastState]:
        """One recorded write on ``states`` (B = 1) by ``path`` where it can run here; returns the
        written states (on the device the path runs on)."""
        if path == "fused" and not self.fused_here:
            path = "torch"
            self.other_kernel += 1
        device = torch.device("cpu") if path == "fused" else self.device
        states = [s.map(lambda t: t.to(device)) for s in states]
        keys = [k.to(device) for k in keys]
        values = [v.to(device) for v in values]
        rho = list(self._rho[device].unbind(0))
        with torch.no_grad():
            dispatch.write_on_path(
                path, states, self._init[device], keys, values, rho,
                adaptive=self.adaptive, mask=None, threads=self.threads,
            )  # fmt: skip
        return states

    def rebuild(
        self,
        spec: StateSpec,
        base: bytes,
        log: Iterable[bytes],
        *,
        key: bytes | None,
        check_reply: ReplyCheck | None,
    ) -> Snapshot:
        """The episode as its base plus ``log`` leave it (CPU states); ``log`` is consumed in
        order, one record at a time (records may still be arriving). ``SnapshotMismatch`` /
        ``InvalidSnapshot`` (naming the base or the record) if any part is refused."""
        snapshot = self._base(spec, base, key, check_reply)
        states, next_step = snapshot.states, snapshot.next_step
        reply, writes_enabled = snapshot.reply, snapshot.writes_enabled
        for i, data in enumerate(log):
            try:
                record = decode_record(spec, self.writer, data, key=key, check_reply=check_reply)
            except InvalidSnapshot as exc:
                (part, expected, got) = exc.differences[0]
                raise InvalidSnapshot(f"log[{i}].{part}", str(expected), str(got)) from None
            if record.kind != "step" or record.next_step != next_step + 1:
                got = f"a {record.kind} record to step {record.next_step}"
                raise InvalidSnapshot(f"log[{i}]", f"the record of step {next_step}", got)
            if record.keys is not None and record.values is not None:
                states = self.apply(states, record.keys, record.values, record.path)
            next_step, reply, writes_enabled = record.next_step, record.reply, record.writes_enabled
        states = [s.map(lambda t: t.to("cpu")) for s in states]
        _check_finite(states)
        return dataclasses.replace(
            snapshot, states=states, next_step=next_step, reply=reply, writes_enabled=writes_enabled
        )

    def _base(
        self, spec: StateSpec, base: bytes, key: bytes | None, check_reply: ReplyCheck | None
    ) -> Snapshot:
        """The stored base decoded: a snapshot, or a reset record (W0 and its protocol data)."""
        if record_format(base) != RECORD_FORMAT:
            return decode_snapshot(spec, base, key=key, check_reply=check_reply)
        reset = decode_record(spec, self.writer, base, key=key, check_reply=check_reply)
        if reset.kind != "reset":
            raise InvalidSnapshot("base", "a snapshot or a reset record", f"a {reset.kind} record")
        return Snapshot(self.fresh(), reset.next_step, reset.reply, reset.writes_enabled, reset.principal)

    def path_here(self, states: Sequence[FastState], keys: Sequence[torch.Tensor]) -> str:
        """The path a record of the fused kernel replays by here, for these states and bindings:
        ``fused`` where the kernel runs and takes them, else ``torch``."""
        with torch.no_grad():  # as a replay runs (the kernel takes no autograd inputs)
            return "fused" if self.fused_here and cpu_write.supports(states, keys) else "torch"

    def measure_ms(self, repeats: int = 3) -> float:
        """Median ms of one replayed write (B = 1, the path B = 1 serves here) on synthetic inputs
        of the model's shapes: what each record costs a restore."""
        init = self._init[torch.device("cpu")]
        first, keys, values = dispatch.synthetic_inputs(init, self._tokens, 1)
        path = self.path_here(first, keys)
        times = []
        for _ in range(repeats + 1):
            # the same first write each time: writing the same bindings again and again drives the
            # state to a fixed point whose tiny gradients (subnormal floats) no real log has
            states = [s.map(torch.clone) for s in first]
            started = time.perf_counter()
            self.apply(states, keys, values, path)
            times.append((time.perf_counter() - started) * 1e3)
        return statistics.median(times[1:])


def _check_finite(states: Sequence[FastState]) -> None:
    for layer, state in enumerate(states):
        for name, t in zip(FastState._fields, state):
            if not bool(torch.isfinite(t).all()):
                raise InvalidSnapshot(f"layers.{layer}.{name}", "finite values after the log", "non-finite")
