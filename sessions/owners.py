"""Owners of episodes: an episode belongs to the principal that created it, and only that
principal (or an admin) may name it.

A principal is a name the server derives from a call's credentials (``token:<fingerprint>``,
``none`` on a server without tokens); the store records the creator's name as the episode's
``owner`` and treats every other principal's call as one naming an unknown episode (``NotFound``,
the same answer as for an ID that was never used: no oracle of which IDs exist). ``None`` for a
principal is the server itself (its fleet replication, in-process tools): it may use every
episode, and episodes it creates have no owner (anyone may use them).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# A principal's name: what snapshots carry in their ``principal`` metadata.
PRINCIPAL_NAME = re.compile(r"[A-Za-z0-9:._-]{1,64}")


@dataclass(frozen=True)
class Principal:
    """Who makes a call: ``name`` and whether it may act on every episode (``admin``)."""

    name: str
    admin: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or PRINCIPAL_NAME.fullmatch(self.name) is None:
            raise ValueError(f"name: expected 1 to 64 of [A-Za-z0-9:._-], got {self.name!r:.80}")

    def may_use(self, owner: str | None) -> bool:
        """Whether this principal may name an episode owned by ``owner`` (None: no owner)."""
        return self.admin or owner is None or owner == self.name


# Who makes a call: a principal, or None for the server itself (which may use every episode).
Who = Principal | None


def may_use(principal: Principal | None, owner: str | None) -> bool:
    """``principal.may_use(owner)``; the server itself (None) may use every episode."""
    return principal is None or principal.may_use(owner)


def creator(principal: Principal | None, recorded: str | None = None) -> str | None:
    """The owner of an episode ``principal`` creates. ``recorded``: the owner a restored snapshot
    names, which the server itself and an admin keep (a migration), and any other principal
    replaces with its own name (the episode is its from now on)."""
    if principal is None:
        return recorded
    if principal.admin and recorded is not None:
        return recorded
    return principal.name
