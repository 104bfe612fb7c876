"""MemER's high-level model: a Qwen3-VL-shaped VLM that reads images and generates a subgoal.

Built from the project's blocks (``t2mem.blocks``: ``Attention`` weights, ``RMSNorm``,
``rope_half``, ``fold_mask`` / ``mq_attention`` for grouped-query attention, ``GeGLU``'s fused
gate/up layout, ``LowRank`` adapters; ``t2mem.vit.VisionBlock``), with what Qwen3-VL adds:

    vision    patches of 2 x p x p x 3 (a still image repeated along Qwen's temporal patch) ->
              width W_v, learned positions, pre-LN blocks, then the merger: LayerNorm, every
              2 x 2 neighbourhood concatenated (4 W_v), Linear 4W_v -> 4W_v, GELU, -> decoder width
    decoder   causal, RMSNorm pre-norms, GQA (H query heads over K KV heads, head dim D) with
              RMSNorm on each q and k head before RoPE, SwiGLU MLP, tied embeddings as the LM head
    LoRA      rank-r adapters, unmerged (as a PEFT model serves them), on q, k, v, o and the MLP's
              gate/up and down projections of every decoder layer

``generate`` runs one high-level call: the vision encoder over all images, one causal prefill
over [image tokens | instruction tokens] filling a preallocated KV cache [B,K,T_max,D] per layer,
then greedy decoding of ``new_tokens`` tokens (the prefill's logits give the first; each later
step embeds the last token, appends its keys/values at the next cache position and attends over
the cache). Left out: Qwen's 2D/multimodal RoPE variants (same cost as 1D RoPE) and DeepStack's
three extra mergers into early decoder layers (about 2% of the prefill's FLOPs at reference).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from t2mem.baselines.scaling import MemERConfig, QwenDecoderConfig, QwenVisionConfig
from t2mem.blocks import (
    Attention,
    GeGLU,
    LowRank,
    RMSNorm,
    fold_mask,
    mq_attention,
    rope_half,
    rope_half_tables,
)
from t2mem.vit import VisionBlock, images_to_float


class QwenVision(nn.Module):
    """Qwen3-VL-shaped vision encoder: uint8 images [N,S,S,3] -> decoder tokens [N,(g/2)^2,out]."""

    def __init__(self, cfg: QwenVisionConfig, out_width: int, device=None, dtype=None):
        super().__init__()
        kw = dict(device=device, dtype=dtype)
        self.cfg = cfg
        w, m = cfg.width, cfg.merge**2 * cfg.width
        self.patch = nn.Linear(cfg.temporal_patch * 3 * cfg.patch_size**2, w, **kw)
        self.pos = nn.Parameter(torch.empty(cfg.patches_per_image, w, **kw))
        self.blocks = nn.ModuleList(
            VisionBlock(w, cfg.mlp_dim, cfg.num_heads, **kw) for _ in range(cfg.depth)
        )
        self.merger_norm = nn.LayerNorm(w, eps=1e-6, **kw)
        self.merger_fc1 = nn.Linear(m, m, **kw)
        self.merger_fc2 = nn.Linear(m, out_width, **kw)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        n, g, p, r = images.shape[0], c.grid, c.patch_size, c.merge
        x = images_to_float(images, self.patch.weight.dtype)  # [N,3,S,S]
        x = x.reshape(n, 3, g, p, g, p).permute(0, 2, 4, 1, 3, 5).reshape(n, g * g, 3 * p * p)
        x = self.patch(x.repeat(1, 1, c.temporal_patch)) + self.pos  # [N,g*g,W]
        for block in self.blocks:
            x = block(x)
        x = self.merger_norm(x).reshape(n, g // r, r, g // r, r, -1).permute(0, 1, 3, 2, 4, 5)
        x = x.reshape(n, (g // r) ** 2, -1)  # [N,(g/2)^2,4W]
        return self.merger_fc2(F.gelu(self.merger_fc1(x)))

    def init_weights(self, generator: torch.Generator) -> None:
        with torch.no_grad():
            self.pos.normal_(0.0, 0.02, generator=generator)


class DecoderLoRA(nn.Module):
    """Unmerged rank-r adapters of one decoder layer (zero at initialization, as LoRA starts)."""

    def __init__(self, cfg: QwenDecoderConfig, rank: int, device=None, dtype=None):
        super().__init__()
        kw = dict(device=device, dtype=dtype)
        w, qd, kvd = cfg.width, cfg.num_heads * cfg.head_dim, cfg.num_kv_heads * cfg.head_dim
        self.q = LowRank(w, qd, rank, **kw)
        self.k = LowRank(w, kvd, rank, **kw)
        self.v = LowRank(w, kvd, rank, **kw)
        self.o = LowRank(qd, w, rank, **kw)
        self.gate_up = LowRank(w, 2 * cfg.mlp_dim, rank, **kw)
        self.down = LowRank(cfg.mlp_dim, w, rank, **kw)


@dataclass
class KVCache:
    """Per-layer keys and values [B,K,T_max,D]; positions < ``length`` are filled."""

    k: list[torch.Tensor]
    v: list[torch.Tensor]
    length: int = 0


class QwenDecoderLayer(nn.Module):
    def __init__(self, cfg: QwenDecoderConfig, rank: int, eps: float = 1e-6, device=None, dtype=None):
        super().__init__()
        kw = dict(device=device, dtype=dtype)
        self.cfg = cfg
        self.attn_norm = RMSNorm(cfg.width, eps, **kw)
        self.attn = Attention(cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim, **kw)
        self.q_norm = RMSNorm(cfg.head_dim, eps, **kw)
        self.k_norm = RMSNorm(cfg.head_dim, eps, **kw)
        self.mlp_norm = RMSNorm(cfg.width, eps, **kw)
        self.mlp = GeGLU(cfg.width, cfg.mlp_dim, **kw)  # the fused gate/up layout; SiLU below
        self.lora = DecoderLoRA(cfg, rank, **kw)

    def forward(
        self,
        x: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        cache_k: torch.Tensor,
        cache_v: torch.Tensor,
        start: int,
        mask: torch.Tensor,
    ) -> torch.Tensor:
        """x [B,S,W] at positions start .. start + S - 1 -> [B,S,W].

        Writes the S new keys/values into ``cache_k``/``cache_v`` [B,K,T_max,D] at ``start`` and
        attends over the first start + S cache entries; ``mask`` [B,1,S*G,start+S] folded.
        """
        c, a, lo = self.cfg, self.attn, self.lora
        b, s, _ = x.shape
        end = start + s
        h = self.attn_norm(x)
        q = (a.q(h) + lo.q(h)).view(b, s, c.num_heads, c.head_dim)
        k = (a.k(h) + lo.k(h)).view(b, s, c.num_kv_heads, c.head_dim)
        v = (a.v(h) + lo.v(h)).view(b, s, c.num_kv_heads, c.head_dim)
        q = rope_half(self.q_norm(q), cos, sin)  # [B,S,H,D]
        cache_k[:, :, start:end] = rope_half(self.k_norm(k), cos, sin).transpose(1, 2)
        cache_v[:, :, start:end] = v.transpose(1, 2)
        o = mq_attention(q, cache_k[:, :, :end], cache_v[:, :, :end], mask)  # [B,S,H*D]
        x = x + a.o(o) + lo.o(o)
        h = self.mlp_norm(x)
        gate, up = (self.mlp.gate_up(h) + lo.gate_up(h)).chunk(2, dim=-1)
        m = F.silu(gate) * up  # [B,S,M]
        return x + self.mlp.down(m) + lo.down(m)


class QwenVL(nn.Module):
    """The high-level model: ``generate(images, prompt)`` -> greedy token ids."""

    def __init__(self, cfg: MemERConfig, eps: float = 1e-6, device=None, dtype=None):
        super().__init__()
        kw = dict(device=device, dtype=dtype)
        d = cfg.decoder
        self.cfg = cfg
        self.vision = QwenVision(cfg.vision, d.width, **kw)
        self.embed = nn.Embedding(d.vocab_size, d.width, **kw)
        self.layers = nn.ModuleList(QwenDecoderLayer(d, cfg.lora_rank, eps, **kw) for _ in range(d.depth))
        self.norm = RMSNorm(d.width, eps, **kw)

    def new_cache(self, batch: int) -> KVCache:
        d = self.cfg.decoder
        shape = (batch, d.num_kv_heads, self.cfg.max_len, d.head_dim)
        w = self.embed.weight
        return KVCache(
            [w.new_empty(shape) for _ in range(d.depth)], [w.new_empty(shape) for _ in range(d.depth)]
        )

    def forward_tokens(self, x: torch.Tensor, cache: KVCache, mask: torch.Tensor) -> torch.Tensor:
        """Decoder pass of x [B,S,W] at the cache's next S positions -> next-token logits [B,V] of
        the last position. ``mask`` [B,1,S*G,length+S] folded."""
        b, s, _ = x.shape
        d = self.cfg.decoder
        positions = cache.length + torch.arange(s, device=x.device).expand(b, s)  # [B,S]
        cos, sin = rope_half_tables(positions, d.head_dim, d.rope_base)
        for layer, ck, cv in zip(self.layers, cache.k, cache.v):
            x = layer(x, cos, sin, ck, cv, cache.length, mask)
        cache.length += s
        return F.linear(self.norm(x[:, -1]), self.embed.weight)  # tied LM head, [B,V]

    def embed_inputs(self, images: torch.Tensor, prompt: torch.Tensor) -> torch.Tensor:
        """[image tokens | instruction tokens] [B, I * tokens_per_image + T, W] from uint8 images
        [B,I,S,S,3] and int64 instruction tokens [B,T]."""
        b = images.shape[0]
        vis = self.vision(images.flatten(0, 1)).reshape(b, -1, self.cfg.decoder.width)  # [B,I*n,W]
        return torch.cat([vis, self.embed(prompt)], dim=1)

    def causal_mask(self, x: torch.Tensor) -> torch.Tensor:
        """The folded causal mask [B,1,S*G,S] of a prefill of x [B,S,W] from position 0."""
        b, s, _ = x.shape
        d = self.cfg.decoder
        causal = torch.ones(s, s, dtype=torch.bool, device=x.device).tril().expand(b, s, s)
        return fold_mask(causal, d.num_heads // d.num_kv_heads, x.dtype)

    @torch.no_grad()
    def generate(self, images: torch.Tensor, prompt: torch.Tensor) -> torch.Tensor:
        """Greedy subgoal tokens [B,new_tokens] int64.

        Args: images uint8 [B,I,S,S,3] (the recent images, then the keyframes); prompt [B,T]
        int64 instruction tokens. Prefill length I * tokens_per_image + T.
        """
        cfg, d = self.cfg, self.cfg.decoder
        x = self.embed_inputs(images, prompt)  # [B,P,W]
        b = x.shape[0]
        cache = self.new_cache(b)
        token = self.forward_tokens(x, cache, self.causal_mask(x)).argmax(-1, keepdim=True)  # [B,1]
        out = [token]
        groups = d.num_heads // d.num_kv_heads
        visible = torch.zeros(b, 1, groups, cfg.max_len, dtype=x.dtype, device=x.device)  # decode: all keys
        for _ in range(cfg.new_tokens - 1):
            logits = self.forward_tokens(self.embed(token), cache, visible[..., : cache.length + 1])
            token = logits.argmax(-1, keepdim=True)
            out.append(token)
        return torch.cat(out, dim=1)

    @torch.no_grad()
    def generate_uncached(self, images: torch.Tensor, prompt: torch.Tensor) -> torch.Tensor:
        """The same greedy tokens by re-running the whole causal sequence at every step (tests)."""
        d = self.cfg.decoder
        seq = self.embed_inputs(images, prompt)
        out = []
        for _ in range(self.cfg.new_tokens):
            shape = (seq.shape[0], d.num_kv_heads, seq.shape[1], d.head_dim)
            cache = KVCache(
                [seq.new_empty(shape) for _ in self.layers], [seq.new_empty(shape) for _ in self.layers]
            )
            token = self.forward_tokens(seq, cache, self.causal_mask(seq)).argmax(-1, keepdim=True)
            out.append(token)
            seq = torch.cat([seq, self.embed(token)], dim=1)
        return torch.cat(out, dim=1)
