"""SigLIP-shaped vision transformer: images -> VLM-width tokens.

Conv patch embedding (with bias) + learned position embedding, pre-LayerNorm blocks
(multi-head attention with biases, GELU-tanh MLP), a final LayerNorm and a linear head into
the VLM width (the pi0 "img" projection). No pooling: every patch is a prefix token.
Reference (So400m/14 at 224^2): 256 tokens per image, width 1152, 27 blocks, MLP 4304.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from t2mem.config import VisionConfig


def images_to_float(images: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """uint8 [N,S,S,3] -> [N,3,S,S] in [-1, 1] (SigLIP's input range), in ``dtype``."""
    return images.permute(0, 3, 1, 2).to(dtype).div_(127.5).sub_(1.0)


class VisionBlock(nn.Module):
    def __init__(self, width: int, mlp_dim: int, num_heads: int, device=None, dtype=None):
        super().__init__()
        kw = dict(device=device, dtype=dtype)
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(width, eps=1e-6, **kw)
        self.qkv = nn.Linear(width, 3 * width, **kw)
        self.proj = nn.Linear(width, width, **kw)
        self.norm2 = nn.LayerNorm(width, eps=1e-6, **kw)
        self.fc1 = nn.Linear(width, mlp_dim, **kw)
        self.fc2 = nn.Linear(mlp_dim, width, **kw)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [N,P,W] -> [N,P,W]. Cost per block: P (4 W^2 + 2 W mlp) + 2 P^2 W multiply-adds."""
        n, p, w = x.shape
        qkv = self.qkv(self.norm1(x)).view(n, p, 3, self.num_heads, w // self.num_heads)  # [N,P,3,h,dh]
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x [N,h,P,dh]
        a = F.scaled_dot_product_attention(q, k, v)  # [N,h,P,dh]
        x = x + self.proj(a.transpose(1, 2).reshape(n, p, w))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x)), approximate="tanh"))


class VisionTransformer(nn.Module):
    def __init__(self, cfg: VisionConfig, out_width: int, device=None, dtype=None):
        super().__init__()
        kw = dict(device=device, dtype=dtype)
        self.cfg = cfg
        self.patch = nn.Conv2d(3, cfg.width, cfg.patch_size, stride=cfg.patch_size, **kw)
        self.pos = nn.Parameter(torch.empty(cfg.tokens_per_image, cfg.width, **kw))
        self.blocks = nn.ModuleList(
            VisionBlock(cfg.width, cfg.mlp_dim, cfg.num_heads, **kw) for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(cfg.width, eps=1e-6, **kw)
        self.head = nn.Linear(cfg.width, out_width, **kw)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 images [N,S,S,3] -> tokens [N,P,out_width], P = (S / patch)^2."""
        x = images_to_float(images, self.patch.weight.dtype)  # [N,3,S,S]
        x = self.patch(x).flatten(2).transpose(1, 2) + self.pos  # [N,P,W]
        for block in self.blocks:
            x = block(x)
        return self.head(self.norm(x))  # [N,P,out]

    def init_weights(self, generator: torch.Generator) -> None:
        with torch.no_grad():
            self.pos.normal_(0.0, 1.0 / math.sqrt(self.cfg.width), generator=generator)
