"""Idle TTL: off by default; an expired episode raises Expired on next use and its storage is freed."""

from __future__ import annotations

import pytest

from t2mem_protos.errors import ErrorCode
from t2mem_sessions import Expired, NotFound, Tier
from t2mem_sessions.spill import SPARE_FILES


def _use(store, episode_id):
    with store.use(episode_id) as session:
        return session.next_step


def test_no_ttl_by_default(make_store, fill, clock):
    store = make_store(device=1, clock=clock)
    fill(store, "a", 1.0)
    clock.advance(1e9)
    assert _use(store, "a") == 1
    assert store.expire_idle() == 0


def test_idle_episode_expires_on_next_use_and_frees_its_slot(make_store, fill, clock):
    store = make_store(device=1, ttl=10.0, clock=clock)
    fill(store, "a", 1.0)
    clock.advance(9.0)
    assert _use(store, "a") == 1  # used within the TTL: the idle time starts again
    clock.advance(10.5)
    with pytest.raises(Expired, match="expired after more than 10 s idle") as err:
        _use(store, "a")
    assert err.value.code is ErrorCode.EXPIRED
    stats = store.stats()
    assert stats["episodes"]["device"] == 0 and stats["expirations"] == 1
    with pytest.raises(Expired):
        _use(store, "a")  # still reported as expired, not as unknown
    fill(store, "b", 2.0)  # the freed slot is available (device=1, no host tier)


def test_reset_revives_an_expired_episode(make_store, fill, clock, init, read_state, states_equal):
    store = make_store(device=2, ttl=5.0, clock=clock)
    fill(store, "a", 1.0)
    clock.advance(6.0)
    with pytest.raises(Expired):
        _use(store, "a")
    store.reset("a")
    assert _use(store, "a") == 0
    assert states_equal(read_state(store, "a"), init)


def test_sweep_expires_idle_episodes_on_every_tier(make_store, fill, clock, tmp_path):
    store = make_store(device=1, host=1, disk=4, ttl=5.0, clock=clock)
    for i in range(4):
        fill(store, f"e{i}", float(i))
    assert store.tier_of("e0") is Tier.DISK and list((tmp_path / "spill").rglob("*.state"))
    clock.advance(3.0)
    _use(store, "e3")
    clock.advance(3.0)
    assert store.expire_idle() == 3
    assert len(store) == 1 and "e3" in store
    assert len(list((tmp_path / "spill").rglob("*.state"))) <= SPARE_FILES
    assert store.stats()["bytes"] == {"device": store.spec.nbytes, "host": 0, "disk": 0}
    with pytest.raises(Expired):
        _use(store, "e0")


def test_expiry_is_recognisable_for_the_retention_then_forgotten(make_store, fill, clock):
    store = make_store(device=1, ttl=5.0, clock=clock)  # retention: 10 TTLs (the default)
    fill(store, "a", 1.0)
    clock.advance(6.0)
    assert store.expire_idle() == 1
    for _ in range(9):  # 45 s after the expiry: far longer than one TTL, still "expired"
        clock.advance(5.0)
        store.expire_idle()
        with pytest.raises(Expired):
            _use(store, "a")
    clock.advance(5.5)
    store.expire_idle()
    with pytest.raises(NotFound):
        _use(store, "a")


def test_end_of_an_expired_episode_succeeds(make_store, fill, clock):
    store = make_store(device=1, ttl=5.0, clock=clock)
    fill(store, "a", 1.0)
    clock.advance(6.0)
    store.end("a")
    with pytest.raises(NotFound):
        _use(store, "a")


def test_eviction_reclaims_expired_episodes_first(make_store, fill, clock):
    store = make_store(device=1, host=1, ttl=5.0, clock=clock)
    fill(store, "a", 1.0)
    fill(store, "b", 2.0)
    clock.advance(6.0)
    fill(store, "c", 3.0)  # without the sweep this would need a disk tier
    assert len(store) == 1 and store.stats()["expirations"] == 2
