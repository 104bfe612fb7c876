"""The paper's memory interventions (Appendix D) as episode protocols over the SDK.

Every condition plays one episode of the task through a ``T2MemClient`` (a real server) with the
episode's environment seed and sampling seed fixed, so conditions differ only in what the memory
is given:

    normal       the demonstration prefix observed at the client's schedule, execution writes on
    no_writes    the same calls, every write skipped server-side from reset ("disable writing":
                 W0, reads and the call / RNG cadence retained)
    conflict     the memory built from a *donor* episode's prefix (same prompt, the prompted colour
                 under another cup), restored into the target episode, then the act loop
    empty        no prefix observed: the learned W0 (execution writes on)
    prefix_all   writes restricted to the prefix frames of the schedule (execution writes off)
    prefix_pre   ... to those before the occlusion (frame 32): the binding is visible
    prefix_post  ... to those from the occlusion on: equal budget, nothing to remember
    no_exec_writes  prefix writes only, execution writes disabled: the client's own prefix schedule
                 (``WriteSchedule(execution=False)``), neither the Act-committed nor the midpoint
                 writes of the act loop. Same write set as prefix_all, chosen by the SDK rather
                 than the evaluator, and defined for every task. Where the cue comes during
                 execution (ButtonUnmask, no prefix) those writes are what carries it; without
                 them the memory stays W0

Baseline: ``pi05`` plays the normal protocol against a server of the same checkpoint with
``--memory off`` (``T2MemPolicy`` memory "off": pi0.5 itself, no interface keys, no proprio token;
its writes change nothing): the paper's "pi0.5 without memory" from one checkpoint. The
evaluator gives its episodes that server's client; ``run_condition`` plays them as ``normal``.

Sanity check (not a memory intervention): ``view`` replaces the images of the first observation
by prefix frame 8 (the binding visible, the gripper at the same start pose), with every write
disabled: whether the policy acts correctly when the binding is in plain sight.

``prefix_*`` take the frames the client would observe (``demo_frames`` at the server's write
stride) and split them at the occlusion, so the pre and post windows have equal write budgets
under the default stride-16 schedule ({8, 24} vs {40, 56}).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from t2mem_client.rollout import run_episode
from t2mem_client.schedule import WriteSchedule, demo_frames
from t2mem_client.sdk import T2MemClient

OCCLUSION_FRAME = 32  # VideoUnmask: the cups cover the cubes completely from this prefix frame
VIEW_FRAME = 8  # the prefix frame shown by the privileged "view" check (cubes uncovered)
CONDITIONS = (
    "normal",
    "no_writes",
    "conflict",
    "empty",
    "prefix_all",
    "prefix_pre",
    "prefix_post",
    "no_exec_writes",
    "pi05",
)
SANITY = ("view",)
MEMORY_OFF = ("pi05",)  # conditions served by a --memory off server
VIDEO_UNMASK_DEFAULT = CONDITIONS[:7]  # what ``t2mem-eval --task VideoUnmask`` runs unless told
PREFIX_TASKS = ("VideoUnmask", "MoveCube")  # the tasks with a demonstration prefix
CUP_PREFIX_TASKS = ("VideoUnmask",)  # ... whose prefix shows the binding before frame 32


def task_conditions(task: str) -> tuple[str, ...]:
    """The conditions defined for ``task`` (conditions and sanity checks, in report order).

    Every task: normal, no_writes, no_exec_writes. With a prefix: empty and prefix_all too (without
    one they repeat normal and no_exec_writes). VideoUnmask only: conflict (donor pairing by prompt
    colour and cup), prefix_pre / prefix_post (its occlusion frame) and view (its prefix frame 8).
    """
    allowed = {"normal", "no_writes", "no_exec_writes", "pi05"}
    if task in PREFIX_TASKS:
        allowed |= {"empty", "prefix_all"}
    if task in CUP_PREFIX_TASKS:
        allowed |= {"conflict", "prefix_pre", "prefix_post", "view"}
    return tuple(c for c in CONDITIONS + SANITY if c in allowed)


def default_conditions(task: str) -> tuple[str, ...]:
    """What ``t2mem-eval`` runs without ``--conditions``: VideoUnmask's original seven, else every
    condition of :func:`task_conditions` except the sanity checks and ``pi05`` (it needs a second
    server: ask for it)."""
    if task == "VideoUnmask":
        return VIDEO_UNMASK_DEFAULT
    return tuple(c for c in task_conditions(task) if c not in SANITY + MEMORY_OFF)


@dataclass(frozen=True)
class Outcome:
    condition: str
    seed: int  # environment seed (the target episode)
    sample_seed: int  # evaluation seed index
    success: bool
    failure: bool
    reason: str
    steps: int
    donor: int | None = None
    wall_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dict(vars(self))


def prefix_window(
    n_frames: int, stride: int, which: str, occlusion: int = OCCLUSION_FRAME
) -> tuple[int, ...]:
    """The schedule's prefix frames (``demo_frames``), all / before / from the occlusion."""
    frames = demo_frames(n_frames, stride)
    if which == "all":
        return tuple(frames)
    if which == "pre":
        return tuple(f for f in frames if f < occlusion)
    if which == "post":
        return tuple(f for f in frames if f >= occlusion)
    raise ValueError(f"which: expected 'all', 'pre' or 'post', got {which!r}")


def play(
    env: Any, client: T2MemClient, obs: dict[str, Any], info: dict[str, Any]
) -> tuple[dict[str, Any], int]:
    """The act loop from ``obs`` until the episode ends: (last info, steps)."""
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(client.act(obs))
        steps += 1
        if terminated or truncated:
            return info, steps


def with_donor_memory(
    env: Any, client: T2MemClient, seed: int, donor: int, difficulty: str, noise_seed: int
) -> tuple[dict[str, Any], int]:
    """Build the donor's prefix memory, snapshot it, restore it into the target episode, play."""
    _, donor_info = env.reset(seed=donor, difficulty=difficulty)
    obs, info = env.reset(seed=seed, difficulty=difficulty)
    prompt = obs["prompt"]
    client.reset(prompt=prompt)
    client.observe_demo([{**f, "prompt": prompt} for f in donor_info["demo"]])
    memory = client.snapshot().data
    client.reset(prompt=prompt, noise_seed=noise_seed)
    client.restore(memory, keep_step=True)
    try:
        return play(env, client, obs, info)
    finally:
        client.end()


def with_privileged_view(
    env: Any, client: T2MemClient, seed: int, difficulty: str, noise_seed: int
) -> tuple[dict[str, Any], int]:
    """Writes disabled; the first act sees prefix frame ``VIEW_FRAME``'s images, then normal play."""
    obs, info = env.reset(seed=seed, difficulty=difficulty)
    client.reset(prompt=obs["prompt"], disable_writes=True, noise_seed=noise_seed)
    try:
        action = client.act({**obs, "images": info["demo"][VIEW_FRAME]["images"]})
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info, 1
        info, steps = play(env, client, obs, info)
        return info, steps + 1
    finally:
        client.end()


def run_condition(
    condition: str,
    env: Any,
    client: T2MemClient,
    seed: int,
    sample_seed: int,
    noise_seed: int,
    *,
    difficulty: str = "easy",
    donor: int | None = None,
) -> Outcome:
    """One episode of ``condition`` (see the module docstring)."""
    started = time.perf_counter()
    if condition == "conflict":
        if donor is None:
            raise ValueError("conflict: needs a donor seed")
        info, steps = with_donor_memory(env, client, seed, donor, difficulty, noise_seed)
        success, failure, reason = bool(info["success"]), bool(info["failure"]), str(info["reason"])
    elif condition == "view":
        info, steps = with_privileged_view(env, client, seed, difficulty, noise_seed)
        success, failure, reason = bool(info["success"]), bool(info["failure"]), str(info["reason"])
    else:
        kwargs: dict[str, Any] = {}
        if condition == "no_writes":
            kwargs["disable_writes"] = True
        elif condition == "empty":
            kwargs["schedule"] = WriteSchedule(demo=())
        elif condition == "no_exec_writes":
            kwargs["schedule"] = WriteSchedule(execution=False)
        elif condition.startswith("prefix_"):
            n = len(env.reset(seed=seed, difficulty=difficulty)[1]["demo"])
            frames = prefix_window(n, client.horizons.write_stride, condition.removeprefix("prefix_"))
            kwargs["schedule"] = WriteSchedule(demo=frames, execution=False)
        elif condition not in ("normal", "pi05"):  # pi05: the normal protocol, a memory-off server
            raise ValueError(f"condition: expected one of {list(CONDITIONS + SANITY)}, got {condition!r}")
        r = run_episode(env, client, seed, difficulty, noise_seed=noise_seed, **kwargs)
        success, failure, reason, steps = r.success, r.failure, r.reason, r.steps
    return Outcome(
        condition, seed, sample_seed, success, failure, reason, steps, donor, time.perf_counter() - started
    )


def conflicting_donors(
    seeds: Sequence[int], facts: Callable[[int], tuple[str, int]], pool: Sequence[int]
) -> dict[int, int]:
    """A donor for every target seed: same prompted colour, that colour under another cup.

    ``facts(seed) -> (prompt colour, target cup)``. Donors come from ``seeds`` first (so that
    pairs run in both directions), then from ``pool``. Raises if a seed has no possible donor.
    """
    info = {s: facts(s) for s in (*seeds, *pool)}
    donors: dict[int, int] = {}
    for s in seeds:
        colour, cup = info[s]
        candidates = [d for d in (*seeds, *pool) if d != s and info[d][0] == colour and info[d][1] != cup]
        paired = [d for d in candidates if donors.get(d) == s]
        choice = paired[0] if paired else next((d for d in candidates if d not in donors.values()), None)
        if choice is None:
            choice = candidates[0] if candidates else None
        if choice is None:
            raise ValueError(f"seed {s}: no donor with colour {colour!r} under another cup")
        donors[s] = choice
    return donors
