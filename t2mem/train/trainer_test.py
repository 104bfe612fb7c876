"""The trainer: what each stage trains (parameter deltas), learning, gradients through writes, resume.

Zero-initialized parameters are perturbed first (``t2mem.testing.perturb``) so that no path is
inert and a parameter that should move does get a gradient.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from t2mem.config import LoRAConfig, get_config
from t2mem.policy import T2MemPolicy
from t2mem.testing import perturb, torch_threads
from t2mem.train import batches, data, groups, recipe, state
from t2mem.train.batches import Frame, Step
from t2mem.train.objective import Objective
from t2mem.train.trainer import Trainer

# Parameters with no consumer (see t2mem.policy): the last VLM layer computes keys and values
# only, and the last layer's interface update (its queries, read, fusion) and memory are never
# read by a later layer (17 of 18 memories are effective at the reference size).
LAST = get_config("tiny").depth - 1
DEAD_PREFIXES = (
    f"vlm.{LAST}.attn.q.",
    f"vlm.{LAST}.attn.o.",
    f"vlm.{LAST}.mlp.",
    f"vlm.{LAST}.pre_ffw_norm.",
    f"interface.memory.{LAST}.",
    f"interface.adapters.{LAST}.q.",
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def dataset(synthetic_data: Path) -> data.Dataset:
    return data.load(synthetic_data)


def make_policy(ds: data.Dataset, seed: int = 0) -> T2MemPolicy:
    return perturb(T2MemPolicy(get_config("tiny"), norm_stats=ds.norm_stats, seed=seed), seed).train()


def snapshot(policy: T2MemPolicy) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in policy.named_parameters()}


def changed(before: dict[str, torch.Tensor], policy: T2MemPolicy) -> set[str]:
    return {n for n, p in policy.named_parameters() if not torch.equal(before[n], p.detach())}


@pytest.mark.parametrize(
    "phase, trained",
    [
        ("stage1", {groups.POLICY, groups.PROPRIO, groups.VLM}),
        ("memory", {groups.MEMORY, groups.GATES}),
        ("policy", {groups.POLICY, groups.PROPRIO, groups.VLM}),
        ("joint", set(groups.GROUPS) - {groups.LORA}),
    ],
)
def test_each_stage_trains_exactly_its_groups(dataset, tmp_path, phase, trained):
    r = recipe.get_recipe(
        "test",
        mode="joint" if phase == "joint" else "alternating",
        stage1_updates=0 if phase != "stage1" else 1,
        memory_updates=1,
        policy_updates=1,
        joint_updates=1,
        demo_offset=2,
    )
    policy = make_policy(dataset)
    trainer = Trainer(policy, dataset, r, tmp_path, progress=False)
    while r.phase_at(trainer.update)[0] != phase:
        trainer.train_step()
    before = snapshot(policy)
    trainer.train_step()
    moved = changed(before, policy)
    names = {n for n, _ in policy.named_parameters()}
    in_group = {n for n in names if groups.group_of(n) in trained}
    live = {n for n in in_group if not n.startswith(DEAD_PREFIXES)}
    assert moved == live, f"unexpected: {sorted(moved - live)[:5]}; missing: {sorted(live - moved)[:5]}"


@pytest.mark.parametrize(
    "phase, trained",
    [
        ("stage1", {groups.LORA, groups.POLICY}),
        ("memory", {groups.MEMORY, groups.GATES}),
        ("policy", {groups.LORA, groups.POLICY, groups.PROPRIO}),
    ],
)
def test_paper_groups_with_vlm_lora(dataset, tmp_path, phase, trained):
    """The paper's table on the tiny model: VLM LoRA trains in Stage 1 and 2B, the base VLM and
    the vision encoder never; the proprio projection only from 2B on."""
    r = recipe.get_recipe(
        "test",
        train_vlm=False,
        stage1_proprio=False,
        vlm_lora_rank=2,
        stage1_updates=0 if phase != "stage1" else 1,
        memory_updates=1,
        policy_updates=1,
        demo_offset=2,
    )
    policy = perturb(
        T2MemPolicy(get_config("tiny", vlm_lora=r.lora()), norm_stats=dataset.norm_stats, seed=0), 0
    ).train()
    with torch.no_grad():  # B = 0 at attach time would leave A without a gradient in one step
        for n, p in policy.named_parameters():
            if n.endswith("lora_b"):
                p.normal_(0.0, 0.05)
    trainer = Trainer(policy, dataset, r, tmp_path, progress=False)
    while r.phase_at(trainer.update)[0] != phase:
        trainer.train_step()
    before = snapshot(policy)
    trainer.train_step()
    moved = changed(before, policy)
    in_group = {n for n, _ in policy.named_parameters() if groups.group_of(n) in trained}
    live = {n for n in in_group if not n.startswith(DEAD_PREFIXES)}
    assert moved == live, f"unexpected: {sorted(moved - live)[:5]}; missing: {sorted(live - moved)[:5]}"
    assert any(n.endswith("lora_a") for n in moved) == (groups.LORA in trained)


def test_trainer_attaches_the_recipes_lora(dataset, tmp_path):
    r = recipe.get_recipe("test", vlm_lora_rank=3, vlm_lora_targets=("q", "down"))
    policy = make_policy(dataset)
    Trainer(policy, dataset, r, tmp_path, progress=False)
    assert policy.cfg.vlm_lora == LoRAConfig(3, 16.0, ("q", "down"))
    assert policy.vlm[0].attn.q.lora_rank == 3 and policy.vlm[0].attn.k.lora_rank == 0
    with pytest.raises(ValueError, match="vlm_lora: the policy has rank 3"):
        Trainer(policy, dataset, recipe.get_recipe("test", vlm_lora_rank=4), tmp_path, progress=False)


def test_groups_cover_every_parameter():
    policy = T2MemPolicy(get_config("tiny"), device="meta")
    seen = {groups.group_of(n) for n, _ in policy.named_parameters()}
    assert seen == set(groups.GROUPS) - {groups.LORA}
    with_lora = T2MemPolicy(get_config("tiny", vlm_lora=LoRAConfig(rank=2)), device="meta")
    assert {groups.group_of(n) for n, _ in with_lora.named_parameters()} == set(groups.GROUPS)
    assert groups.group_of("interface.memory.0.alpha") == groups.GATES
    assert groups.group_of("interface.memory.2.rho") == groups.MEMORY
    assert groups.group_of("state_proj.weight") == groups.PROPRIO
    assert groups.group_of("vlm.1.mlp.gate_up.lora_b") == groups.LORA
    assert groups.group_of("vlm.1.mlp.gate_up.weight") == groups.VLM


def test_a_few_updates_lower_the_loss(dataset, tmp_path):
    """Stage 1 on the toy task; the loss is measured on a fixed batch (fixed noise and flow times)."""
    r = recipe.get_recipe(
        "test", stage1_updates=25, stage1_batch=8, stage1_lr=1e-3, stage1_demo_view=0.0, cycles=0, warmup=1
    )
    policy = make_policy(dataset)
    trainer = Trainer(policy, dataset, r, tmp_path, progress=False)
    steps = trainer.batch(0)

    def loss() -> float:
        with torch.no_grad():
            return float(trainer.objective(steps, memory=False)[0])

    first = loss()
    trainer.run()
    assert loss() < 0.5 * first


def two_rows(dataset) -> tuple[T2MemPolicy, list, torch.Tensor, torch.Tensor]:
    """A perturbed policy, the episodes, and fixed noise and flow times for 2 rows."""
    policy = make_policy(dataset)
    c = policy.cfg
    noise = torch.randn(2, c.horizon, c.action_pad_dim, generator=torch.Generator().manual_seed(0))
    return policy, dataset.episodes, noise, torch.full((2,), 0.5)


def test_gradients_reach_w0_and_rho_through_writes(dataset):
    policy, eps, noise, tau = two_rows(dataset)
    demo = [Step(Frame(i, 2, True), write=True, loss=False) for i in range(2)]
    act = [Step(Frame(i, 0, False), write=False, loss=True) for i in range(2)]

    def grads(write: bool) -> dict[str, torch.Tensor]:
        policy.zero_grad(set_to_none=True)
        first = [Step(s.frame, write=write, loss=False) for s in demo]
        steps = [batches.step_inputs(policy, eps, rows, noise, tau) for rows in (first, act)]
        Objective(policy)(steps, memory=True)[0].backward()
        return {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}

    with_write, without = grads(True), grads(False)
    for layer in range(LAST):
        rho = f"interface.memory.{layer}.rho"
        assert with_write[rho].abs() > 0, f"{rho}: no gradient through the write"
        assert rho not in without or without[rho].abs() == 0
        w1 = f"interface.memory.{layer}.w1"
        assert not torch.allclose(with_write[w1], without[w1]), f"{w1}: the write adds no gradient"
        assert with_write[f"interface.memory.{layer}.k_proj.weight"].abs().sum() > 0
    assert f"interface.memory.{LAST}.rho" not in with_write  # the last layer's memory has no reader


def test_resume_continues_bit_exactly(dataset, tmp_path):
    r = recipe.get_recipe("test", stage1_updates=3, demo_offset=None)  # stage1 3, memory 1, policy 1
    straight = make_policy(dataset)
    Trainer(straight, dataset, r, tmp_path / "a", progress=False, save_every=100).run()
    first = make_policy(dataset)
    Trainer(first, dataset, r, tmp_path / "b", progress=False, save_every=100).run(until=2)
    assert state.latest(tmp_path / "b").name == "update-000002"
    resumed = make_policy(dataset, seed=1)  # different weights: everything must come from the save
    t = Trainer(resumed, dataset, r, tmp_path / "b", progress=False, resume=True)
    assert t.update == 2 and t.optimizer_updates == {"stage1": 2}
    t.run()
    a, b = dict(straight.named_parameters()), dict(resumed.named_parameters())
    for n in a:
        assert torch.equal(a[n], b[n]), n
    oa = load_file(str(tmp_path / "a" / "training" / "update-000005" / state.OPTIMIZER_FILE))
    ob = load_file(str(tmp_path / "b" / "training" / "update-000005" / state.OPTIMIZER_FILE))
    assert oa.keys() == ob.keys() and all(torch.equal(oa[k], ob[k]) for k in oa)


def test_resume_survives_its_own_saves_removing_the_state_it_resumed_from(dataset, tmp_path):
    """Resumed at update 1 of Stage 1, saving every update: by the memory phase (update 3) the
    directory it resumed from is gone (only the newest two are kept); the phases' optimizers still
    get their saved moments, and the run equals the one never stopped."""
    r = recipe.get_recipe("test", stage1_updates=3, demo_offset=None)
    straight = make_policy(dataset)
    Trainer(straight, dataset, r, tmp_path / "a", progress=False, save_every=1).run()
    Trainer(make_policy(dataset), dataset, r, tmp_path / "b", progress=False, save_every=1).run(until=1)
    resumed = make_policy(dataset, seed=1)
    Trainer(resumed, dataset, r, tmp_path / "b", progress=False, save_every=1, resume=True).run()
    assert not (tmp_path / "b" / "training" / "update-000001").exists()
    a, b = dict(straight.named_parameters()), dict(resumed.named_parameters())
    assert all(torch.equal(a[n], b[n]) for n in a)


def test_resume_with_more_cycles_equals_the_longer_run(dataset, tmp_path):
    short, longer = recipe.get_recipe("test"), recipe.get_recipe("test", cycles=2)
    straight = make_policy(dataset)
    Trainer(straight, dataset, longer, tmp_path / "a", progress=False).run()
    extended = make_policy(dataset)
    Trainer(extended, dataset, short, tmp_path / "b", progress=False).run()
    Trainer(extended, dataset, longer, tmp_path / "b", progress=False, resume=True).run()
    a, b = dict(straight.named_parameters()), dict(extended.named_parameters())
    assert all(torch.equal(a[n], b[n]) for n in a)


def test_resume_refuses_another_recipe(dataset, tmp_path):
    r = recipe.get_recipe("test")
    Trainer(make_policy(dataset), dataset, r, tmp_path, progress=False).run(until=1)
    other = recipe.get_recipe("test", stage1_lr=1.0)
    with pytest.raises(ValueError, match="another recipe"):
        Trainer(make_policy(dataset), dataset, other, tmp_path, progress=False, resume=True)


def test_recipe_schedule_and_overrides():
    r = recipe.get_recipe("paper")
    assert r.schedule() == [
        ("stage1", 20_000),
        ("memory", 500),
        ("policy", 500),
        ("memory", 500),
        ("policy", 500),
    ]
    assert r.phase_at(20_000) == ("memory", 0, 500) and r.phase_at(21_999) == ("policy", 499, 500)
    assert recipe.get_recipe("paper", mode="joint").schedule() == [("stage1", 20_000), ("joint", 2_000)]
    o = recipe.parse_overrides(["cycles=1", "demo_offset=none", "train_vlm=true", "gate_lr=1e-3"])
    assert o == {"cycles": 1, "demo_offset": None, "train_vlm": True, "gate_lr": 1e-3}
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        recipe.parse_overrides(["nope=1"])


def test_probe_compares_memory_with_writes_disabled(dataset, tmp_path):
    policy = make_policy(dataset)
    trainer = Trainer(policy, dataset, recipe.get_recipe("test", demo_stride=4), tmp_path, progress=False)
    first = trainer.probe()
    assert set(first) == {"probe_memory", "probe_no_writes", "probe_view"}
    assert first["probe_memory"] != first["probe_no_writes"]  # the writes reach the first chunk
    assert trainer.probe() == first  # a fixed batch: the same numbers until the weights change


def test_first_chunk_weight_makes_the_loss_a_weighted_mean_over_frames(dataset):
    """Each row's loss is sum(w_t * l_t) / sum(w_t) over its supervised frames: with weight 3 on
    frame 0 and 1 on frame 5, that of the per-frame losses measured alone (memory-free, so the
    frames are independent)."""
    policy, eps, noise, tau = two_rows(dataset)
    objective = Objective(policy)
    rows = [
        [Step(Frame(i, t, False), write=False, loss=True, weight=w) for i in range(2)]
        for t, w in ((0, 3.0), (5, 1.0))
    ]
    with torch.no_grad():
        alone = [
            float(objective([batches.step_inputs(policy, eps, r, noise, tau)], memory=False)[0]) for r in rows
        ]
        both = float(
            objective([batches.step_inputs(policy, eps, r, noise, tau) for r in rows], memory=False)[0]
        )
    assert alone[0] != pytest.approx(alone[1], rel=1e-3)  # otherwise any weighting would pass
    assert both == pytest.approx((3.0 * alone[0] + alone[1]) / 4.0, rel=1e-5)
    assert both != pytest.approx((alone[0] + alone[1]) / 2.0, rel=1e-4)
