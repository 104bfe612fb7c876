"""Retry policy: backoff delays, which errors are retried, how many calls are made."""

from __future__ import annotations

import random

import pytest

from t2mem_client.errors import (
    DeadlineExceeded,
    InvalidArgument,
    Overloaded,
    T2MemError,
    Unavailable,
    WrongStep,
)
from t2mem_client.retry import RetryPolicy, call_with_retries


def test_delays_double_up_to_the_cap_without_jitter() -> None:
    policy = RetryPolicy(retries=6, base_s=0.1, max_s=1.0, jitter=0.0)
    assert list(policy.delays()) == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.0, 1.0])


def test_jitter_only_shortens_delays() -> None:
    policy = RetryPolicy(retries=5, base_s=0.1, max_s=1.0, jitter=0.5)
    full = list(RetryPolicy(retries=5, base_s=0.1, max_s=1.0, jitter=0.0).delays())
    jittered = list(policy.delays(random.Random(0)))
    assert all(f / 2 <= j <= f for f, j in zip(full, jittered, strict=True))
    assert jittered != full


class Flaky:
    """Fails with ``errors`` in turn, then returns ``"ok"``."""

    def __init__(self, *errors: T2MemError) -> None:
        self.errors = list(errors)
        self.calls = 0

    def __call__(self) -> str:
        self.calls += 1
        if self.errors:
            raise self.errors.pop(0)
        return "ok"


def test_transport_failures_are_retried_until_success() -> None:
    slept: list[float] = []
    seen: list[tuple[int, str]] = []
    call = Flaky(Unavailable("connection reset"), DeadlineExceeded("deadline"))
    result = call_with_retries(
        call,
        RetryPolicy(retries=3, jitter=0.0),
        sleep=slept.append,
        on_retry=lambda n, e: seen.append((n, e.code)),
    )
    assert result == "ok"
    assert call.calls == 3
    assert slept == pytest.approx([0.05, 0.1])
    assert seen == [(1, "unavailable"), (2, "deadline_exceeded")]


def test_the_last_error_surfaces_when_retries_run_out() -> None:
    call = Flaky(*(Unavailable(f"down {i}") for i in range(5)))
    with pytest.raises(Unavailable, match="down 2") as info:
        call_with_retries(call, RetryPolicy(retries=2), sleep=lambda s: None)
    assert call.calls == 3
    assert info.value.attempts == 3


@pytest.mark.parametrize("error", [InvalidArgument("state: bad"), WrongStep("step: expected 3, got 5")])
def test_protocol_errors_are_not_retried(error: T2MemError) -> None:
    call = Flaky(error)
    with pytest.raises(type(error)):
        call_with_retries(call, RetryPolicy(retries=3), sleep=lambda s: None)
    assert call.calls == 1


def test_zero_retries_calls_once() -> None:
    call = Flaky(Unavailable("down"))
    with pytest.raises(Unavailable):
        call_with_retries(call, RetryPolicy(retries=0), sleep=lambda s: None)
    assert call.calls == 1


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"retries": -1}, "retries"), ({"base_s": 1.0, "max_s": 0.5}, "base_s"), ({"jitter": 2.0}, "jitter")],
)
def test_policy_names_the_bad_field(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        RetryPolicy(**kwargs)


def test_retry_after_hint_lengthens_the_wait_up_to_the_cap() -> None:
    slept: list[float] = []
    call = Flaky(Overloaded("queue full", retry_after_s=1.0), Overloaded("queue full", retry_after_s=60.0))
    policy = RetryPolicy(retries=2, base_s=0.05, max_s=2.0, jitter=0.0)
    assert call_with_retries(call, policy, sleep=slept.append) == "ok"
    assert slept == pytest.approx([1.0, 2.0])
