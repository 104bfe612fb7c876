"""The training loop: Stage 1, then alternating 2A / 2B (or the joint baseline), resumable, DDP-ready.

Each phase trains its parameter groups (``t2mem.train.groups``) with its own AdamW optimizer,
which keeps its moments across the phase's recurrences (the memory optimizer of cycle 2 continues
the one of cycle 1):

    stage1   policy (+ vlm)          memory-free single frames           lr stage1_lr (cosine)
    memory   memory, gates (2A)      sequences; policy frozen            memory_lr, gate_lr
    policy   policy (+ vlm) (2B)     sequences; memory mechanism frozen  policy_lr
    joint    everything              sequences                           joint_*_lr

Every optimizer warms up linearly over its first ``warmup`` updates; gradients are clipped to
``grad_clip`` (global norm). Update u's batch, noise and flow times are drawn from generators
seeded with (recipe.seed, u), for the global batch, and each rank takes rows rank, rank + world,
...: a resumed run continues bit-exactly, and W ranks compute the gradient of the same global
batch (averaged by ``DistributedDataParallel``, gloo on CPU, NCCL on GPUs).

Outputs under ``out``: the latest policy as a checkpoint (``t2mem.checkpoint``) with
``training.json`` (recipe, write schedule, data, and under ``datasets`` every dataset trained on
with its exact seeds: ``t2mem.train.mixture``), ``metrics.jsonl`` (loss, learning rates, gradient
norm, beta / eta / gate / step multiplier per layer, and every ``probe_every`` updates the memory
probe: the replanning-frame loss of a fixed batch with and without writes) and ``training/``
(resume state). ``dataset`` may be one ``Dataset`` or a ``mixture.Mixture`` of several.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from t2mem import checkpoint, flow, lora
from t2mem.policy import T2MemPolicy
from t2mem.train import batches, groups, state
from t2mem.train.batches import Frame, PromptFn, Schedule, Step, StepInputs
from t2mem.train.data import Dataset, Episode
from t2mem.train.mixture import Mixture, distinct_episodes  # noqa: F401 (distinct_episodes: re-exported)
from t2mem.train.objective import Objective
from t2mem.train.recipe import JOINT, MEMORY_PHASE, POLICY_PHASE, STAGE1, Recipe

METRICS_FILE = "metrics.jsonl"
TRAINING_INFO = "training.json"
PROBE_ROWS = 24


class DataMismatchError(ValueError):
    """A resume with other data than the saved run's (another dataset list, order or weights, or
    a dataset whose episodes changed); the message says what differs."""

    def __init__(self, step_dir: Path, saved: dict[str, Any], given: dict[str, Any]):
        self.saved, self.given = saved, given

        def listed(d: dict[str, Any]) -> list[tuple[str, Any]]:
            parts = d.get("datasets", [d])
            return [(p.get("root"), p.get("weight")) for p in parts]

        a, b = listed(saved), listed(given)
        if [r for r, _ in a] != [r for r, _ in b]:
            what = f"the run was saved with --data {[r for r, _ in a]}, given {[r for r, _ in b]}"
        elif a != b:
            what = f"the run was saved with weights {[w for _, w in a]}, given {[w for _, w in b]}"
        else:
            what = f"the datasets' contents changed: saved {saved}, given {given}"
        super().__init__(
            f"{step_dir}: {what}; resume needs the same datasets in the same order with the same weights"
        )


@dataclass(frozen=True)
class Dist:
    """This process's place in a (possibly single-process) run."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str = "auto") -> tuple[Dist, torch.device]:
    """From torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK): process group and device.

    A plain ``python`` run is a world of one (no process group). gloo on CPU, NCCL on CUDA.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    dev = torch.device(f"cuda:{local}") if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return Dist(rank, world), dev


@dataclass
class _Window:
    """Metrics accumulated between two log lines."""

    losses: list[float] = field(default_factory=list)
    grad_norms: list[float] = field(default_factory=list)
    beta: list[np.ndarray] = field(default_factory=list)
    eta: list[np.ndarray] = field(default_factory=list)
    started: float = field(default_factory=time.perf_counter)


class Trainer:
    """Runs ``recipe`` on ``dataset`` from ``policy``'s current weights, writing under ``out``.

    ``resume``: continue from ``out/training`` if a state is there (the recipe and data must
    match). ``prompt_fn`` maps an episode to the prompt the model sees (the privileged sanity
    check names the target instead). ``init``: what ``training.json`` records of the checkpoint
    the weights came from (``mixture.init_record``).
    """

    def __init__(
        self,
        policy: T2MemPolicy,
        dataset: Dataset | Mixture,
        recipe: Recipe,
        out: Path,
        *,
        resume: bool = False,
        save_every: int = 200,
        log_every: int = 10,
        probe_every: int = 0,
        progress: bool = True,
        prompt_fn: PromptFn = batches.task_prompt,
        dist_info: Dist = Dist(),
        init: dict[str, Any] | None = None,
    ):
        self.policy = policy
        self.init = init  # training.json's "init": the starting checkpoint's data (mixture.init_record)
        self.data = dataset if isinstance(dataset, Mixture) else Mixture([dataset])
        self.recipe = recipe
        self.out = Path(out)
        self.save_every = save_every
        self.log_every = log_every
        self.probe_every = probe_every
        self.progress = progress
        self.prompt_fn = prompt_fn
        self.dist = dist_info
        if recipe.sequence_batch % dist_info.world or recipe.stage1_batch % dist_info.world:
            raise ValueError(
                f"batch sizes ({recipe.stage1_batch}, {recipe.sequence_batch}) must be multiples of the "
                f"world size {dist_info.world}"
            )
        if recipe.vlm_lora_rank:  # the recipe's VLM LoRA, before any parameter is named
            lora.attach(policy, recipe.lora(), seed=recipe.seed)
        self.objective = Objective(policy)
        self.schedule = Schedule(
            demo_stride=recipe.demo_stride,
            demo_offset=recipe.demo_offset,
            write_stride=recipe.write_stride,
            execution_horizon=recipe.execution_horizon,
            loss_frames=recipe.loss_frames,
            first_chunk_weight=recipe.first_chunk_weight,
        )
        self.update = 0
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self.optimizer_updates: dict[str, int] = {}
        self._names = {id(p): n for n, p in policy.named_parameters()}
        self._saved_optimizers: dict[str, torch.Tensor] = {}  # a resumed run's, until each phase starts
        self._phase: str | None = None
        self._model: torch.nn.Module = self.objective
        self._window = _Window()
        self._probe: tuple[list[StepInputs], list[StepInputs]] | None = None
        if resume and (found := state.latest(self.out)) is not None:
            self._resume(found)

    # -- public -------------------------------------------------------------------------------

    def run(self, until: int | None = None) -> None:
        """Train up to update ``until`` (default: the end of the recipe), then save."""
        end = self.recipe.total_updates if until is None else min(until, self.recipe.total_updates)
        bar = tqdm(
            total=self.recipe.total_updates,
            initial=self.update,
            disable=not (self.progress and self.dist.main),
            unit="upd",
            dynamic_ncols=True,
        )
        try:
            while self.update < end:
                phase, _, _ = self.recipe.phase_at(self.update)
                loss = self.train_step()
                bar.update(1)
                bar.set_postfix_str(f"{phase} loss {loss:.4f}")
                if self.update % self.log_every == 0 or self.update == end:
                    self._log(phase)
                if self.update % self.save_every == 0 and self.update < end:
                    self.save()
        finally:
            bar.close()
        self.save()

    def train_step(self) -> float:
        """One update of the active phase; returns its loss (averaged over ranks)."""
        phase, index, length = self.recipe.phase_at(self.update)
        model = self._enter(phase)
        opt = self._optimizer(phase)
        steps = self.batch(self.update)
        loss, stats = model(steps, memory=phase != STAGE1)
        loss.backward()
        params = [p for g in opt.param_groups for p in g["params"] if p.grad is not None]
        grad_norm = (
            torch.nn.utils.clip_grad_norm_(params, self.recipe.grad_clip) if params else torch.zeros(())
        )
        k = self.optimizer_updates.get(phase, 0)
        factor = self._lr_factor(phase, k, index, length)
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * factor
        opt.step()
        opt.zero_grad(set_to_none=True)
        self.optimizer_updates[phase] = k + 1
        self.update += 1
        value = loss.detach()
        if self.dist.world > 1:
            dist.all_reduce(value)
            value /= self.dist.world
        w = self._window
        w.losses.append(float(value))
        w.grad_norms.append(float(grad_norm))
        if not torch.isnan(stats["beta"]).any():
            w.beta.append(stats["beta"].cpu().numpy())
            w.eta.append(stats["eta"].cpu().numpy())
        return float(value)

    def batch(self, update: int) -> list[StepInputs]:
        """Update ``update``'s inputs for this rank's rows (a pure function of seed and update)."""
        phase, _, _ = self.recipe.phase_at(update)
        rng = np.random.default_rng([self.recipe.seed, update])
        episodes = self.data.episodes
        if phase == STAGE1:
            r = self.recipe
            frames = self.data.sample_frames(
                r.stage1_batch, rng, r.stage1_demo_view, r.demo_view_frames, r.stage1_first_without_prefix
            )
            plans = [[Step(f, write=False, loss=True)] for f in frames]
        else:
            rows = self.data.sample_episodes(self.recipe.sequence_batch, rng)
            plans = batches.pad_plans(
                [batches.sequence_plan(episodes, int(e), self.schedule, rng) for e in rows]
            )
        mine = list(range(self.dist.rank, len(plans), self.dist.world))
        return self._inputs(plans, int(rng.integers(2**62)), mine)

    def probe(self) -> dict[str, float]:
        """Replanning-frame loss of a fixed batch with the demo memory and with writes disabled.

        The batch: one sequence per distinct episode configuration (at most ``PROBE_ROWS``), the
        SDK's demo schedule (offset stride / 2), fixed noise and flow times, supervised at the
        replanning frames only (where the deployed policy is queried). The gap
        ``probe_no_writes - probe_memory`` is how much the memory lowers the loss;
        ``probe_view`` is the same first chunk predicted memory-free from the demo frame itself
        (the binding in view: what perfect recall could reach).
        """
        if self._probe is None:
            sched = Schedule(
                demo_stride=self.recipe.demo_stride,
                demo_offset=self.recipe.demo_stride // 2,
                write_stride=self.recipe.write_stride,
                execution_horizon=self.recipe.execution_horizon,
                loss_frames=0,
            )
            rng = np.random.default_rng([self.recipe.seed, 2**31])
            rows = self.data.probe_rows(PROBE_ROWS)
            eps = self.data.episodes
            plans = batches.pad_plans([batches.sequence_plan(eps, e, sched, rng) for e in rows])
            view = [[Step(view_frame(eps, e, sched.demo_offset), write=False, loss=True)] for e in rows]
            every = list(range(len(rows)))
            self._probe = (self._inputs(plans, 12345, every), self._inputs(view, 12345, every))
        sequences, view = self._probe
        with torch.no_grad():
            return {
                "probe_memory": float(self.objective(sequences, memory=True)[0]),
                "probe_no_writes": float(self.objective(sequences, memory=False)[0]),
                "probe_view": float(self.objective(view, memory=False)[0]),
            }

    def _inputs(self, plans: list[list[Step]], seed: int, rows: list[int]) -> list[StepInputs]:
        """Step inputs of ``rows`` of equal-length ``plans``; noise and flow times are drawn for
        all plans from ``seed`` (so any split of the rows sees the same draws)."""
        g = torch.Generator().manual_seed(seed)
        c = self.policy.cfg
        total = len(plans)
        out = []
        for j in range(len(plans[0])):
            noise = torch.randn(total, c.horizon, c.action_pad_dim, generator=g)
            tau = flow.sample_time(total, c.time_beta_alpha, generator=g)
            steps = [plans[b][j] for b in rows]
            out.append(
                batches.step_inputs(
                    self.policy, self.data.episodes, steps, noise[rows], tau[rows], self.prompt_fn
                )
            )
        return out

    def save(self) -> None:
        """Checkpoint + resume state (rank 0), then a barrier."""
        if self.dist.main:
            state.save(
                self.out,
                self.update,
                self.policy,
                self.optimizers,
                self.optimizer_updates,
                self.recipe.to_dict(),
                self.data_summary(),
            )
            checkpoint.save(self.policy, self.out)
            info = {
                "updates": self.update,
                "recipe": self.recipe.to_dict(),
                "schedule": self.recipe.schedule(),
                "write_schedule": write_schedule(self.recipe, self.policy.cfg.horizon),
                "data": self.data_summary(),
            }
            info["datasets"] = self.data.records()
            if self.init is not None:
                info["init"] = self.init
            (self.out / TRAINING_INFO).write_text(json.dumps(info, indent=2) + "\n")
        if self.dist.world > 1:
            dist.barrier()

    def data_summary(self) -> dict[str, Any]:
        """The data as the resume state records it (``Mixture.summary``)."""
        return self.data.summary()

    # -- phases and optimizers ----------------------------------------------------------------

    def _groups(self, phase: str) -> list[str]:
        return groups.phase_groups(self.recipe, phase)

    def _enter(self, phase: str) -> torch.nn.Module:
        """Freeze / unfreeze for ``phase`` and (re)wrap the objective for DDP on a change."""
        if phase != self._phase:
            groups.set_trainable(self.policy, self._groups(phase))
            self._phase = phase
            self._model = self.objective
            if self.dist.world > 1:
                self._model = DistributedDataParallel(self.objective, find_unused_parameters=True)
        return self._model

    def _optimizer(self, phase: str) -> torch.optim.Optimizer:
        if phase in self.optimizers:
            return self.optimizers[phase]
        r = self.recipe
        memory_side = {groups.MEMORY, groups.GATES}
        theta = [g for g in self._groups(JOINT) if g not in memory_side]
        spec = {
            STAGE1: [(self._groups(STAGE1), r.stage1_lr)],
            POLICY_PHASE: [(self._groups(POLICY_PHASE), r.policy_lr)],
            MEMORY_PHASE: [([groups.MEMORY], r.memory_lr), ([groups.GATES], r.gate_lr)],
            JOINT: [
                ([groups.MEMORY], r.joint_memory_lr),
                ([groups.GATES], r.joint_gate_lr),
                (theta, r.joint_policy_lr),
            ],
        }[phase]
        param_groups = [
            {"params": [p for _, p in groups.named(self.policy, gs)], "lr": lr, "base_lr": lr}
            for gs, lr in spec
        ]
        opt = torch.optim.AdamW(param_groups, betas=(0.9, 0.95), eps=1e-8, weight_decay=r.weight_decay)
        state.load_optimizer(self._saved_optimizers, phase, opt, self._names)
        self.optimizers[phase] = opt
        return opt

    def _lr_factor(self, phase: str, k: int, index: int, length: int) -> float:
        """Warm-up over the optimizer's first updates; Stage 1 then decays (cosine) to 10%."""
        factor = min(1.0, (k + 1) / max(1, self.recipe.warmup))
        if phase == STAGE1 and self.recipe.stage1_cosine:
            factor *= 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * index / max(1, length)))
        return factor

    def _resume(self, step_dir: Path) -> None:
        got = state.load_into(step_dir, self.policy)
        if not self.recipe.extends(Recipe.from_dict(got.recipe)):
            raise ValueError(
                f"{step_dir}: saved with another recipe; resume needs the same one (or more cycles)"
            )
        if got.data != self.data_summary():
            raise DataMismatchError(step_dir, got.data, self.data_summary())
        self.update = got.update
        self.optimizer_updates = got.optimizer_updates
        self._saved_optimizers = state.read_optimizers(step_dir)

    # -- logging ------------------------------------------------------------------------------

    def _log(self, phase: str) -> None:
        w = self._window
        self._window = _Window()
        if not self.dist.main or not w.losses:
            return
        p = self.policy
        row: dict[str, Any] = {
            "update": self.update,
            "phase": phase,
            "loss": float(np.mean(w.losses)),
            "grad_norm": float(np.mean(w.grad_norms)),
            "lr": [g["lr"] for g in self.optimizers[phase].param_groups],
            "seconds": time.perf_counter() - w.started,
            "gate": [float(torch.tanh(m.alpha.detach()).abs().mean()) for m in p.interface.memory],
            "step_multiplier": [float(0.5 * F.softplus(m.rho.detach())) for m in p.interface.memory],
        }
        if w.beta:
            row["beta"] = np.mean(w.beta, 0).round(4).tolist()
            row["eta"] = np.mean(w.eta, 0).round(4).tolist()
        if self.probe_every and (
            self.update % self.probe_every == 0 or self.update == self.recipe.total_updates
        ):
            row.update(self.probe())
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / METRICS_FILE, "a") as f:
            f.write(json.dumps(row) + "\n")


def view_frame(episodes: list[Episode], e: int, demo_offset: int) -> Frame:
    """The probe's memory-free frame with the cue in view: prefix frame ``demo_offset``, or for an
    episode without a prefix (its cue is shown during execution: ButtonUnmask) execution frame 0."""
    if episodes[e].demo_frames:
        return Frame(e, demo_offset, True)
    return Frame(e, 0, False)


def write_schedule(recipe: Recipe, horizon: int) -> dict[str, Any]:
    """The write schedule a checkpoint was trained with (what the client should use)."""
    offset = recipe.demo_offset
    return {
        "demo_stride": recipe.demo_stride,
        "demo_offset": offset
        if offset is not None
        else f"any in [0, {recipe.demo_stride}) (drawn per sequence)",
        "write_stride": recipe.write_stride,
        "execution_horizon": recipe.execution_horizon,
        "prediction_horizon": horizon,
    }
