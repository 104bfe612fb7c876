"""Idle TTL counts only time with no request in flight or queued; expiry stays recognisable, bounded.

Every test drives the store's injectable clock by hand: no sleeps, no timing assertions.
"""

from __future__ import annotations

import pytest

from t2mem_sessions import Expired, InvalidArgument, NotFound, SessionStore, StoreConfig, Tier


def _use(store, episode_id):
    with store.use(episode_id) as session:
        return session.next_step


def test_a_queued_request_keeps_its_episode_alive_however_long_it_waits(make_store, fill, clock):
    store = make_store(device=2, ttl=5.0, clock=clock)
    fill(store, "busy", 1.0)
    fill(store, "control", 2.0)
    store.request_started("busy")  # admitted: waiting in a long queue
    clock.advance(60.0)  # twelve TTLs in the queue
    assert store.expire_idle() == 1  # only the control episode, which sent nothing
    assert _use(store, "busy") == 1  # the request finally runs: state and step intact
    with pytest.raises(Expired):
        _use(store, "control")
    store.request_finished("busy")
    clock.advance(4.0)
    assert store.expire_idle() == 0 and _use(store, "busy") == 1  # idle time starts at the answer


def test_idle_time_starts_when_the_last_request_in_flight_is_answered(make_store, fill, clock):
    store = make_store(device=1, ttl=5.0, clock=clock)
    fill(store, "a", 1.0)
    store.request_started("a")
    store.request_started("a")  # two requests queued
    clock.advance(10.0)
    store.request_finished("a")
    clock.advance(10.0)
    assert store.expire_idle() == 0  # one is still in flight
    store.request_finished("a")
    clock.advance(4.9)
    assert store.expire_idle() == 0
    clock.advance(0.2)
    assert store.expire_idle() == 1


def test_an_episode_idle_past_the_ttl_expires_when_its_next_request_arrives(
    make_store, fill, clock, tmp_path
):
    store = make_store(device=1, host=1, disk=2, ttl=5.0, clock=clock)
    fill(store, "a", 1.0)
    fill(store, "b", 2.0)
    fill(store, "c", 3.0)
    assert store.tier_of("a") is Tier.DISK
    clock.advance(6.0)
    store.request_started("a")  # admission sees the idle time, not the time the request waits
    with pytest.raises(Expired):
        _use(store, "a")
    store.request_finished("a")
    assert store.stats()["expirations"] == 1 and store.stats()["episodes"]["disk"] == 0
    store.expire_idle()  # the sweep releases its spill file (kept as a spare)
    assert len(list((tmp_path / "spill").rglob("*.state"))) == 1


def test_a_reset_queued_for_a_new_episode_needs_no_entry(make_store, clock):
    store = make_store(device=1, ttl=5.0, clock=clock)
    store.request_started("new")
    clock.advance(30.0)
    store.reset("new")
    store.request_finished("new")
    assert _use(store, "new") == 0
    store.request_finished("never-started")  # an unmatched finish changes nothing
    assert len(store) == 1


def test_expired_markers_are_bounded_in_count(spec, init, clock):
    config = StoreConfig(max_sessions=4, idle_ttl_s=5.0, max_expired_ids=2)
    store = SessionStore(spec, init, config, clock=clock)
    for name in ("a", "b", "c"):
        store.reset(name)
        clock.advance(1.0)
    clock.advance(10.0)
    assert store.expire_idle() == 3
    assert store.stats()["episodes"]["expired_markers"] == 2
    with pytest.raises(NotFound):
        _use(store, "a")  # the oldest marker was dropped
    for name in ("b", "c"):
        with pytest.raises(Expired):
            _use(store, name)
    store.close()


@pytest.mark.parametrize(
    ("field", "value"),
    [("expired_retention_ttls", 1.0), ("max_expired_ids", 0), ("max_expired_ids", True)],
)
def test_retention_settings_are_checked(spec, init, field, value):
    with pytest.raises(InvalidArgument, match=field):
        SessionStore(spec, init, StoreConfig(max_sessions=1, **{field: value}))


def test_eviction_spares_an_episode_with_a_request_queued(make_store, fill, read_state):
    store = make_store(device=2, host=2)
    fill(store, "queued", 1.0)  # the least recently used device episode
    fill(store, "other", 2.0)
    store.request_started("queued")
    fill(store, "new", 3.0)  # needs a slot: the LRU idle episode without a queued request goes
    assert store.tier_of("queued") is Tier.DEVICE and store.tier_of("other") is Tier.HOST
    store.request_finished("queued")
    store.request_started("new")
    store.request_started("queued")
    fill(store, "last", 4.0)  # every idle device episode has a request queued: the LRU one goes
    assert store.tier_of("new") is Tier.HOST and store.tier_of("queued") is Tier.DEVICE
    assert all(bool((t == 3.0).all()) for layer in read_state(store, "new") for t in layer)
