"""Prompt tokenizers. The config names one (``PolicyConfig.tokenizer``); ``get_tokenizer`` builds it.

The built-in ``bytes`` tokenizer maps the UTF-8 bytes of the cleaned prompt to ids 3..258
(0 = pad, 1 = bos, 2 = eos; vocabulary 259). A prompt is encoded as
``[bos] + bytes(prompt.strip() + "\\n")``, truncated to the token budget and right-padded.
A real tokenizer plugs in by registering a factory under a new name::

    register("my-spm", lambda: MySentencePieceTokenizer(path))

Any object with ``vocab_size``, ``pad_id`` and ``encode(text) -> list[int]`` will do.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import torch


class Tokenizer(Protocol):
    vocab_size: int
    pad_id: int

    def encode(self, text: str) -> list[int]: ...


class ByteTokenizer:
    """UTF-8 bytes offset by 3; ids 0/1/2 are pad/bos/eos."""

    pad_id = 0
    bos_id = 1
    eos_id = 2
    offset = 3
    vocab_size = 256 + 3

    def encode(self, text: str) -> list[int]:
        cleaned = text.strip().replace("_", " ").replace("\n", " ") + "\n"
        return [self.bos_id] + [b + self.offset for b in cleaned.encode("utf-8")]

    def decode(self, ids: Sequence[int]) -> str:
        data = bytes(i - self.offset for i in ids if i >= self.offset)
        return data.decode("utf-8", errors="replace")


_REGISTRY: dict[str, Callable[[], Tokenizer]] = {"bytes": ByteTokenizer}


def register(name: str, factory: Callable[[], Tokenizer]) -> None:
    _REGISTRY[name] = factory


def get_tokenizer(name: str) -> Tokenizer:
    try:
        return _REGISTRY[name]()
    except KeyError:
        raise KeyError(f"unknown tokenizer {name!r}; expected one of {sorted(_REGISTRY)}") from None


def encode_batch(tok: Tokenizer, prompts: Sequence[str], length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Token ids [B,length] int64 and their validity mask [B,length] bool (right padding).

    Prompts longer than ``length`` tokens are truncated (the end of the prompt is lost).
    """
    ids = torch.full((len(prompts), length), tok.pad_id, dtype=torch.int64)
    mask = torch.zeros((len(prompts), length), dtype=torch.bool)
    for i, p in enumerate(prompts):
        t = tok.encode(p)[:length]
        ids[i, : len(t)] = torch.tensor(t, dtype=torch.int64)
        mask[i, : len(t)] = True
    return ids, mask
