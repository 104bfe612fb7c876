"""Tiers and the pure planning rule for bringing one episode onto the device tier.

Tiers, fastest first: ``DEVICE`` (slot pool), ``HOST`` (host buffers), ``DISK`` (spill files).
Making room moves the least recently used *idle* episode one tier down. To bring episode A up:

1. A on disk: read it into a free host buffer (A's file stays until the end).
2. If the host tier would end over its capacity, move the LRU idle host episode to disk.
3. If no device slot is free, move the LRU idle device episode to host.
4. Copy A into the slot; free A's host buffer and file.

The host pool holds ``host capacity + 1`` buffers; the extra one (the transfer reserve) lets A
and the evicted episode trade places when both tiers are full. After every move the host tier
is back within capacity; the disk tier may exceed its capacity by one file during step 2 when A
itself comes from disk. ``plan_promotion`` decides steps 2 and 3 from counts alone, so a plan
that cannot complete is refused before anything moves.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from t2mem_sessions.errors import ResourceExhausted


class Tier(enum.Enum):
    DEVICE = "device"
    HOST = "host"
    DISK = "disk"


@dataclass(frozen=True)
class Occupancy:
    """Counts the planner needs, taken under the store lock (episodes, not bytes)."""

    free_slots: int
    device_slots: int
    device_busy: int
    host_count: int
    host_capacity: int
    host_busy: int
    disk_count: int
    disk_capacity: int
    episode_bytes: int


@dataclass(frozen=True)
class MovePlan:
    evict_device: bool  # step 3: LRU idle device episode -> host
    demote_host: bool  # step 2: LRU idle host episode -> disk


def plan_promotion(source: Tier | None, occ: Occupancy) -> MovePlan:
    """The moves needed to give an episode coming from ``source`` (None: a new one) a device slot.

    Raises ``ResourceExhausted`` naming the first tier that cannot make room.
    """
    if occ.free_slots > 0:
        return MovePlan(evict_device=False, demote_host=False)
    if occ.device_busy >= occ.device_slots:
        raise _exhausted(occ, Tier.DEVICE, "every slot is held by a busy episode")
    if occ.host_capacity == 0:
        raise _exhausted(occ, Tier.DEVICE, "all slots in use and the host tier is disabled (host_bytes=0)")
    host_after = occ.host_count + 1 - (source is Tier.HOST)
    if host_after <= occ.host_capacity:
        return MovePlan(evict_device=True, demote_host=False)
    if occ.host_busy >= occ.host_count:
        raise _exhausted(occ, Tier.HOST, "full and every host episode is busy")
    if occ.disk_capacity == 0:
        raise _exhausted(occ, Tier.HOST, "full and the disk tier is disabled (disk_bytes=0)")
    disk_after = occ.disk_count + 1 - (source is Tier.DISK)
    if disk_after > occ.disk_capacity:
        raise _exhausted(occ, Tier.DISK, "full: the store holds as many episodes as its budgets allow")
    return MovePlan(evict_device=True, demote_host=True)


def _exhausted(occ: Occupancy, tier: Tier, reason: str) -> ResourceExhausted:
    capacity, busy = {
        Tier.DEVICE: (occ.device_slots, occ.device_busy),
        Tier.HOST: (occ.host_capacity, occ.host_busy),
        Tier.DISK: (occ.disk_capacity, 0),
    }[tier]
    return ResourceExhausted(tier.value, capacity, capacity * occ.episode_bytes, busy, reason)
