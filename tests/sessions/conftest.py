"""Shared fixtures of the session-store tests: a small state spec, W0 and a store factory."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
import torch

from t2mem.memory import FastState, init_state
from t2mem_sessions import SessionStore, StateSpec, StoreConfig

LAYERS, HEADS, HEAD_DIM, HIDDEN = 2, 2, 4, 8
FINGERPRINT = "cfg-test-1"


class FakeClock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def spec() -> StateSpec:
    return StateSpec(LAYERS, HEADS, HEAD_DIM, HIDDEN, fingerprint=FINGERPRINT)


@pytest.fixture
def init() -> list[FastState]:
    generator = torch.Generator().manual_seed(1234)
    return [init_state(HEADS, HEAD_DIM, HIDDEN, generator=generator) for _ in range(LAYERS)]


@pytest.fixture
def make_store(spec, init, tmp_path) -> Iterator[Callable[..., SessionStore]]:
    """``make_store(device=2, host=2, disk=4, ttl=None, clock=None)``: capacities in episodes."""
    stores = []

    def make(
        device: int = 2, host: int = 0, disk: int = 0, ttl: float | None = None, clock=None
    ) -> SessionStore:
        config = StoreConfig(
            max_sessions=device,
            host_bytes=(host + 1) * spec.nbytes if host else 0,  # + the transfer reserve
            disk_bytes=disk * spec.nbytes,
            spill_dir=tmp_path / "spill" if disk else None,
            idle_ttl_s=ttl,
        )
        kwargs = {"clock": clock} if clock is not None else {}
        store = SessionStore(spec, init, config, **kwargs)
        stores.append(store)
        return store

    yield make
    for store in stores:
        store.close()


def _fill(store: SessionStore, episode_id: str, value: float) -> None:
    """Reset ``episode_id`` and set every scalar of its state to ``value`` (as step 0)."""
    store.reset(episode_id)
    with store.use(episode_id) as session:
        for layer in session.state:
            for tensor in layer:
                tensor.fill_(value)
        session.commit(0, f"reply-{episode_id}".encode())


def _read_state(store: SessionStore, episode_id: str) -> list[FastState]:
    """A CPU copy of the episode's state."""
    with store.use(episode_id) as session:
        return [layer.map(lambda t: t.detach().to("cpu", copy=True)) for layer in session.state]


def _states_equal(a: list[FastState], b: list[FastState]) -> bool:
    """Bit-exact equality (NaN payloads and signed zeros included)."""
    return all(
        torch.equal(x.view(torch.int32), y.view(torch.int32)) for la, lb in zip(a, b) for x, y in zip(la, lb)
    )


# Helpers as fixtures (test modules are imported with --import-mode=importlib and cannot import conftest).


@pytest.fixture
def fill() -> Callable[[SessionStore, str, float], None]:
    return _fill


@pytest.fixture
def read_state() -> Callable[[SessionStore, str], list[FastState]]:
    return _read_state


@pytest.fixture
def states_equal() -> Callable[[list[FastState], list[FastState]], bool]:
    return _states_equal


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()
