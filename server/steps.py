"""The step runner: runs a batch plan (``t2mem_server.plan``) on the model, in four parts.

1. ``prepare(plan)``: the replays and failures are answered; every new step's observation is
   prepared (one that fails is answered with its error); the rows' states are gathered
   (``StateBatch``: zero-copy when the slots are consecutive), acts first.
2. ``act(batch)``: the acts' actions, with W held fixed, answered at once: nothing else is done
   between the model and them.
3. ``observe(batch)``: the observes read-then-write in place, their steps committed, answered.
4. ``update(acted)``: once the event loop has taken the act replies (at most
   ``HANDOFF_WAIT_S``: the Python set-up below would otherwise hold the GIL while the loop
   encodes and sends them), each act reply is cached (``ReplyCache.pack``), the steps of acts
   without a write are committed, the scheduled writes land in place, their steps committed.

So an Act's write is off its reply's path, and a failed request changes nothing in its session:
a step is committed, with its cached reply, only after its state is stored. What the model
computed is checked before it is kept (``t2mem_server.output_checks``): an Act with non-finite
actions is answered ``out_of_range`` and writes nothing; a write is kept only once its rows are
in the state range (their states are kept before it, ``StateBatch.keep``, and put back when a
row leaves the range or the write raises); a refused Observe is answered ``out_of_range``, a
refused Act's write (its reply already sent) leaves its step uncommitted and the episode's
``pending_error`` for its next step call. (Words: a step is
*committed*, ``Session.commit``: the episode's next step and cached reply; a write *lands*:
``policy.commit_write`` computes it in place, ``StateBatch.commit`` stores the written rows in
their slots when the batch's states were staged.)

Fixed noise: an Act with ``noise_seed`` uses ``seeded_noise(seed, horizon, action_pad_dim)``
(documented in protos/README.md), so batched and unbatched runs are comparable.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch

from t2mem.memory import FastState
from t2mem.observation import Observation
from t2mem.policy import PendingWrite, T2MemPolicy
from t2mem.timing import StageTimer
from t2mem_protos.messages import TIMING_FIELDS, ActReply, ObserveReply
from t2mem_server.act_threads import ActThreads, Choice
from t2mem_server.hooks import LOCAL, NO_METRICS, AnnouncedWrite, EngineMetrics, Replica
from t2mem_server.output_checks import actions_error, non_finite_rows, write_error
from t2mem_server.plan import BatchPlan, Row
from t2mem_server.profiling import region
from t2mem_server.replies import ReplyCache
from t2mem_sessions import Batcher, StateBatch
from t2mem_sessions.spec import in_range

log = logging.getLogger("t2mem.engine")

HANDOFF_WAIT_S = 0.002  # an Act's write waits at most this long for the event loop to take its reply
_STAGES = frozenset(TIMING_FIELDS)

Prepared = list[tuple[Row, Observation]]


def seeded_noise(
    seed: int, horizon: int, action_pad_dim: int, out: torch.Tensor | None = None
) -> torch.Tensor:
    """The initial noise of an Act with ``noise_seed``: float32 [horizon, action_pad_dim] on the CPU."""
    generator = torch.Generator(device="cpu").manual_seed(seed)
    return torch.randn((horizon, action_pad_dim), generator=generator, out=out)


@dataclass
class Batch:
    """The model's batch of a plan: the prepared act and observe rows, their observations and
    states (acts first), gathered by ``prepare``."""

    acts: Prepared = field(default_factory=list)
    observes: Prepared = field(default_factory=list)
    obs: Observation | None = None
    states: StateBatch | None = None


@dataclass
class Acted:
    """What ``act`` leaves to ``update``: the answered acts (by batch row), who writes, the
    pending write."""

    replies: list[tuple[int, Row, ActReply]] = field(default_factory=list)  # (batch row, row, reply)
    writes: list[bool] = field(default_factory=list)  # per act row: its write is scheduled
    pending: PendingWrite | None = None
    states: StateBatch | None = None


class StepRunner:
    """Runs the plans of one engine's worker thread (which owns the model and the held sessions).
    ``act`` and ``observe`` are the engine entries of the step calls (``CallSpec.entry``)."""

    def __init__(
        self,
        policy: T2MemPolicy,
        replies: ReplyCache,
        batcher: Batcher,
        *,
        replica: Replica = LOCAL,
        metrics: EngineMetrics = NO_METRICS,
        sync: bool = False,
        act_threads: int | None = None,
    ) -> None:
        self.policy = policy
        self.replies = replies
        self._batcher = batcher
        self._replica = replica
        self._metrics = metrics
        self._sync = sync
        most = act_threads if policy.device.type == "cpu" else None  # Act threads up to this many
        self.act_threads = ActThreads(torch.get_num_threads(), most)
        self._generator = torch.Generator(device="cpu").manual_seed(int.from_bytes(os.urandom(8), "little"))

    def prepare(self, plan: BatchPlan) -> Batch:
        """Answer the plan's replays and failures; the model inputs of its acts and observes (a row
        whose observation fails is answered with its error), their states gathered."""
        self._answer_known(plan)
        timer = StageTimer(self._sync, self.policy.device)
        with region("t2mem.prepare"), timer.stage("prepare"):
            batch = Batch(self._prepared(plan.acts), self._prepared(plan.observes))
        rows = batch.acts + batch.observes
        for row, _ in rows:
            row.work.timings["prepare_ms"] = timer.ms["prepare"]
        if rows:
            batch.obs = Observation.cat([o for _, o in rows])
            batch.states = self._batcher.gather([row.session for row, _ in rows])
        return batch

    def act(self, batch: Batch) -> Acted:
        """Actions of the act rows (W held fixed), each reply sent at once; their writes pending."""
        acts, na = batch.acts, len(batch.acts)
        if not acts:
            return Acted()
        writes = [row.work.request.write and self._writes(row) for row, _ in acts]
        mask = torch.tensor(writes, dtype=torch.bool) if any(writes) else False
        with region("t2mem.act"), chosen_threads(self.act_threads, na, self._chosen):
            res = self.policy.act(
                batch.obs.rows(slice(0, na)),
                batch.states.rows(0, na),
                noise=self._noise(acts),
                write=mask,
                sync=self._sync,
            )
        refused = self._refuse_non_finite(acts, res.actions)
        pending = res.pending
        if refused and pending is not None:  # a refused Act writes nothing
            writes = [w and i not in refused for i, w in enumerate(writes)]
            pending.mask = torch.tensor(writes, dtype=torch.bool, device=self.policy.device)
            pending = pending if any(writes) else None
        replies = self._answer_acts(acts, res.actions, res.timings, writes, refused)
        return Acted(replies, writes, pending, batch.states)

    def observe(self, batch: Batch) -> None:
        """Read-then-write of the observe rows (after the act rows in the batch); steps committed,
        replies sent. A failure fails these rows only (the acts' writes still land)."""
        rows, start = batch.observes, len(batch.acts)
        if not rows:
            return
        writes = [self._writes(row) for row, _ in rows]
        written = [start + i for i, wrote in enumerate(writes) if wrote]
        try:
            with region("t2mem.observe"), _undone_on_error(batch.states, written):
                res = self.policy.observe(
                    batch.obs.rows(slice(start, None)),
                    batch.states.rows(start, start + len(rows)),
                    mask=torch.tensor(writes, dtype=torch.bool),
                    in_place=True,
                    sync=self._sync,
                )
                refused = self._refuse_out_of_range(batch.states, written)
                batch.states.commit([r for r in written if r not in refused])
            kept = [(i, row) for i, (row, _) in enumerate(rows) if writes[i] and start + i not in refused]
            if res.bindings is not None and kept:
                self._report_writes(kept, *res.bindings, states=res.states)
            self._answer_observes(rows, res.timings, writes, {r - start: m for r, m in refused.items()})
        except Exception as exc:
            for row, _ in rows:
                if not row.work.settled:
                    row.work.fail(exc)

    def update(self, acted: Acted) -> None:
        """Cache the act replies, land the writes, commit the steps (module docstring)."""
        if not acted.replies:
            return
        deadline = time.perf_counter() + HANDOFF_WAIT_S
        for _, row, _ in acted.replies:
            row.work.taken.wait(max(0.0, deadline - time.perf_counter()))
        cached = [self.replies.pack(row.work.call, reply) for _, row, reply in acted.replies]
        for (i, row, _), entry in zip(acted.replies, cached):
            if not acted.writes[i]:
                row.session.commit(row.work.request.step, entry)
        if acted.pending is None:
            return
        written = [i for i, wrote in enumerate(acted.writes) if wrote]
        self._announce_writes(acted, cached)
        with region("t2mem.write"), _undone_on_error(acted.states, written):
            res = self.policy.commit_write(acted.pending, in_place=True, sync=self._sync)
            refused = self._refuse_out_of_range(acted.states, written)
            acted.states.commit([i for i in written if i not in refused])
        self._metrics.observe_stage("act", "write", res.timings["write"] / 1e3)
        pending = acted.pending
        kept = [(i, row) for i, row, _ in acted.replies if acted.writes[i] and i not in refused]
        if pending.keys and kept:
            self._report_writes(kept, pending.keys, pending.values, states=pending.states)
        for (i, row, _), entry in zip(acted.replies, cached):
            if i in refused:  # answered already: its episode's next step call learns it
                work = row.work
                row.session.pending_error = write_error(work.episode_id, work.request.step, "act", refused[i])
            elif acted.writes[i]:
                row.session.commit(row.work.request.step, entry)

    # -- parts ------------------------------------------------------------------------------------

    def _announce_writes(self, acted: Acted, cached: Sequence[object]) -> None:
        """Tell the replica of each answered act's write about to run, with the reply its step is
        to be committed with (its record may travel to the store while the write runs)."""
        pending = acted.pending
        if pending is None or not pending.keys:
            return
        path = self.policy.write_path(pending.states, pending.keys)
        for (i, row, _), entry in zip(acted.replies, cached):
            if acted.writes[i]:
                keys, values = [k[i : i + 1] for k in pending.keys], [v[i : i + 1] for v in pending.values]
                write = AnnouncedWrite(
                    row.work.request.step + 1, entry, row.session.writes_enabled, keys, values, path
                )
                self._replica.writing(row.work.episode_id, write)

    def _report_writes(
        self,
        written: Sequence[tuple[int, Row]],
        keys: Sequence[torch.Tensor],
        values: Sequence[torch.Tensor],
        *,
        states: Sequence[FastState],
    ) -> None:
        """Tell the replica the bindings ([1,H,N,d] views per layer of row ``i`` of ``keys`` and
        ``values``) of each written (i, row) and the write path; rows whose write was refused and
        undone are not among them."""
        path = self.policy.write_path(states, keys)
        for i, row in written:
            self._replica.wrote(
                row.work.episode_id, [k[i : i + 1] for k in keys], [v[i : i + 1] for v in values], path
            )

    def _chosen(self, choice: Choice) -> None:
        self._metrics.set_act_threads(choice.rows, choice.threads)
        log.info("%s", choice)

    def _writes(self, row: Row) -> bool:
        """Whether the row's observation is written: the episode's writes are enabled and the model
        has a memory (with ``memory="off"``, pi0.5, nothing is ever written)."""
        return self.policy.memory_on and row.session.writes_enabled

    def _refuse_non_finite(self, acts: Prepared, actions: torch.Tensor) -> dict[int, tuple[int, int]]:
        """Fail the acts whose actions are not finite (``out_of_range``); their rows -> counts."""
        refused = non_finite_rows(actions)
        for i, counts in refused.items():
            work = acts[i][0].work
            work.fail(actions_error(work.episode_id, work.request.step, counts, actions[i].numel()))
        return refused

    @staticmethod
    def _refuse_out_of_range(states: StateBatch, written: list[int]) -> dict[int, float]:
        """The written rows whose state left the range (row -> largest magnitude), put back as they
        were before the write (``StateBatch.undo``)."""
        refused = {
            row: magnitude
            for row, magnitude in zip(written, states.magnitudes(written))
            if not in_range(magnitude)
        }
        states.undo(list(refused))
        return refused

    def _answer_known(self, plan: BatchPlan) -> None:
        """Repeats from the reply cache (``wrong_step`` if the step was the other call); failures;
        the pending errors of episodes (each answered once, then cleared)."""
        for row in plan.replays:
            work = row.work
            try:
                work.answer(self.replies.replay(work.call, work.request, row.session, work.timings))
            except Exception as exc:
                work.fail(exc)
        for work, error in plan.failures:
            work.fail(error)
        for row in plan.pending:
            error, row.session.pending_error = row.session.pending_error, None
            row.work.fail(error)

    def _prepared(self, rows: Sequence[Row]) -> Prepared:
        kept = []
        for row in rows:
            obs = row.work.request.observation
            try:
                kept.append((row, self.policy.prepare_checked([obs], [obs.token_ids])))
            except Exception as exc:
                row.work.fail(exc)
        return kept

    def _noise(self, acts: Prepared) -> torch.Tensor:
        """[B, horizon, action_pad_dim] float32: each row's seeded noise, or the runner's draw."""
        cfg = self.policy.cfg
        noise = torch.empty(len(acts), cfg.horizon, cfg.action_pad_dim)
        for i, (row, _) in enumerate(acts):
            seed = row.work.request.noise_seed
            if seed is None:
                torch.randn((cfg.horizon, cfg.action_pad_dim), generator=self._generator, out=noise[i])
            else:
                seeded_noise(seed, cfg.horizon, cfg.action_pad_dim, out=noise[i])
        return noise

    def _answer_acts(
        self,
        acts: Prepared,
        actions: torch.Tensor,
        timings: dict[str, float],
        writes: list[bool],
        refused: dict[int, tuple[int, int]],
    ) -> list[tuple[int, Row, ActReply]]:
        """Each act's reply (actions [horizon, action_dim] float32), sent now (but the refused)."""
        out: np.ndarray = actions.detach().to("cpu", torch.float32).numpy()
        stages = _stage_ms(timings)
        answered = []
        for i, (row, _) in enumerate(acts):
            if i in refused:
                continue
            work, step = row.work, row.work.request.step
            work.timings.update(stages)
            work.timings["write_ms"] = 0.0  # the write lands after the reply
            reply = ActReply(work.episode_id, step, out[i].copy(), writes[i], False, work.timings)
            self._replica.step_answered(work.episode_id, step)  # its next call waits for the store
            work.answer(reply)
            answered.append((i, row, reply))
        return answered

    def _answer_observes(
        self, rows: Prepared, timings: dict[str, float], writes: list[bool], refused: dict[int, float]
    ) -> None:
        """Each observe's step committed with its cached reply, then the reply sent; the refused
        (row -> the largest magnitude its write gave) answered with ``out_of_range``."""
        stages = _stage_ms(timings)
        for i, ((row, _), wrote) in enumerate(zip(rows, writes)):
            work, step = row.work, row.work.request.step
            if i in refused:
                work.fail(write_error(work.episode_id, step, "observe", refused[i]))
                continue
            work.timings.update(stages)
            reply = ObserveReply(work.episode_id, step, wrote, False, work.timings)
            row.session.commit(step, self.replies.pack(work.call, reply))
            self._replica.step_answered(work.episode_id, step)
            work.answer(reply)


@contextmanager
def chosen_threads(chooser: ActThreads, rows: int, chosen: Callable[[Choice], None]) -> Iterator[None]:
    """Run the body (an Act batch of ``rows``) on the torch threads ``chooser`` picks, timed for it;
    ``chosen`` gets the size class's new choice when this batch changed it."""
    threads, before = chooser.choose(rows), torch.get_num_threads()
    if threads != before:
        torch.set_num_threads(threads)
    started = time.perf_counter()
    try:
        yield
    finally:
        if threads != before:
            torch.set_num_threads(before)
    choice = chooser.record(rows, threads, time.perf_counter() - started)
    if choice is not None:
        chosen(choice)


@contextmanager
def _undone_on_error(states: StateBatch, written: list[int]) -> Iterator[None]:
    """An in-place write of ``written`` rows inside the block: their states kept before it
    (``StateBatch.keep``) and put back if the block raises, so a failed write changes nothing."""
    states.keep(written)
    try:
        yield
    except BaseException:
        states.undo(written)
        raise


def _stage_ms(timings: dict[str, float]) -> dict[str, float]:
    """The model's stage timings (ms by stage name) as the reply's ``<stage>_ms`` timings."""
    return {key: ms for name, ms in timings.items() if (key := f"{name}_ms") in _STAGES}
