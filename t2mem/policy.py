"""The T2Mem policy: a pi0.5-shaped VLA with the observation-grounded memory interface.

One observation flows through four stages:

    prefix     images (ViT) + prompt through the VLM, bidirectional; its per-layer KV cache is
               computed once per observation                                  ``encode_prefix``
    interface  16 interface tokens through the action expert's layers (+ rank-r adapters on
               q/k/v), queries over valid VLM keys only; at each layer a memory read and the
               gated fusion; yields the interface keys/values the action tokens attend to and
               the bindings (K, V) of a write. A function of the observation and W alone, so it
               is computed once and reused by every Euler step                ``run_interface``
    denoise    proprio + 64 noisy action tokens through the expert (adaptive RMSNorm on flow
               time), attending to prefix, interface and themselves; 10 Euler steps   ``velocity``
    write      one adaptive write per layer from the same pass's bindings (reads precede it)

Public API (all batched over B episodes; ``states`` is ``list[FastState]``, one per layer, each
of batch B, owned by the caller and modified in place only where a call says ``in_place=True``,
the serving path that commits writes into the caller's slots):

    new_state(batch)                     -> states (copies of W0)
    reset_rows(states, rows)             -> states with W0 at ``rows``
    prepare(obs_dicts)                   -> Observation
    act(obs, states, noise=, write=)     -> ActResult(actions, pending, timings); W fixed
    commit_write(pending, in_place=)     -> StateResult(states, stats, timings)
    observe(obs, states, mask=, in_place=) -> StateResult: read-then-write of one observation
    loss(obs, states, actions, valid, write=) -> LossResult; differentiable (training)

``act`` never writes: with ``write=True`` (or a [B] bool mask) it returns a ``PendingWrite``
holding that observation's bindings, so a server can send the actions first and commit later.

Memory modes (``memory=``, ``MEMORY_MODES``), one checkpoint for both:

    on   the paper's T2Mem: the interface's keys and the proprio token(s) join the action
         expert's attention, the suffix positions are [interface | proprio | actions]
    off  pi0.5 itself (the paper's no-memory baseline): no interface pass, no proprio token;
         the H action tokens attend to the valid prefix and to each other, at positions
         length(prefix) + 0..H-1, as openpi's ``PI0Pytorch(pi05=True)`` computes them. Writes
         are accepted and change nothing (``commit_write`` / ``observe`` return the states as
         they came, with no stats); the fast state is never read.

Choices the paper leaves open, made here:
  * Interface tokens run through the expert layers' weights (+ adapters on q/k/v) with the
    adaptive norms evaluated without a condition, i.e. parameter-free RMSNorm and ungated
    residuals (adding norm scales would add parameters the paper's count does not have).
  * Proprio tokens belong to the denoised stream and get the same flow-time-conditioned norms as
    the action tokens (they are recomputed at every step anyway).
  * Suffix positions continue after the valid prefix: interface tokens first, then proprio and
    action tokens, so the interface's positions do not depend on the stream.
  * The last VLM layer computes keys and values only: its queries, outputs and FFN have no
    consumer (pi0 computes and drops them). Likewise the last layer's interface update (read,
    fusion, FFN) has no consumer (17 of 18 memories are effective); it is computed anyway, as
    its write, so that every layer's state evolves as the paper allocates it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from t2mem import flow, masks, memory
from t2mem.blocks import (
    AdaRMSNorm,
    DecoderLayer,
    fold_mask,
    kv_buffer,
    mq_attention,
    rope_half_tables,
    upcast,
    with_stream,
)
from t2mem.config import PolicyConfig
from t2mem.initialization import initialize_module
from t2mem.interface import Interface, interface_update
from t2mem.kernels import dispatch
from t2mem.kernels.dispatch import WritePlan
from t2mem.memory import FastState, WriteStats
from t2mem.normalize import NormStats
from t2mem.observation import Observation, observation_tokens, prepare, prepare_checked
from t2mem.timing import StageTimer
from t2mem.tokenizer import Tokenizer, get_tokenizer
from t2mem.vit import VisionTransformer


class PrefixCache(NamedTuple):
    """The VLM's per-layer keys and values of one observation batch."""

    k: list[torch.Tensor]  # per layer [B,K,P,D], RoPE applied
    v: list[torch.Tensor]  # per layer [B,K,P,D]
    valid: torch.Tensor  # [B,P] bool
    length: torch.Tensor  # [B] int64, valid prefix tokens (the suffix's first position)


class InterfaceOut(NamedTuple):
    """The interface pass of one observation batch (reads done with the given states)."""

    k: list[torch.Tensor]  # per layer [B,K,N,D] keys of the interface tokens (for action tokens)
    v: list[torch.Tensor]  # per layer [B,K,N,D]
    mem_k: list[torch.Tensor]  # per layer [B,Hm,N,dm] FP32 write keys
    mem_v: list[torch.Tensor]  # per layer [B,Hm,N,dm] FP32 write values
    tokens: torch.Tensor  # [B,N,W] interface state after the last layer (no consumer)


class DenoiseContext(NamedTuple):
    """What every Euler step reuses: cached keys/values, the mask, positions, proprio tokens.

    ``k``/``v`` per layer are either KV buffers [B,K,P+N+S,D] (``denoise_context``: prefix and
    interface written once, the last S slots overwritten in place by each step's stream, see
    ``t2mem.blocks.with_stream``) or the cached keys alone [B,K,P+N,D] (each step concatenates).
    With memory off (pi0.5) N = 0 and the stream is the H action tokens alone (S = H,
    ``proprio`` [B,0,W]).
    """

    k: list[torch.Tensor]  # per layer [B,K,P+N+S,D] prefix, interface, stream slots (or [B,K,P+N,D])
    v: list[torch.Tensor]  # per layer, as k
    mask: torch.Tensor  # [B,1,S*G,P+N+S] folded stream mask
    cos: torch.Tensor  # [B,S,1,D]
    sin: torch.Tensor  # [B,S,1,D]
    proprio: torch.Tensor  # [B,n_proprio,W]


@dataclass
class PendingWrite:
    """A write of one observation, not yet applied: commit it with ``T2MemPolicy.commit_write``.

    ``states`` are the pre-write states the actions were computed with (references, not
    copies); the write is a gradient step at those states.
    """

    states: list[FastState]
    keys: list[torch.Tensor]  # per layer [B,Hm,N,dm] FP32
    values: list[torch.Tensor]
    mask: torch.Tensor | None  # [B] bool, None = every row


@dataclass
class ActResult:
    actions: torch.Tensor  # [B,H,action_dim] FP32, the robot's units
    normalized: torch.Tensor  # [B,H,action_pad_dim] FP32, the model's output space
    pending: PendingWrite | None
    timings: dict[str, float] = field(default_factory=dict)  # ms: prefix, interface, denoise


@dataclass
class StateResult:
    states: list[FastState]
    stats: list[WriteStats] | None
    timings: dict[str, float] = field(default_factory=dict)  # ms
    # observe: the write's bindings (K, V per layer [B,Hm,N,dm] FP32; None with memory off)
    bindings: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None


@dataclass
class LossResult:
    loss: torch.Tensor | None  # [B] FP32 per-chunk masked MSE (None without actions)
    states: list[FastState]  # after the write (the input states without one)
    stats: list[WriteStats] | None


class JointOut(NamedTuple):
    """The uncached reference pass (``joint_forward``): everything it computed, per layer."""

    velocity: torch.Tensor  # [B,H,action_pad_dim]
    prefix_k: list[torch.Tensor]
    prefix_v: list[torch.Tensor]
    iface_k: list[torch.Tensor]
    iface_v: list[torch.Tensor]
    mem_k: list[torch.Tensor]
    mem_v: list[torch.Tensor]
    iface_tokens: torch.Tensor  # [B,N,W]


WriteArg = bool | torch.Tensor
MEMORY_MODES = ("on", "off")


def _on_meta(device: torch.device | str | None) -> bool:
    """Whether ``device`` is the meta device (shapes only, no storage)."""
    return torch.device(device or "cpu").type == "meta"


class T2MemPolicy(nn.Module):
    """SigLIP-shaped ViT + Gemma-shaped VLM + Gemma-shaped action expert + memory interface.

    Parameters are created on ``device`` in ``dtype`` and initialized with ``seed``
    (``initialize``); ``device="meta"`` allocates and initializes nothing (parameter counts,
    checkpoint loading), nor does ``seed=None``. ``norm_stats`` maps robot units to the
    model's (identity by default). ``memory`` "on" is T2Mem, "off" pi0.5 from the same weights
    (see the module docstring).
    """

    def __init__(
        self,
        cfg: PolicyConfig,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        norm_stats: NormStats | None = None,
        seed: int | None = 0,
        tokenizer: Tokenizer | None = None,
        memory: str = "on",
    ):
        super().__init__()
        if memory not in MEMORY_MODES:
            raise ValueError(f"memory: expected one of {list(MEMORY_MODES)}, got {memory!r}")
        self.cfg = cfg
        self.memory_mode = memory
        # A config naming a file-backed tokenizer ("gemma") takes the loaded one (t2mem.checkpoint).
        self.tokenizer = tokenizer if tokenizer is not None else get_tokenizer(cfg.tokenizer)
        if cfg.state_in_prompt and not hasattr(self.tokenizer, "encode_text"):
            raise ValueError(
                f"state_in_prompt: expected a tokenizer with encode_text (tokenizer {cfg.tokenizer!r})"
            )
        if self.tokenizer.vocab_size > cfg.vocab_size:
            raise ValueError(
                f"vocab_size: expected >= {self.tokenizer.vocab_size} (tokenizer {cfg.tokenizer!r})"
            )
        self.norm_stats = norm_stats or NormStats.identity(cfg.proprio_dim, cfg.action_dim)
        kw = dict(device=device, dtype=dtype)
        v, e = cfg.vlm, cfg.expert
        self.vision = VisionTransformer(cfg.vision, v.width, **kw)
        # On the meta device (a checkpoint's skeleton, weights assigned after) the embedding takes
        # an empty table: its default normal_ init there would import torch._dynamo (~1.3 s).
        table = torch.empty(cfg.vocab_size, v.width, **kw) if _on_meta(device) else None
        self.embed = nn.Embedding(cfg.vocab_size, v.width, _weight=table, **kw)
        self.vlm = nn.ModuleList(
            DecoderLayer(
                v.width, v.mlp_dim, v.num_heads, v.num_kv_heads, v.head_dim, None, cfg.norm_eps, **kw
            )
            for _ in range(v.depth)
        )
        if cfg.vlm_lora.enabled:  # LoRA on the VLM (t2mem.lora); zero delta at init
            for layer in self.vlm:
                layer.add_lora(cfg.vlm_lora.rank, cfg.vlm_lora.alpha, cfg.vlm_lora.targets)
        self.expert = nn.ModuleList(
            DecoderLayer(
                e.width, e.mlp_dim, e.num_heads, e.num_kv_heads, e.head_dim, e.width, cfg.norm_eps, **kw
            )
            for _ in range(e.depth)
        )
        self.final_norm = AdaRMSNorm(e.width, e.width, cfg.norm_eps, **kw)
        self.interface = Interface(
            cfg.memory, e.depth, e.num_heads * e.head_dim, e.num_kv_heads * e.head_dim, **kw
        )
        self.state_proj = nn.Linear(cfg.state_pad_dim, cfg.proprio_tokens * e.width, **kw)
        self.action_in = nn.Linear(cfg.action_pad_dim, e.width, **kw)
        self.action_out = nn.Linear(e.width, cfg.action_pad_dim, **kw)
        self.time_mlp_in = nn.Linear(e.width, e.width, **kw)
        self.time_mlp_out = nn.Linear(e.width, e.width, **kw)
        # Which path commits in-place (serving) writes, per batch size: the torch closed form
        # until ``plan_writes`` measures (t2mem.kernels.dispatch); ``write_kernel`` says which.
        self.write_plan: WritePlan = dispatch.unplanned()
        # What runs ``act``'s Euler loop: None, this module's ``sample``; else an object with
        # ``sample(ctx, noise)`` and ``max_batch`` (t2mem.graphs: padded buckets, CUDA graphs).
        self.denoiser: Any = None
        if seed is not None and not _on_meta(device):
            self.initialize(seed)

    # -----------------------------------------------------------------------------------------
    # Parameters

    def initialize(self, seed: int = 0) -> T2MemPolicy:
        """Random init (deterministic in ``seed`` per device): linear/conv N(0, 1/fan_in), zero
        biases, LayerNorms (1, 0); then each module's own rule (zero modulations and adapter
        up-projections, Gemma norm scales 0, W0 N(0, 0.02^2) / 0, tanh(alpha) = 0.01, rho)."""
        dev = next(self.parameters()).device
        initialize_module(self, torch.Generator(device=dev).manual_seed(seed))
        return self

    def fp32_names(self) -> set[str]:
        """Parameters kept in FP32 whatever the weights' dtype: W0 and rho of every layer."""
        return {
            n
            for n, _ in self.named_parameters()
            if n.startswith("interface.memory.") and n.rsplit(".", 1)[-1] in ("w1", "b1", "w2", "b2", "rho")
        }

    def cast_weights(self, dtype: torch.dtype) -> T2MemPolicy:
        """Cast every weight to ``dtype`` except W0 and rho (FP32 always)."""
        keep = self.fp32_names()
        with torch.no_grad():
            for n, p in self.named_parameters():
                p.data = p.data.to(torch.float32 if n in keep else dtype)
        return self

    @property
    def memory_on(self) -> bool:
        """Whether the memory interface takes part (``memory="on"``, T2Mem) or not (pi0.5)."""
        return self.memory_mode == "on"

    @property
    def dtype(self) -> torch.dtype:
        """Compute dtype of the transformer stacks (FP32, or BF16 after ``cast_weights``)."""
        return self.embed.weight.dtype

    @property
    def device(self) -> torch.device:
        return self.embed.weight.device

    # -----------------------------------------------------------------------------------------
    # Fast state

    def init_states(self) -> list[FastState]:
        """W0 of every layer: the learned parameters (leading dim 1, FP32). Do not modify."""
        return self.interface.init_states()

    def new_state(self, batch: int, *, differentiable: bool = False) -> list[FastState]:
        """Fresh fast states for ``batch`` episodes: independent FP32 copies of W0 (a reset).

        ``differentiable=True`` keeps the copies attached to W0 (training); otherwise they are
        plain tensors the caller owns.
        """
        with torch.set_grad_enabled(differentiable and torch.is_grad_enabled()):
            return [memory.expand_state(w0, batch) for w0 in self.init_states()]

    def reset_rows(self, states: list[FastState], rows: torch.Tensor) -> list[FastState]:
        """New states equal to ``states`` except W0 at rows where ``rows`` [B] bool is True."""
        with torch.no_grad():
            out = []
            for s, w0 in zip(states, self.init_states()):
                fields = []
                for t, t0 in zip(s, w0):
                    keep = rows.to(t.device).view(-1, *([1] * (t.dim() - 1)))
                    fields.append(torch.where(keep, t0.to(t.dtype), t))
                out.append(FastState(*fields))
            return out

    def _check_states(self, states: Sequence[FastState], batch: int) -> None:
        if len(states) != self.cfg.depth:
            raise ValueError(f"states: expected {self.cfg.depth} layers, got {len(states)}")
        for l, (s, w0) in enumerate(zip(states, self.init_states())):
            for name, t, t0 in zip(FastState._fields, s, w0):
                if t.shape[1:] != t0.shape[1:] or t.shape[0] not in (1, batch):
                    raise ValueError(
                        f"states[{l}].{name}: expected shape [{batch}, {', '.join(map(str, t0.shape[1:]))}], "
                        f"got {list(t.shape)}"
                    )

    # -----------------------------------------------------------------------------------------
    # Inputs

    def prepare(self, observations: Sequence[Mapping[str, Any]] | Mapping[str, Any]) -> Observation:
        """Observation dicts -> an ``Observation`` on the model's device (see t2mem.observation)."""
        return prepare(observations, self.cfg, self.tokenizer, self.norm_stats, self.device)

    def prepare_checked(
        self, observations: Sequence[Mapping[str, Any]], token_ids: Sequence[Sequence[int]]
    ) -> Observation:
        """``prepare`` for observations already validated and tokenized by the caller (a server's
        request validation): no second check, no second tokenization."""
        return prepare_checked(
            observations, token_ids, self.tokenizer.pad_id, self.cfg, self.norm_stats, self.device
        )

    def prompt_tokens(self, observation: Mapping[str, Any]) -> list[int]:
        """The token ids of a (valid) observation's prompt as this config formats it: the
        plain prompt, or with its normalized, discretized state (``state_in_prompt``)."""
        return observation_tokens(observation, self.cfg, self.tokenizer, self.norm_stats)

    def _as_obs(self, obs: Observation | Sequence[Mapping[str, Any]] | Mapping[str, Any]) -> Observation:
        return obs if isinstance(obs, Observation) else self.prepare(obs)

    def prepare_actions(
        self, actions: torch.Tensor, valid: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Robot-unit actions [B,H,action_dim] -> normalized, zero-padded [B,H,action_pad_dim]
        and the loss mask [B,H,action_pad_dim] (valid steps x the first action_dim channels).
        ``valid`` [B,H] bool marks valid future steps (all if None)."""
        c = self.cfg
        a = torch.as_tensor(actions, dtype=torch.float32, device=self.device)
        if a.shape[1:] != (c.horizon, c.action_dim):
            raise ValueError(f"actions: expected [B, {c.horizon}, {c.action_dim}], got {list(a.shape)}")
        out = a.new_zeros(a.shape[0], c.horizon, c.action_pad_dim)
        out[..., : c.action_dim] = self.norm_stats.normalize_actions(a)
        return out, self.loss_mask(valid, a.shape[0])

    def loss_mask(self, valid: torch.Tensor | None, batch: int) -> torch.Tensor:
        """[B,H] or [B,H,A] bool (or None) -> [B,H,action_pad_dim] bool, channels >= action_dim off."""
        c = self.cfg
        chan = torch.arange(c.action_pad_dim, device=self.device) < c.action_dim  # [A]
        if valid is None:
            return chan.expand(batch, c.horizon, c.action_pad_dim)
        valid = valid.to(self.device, torch.bool)
        if valid.dim() == 2:
            valid = valid.unsqueeze(-1)
        return valid & chan

    # -----------------------------------------------------------------------------------------
    # Stage 1: prefix

    def _rope(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """RoPE tables [B,S,1,D] of the joint attention for positions [B,S]."""
        return rope_half_tables(positions, self.cfg.vlm.head_dim, self.cfg.rope_base)

    def _groups(self) -> int:
        return self.cfg.vlm.num_heads // self.cfg.vlm.num_kv_heads

    def embed_prefix(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """Prefix tokens [B,P,Wv] (cameras in config order, then the prompt) and validity [B,P]."""
        b, c = obs.image_mask.shape
        n = self.cfg.vision.tokens_per_image
        img = self.vision(obs.images.flatten(0, 1)).reshape(b, c * n, -1)  # [B,C*n,Wv]
        txt = self.embed(obs.tokens) * math.sqrt(self.cfg.vlm.width)  # [B,T,Wv]
        x = torch.cat([img, txt.to(img.dtype)], dim=1)  # [B,P,Wv]
        valid = torch.cat([obs.image_mask.repeat_interleave(n, dim=1), obs.token_mask], dim=1)  # [B,P]
        return x, valid

    def encode_prefix(self, obs: Observation) -> PrefixCache:
        """The VLM's KV cache of the observation. Bidirectional over valid tokens; no suffix.

        The last layer computes keys and values only (its queries and outputs have no consumer).
        Cost: ViT + about 2 P (attention + GeGLU weights) multiply-adds per VLM layer.
        """
        x, valid = self.embed_prefix(obs)
        p = x.shape[1]
        positions = (valid.cumsum(-1) - 1).clamp_min(0)  # [B,P]
        cos, sin = self._rope(positions)
        t = masks.types(p, masks.PREFIX, x.device)
        mask = fold_mask(masks.block_mask(t, t, valid), self._groups(), self.dtype)
        ks, vs = [], []
        for l, layer in enumerate(self.vlm):
            h, _ = layer.attn_input(x)
            if l + 1 == len(self.vlm):
                k, v = layer.attn.kv(h, cos, sin)
            else:
                q, k, v = layer.attn.qkv(h, cos, sin)
                x = layer.attn_residual(x, mq_attention(q, k, v, mask), None)
                x = layer.ffw_residual(x)
            ks.append(k)
            vs.append(v)
        return PrefixCache(ks, vs, valid, valid.sum(-1))

    # -----------------------------------------------------------------------------------------
    # Stage 2: interface (reads)

    def run_interface(self, prefix: PrefixCache, states: Sequence[FastState]) -> InterfaceOut:
        """Interface tokens through every expert layer; reads ``states``; writes nothing.

        Interface queries attend to the layer's valid VLM keys only; there is no flow-time
        condition, so the result depends on the observation and the states alone.
        """
        cfg = self.cfg.memory
        b = prefix.valid.shape[0]
        dev = prefix.valid.device
        n = cfg.num_tokens
        e = self.interface.embeddings.to(self.dtype).unsqueeze(0).expand(b, n, cfg.width)  # [B,N,W]
        cos, sin = self._rope(prefix.length[:, None] + torch.arange(n, device=dev))  # [B,N,1,D]
        p = prefix.valid.shape[1]
        mask = fold_mask(
            masks.block_mask(
                masks.types(n, masks.INTERFACE, dev), masks.types(p, masks.PREFIX, dev), prefix.valid
            ),
            self._groups(),
            self.dtype,
        )
        mrope = self.interface.rope(dev)
        ks, vs, mks, mvs = [], [], [], []
        for l, (layer, adapter, mem) in enumerate(
            zip(self.expert, self.interface.adapters, self.interface.memory)
        ):
            h, _ = layer.attn_input(e, None)
            q, k, v = layer.attn.qkv(h, cos, sin, adapter)
            u = layer.attn.o(mq_attention(q, prefix.k[l], prefix.v[l], mask))  # [B,N,W]
            e, mk, mv = interface_update(layer, mem, states[l], e, u, mrope)
            ks.append(k)
            vs.append(v)
            mks.append(mk)
            mvs.append(mv)
        return InterfaceOut(ks, vs, mks, mvs, e)

    def interface_pass(self, prefix: PrefixCache, states: Sequence[FastState]) -> InterfaceOut | None:
        """``run_interface`` with memory on; None with memory off (pi0.5 has no interface)."""
        return self.run_interface(prefix, states) if self.memory_on else None

    # -----------------------------------------------------------------------------------------
    # Stage 3: denoising

    def time_condition(self, tau: torch.Tensor) -> torch.Tensor:
        """Flow time [B] -> adaptive-norm condition [B,W]: swish(out(swish(in(sincos(tau)))))."""
        c = self.cfg
        emb = flow.time_embedding(
            tau, c.expert.width, c.time_min_period, c.time_max_period, getattr(torch, c.time_embedding_dtype)
        ).to(self.dtype)
        return F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(emb))))

    def proprio_tokens(self, state: torch.Tensor) -> torch.Tensor:
        """Normalized padded state [B,state_pad_dim] -> [B,n_proprio,W]."""
        b = state.shape[0]
        return self.state_proj(state.to(self.dtype)).view(b, self.cfg.proprio_tokens, self.cfg.expert.width)

    def _stream_types(self, device: torch.device, proprio: bool = True) -> torch.Tensor:
        """Token types of the denoised stream: [proprio | actions], or the actions alone."""
        c = self.cfg
        return torch.cat(
            [
                masks.types(c.proprio_tokens if proprio else 0, masks.PROPRIO, device),
                masks.types(c.horizon, masks.ACTION, device),
            ]
        )

    def denoise_context(
        self, prefix: PrefixCache, iface: InterfaceOut | None, state: torch.Tensor
    ) -> DenoiseContext:
        """Everything the Euler steps share (built once per observation).

        Keys and values per layer are KV buffers [B,K,P+N+S,D] (weights' dtype): the prefix and
        interface KV copied in once, then S stream slots (zero here) that every ``velocity``
        call overwrites in place under no-grad, so no step copies the prefix again. A context
        serves one denoise loop at a time. ``iface`` None (memory off): pi0.5's context, the
        prefix KV alone and a stream of the H action tokens at positions length + 0..H-1.
        """
        c = self.cfg
        dev = prefix.valid.device
        b, p = prefix.valid.shape
        on = iface is not None
        n = c.memory.num_tokens if on else 0
        stream = self._stream_types(dev, proprio=on)
        s = stream.shape[0]
        k_types = torch.cat([masks.types(p, masks.PREFIX, dev), masks.types(n, masks.INTERFACE, dev), stream])
        k_valid = torch.cat([prefix.valid, prefix.valid.new_ones(b, n + s)], dim=1)  # [B,P+N+S]
        mask = fold_mask(masks.block_mask(stream, k_types, k_valid), self._groups(), self.dtype)
        cos, sin = self._rope(prefix.length[:, None] + n + torch.arange(s, device=dev))  # [B,S,1,D]
        if on:
            k = [kv_buffer([pk, ik], s) for pk, ik in zip(prefix.k, iface.k)]  # [B,K,P+N+S,D]
            v = [kv_buffer([pv, iv], s) for pv, iv in zip(prefix.v, iface.v)]
            proprio = self.proprio_tokens(state)  # [B,n_proprio,W]
        else:
            k = [kv_buffer([pk], s) for pk in prefix.k]  # [B,K,P+H,D]
            v = [kv_buffer([pv], s) for pv in prefix.v]
            proprio = prefix.k[0].new_zeros(b, 0, c.expert.width)  # [B,0,W]
        return DenoiseContext(k, v, mask, cos, sin, proprio)

    def velocity(self, ctx: DenoiseContext, x_t: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Predicted velocity v(x_tau, tau) [B,H,A] FP32 for noisy actions x_t [B,H,A], tau [B].

        Cost per call: about 2 S (attention + GeGLU weights) multiply-adds per expert layer, plus
        attention over P + N + S keys, S = n_proprio + H. With ``ctx``'s KV buffers and grad off,
        the step's stream keys/values go into the buffers' tails in place (``with_stream``);
        with grad on (training) they are concatenated to the cached part (autograd-safe).
        """
        cond = self.time_condition(tau)  # [B,W]
        total = ctx.mask.shape[-1]  # P + N + S
        x = torch.cat([ctx.proprio, self.action_in(x_t.to(self.dtype))], dim=1)  # [B,S,W]
        for l, layer in enumerate(self.expert):
            h, gate = layer.attn_input(x, cond)
            q, k, v = layer.attn.qkv(h, ctx.cos, ctx.sin)
            keys = with_stream(ctx.k[l], k, total)  # [B,K,P+N+S,D]
            values = with_stream(ctx.v[l], v, total)
            x = layer.attn_residual(x, mq_attention(q, keys, values, ctx.mask), gate)
            x = layer.ffw_residual(x, cond)
        h, _ = self.final_norm(x[:, ctx.proprio.shape[1] :], cond)  # [B,H,W]
        return upcast(self.action_out(h))

    def sample(self, ctx: DenoiseContext, noise: torch.Tensor) -> torch.Tensor:
        """Euler integration from noise [B,H,A] at tau = 1 to actions at tau = 0 (normalized)."""
        return flow.euler_sample(
            lambda x, tau: self.velocity(ctx, x, tau), noise, self.cfg.num_steps, self.cfg.euler_taus
        )

    def make_noise(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Standard normal eps [B,H,action_pad_dim] FP32 on the model's device (drawn on the
        generator's device, so a CPU generator gives the same noise for a CPU or GPU model)."""
        c = self.cfg
        dev = generator.device if generator is not None else self.device
        eps = torch.randn(batch, c.horizon, c.action_pad_dim, generator=generator, device=dev)
        return eps.to(self.device)

    # -----------------------------------------------------------------------------------------
    # Stage 4: write

    def apply_write(
        self,
        states: Sequence[FastState],
        keys: Sequence[torch.Tensor],
        values: Sequence[torch.Tensor],
        mask: torch.Tensor | None,
        *,
        adaptive: bool | None = None,
        in_place: bool = False,
    ) -> tuple[list[FastState], list[WriteStats]]:
        """One adaptive write per layer (``t2mem.memory.write``) with the layer's W0 and rho.

        Args: per-layer states (batch B, or 1 to broadcast), bindings K, V [B,Hm,N,dm] FP32,
        mask [B] bool or None; ``adaptive`` overrides the config's (False: the beta = 1 control);
        ``in_place`` commits into the given states (batch B; serving: no state-sized allocation,
        not differentiable). Otherwise returns new states (inputs untouched); differentiable
        when called with grad enabled (training). Returns the states and per-layer stats.
        """
        adaptive = self.cfg.memory.adaptive if adaptive is None else adaptive
        mems = self.interface.memory
        if in_place:  # the serving write, by the path ``write_plan`` serves at this batch size
            rhos = [mem.rho for mem in mems]
            stats = dispatch.write_in_place(
                self.write_plan, states, self.init_states(), keys, values, rhos, adaptive=adaptive, mask=mask
            )
            return list(states), stats
        new, stats = [], []
        for s, w0, mem, k, v in zip(states, self.init_states(), mems, keys, values):
            if s.batch != k.shape[0]:
                s = memory.expand_state(s, k.shape[0]) if s.batch == 1 else s
            ns, st = memory.write(s, w0, k, v, mem.rho, adaptive=adaptive, mask=mask)
            new.append(ns)
            stats.append(st)
        return new, stats

    def plan_writes(self, mode: str | None = None, max_batch: int = 16, **kw: Any) -> WritePlan:
        """Choose the serving write by measurement on this machine (``dispatch.plan_writes``):
        both paths timed on this config's shapes at B = 1, 4, 16, ... up to ``max_batch``;
        ``mode`` auto/on/off pins it (None: ``T2MEM_FUSED_WRITE``). Keeps and returns the plan
        (``write_plan``). A server calls it before taking requests (it builds the kernel)."""
        rho = torch.stack([mem.rho.detach() for mem in self.interface.memory]).float()
        init = [w0.map(torch.Tensor.detach) for w0 in self.init_states()]
        with torch.no_grad():
            plan = dispatch.plan_writes(
                init, rho, self.cfg.memory.num_tokens, mode=mode, max_batch=max_batch, **kw
            )
        self.write_plan = plan
        return plan

    @torch.no_grad()
    def write_path(self, states: Sequence[FastState], keys: Sequence[torch.Tensor]) -> str:
        """The path an in-place write of these states and keys takes (``fused`` / ``torch``; ``none``
        with memory off), as ``commit_write`` and ``observe`` run it (without autograd): what a
        record of the write names, so that its replay runs the same."""
        if not self.memory_on:
            return "none"
        return dispatch.served_path(self.write_plan, states, keys)

    def write_kernel(self) -> str:
        """What performs serving (in-place) writes, in words: the plan's one-line summary."""
        return self.write_plan.summary()

    @staticmethod
    def _write_mask(write: WriteArg, batch: int, device: torch.device) -> tuple[bool, torch.Tensor | None]:
        """(whether to write, [B] bool mask or None for all rows)."""
        if isinstance(write, torch.Tensor):
            m = write.to(device=device, dtype=torch.bool)
            if m.shape != (batch,):
                raise ValueError(f"write mask: expected shape ({batch},), got {tuple(m.shape)}")
            return True, m
        return bool(write), None

    # -----------------------------------------------------------------------------------------
    # Serving API

    @torch.no_grad()
    def act(
        self,
        obs: Observation | Sequence[Mapping[str, Any]] | Mapping[str, Any],
        states: Sequence[FastState],
        *,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        write: WriteArg = False,
        sync: bool = False,
    ) -> ActResult:
        """Actions for a batch with W held fixed (reads only).

        Args:
            obs: an ``Observation`` batch or observation dicts (B of them).
            states: per-layer fast states of the B episodes (batch B, or 1 to broadcast).
            noise: [B,H,action_pad_dim] initial noise (fixed noise gives identical actions);
                drawn from ``generator`` otherwise.
            write: False, True, or a [B] bool mask: return a ``PendingWrite`` of this
                observation for ``commit_write`` (applied by the caller after the reply).
            sync: synchronize the device at stage boundaries for the timings.
        Returns: ``ActResult`` with timings (ms) for prefix, interface, denoise.
        """
        obs = self._as_obs(obs)
        b = obs.batch
        self._check_states(states, b)
        do_write, mask = self._write_mask(write, b, self.device)
        timer = StageTimer(sync, self.device)
        with timer.stage("prefix"):
            prefix = self.encode_prefix(obs)
        with timer.stage("interface"):
            iface = self.interface_pass(prefix, states)
        with timer.stage("denoise"):
            if noise is None:
                noise = self.make_noise(b, generator)
            elif noise.shape != (b, self.cfg.horizon, self.cfg.action_pad_dim):
                raise ValueError(
                    f"noise: expected [{b}, {self.cfg.horizon}, {self.cfg.action_pad_dim}], "
                    f"got {list(noise.shape)}"
                )
            sample = self.sample if self.denoiser is None else self.denoiser.sample
            x0 = sample(self.denoise_context(prefix, iface, obs.state), noise.to(self.device, torch.float32))
            actions = self.norm_stats.unnormalize_actions(x0[..., : self.cfg.action_dim])
        pending = None
        if do_write:
            keys, values = (iface.mem_k, iface.mem_v) if iface is not None else ([], [])
            pending = PendingWrite(list(states), keys, values, mask)
        return ActResult(actions, x0, pending, timer.ms)

    @torch.no_grad()
    def commit_write(
        self,
        pending: PendingWrite,
        *,
        states: Sequence[FastState] | None = None,
        in_place: bool = False,
        sync: bool = False,
    ) -> StateResult:
        """Apply a pending write: W' = W - mask * beta * eta * g at every layer.

        ``states`` defaults to the states the actions were computed with. Returns new states
        (the inputs are not modified; with ``in_place`` the inputs themselves, written) and
        per-layer ``WriteStats``; timings: write (ms). With memory off: the states as they
        came, no stats (nothing is written).
        """
        states = list(pending.states if states is None else states)
        if not self.memory_on:
            return StateResult(states, [], {"write": 0.0})
        self._check_states(states, pending.keys[0].shape[0])
        timer = StageTimer(sync, self.device)
        with timer.stage("write"):
            new, stats = self.apply_write(
                states, pending.keys, pending.values, pending.mask, in_place=in_place
            )
        return StateResult(new, stats, timer.ms)

    @torch.no_grad()
    def observe(
        self,
        obs: Observation | Sequence[Mapping[str, Any]] | Mapping[str, Any],
        states: Sequence[FastState],
        *,
        mask: torch.Tensor | None = None,
        in_place: bool = False,
        sync: bool = False,
    ) -> StateResult:
        """Read-then-write of one observation per episode (demonstration prefix, midpoint writes).

        ``mask`` [B] bool selects the episodes that write (all if None); ``in_place`` commits
        into ``states`` (batch B) instead of returning new ones. Timings: prefix, interface,
        write (ms). With memory off nothing is computed: the states as they came, no stats.
        """
        obs = self._as_obs(obs)
        b = obs.batch
        self._check_states(states, b)
        if not self.memory_on:
            return StateResult(list(states), [], {"prefix": 0.0, "interface": 0.0, "write": 0.0})
        _, mask = self._write_mask(mask if mask is not None else True, b, self.device)
        timer = StageTimer(sync, self.device)
        with timer.stage("prefix"):
            prefix = self.encode_prefix(obs)
        with timer.stage("interface"):
            iface = self.run_interface(prefix, states)
        with timer.stage("write"):
            new, stats = self.apply_write(states, iface.mem_k, iface.mem_v, mask, in_place=in_place)
        return StateResult(new, stats, timer.ms, (iface.mem_k, iface.mem_v))

    # -----------------------------------------------------------------------------------------
    # Training

    def loss(
        self,
        obs: Observation,
        states: Sequence[FastState],
        actions: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        *,
        write: WriteArg = False,
        noise: torch.Tensor | None = None,
        tau: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> LossResult:
        """Flow-matching loss of one observation step, differentiable through reads and writes.

        Args:
            obs: B observations (one time step of B sequences).
            states: the fast states before this step (``new_state(B, differentiable=True)`` at
                the start of a sequence, then the ``states`` of the previous result).
            actions: normalized padded chunks [B,H,action_pad_dim] (``prepare_actions``);
                None for a frame that only writes (e.g. a demonstration frame).
            valid: [B,H] or [B,H,A] bool loss mask (``prepare_actions`` gives one); channels
                >= action_dim are never supervised.
            write: False, True or a [B] bool mask: the scheduled write of this observation,
                applied after the read (reads precede writes).
            noise, tau: fixed eps [B,H,A] and flow time [B]; sampled otherwise
                (tau ~ Beta(1.5, 1) * 0.999 + 0.001).
        Returns: per-chunk loss [B] (masked MSE of v - (eps - A), normalized by valid elements)
        and the post-write states. With memory off: pi0.5's loss, nothing written.
        """
        b = obs.batch
        self._check_states(states, b)
        prefix = self.encode_prefix(obs)
        iface = self.interface_pass(prefix, states)
        loss = None
        if actions is not None:
            a = actions.to(self.device, torch.float32)
            eps = self.make_noise(b, generator) if noise is None else noise.to(self.device, torch.float32)
            t = (
                flow.sample_time(b, self.cfg.time_beta_alpha, generator=generator, device=self.device)
                if tau is None
                else tau.to(self.device, torch.float32)
            )
            ctx = self.denoise_context(prefix, iface, obs.state)
            v = self.velocity(ctx, flow.noisy_actions(a, eps, t), t)
            loss = flow.masked_chunk_mse(v, flow.velocity_target(a, eps), self.loss_mask(valid, b))
        do_write, mask = self._write_mask(write, b, self.device)
        if do_write and iface is not None:
            new, stats = self.apply_write(states, iface.mem_k, iface.mem_v, mask)
        else:
            new, stats = list(states), None
        return LossResult(loss, new, stats)

    # -----------------------------------------------------------------------------------------
    # Uncached reference path (tests, debugging)

    def joint_forward(
        self, obs: Observation, states: Sequence[FastState], x_t: torch.Tensor, tau: torch.Tensor
    ) -> JointOut:
        """One pass over the whole sequence [prefix | interface | proprio | actions] per layer.

        Every token type goes through its own weights, all queries attend jointly under the
        full mask of ``t2mem.masks``, and the memory is read inside the pass. Nothing is cached
        or reused: this is the reference the cached stages must equal (memory on only).
        """
        if not self.memory_on:
            raise ValueError("joint_forward: the T2Mem reference pass (memory on); got memory 'off'")
        c = self.cfg
        b = obs.batch
        xp, valid = self.embed_prefix(obs)  # [B,P,Wv]
        p, n, s = xp.shape[1], c.memory.num_tokens, c.stream_len
        dev = xp.device
        e = self.interface.embeddings.to(self.dtype).unsqueeze(0).expand(b, n, c.memory.width)
        cond = self.time_condition(tau)
        xs = torch.cat([self.proprio_tokens(obs.state), self.action_in(x_t.to(self.dtype))], dim=1)  # [B,S,W]
        k_types = torch.cat(
            [masks.types(p, masks.PREFIX, dev), masks.types(n, masks.INTERFACE, dev), self._stream_types(dev)]
        )
        k_valid = torch.cat([valid, valid.new_ones(b, n + s)], dim=1)  # [B,T]
        mask = fold_mask(
            masks.block_mask(k_types, k_types, k_valid), self._groups(), self.dtype
        )  # [B,1,T*G,T]
        length = valid.sum(-1, keepdim=True)  # [B,1]
        positions = torch.cat(
            [(valid.cumsum(-1) - 1).clamp_min(0), length + torch.arange(n + s, device=dev)], dim=1
        )  # [B,T]
        cos, sin = self._rope(positions)
        cp, ci, cs = cos.split([p, n, s], dim=1)
        sp, si, ss = sin.split([p, n, s], dim=1)
        mrope = self.interface.rope(dev)
        out = {k: [] for k in ("pk", "pv", "ik", "iv", "mk", "mv")}
        for l in range(c.depth):
            vl, ex = self.vlm[l], self.expert[l]
            adapter, mem = self.interface.adapters[l], self.interface.memory[l]
            hp, _ = vl.attn_input(xp)
            hi, _ = ex.attn_input(e, None)
            hs, gate = ex.attn_input(xs, cond)
            qp, kp, vp = vl.attn.qkv(hp, cp, sp)
            qi, ki, vi = ex.attn.qkv(hi, ci, si, adapter)
            qs, ks, vs = ex.attn.qkv(hs, cs, ss)
            att = mq_attention(
                torch.cat([qp, qi, qs], 1), torch.cat([kp, ki, ks], 2), torch.cat([vp, vi, vs], 2), mask
            )  # [B,T,H*D]
            ap, ai, as_ = att.split([p, n, s], dim=1)
            xp = vl.ffw_residual(vl.attn_residual(xp, ap, None))
            e, mk, mv = interface_update(ex, mem, states[l], e, ex.attn.o(ai), mrope)
            xs = ex.ffw_residual(ex.attn_residual(xs, as_, gate), cond)
            for key, val in zip(("pk", "pv", "ik", "iv", "mk", "mv"), (kp, vp, ki, vi, mk, mv)):
                out[key].append(val)
        h, _ = self.final_norm(xs[:, c.proprio_tokens :], cond)
        return JointOut(
            upcast(self.action_out(h)), out["pk"], out["pv"], out["ik"], out["iv"], out["mk"], out["mv"], e
        )
