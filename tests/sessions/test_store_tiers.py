"""Budgets, LRU eviction through host and disk, busy episodes, and refusals that name the limit."""

from __future__ import annotations

import pytest
import torch

from t2mem_protos.errors import ErrorCode
from t2mem_sessions import (
    InvalidArgument,
    NotFound,
    ResourceExhausted,
    SessionStore,
    StorageError,
    StoreConfig,
    Tier,
)
from t2mem_sessions.spill import SPARE_FILES


def _tiers(store: SessionStore, ids) -> dict[str, str]:
    return {e: store.tier_of(e).value for e in ids}


def test_lru_order_through_host_and_disk(make_store, fill):
    store = make_store(device=2, host=2, disk=4)
    for i in range(4):
        fill(store, f"e{i}", float(i))
    assert _tiers(store, ["e0", "e1", "e2", "e3"]) == {
        "e0": "host",
        "e1": "host",
        "e2": "device",
        "e3": "device",
    }
    fill(store, "e4", 4.0)  # evicts e2 (LRU on device); host is full, so e0 (LRU on host) goes to disk
    assert _tiers(store, ["e0", "e1", "e2", "e3", "e4"]) == {
        "e0": "disk",
        "e1": "host",
        "e2": "host",
        "e3": "device",
        "e4": "device",
    }
    with store.use("e1"):  # host -> device; e3 is now the device LRU and trades places with e1
        pass
    assert _tiers(store, ["e1", "e3", "e4"]) == {"e1": "device", "e3": "host", "e4": "device"}
    with store.use("e0"):  # disk -> device: e4 to host, host LRU (e2) to disk
        pass
    assert _tiers(store, ["e0", "e1", "e2", "e3", "e4"]) == {
        "e0": "device",
        "e1": "device",
        "e2": "disk",
        "e3": "host",
        "e4": "host",
    }


def test_every_state_comes_back_bit_exact_from_disk(make_store, read_state, states_equal):
    store = make_store(device=1, host=1, disk=8)
    specials = torch.tensor([0.0, -0.0, float("inf"), -float("inf"), 1e-45, -3.4e38])
    originals = {}
    for i in range(6):
        episode = f"e{i}"
        store.reset(episode)
        generator = torch.Generator().manual_seed(i)
        with store.use(episode) as session:
            for layer in session.state:
                for tensor in layer:
                    tensor.copy_(torch.randn(tensor.shape, generator=generator))
            flat_w1 = session.state[0].w1.view(-1)
            flat_w1[: len(specials)] = specials
            flat_w1.view(torch.int32)[-1] = 0x7FC01234  # a NaN with a payload
            originals[episode] = [layer.map(lambda t: t.clone()) for layer in session.state]
    assert store.stats()["episodes"]["disk"] == 4
    for episode, original in originals.items():
        assert states_equal(read_state(store, episode), original), episode


def test_a_busy_episode_is_never_moved(make_store, fill):
    store = make_store(device=2, host=2, disk=8)
    fill(store, "busy", 1.0)
    with store.use("busy") as session:
        slot = session.slot
        for i in range(6):
            fill(store, f"other{i}", float(i))
            with store.use(f"other{(i * 5) % (i + 1)}"):
                pass
            assert store.tier_of("busy") is Tier.DEVICE
        assert session.slot == slot and bool((session.state[0].w1 == 1.0).all())


def test_everything_busy_is_refused_naming_the_device_tier(make_store, fill, read_state):
    store = make_store(device=2, host=2, disk=4)
    fill(store, "a", 1.0)
    fill(store, "b", 2.0)
    fill(store, "c", 3.0)  # a -> host
    with store.use("b"), store.use("c"):
        with pytest.raises(ResourceExhausted) as err:
            store.reset("new")
        assert err.value.tier == "device" and err.value.capacity == 2 and err.value.busy == 2
        assert "device tier" in str(err.value) and "2 busy" in str(err.value)
        assert "new" not in store  # a refused reset creates nothing
        with pytest.raises(ResourceExhausted, match="device tier"):
            with store.use("a"):
                pass
        assert store.tier_of("a") is Tier.HOST
    assert all(bool((t == 1.0).all()) for layer in read_state(store, "a") for t in layer)
    assert store.stats()["resource_exhausted"] == {"device": 2}


def test_a_full_store_is_refused_naming_the_disk_tier(make_store, fill):
    store = make_store(device=1, host=1, disk=2)
    for i in range(4):
        fill(store, f"e{i}", float(i))
    with pytest.raises(ResourceExhausted, match="disk tier: full") as err:
        fill(store, "e4", 4.0)
    assert err.value.capacity == 2 and err.value.details["capacity_bytes"] == 2 * store.spec.nbytes
    assert len(store) == 4
    with store.use("e0") as session:  # a full store still swaps episodes between tiers
        assert bool((session.state[1].b2 == 0.0).all())


def test_without_a_host_tier_the_device_budget_is_the_limit(make_store, fill):
    store = make_store(device=1)
    fill(store, "a", 1.0)
    with pytest.raises(ResourceExhausted, match="host tier is disabled"):
        store.reset("b")


def test_without_a_disk_tier_the_host_budget_is_the_limit(make_store, fill):
    store = make_store(device=1, host=1)
    fill(store, "a", 1.0)
    fill(store, "b", 2.0)
    with pytest.raises(ResourceExhausted, match="host tier: full and the disk tier is disabled"):
        store.reset("c")


def test_end_frees_storage_and_later_calls_are_not_found(make_store, fill):
    store = make_store(device=1, host=1, disk=2)
    for i in range(3):
        fill(store, f"e{i}", float(i))
    for i in range(3):
        store.end(f"e{i}")
    stats = store.stats()
    assert stats["episodes"]["total"] == 0 and stats["bytes"] == {"device": 0, "host": 0, "disk": 0}
    with pytest.raises(NotFound, match="'e1'") as err:
        with store.use("e1"):
            pass
    assert err.value.code is ErrorCode.NOT_FOUND
    with pytest.raises(NotFound):
        store.end("e1")


def test_reset_of_an_evicted_episode_restarts_it(make_store, fill, init, read_state, states_equal):
    store = make_store(device=1, host=1, disk=2)
    fill(store, "a", 5.0)
    fill(store, "b", 6.0)
    fill(store, "c", 7.0)
    assert store.tier_of("a") is Tier.DISK
    store.reset("a")
    assert states_equal(read_state(store, "a"), init)
    with store.use("a") as session:
        assert session.next_step == 0 and not session.has_reply


def test_reset_keep_step_only_empties_the_memory(make_store, fill, init, read_state, states_equal):
    store = make_store(device=1)
    fill(store, "a", 5.0)
    store.reset("a", keep_step=True)
    assert states_equal(read_state(store, "a"), init)
    with store.use("a") as session:
        assert session.next_step == 1 and session.cached_reply == b"reply-a"


def test_host_tier_on_cpu_is_not_pinned(make_store):
    store = make_store(device=1, host=1)
    assert store._host.pinned is False


@pytest.mark.parametrize(
    ("config", "field"),
    [
        (StoreConfig(), "max_sessions"),
        (StoreConfig(max_sessions=0), "max_sessions / device_bytes"),
        (StoreConfig(max_sessions=4, device_bytes=100), "max_sessions / device_bytes"),
        (StoreConfig(max_sessions=1, host_bytes=1), "host_bytes"),
        (StoreConfig(max_sessions=1, disk_bytes=10**6, spill_dir="/tmp"), "host_bytes"),
        (StoreConfig(max_sessions=1, idle_ttl_s=0), "idle_ttl_s"),
    ],
)
def test_unusable_budgets_are_invalid_arguments(spec, init, config, field):
    with pytest.raises(InvalidArgument) as err:
        SessionStore(spec, init, config)
    assert err.value.field == field and err.value.code is ErrorCode.INVALID_ARGUMENT


def test_device_bytes_and_max_sessions_take_the_smaller(spec, init):
    store = SessionStore(spec, init, StoreConfig(max_sessions=10, device_bytes=3 * spec.nbytes + 5))
    assert store.stats()["capacity"]["device"]["episodes"] == 3
    store.close()


def test_init_of_the_wrong_shape_is_refused(spec, init):
    with pytest.raises(InvalidArgument, match=r"init\[0\]"):
        SessionStore(spec, [init[0].map(lambda t: t[:, :1])] * 2, StoreConfig(max_sessions=1))


def test_spill_files_are_reused_and_spares_are_bounded(make_store, fill, read_state, tmp_path):
    store = make_store(device=1, host=1, disk=8)

    def files() -> set:
        return set((tmp_path / "spill").rglob("*.state"))

    for i in range(6):
        fill(store, f"e{i}", float(i))
    first = files()
    assert len(first) == 4
    for i in range(6):
        store.end(f"e{i}")
    assert len(files()) == SPARE_FILES
    for i in range(6):
        fill(store, f"f{i}", 10.0 + i)
    assert len(files()) == 4 and len(files() & first) >= SPARE_FILES  # spares overwritten, not recreated
    for i in range(6):
        assert all(bool((t == 10.0 + i).all()) for layer in read_state(store, f"f{i}") for t in layer)


def test_an_unreadable_spill_file_is_a_storage_error_and_moves_nothing(make_store, fill, tmp_path):
    store = make_store(device=1, host=1, disk=2)
    for i in range(3):
        fill(store, f"e{i}", float(i))
    assert store.tier_of("e0") is Tier.DISK
    (spilled,) = (tmp_path / "spill").rglob("*.state")
    with open(spilled, "r+b") as f:
        f.truncate(100)
    with pytest.raises(StorageError, match="expected .* bytes") as err:
        with store.use("e0"):
            pass
    assert err.value.code is ErrorCode.UNAVAILABLE
    assert _tiers(store, ["e0", "e1", "e2"]) == {"e0": "disk", "e1": "host", "e2": "device"}
    assert store.stats()["busy"] == 0 and store._host.in_use == 1
    with store.use("e1") as session:  # the store keeps working
        assert bool((session.state[0].w1 == 1.0).all())
