"""Act batches' torch threads, chosen by measurement while serving (``t2mem_server.act_threads``).

The chooser is plain data and is tested with made-up timings (no model, no clock); a live
``t2mem-serve`` shows the choice wired in: its Act batches of one row run on both thread counts
while it measures them, then on the one it reports in ``t2mem_act_threads`` and its log.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from t2mem_server.act_threads import ActThreads, class_label, size_class
from t2mem_server.engine import EngineConfig

SLOW, FAST = 0.030, 0.020  # seconds per row


def _run(chooser: ActThreads, rows: int, per_row: dict[int, float], batches: int) -> list[int]:
    """Run ``batches`` batches of ``rows`` at ``per_row`` seconds per row; the threads of each."""
    ran = []
    for _ in range(batches):
        threads = chooser.choose(rows)
        ran.append(threads)
        chooser.record(rows, threads, per_row[threads] * rows)
    return ran


@pytest.mark.parametrize(
    "rows, k, label", [(1, 0, "1"), (2, 1, "2"), (3, 2, "3-4"), (4, 2, "3-4"), (5, 3, "5-8"), (16, 4, "9-16")]
)
def test_size_classes(rows, k, label):
    assert size_class(rows) == k and class_label(k) == label


def test_the_options_alternate_until_enough_ratios_then_the_faster_runs():
    chooser = ActThreads(1, 2, probes=3)
    assert _run(chooser, 8, {1: SLOW, 2: FAST}, 5) == [1, 2, 1, 2, 1]  # 3 sandwiches: 2, 1, 2 inside
    assert chooser.chosen() == {"5-8": 2}
    assert _run(chooser, 8, {1: SLOW, 2: FAST}, 10) == [2] * 10


def test_the_first_choice_takes_seven_sandwiches_so_one_noisy_batch_cannot_make_it():
    """By default a class alternates for 9 batches (7 sandwiches) before choosing: a single batch
    on two threads slowed 3x (a neighbour's burst) among 8 where two threads are faster leaves
    the choice at two threads; with 3 probes it made the class choose one thread."""

    def first_choice(probes: int) -> tuple[list[int], dict[str, int]]:
        chooser, ran, two = ActThreads(1, 2, probes=probes) if probes else ActThreads(1, 2), [], 0
        while not chooser.chosen():
            threads = chooser.choose(8)
            ran.append(threads)
            two += threads == 2
            slow = 3.0 if threads == 2 and two == 1 else 1.0
            chooser.record(8, threads, 8 * slow * (SLOW if threads == 1 else FAST))
        return ran, chooser.chosen()

    ran, chosen = first_choice(0)
    assert ran == [1, 2] * 4 + [1] and chosen == {"5-8": 2}
    assert first_choice(3) == ([1, 2, 1, 2, 1], {"5-8": 1})


def test_sandwiches_cancel_a_drifting_machine():
    """Every batch 1.5x slower than the one before: whichever option runs later looks slower by its
    own timings; against the geometric mean of the batches around it, the true 2/3 shows."""
    chooser, clock = ActThreads(1, 2, probes=3), [1.0]
    for _ in range(5):
        threads = chooser.choose(8)
        clock[0] *= 1.5
        chooser.record(8, threads, 8 * clock[0] * (SLOW if threads == 1 else FAST))
    assert chooser.chosen() == {"5-8": 2}
    assert chooser._classes[3].ratios == pytest.approx([FAST / SLOW] * 3)


def test_more_threads_need_the_gain_and_a_choice_holds_in_between():
    n = ActThreads(1, 2).probes + 2  # batches to the first choice
    assert _run(chooser := ActThreads(1, 2), 4, {1: 0.050, 2: 0.047}, n) and chooser.chosen() == {"3-4": 1}
    assert _run(chooser := ActThreads(1, 2), 4, {1: 0.050, 2: 0.044}, n) and chooser.chosen() == {"3-4": 2}
    assert _run(chooser := ActThreads(1, 2), 4, {1: FAST, 2: SLOW}, n) and chooser.chosen() == {"3-4": 1}
    # chosen at a 0.8 ratio; the load moves it to 0.95: 2 threads stay; past 1: back to 1 thread
    chooser = ActThreads(1, 2, probes=1, window=1, reprobe_every=2, reprobe_max=2)
    _run(chooser, 8, {1: 0.050, 2: 0.040}, 3)
    assert chooser.chosen() == {"5-8": 2}
    _run(chooser, 8, {1: 0.050, 2: 0.0475}, 8)
    assert chooser.chosen() == {"5-8": 2}
    _run(chooser, 8, {1: 0.050, 2: 0.051}, 4)
    assert chooser.chosen() == {"5-8": 1}


def test_size_classes_choose_apart_and_compare_time_per_row():
    chooser = ActThreads(1, 2, probes=3)
    _run(chooser, 3, {1: FAST, 2: SLOW}, 5)
    _run(chooser, 6, {1: SLOW, 2: FAST}, 5)
    assert chooser.chosen() == {"3-4": 1, "5-8": 2}
    assert chooser.choose(8) == 2 and chooser.choose(4) == 1
    # below from_rows: always the fewer threads, nothing measured
    assert _run(chooser, 2, {1: SLOW, 2: FAST}, 6) == [1] * 6 and chooser.record(1, 2, 0.1) is None
    assert "2" not in chooser.chosen() and "1" not in chooser.chosen()
    assert _run(ActThreads(1, 2, probes=3, from_rows=1), 1, {1: SLOW, 2: FAST}, 5) == [1, 2, 1, 2, 1]
    # batches of 5 and 8 rows compare by time per row: 2 threads at 5 rows stay the faster
    chooser = ActThreads(1, 2, probes=3)
    for rows in (8, 5, 8, 5, 8):
        threads = chooser.choose(rows)
        chooser.record(rows, threads, rows * (SLOW if threads == 1 else FAST))
    assert chooser.chosen() == {"5-8": 2}


def test_a_reprobe_every_n_batches_follows_a_changed_load():
    chooser = ActThreads(1, 2, probes=1, window=1, reprobe_every=4, reprobe_max=4)
    _run(chooser, 8, {1: SLOW, 2: FAST}, 3)
    assert chooser.chosen() == {"5-8": 2}
    assert _run(chooser, 8, {1: SLOW, 2: FAST}, 8) == [2, 2, 2, 1, 2, 2, 2, 1]  # one batch in four
    # the load changes: one thread is now the faster; the next re-probe's sandwich sees it
    choices = []
    for _ in range(5):
        threads = chooser.choose(8)
        choices.append(chooser.record(8, threads, 8 * (0.010 if threads == 1 else FAST)))
    choice = next(c for c in choices if c is not None)
    assert (choice.rows, choice.threads, choice.fewer, choice.more) == ("5-8", 1, 1, 2)
    assert choice.ratio == pytest.approx(2.0) and "1 torch threads" in str(choice)
    assert _run(chooser, 8, {1: 0.010, 2: FAST}, 3) == [1, 1, 1]


def test_reprobes_back_off_while_the_choice_holds_and_restart_when_it_changes():
    """Re-probes 4, 8, 16, then every 16 batches while two threads stay faster; once one thread is
    the faster, the new choice re-probes 4 batches later again."""
    chooser = ActThreads(1, 2, probes=1, window=1, reprobe_every=4, reprobe_max=16)
    _run(chooser, 8, {1: SLOW, 2: FAST}, 3)
    assert chooser.chosen() == {"5-8": 2}
    ran = _run(chooser, 8, {1: SLOW, 2: FAST}, 60)
    assert [i + 1 for i, t in enumerate(ran) if t == 1] == [4, 12, 28, 44, 60]
    assert chooser.chosen() == {"5-8": 2}
    # one thread is now the faster: the re-probe 16 batches on, its sandwich's closing batch
    # brings the choice, then re-probes 4 and 8 batches after it
    ran = _run(chooser, 8, {1: 0.010, 2: FAST}, 30)
    assert chooser.chosen() == {"5-8": 1}
    assert [i + 1 for i, t in enumerate(ran) if t == 1][:1] == [16] and ran[16] == 2
    assert [i + 1 for i, t in enumerate(ran[17:], 17) if t == 2] == [21, 29]


def test_a_reprobe_that_points_away_brings_the_next_one_soon():
    """Re-probes back off to every 16 batches while they agree; once one thread is the faster, the
    first re-probe that sees it (16 batches on) brings the next 4 batches on, and that one's
    ratio turns the median of the 3-ratio window: the choice follows after 20 batches, not 32."""
    chooser = ActThreads(1, 2, probes=1, window=3, reprobe_every=4, reprobe_max=16)
    _run(chooser, 8, {1: SLOW, 2: FAST}, 3)
    _run(chooser, 8, {1: SLOW, 2: FAST}, 44)  # re-probes at 4, 12, 28, 44: the interval is 16
    assert chooser.chosen() == {"5-8": 2} and chooser._classes[3].interval == 16
    ran = _run(chooser, 8, {1: 0.010, 2: FAST}, 22)
    assert [i + 1 for i, t in enumerate(ran[:21]) if t == 1] == [16, 20]
    assert chooser.chosen() == {"5-8": 1} and ran[21] == 1


def test_one_option_is_no_choice():
    for chooser in (ActThreads(1, 1), ActThreads(2, None), ActThreads(2, 1)):
        assert chooser.options == (chooser.fewer,) and chooser.choose(8) == chooser.fewer
        assert chooser.record(8, 5, 1.0) is None and chooser.chosen() == {}
    assert ActThreads(1, 4).options == (1, 4)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ActThreads(0),
        lambda: ActThreads(1, 0),
        lambda: ActThreads(1, 2, probes=0),
        lambda: ActThreads(1, 2, from_rows=0),
        lambda: ActThreads(1, 2, probes=4, window=3),
        lambda: ActThreads(1, 2, gain=1.0),
        lambda: ActThreads(1, 2, reprobe_every=0),
        lambda: ActThreads(1, 2, reprobe_every=8, reprobe_max=4),
        lambda: ActThreads(1, 2).record(1, 3, 0.1),
        lambda: ActThreads(1, 2).record(1, 1, float("nan")),
        lambda: size_class(0),
        lambda: EngineConfig(act_threads=0),
    ],
)
def test_bad_arguments_are_refused(make):
    with pytest.raises(ValueError):
        make()


def test_a_live_server_measures_batches_of_three_or_more_then_keeps_one(
    serve, connect, make_obs, metric_value
):
    """4 robots at once (a batch waits up to 200 ms for more): batches of 4 rows alternate 1 and 2
    threads, then the server reports its choice; the lone Reset/Act batches of 1 row never choose."""
    server = serve("--act-threads", "2", "--max-queue-delay-ms", "200")  # the fixture's --threads 1

    def robot(i: int) -> None:
        client = connect(server, "grpc")
        try:
            client.reset(f"ep{i}")
            for step in range(24):  # the default probes take 9 batches of 3-4 rows
                client.act(f"ep{i}", step, make_obs(step), write=True)
        finally:
            client.close()

    with ThreadPoolExecutor(4) as pool:
        list(pool.map(robot, range(4)))
    text = httpx.get(server.http_url + "/metrics", timeout=30).text
    assert metric_value(text, 't2mem_act_threads{rows="3-4"}') in (1.0, 2.0)
    assert 't2mem_act_threads{rows="1"}' not in text
    out = server.output_when(lambda out: "Act batches of 3-4 rows:" in out)  # logged after the replies
    assert "median of sandwiched batches" in out
    server.terminate()


def test_a_bad_act_threads_flag_is_refused():
    from t2mem_server import cli

    with pytest.raises(SystemExit):
        cli.parse_args(["--act-threads", "0"])
