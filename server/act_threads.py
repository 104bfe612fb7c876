"""How many torch intra-op threads each Act batch runs on, chosen by measurement while serving.

An Act at batch 1 is mostly small kernels and Python: a second OpenMP thread gains little there,
and costs while the front-end threads want its core. A batch of 8 spends its time in matmuls,
attention and GELU that split across cores (in one process on a 2-core AMD EPYC Zen 3 with the
bundled tiny checkpoint, two threads took 0.96x the one-thread time at batch 1, 0.68-1.0x at
batch 8 from one 8-second window to the next). Which wins depends on the CPU, the model and the
load, so it is measured where it runs, between ``fewer`` threads (the server's ``--threads``) and
``more`` (``--act-threads``), for batches of at least ``from_rows`` rows (3). Smaller batches
always run on ``fewer``: what is measured is the Act's own time, and there the cost of more
threads falls on the threads around it (the front-ends, the OpenMP workers spinning after it).
Measured end to end with the threads fixed (bench-peers' gRPC and openpi-port robots back to
back, same 2-core AMD EPYC): 2 threads gave the p50 of 1 thread x1.19 at 1 robot, x1.05 at 2,
x0.90 at 4 and x0.80 at 8, while the Act's own time at batch 1 sometimes measured faster.

Batches are grouped by size class (1, 2, 3-4, 5-8, 9-16, ... rows). The machine's speed drifts
(other processes, the load), so a batch of one option is compared with the two batches of the
other option around it (the class's batches just before and after): its time per row over their
geometric mean cancels a steady drift. Each such sandwich gives a ratio, ``more``'s time per row
over ``fewer``'s. A class first alternates the two options (``probes`` ratios, 7: a first choice
that one noisy sandwich cannot make, at the cost of ``probes + 2`` batches, half on the slower
option), then runs ``more`` once the median of its latest ``window`` ratios is at most ``gain``,
goes back to ``fewer`` once it is at least 1, and keeps its choice in between. To follow a changed
load it runs the other option once (one more sandwich) ``reprobe_every`` batches after a choice.
A re-probe whose ratio agrees with the choice doubles the interval to the next, up to
``reprobe_max`` batches; one whose ratio points the other way (at least 1 against ``more``, at
most ``gain`` against ``fewer``) brings the next re-probe ``reprobe_every`` batches on, as does a
change of choice. A re-probe is a batch on the slower option, and a batch of 8 rows is 8 round
trips that share its time, and delays the batch after it: with 8 gRPC robots on the bundled
checkpoint (2-core AMD EPYC Zen 4; the load of ``t2mem_loadtest.call_tail``, when re-probes came
every 128 batches), the re-probe batch computed in 170 ms against a median of
104, and its round trips and the next batch's, queued behind it, were the slowest 12 of 1,152
calls (p99 1.56x the p50). One re-probe in 128 batches would put 0.8% of the round trips there, a
p99 set by re-probes; from 512 on, 0.2% or less. A changed load turns the choice once the median
of the window does: with a full window of 7 ratios, 4 re-probes that point the other way, the
first up to ``reprobe_max`` batches after the last re-probe, the next 3 512 batches apart: at 8
robots (9 batches a second) between about 4 and 10 minutes. Actions do not depend on the
threads, up to the traced denoise loop's split (below).

The caller switches with ``torch.set_num_threads`` around the batch (``t2mem_server.steps``).
That count is process-wide: torch gives each thread its count at the thread's first parallel op,
so a thread whose first op falls inside a batch on ``more`` threads keeps ``more`` (here only
the decode threads that resize large images run torch besides the engine's worker, and the traced
loop's workers, which set their own). With the traced denoise loop (``t2mem.traced``, the CPU
default) a batch on ``more`` threads also has its denoise rows split across ``more`` worker
threads of one thread each, so what is measured and chosen between is 1 thread against that
split: each row computed as a batch of its slice's size would compute it (FP32 matmuls may block
differently at another batch size, within 2e-5; bit for bit on the AMD EPYC above).

Plain data, no torch: ``choose(rows)`` says how many threads, ``record(rows, threads, seconds)``
takes the batch's time and returns the class's new ``Choice`` when it changed (the caller logs
it and sets the metric). One consumer, the engine's worker thread; not thread-safe.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, field

FROM_ROWS = 3  # smaller batches always run on ``fewer`` threads
PROBES = 7  # ratios before a class has a choice
REPROBE_EVERY = 512  # batches of a class from a choice to the first run of its other option
REPROBE_MAX = 4096  # the interval doubles each time a re-probe agrees with the choice, up to this
GAIN = 0.9  # more threads are chosen at a median ratio of at most this, left at 1 or more
WINDOW = 7  # the latest ratios of a class that its median is taken over


def size_class(rows: int) -> int:
    """Batches of 1 row are class 0, 2 rows class 1, 3-4 class 2, 5-8 class 3, ..."""
    if rows < 1:
        raise ValueError(f"rows: expected >= 1, got {rows}")
    return (rows - 1).bit_length()


def class_label(k: int) -> str:
    """The rows of size class ``k``: "1", "2", "3-4", "5-8", ..."""
    low, high = (2 ** (k - 1) + 1, 2**k) if k else (1, 1)
    return str(high) if low == high else f"{low}-{high}"


@dataclass(frozen=True)
class Choice:
    """A size class's threads, and the median ratio (``more``'s time per row over ``fewer``'s, from
    sandwiched batches) it was chosen by."""

    rows: str
    threads: int
    fewer: int
    more: int
    ratio: float

    def __str__(self) -> str:
        return (
            f"Act batches of {self.rows} rows: {self.threads} torch threads ({self.more} threads take "
            f"{self.ratio:.2f}x the time of {self.fewer}, median of sandwiched batches)"
        )


@dataclass
class _Class:
    ratios: deque[float]
    recent: deque[tuple[int, float]]  # the class's latest 3 batches: (threads, seconds per row)
    chosen: int | None = None
    since_probe: int = 0
    interval: int = REPROBE_EVERY  # batches from the last choice or re-probe to the next re-probe
    reprobing: bool = False  # a re-probe ran and its sandwich has not closed yet


@dataclass
class ActThreads:
    """See the module docstring. ``more`` None (or not above ``fewer``): always ``fewer``."""

    fewer: int
    more: int | None = None
    from_rows: int = FROM_ROWS
    probes: int = PROBES
    reprobe_every: int = REPROBE_EVERY
    reprobe_max: int = REPROBE_MAX
    gain: float = GAIN
    window: int = WINDOW
    _classes: dict[int, _Class] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.fewer < 1 or (self.more is not None and self.more < 1):
            raise ValueError(f"fewer, more: expected thread counts >= 1, got {self.fewer}, {self.more}")
        if (
            self.from_rows < 1
            or self.probes < 1
            or self.window < self.probes
            or self.reprobe_every < 1
            or self.reprobe_max < self.reprobe_every
            or not 0 < self.gain < 1
        ):
            raise ValueError(
                "expected from_rows >= 1, probes >= 1, window >= probes, reprobe_every >= 1, "
                f"reprobe_max >= reprobe_every, 0 < gain < 1; got {self.from_rows}, {self.probes}, "
                f"{self.window}, {self.reprobe_every}, {self.reprobe_max}, {self.gain}"
            )
        if self.more is not None and self.more <= self.fewer:
            self.more = None

    @property
    def options(self) -> tuple[int, ...]:
        return (self.fewer,) if self.more is None else (self.fewer, self.more)

    def choose(self, rows: int) -> int:
        """The threads a batch of ``rows`` runs on."""
        if self.more is None or rows < self.from_rows:
            return self.fewer
        c = self._class(rows)
        if c.chosen is None:  # probing: the other option than the class's last batch
            return self.more if c.recent and c.recent[-1][0] == self.fewer else self.fewer
        c.since_probe += 1
        if c.since_probe < c.interval:
            return c.chosen
        c.since_probe, c.reprobing = 0, True
        return self.fewer if c.chosen == self.more else self.more

    def record(self, rows: int, threads: int, seconds: float) -> Choice | None:
        """Take a batch's time; the class's new choice where this changed it, else None."""
        if self.more is None:
            return None
        if threads not in self.options or not seconds >= 0:
            raise ValueError(f"expected threads in {self.options} and seconds >= 0, got {threads}, {seconds}")
        if rows < self.from_rows:
            return None
        c = self._class(rows)
        c.recent.append((threads, seconds / rows))
        if len(c.recent) == 3:
            (before, t0), (middle, t1), (after, t2) = c.recent
            if before == after != middle and min(t0, t1, t2) > 0:
                around = math.sqrt(t0 * t2)
                c.ratios.append(t1 / around if middle == self.more else around / t1)
                if c.reprobing and middle != c.chosen:  # the re-probe's sandwich closed
                    c.interval, c.reprobing = self._next_interval(c, c.ratios[-1]), False
        if len(c.ratios) < self.probes:
            return None
        ratio = statistics.median(c.ratios)
        if ratio <= self.gain:
            best = self.more
        elif ratio >= 1.0 or c.chosen is None:
            best = self.fewer
        else:
            best = c.chosen
        if best == c.chosen:
            return None
        c.chosen, c.since_probe, c.interval, c.reprobing = best, 0, self.reprobe_every, False
        return Choice(class_label(size_class(rows)), best, self.fewer, self.more, ratio)

    def _next_interval(self, c: _Class, ratio: float) -> int:
        """Batches to the next re-probe after one that measured ``ratio``: back to
        ``reprobe_every`` where it points away from the choice, else twice the last interval."""
        away = ratio >= 1.0 if c.chosen == self.more else ratio <= self.gain
        return self.reprobe_every if away else min(2 * c.interval, self.reprobe_max)

    def chosen(self) -> dict[str, int]:
        """Each size class with a choice: its rows' label and threads."""
        return {class_label(k): c.chosen for k, c in sorted(self._classes.items()) if c.chosen is not None}

    def _class(self, rows: int) -> _Class:
        k = size_class(rows)
        if k not in self._classes:
            self._classes[k] = _Class(deque(maxlen=self.window), deque(maxlen=3), interval=self.reprobe_every)
        return self._classes[k]
