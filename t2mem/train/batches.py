"""Frames and sequences drawn from episodes, as model inputs.

Stage 1 draws single execution frames: the observation at step t and the expert's future chunk
``targets[t : t + H]`` (the execution actions, then the recorded tail of the expert's plan, see
``t2mem.train.data``), zero-padded past that with those steps masked out of the loss.

Stages 2A/2B (and joint training) draw episode *sequences* (Appendix B): the observations of one
episode in chronological order, each a ``Step``:

    demonstration frames   at the demo write schedule (stride ``demo_stride`` from an offset):
                           read-then-write, no action loss
    execution frames       write at ``t % write_stride == 0`` (the serving schedule: the replanning
                           observation's write and the chunk midpoint's); supervised (read and
                           masked flow-matching loss) at every valid frame, or, with
                           ``loss_frames = k``, at the replanning frames ``t % execution_horizon
                           == 0`` (where the deployed policy is queried) plus k others drawn at
                           random. Frames that neither write nor carry loss, and writes after the
                           last supervised frame, cannot change the loss and are left out.
                           Execution frame 0 (the first chunk) carries loss weight
                           ``first_chunk_weight`` (1: as any other supervised frame).

All sequences of a batch are padded to the same number of steps with inert steps (no write,
zero loss weight). Everything random is drawn from a generator the caller seeds, so a batch is a
pure function of (data, seed, update).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from t2mem.observation import Observation
from t2mem.policy import T2MemPolicy
from t2mem.train.data import Episode

PromptFn = Callable[[Episode], str]

POSITION_WORDS = ("left", "middle", "right", "far right")


def task_prompt(ep: Episode) -> str:
    return ep.info.prompt


def privileged_prompt(ep: Episode) -> str:
    """A prompt naming the target cup's position (a sanity check: no memory needed)."""
    return privileged_text(int(ep.info.meta["target_cup"]))


def privileged_text(cup: int) -> str:
    return f"lift the {POSITION_WORDS[cup]} cup"


@dataclass(frozen=True)
class Frame:
    """One observation of an episode: a demonstration frame or execution step ``index``."""

    episode: int
    index: int
    demo: bool


@dataclass(frozen=True)
class Step:
    """What one sequence does at one step of the traversal."""

    frame: Frame
    write: bool
    loss: bool  # supervised (execution frames only)
    weight: float = 1.0  # the frame's loss weight within its sequence (when supervised)


@dataclass(frozen=True)
class Schedule:
    """Write and supervision timetable of a training sequence (environment steps / prefix frames)."""

    demo_stride: int = 16
    demo_offset: int | None = None  # None: drawn in [0, demo_stride) per sequence
    write_stride: int = 16
    execution_horizon: int = 32
    loss_frames: int | None = None  # None: every valid execution frame
    first_chunk_weight: float = 1.0  # loss weight of execution frame 0 relative to the others


def demo_indices(n_frames: int, stride: int, offset: int) -> list[int]:
    return list(range(offset, n_frames, stride))


def sequence_plan(
    episodes: Sequence[Episode], e: int, schedule: Schedule, rng: np.random.Generator
) -> list[Step]:
    """The chronological steps of one training sequence of episode ``e``."""
    ep = episodes[e]
    offset = schedule.demo_offset
    if offset is None:
        offset = int(rng.integers(schedule.demo_stride))
    steps = [
        Step(Frame(e, i, True), write=True, loss=False)
        for i in demo_indices(ep.demo_frames, schedule.demo_stride, offset)
    ]
    t_all = np.arange(ep.steps)
    if schedule.loss_frames is None:
        supervised = set(t_all.tolist())
    else:
        anchors = set(t_all[t_all % schedule.execution_horizon == 0].tolist())
        rest = np.array(sorted(set(t_all.tolist()) - anchors), dtype=np.int64)
        k = min(schedule.loss_frames, len(rest))
        supervised = anchors | set(rng.choice(rest, size=k, replace=False).tolist()) if k else anchors
    writes = set(t_all[t_all % schedule.write_stride == 0].tolist())
    last = max(supervised)  # a write at or after the last supervised read cannot change the loss
    writes = {w for w in writes if w < last}
    for t in sorted(supervised | writes):
        weight = schedule.first_chunk_weight if t == 0 else 1.0
        steps.append(Step(Frame(e, t, False), write=t in writes, loss=t in supervised, weight=weight))
    return steps


def pad_plans(plans: list[list[Step]]) -> list[list[Step]]:
    """Plans padded to equal length with inert repeats of their last frame (no write, no loss)."""
    n = max(len(p) for p in plans)
    return [p + [Step(p[-1].frame, False, False)] * (n - len(p)) for p in plans]


def sample_frames(
    episodes: Sequence[Episode],
    count: int,
    rng: np.random.Generator,
    demo_view: float = 0.0,
    view_frames: int = 0,
    first_without_prefix: bool = False,
) -> list[Frame]:
    """``count`` execution frames uniformly over all valid (episode, step) pairs.

    With ``demo_view`` p > 0, each frame is instead, with probability p, a *first-chunk view*
    of a random episode (``first_chunk_views``), supervised with the episode's first execution
    chunk (see ``chunk_of``).
    """
    sizes = np.array([ep.steps for ep in episodes])
    flat = rng.integers(int(sizes.sum()), size=count)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    e = np.searchsorted(starts, flat, side="right") - 1
    frames = [Frame(int(i), int(f - starts[i]), False) for i, f in zip(e, flat)]
    if demo_view > 0:
        view = rng.random(count) < demo_view
        eps = rng.integers(len(episodes), size=count)
        frames = first_chunk_views(episodes, frames, view, eps, rng, view_frames, first_without_prefix)
    return frames


def first_chunk_views(
    episodes: Sequence[Episode],
    frames: list[Frame],
    view: np.ndarray,
    eps: np.ndarray,
    rng: np.random.Generator,
    view_frames: int,
    first_without_prefix: bool,
) -> list[Frame]:
    """``frames`` with each row where ``view`` is set replaced by a view supervised with episode
    ``eps[k]``'s first execution chunk: a prefix frame drawn from [0, view_frames]
    (the gripper rests at its start pose throughout the prefix, so this is the observation the
    robot would have at step 0 had the cups not yet covered the cubes: a privileged view of the
    binding for memory-free training). An episode without a prefix (ButtonUnmask) has no such
    frame: its row stays the execution frame drawn, or, with ``first_without_prefix``, becomes
    its step-0 observation, the one its first chunk is planned from (so a task whose first
    chunk needs localization, not memory, is supervised there as often as a task with a prefix).
    ``view``: bool [len(frames)]; ``eps``: int64 [len(frames)] episode indices.
    """
    last = np.minimum(view_frames, np.array([episodes[int(i)].demo_frames - 1 for i in eps]))
    idx = rng.integers(np.maximum(last, 0) + 1)  # the same draws as integers(last + 1) where last >= 0
    out = []
    for k, f in enumerate(frames):
        if view[k] and last[k] >= 0:
            f = Frame(int(eps[k]), int(idx[k]), True)
        elif view[k] and first_without_prefix:
            f = Frame(int(eps[k]), 0, False)
        out.append(f)
    return out


def observation_dict(ep: Episode, frame: Frame, prompt: str) -> dict[str, Any]:
    """The observation dict of a frame, as the client would send it."""
    if frame.demo:
        images = {c: v[frame.index] for c, v in ep.demo_images.items()}
        state = ep.demo_state[frame.index]
    else:
        images = {c: v[frame.index] for c, v in ep.images.items()}
        state = ep.state[frame.index]
    return {"images": images, "state": state, "prompt": prompt}


def chunk_of(ep: Episode, frame: Frame, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The supervised chunk of a frame: from its step, or from step 0 for a (demo-view) prefix frame."""
    return chunk(ep, 0 if frame.demo else frame.index, horizon)


def chunk(ep: Episode, t: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Expert actions [H,A] from step t (execution steps, then the tail; zero past both) and
    their validity [H] bool."""
    a = ep.targets[t : t + horizon]
    out = np.zeros((horizon, ep.actions.shape[1]), np.float32)
    out[: len(a)] = a
    valid = np.zeros(horizon, bool)
    valid[: len(a)] = True
    return out, valid


@dataclass
class StepInputs:
    """One traversal step of the local rows, ready for ``T2MemPolicy.loss``."""

    obs: Observation
    actions: torch.Tensor | None  # [B,H,action_pad_dim] normalized, None if no row is supervised
    valid: torch.Tensor | None  # [B,H,action_pad_dim] bool
    weight: torch.Tensor  # [B] float: the step's loss weight for supervised rows, 0 for the others
    write: torch.Tensor  # [B] bool
    noise: torch.Tensor  # [B,H,action_pad_dim]
    tau: torch.Tensor  # [B]


def step_inputs(
    policy: T2MemPolicy,
    episodes: Sequence[Episode],
    steps: Sequence[Step],
    noise: torch.Tensor,
    tau: torch.Tensor,
    prompt_fn: PromptFn = task_prompt,
) -> StepInputs:
    """Model inputs of one step for B rows (``steps[b]`` is row b's step)."""
    horizon = policy.cfg.horizon
    obs = policy.prepare(
        [
            observation_dict(episodes[s.frame.episode], s.frame, prompt_fn(episodes[s.frame.episode]))
            for s in steps
        ]
    )
    weight = torch.tensor([s.weight if s.loss else 0.0 for s in steps], device=policy.device)
    write = torch.tensor([s.write for s in steps], device=policy.device)
    actions = valid = None
    if any(s.loss for s in steps):
        chunks, masks = zip(
            *(
                chunk_of(episodes[s.frame.episode], s.frame, horizon) if s.loss else _empty_chunk(policy)
                for s in steps
            )
        )
        actions, valid = policy.prepare_actions(
            torch.from_numpy(np.stack(chunks)), torch.from_numpy(np.stack(masks))
        )
    return StepInputs(obs, actions, valid, weight, write, noise.to(policy.device), tau.to(policy.device))


def _empty_chunk(policy: T2MemPolicy) -> tuple[np.ndarray, np.ndarray]:
    c = policy.cfg
    return np.zeros((c.horizon, c.action_dim), np.float32), np.zeros(c.horizon, bool)
