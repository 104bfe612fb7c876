"""The planning rule: which moves give an episode a device slot, and which limit refuses."""

from __future__ import annotations

import pytest

from t2mem_protos.errors import ErrorCode
from t2mem_sessions import ResourceExhausted, Tier
from t2mem_sessions.placement import MovePlan, Occupancy, plan_promotion


def _occ(**overrides) -> Occupancy:
    base = dict(
        free_slots=0,
        device_slots=4,
        device_busy=1,
        host_count=3,
        host_capacity=3,
        host_busy=0,
        disk_count=0,
        disk_capacity=5,
        episode_bytes=100,
    )
    base.update(overrides)
    return Occupancy(**base)


def test_free_slot_needs_no_move():
    assert plan_promotion(Tier.DISK, _occ(free_slots=1)) == MovePlan(evict_device=False, demote_host=False)


def test_host_room_means_eviction_only():
    assert plan_promotion(None, _occ(host_count=2)) == MovePlan(evict_device=True, demote_host=False)


def test_episode_from_full_host_trades_places_without_touching_disk():
    assert plan_promotion(Tier.HOST, _occ(disk_capacity=0)) == MovePlan(evict_device=True, demote_host=False)


def test_full_host_demotes_to_disk():
    assert plan_promotion(None, _occ()) == MovePlan(evict_device=True, demote_host=True)
    assert plan_promotion(Tier.DISK, _occ()) == MovePlan(evict_device=True, demote_host=True)


def test_episode_from_full_disk_swaps_with_the_host_lru():
    assert plan_promotion(Tier.DISK, _occ(disk_count=5)) == MovePlan(evict_device=True, demote_host=True)


@pytest.mark.parametrize(
    ("source", "overrides", "tier", "text"),
    [
        (None, {"device_busy": 4}, "device", "every slot is held by a busy episode"),
        (None, {"host_capacity": 0, "host_count": 0}, "device", "host tier is disabled"),
        (None, {"host_busy": 3}, "host", "every host episode is busy"),
        (None, {"disk_capacity": 0}, "host", "disk tier is disabled"),
        (None, {"disk_count": 5}, "disk", "as many episodes as its budgets allow"),
    ],
)
def test_refusals_name_the_limit(source, overrides, tier, text):
    with pytest.raises(ResourceExhausted, match=text) as err:
        plan_promotion(source, _occ(**overrides))
    assert err.value.tier == tier and err.value.code is ErrorCode.SESSION_BUDGET
    assert f"{tier} tier" in str(err.value) and "capacity" in str(err.value)
