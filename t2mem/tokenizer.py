"""Prompt tokenizers. The config names one (``PolicyConfig.tokenizer``); ``get_tokenizer`` builds it.

The built-in ``bytes`` tokenizer maps the UTF-8 bytes of the cleaned prompt to ids 3..258
(0 = pad, 1 = bos, 2 = eos; vocabulary 259). A prompt is encoded as
``[bos] + bytes(prompt.strip() + "\\n")``, truncated to the token budget and right-padded.

``gemma`` is the PaliGemma / Gemma SentencePiece model of a checkpoint imported from pi0.5,
stored beside the weights as ``tokenizer.model`` (``load_tokenizer(name, directory)`` reads it).
Plain prompts are encoded as openpi does without the discrete state input:
``sp.encode(cleaned, add_bos=True) + sp.encode("\\n")`` with ``cleaned = prompt.strip()`` and "_"
and newlines replaced by spaces.

With the config's ``state_in_prompt`` (openpi's discrete state input, pi0.5's default and
``pi05_droid``'s), the prompt carries the normalized state: ``prompt_tokens`` encodes
``"Task: {cleaned}, State: {b_1} ... {b_D};\nAction: "`` (``state_prompt``) with a bos and no
separate "\n", where b_i is the bin of state value i among 256 equal bins of [-1, 1]
(``discretize_state``: -1 below the range, 255 from its last edge up).

A real tokenizer plugs in by registering a factory under a new name::

    register("my-spm", lambda: MySentencePieceTokenizer(path))

Any object with ``vocab_size``, ``pad_id`` and ``encode(text) -> list[int]`` will do (and
``encode_text(text)``, bos + the text's pieces, for ``state_in_prompt``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

STATE_BINS = 256  # discretized state: equal bins over [-1, 1]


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
        return self.encode_text(clean_prompt(text) + "\n")

    def encode_text(self, text: str) -> list[int]:
        """bos + the bytes of ``text`` as it is (no cleaning)."""
        return [self.bos_id] + [b + self.offset for b in text.encode("utf-8")]

    def decode(self, ids: Sequence[int]) -> str:
        data = bytes(i - self.offset for i in ids if i >= self.offset)
        return data.decode("utf-8", errors="replace")


class TokenizerError(ValueError):
    """A tokenizer that cannot be built: an unreadable model file, or a file-backed tokenizer
    asked for without its file."""


def clean_prompt(text: str) -> str:
    """openpi's prompt cleaning: strip, "_" -> " ", newlines -> " "."""
    return text.strip().replace("_", " ").replace("\n", " ")


class SentencePieceTokenizer:
    """A SentencePiece model (Gemma's for pi0.5 checkpoints) with openpi's pi0 prompt format.

    ``model_proto`` is the serialized model (the bytes of ``tokenizer.model``). Encoding is
    ``[bos] + pieces(cleaned) + pieces("\n")``; the pad id is the model's, or 0 if it has none.
    Needs the ``sentencepiece`` package (the ``server`` extra).
    """

    def __init__(self, model_proto: bytes):
        try:
            import sentencepiece
        except ImportError as err:  # pragma: no cover - the server extra installs it
            raise TokenizerError("tokenizer 'gemma' needs the sentencepiece package") from err
        self.model_proto = bytes(model_proto)
        self._sp = sentencepiece.SentencePieceProcessor()
        try:
            self._sp.LoadFromSerializedProto(self.model_proto)
        except (RuntimeError, OSError) as err:
            raise TokenizerError(
                f"tokenizer.model: expected a SentencePiece model, got an error ({err})"
            ) from None
        self.vocab_size = self._sp.get_piece_size()
        self.bos_id = self._sp.bos_id()
        self.pad_id = max(self._sp.pad_id(), 0)
        if self.bos_id < 0:
            raise TokenizerError("tokenizer.model: expected a model with a bos piece, got none")

    @classmethod
    def from_file(cls, path: str | Path) -> SentencePieceTokenizer:
        p = Path(path)
        if not p.is_file():
            raise TokenizerError(f"{p}: expected a SentencePiece model file, got none")
        return cls(p.read_bytes())

    def encode(self, text: str) -> list[int]:
        return self._sp.encode(clean_prompt(text), add_bos=True) + self._sp.encode("\n")

    def encode_text(self, text: str) -> list[int]:
        """bos + the pieces of ``text`` as it is (no cleaning, nothing appended)."""
        return self._sp.encode(text, add_bos=True)

    def decode(self, ids: Sequence[int]) -> str:
        return self._sp.decode([int(i) for i in ids])


def discretize_state(state: np.ndarray) -> list[int]:
    """The bin of each value of a normalized state [D] among ``STATE_BINS`` equal bins of
    [-1, 1]: i where edge_i <= x < edge_(i+1), edges -1 + 2 i / 256 (i < 256); -1 below -1,
    255 from 1 - 2/256 up. Computed in float64."""
    edges = np.linspace(-1.0, 1.0, STATE_BINS + 1)[:-1]  # [256] left edges
    x = np.asarray(state, dtype=np.float64).reshape(-1)
    return [int(i) for i in np.searchsorted(edges, x, side="right") - 1]


def state_prompt(prompt: str, bins: Sequence[int]) -> str:
    """openpi's pi0.5 prompt with the state: ``"Task: {cleaned}, State: 1 2 3;\nAction: "``."""
    return f"Task: {clean_prompt(prompt)}, State: {' '.join(str(int(b)) for b in bins)};\nAction: "


def prompt_tokens(tokenizer: Tokenizer, prompt: str, state: np.ndarray | None = None) -> list[int]:
    """The prompt's token ids: ``tokenizer.encode(prompt)`` without a state; with the normalized
    state [D] (``state_in_prompt``), bos + ``state_prompt(prompt, discretize_state(state))``."""
    if state is None:
        return tokenizer.encode(prompt)
    encode_text = getattr(tokenizer, "encode_text", None)
    if encode_text is None:
        raise TokenizerError(f"{type(tokenizer).__name__}: no encode_text, needed for a state in the prompt")
    return encode_text(state_prompt(prompt, discretize_state(state)))


TOKENIZER_FILE = "tokenizer.model"
_REGISTRY: dict[str, Callable[[], Tokenizer]] = {"bytes": ByteTokenizer}
FILE_TOKENIZERS = ("gemma",)  # built from a checkpoint's tokenizer.model


def register(name: str, factory: Callable[[], Tokenizer]) -> None:
    _REGISTRY[name] = factory


def names() -> tuple[str, ...]:
    """Every tokenizer name a config may give: the registered ones and the file-backed ones."""
    return (*_REGISTRY, *FILE_TOKENIZERS)


def get_tokenizer(name: str) -> Tokenizer:
    """A registered tokenizer by name. File-backed names raise ``TokenizerError``: use
    ``load_tokenizer`` with the checkpoint directory."""
    if name in FILE_TOKENIZERS:
        raise TokenizerError(
            f"tokenizer {name!r} is read from a checkpoint's {TOKENIZER_FILE}: load the checkpoint "
            "(t2mem.checkpoint.load) or pass tokenizer= to the policy"
        )
    try:
        return _REGISTRY[name]()
    except KeyError:
        raise KeyError(
            f"unknown tokenizer {name!r}; expected one of {sorted([*_REGISTRY, *FILE_TOKENIZERS])}"
        ) from None


def load_tokenizer(name: str, directory: str | Path | None) -> Tokenizer:
    """The tokenizer ``name`` (``PolicyConfig.tokenizer``), reading ``directory/tokenizer.model``
    for a file-backed one."""
    if name in FILE_TOKENIZERS:
        if directory is None:
            return get_tokenizer(name)  # raises, naming what is missing
        return SentencePieceTokenizer.from_file(Path(directory) / TOKENIZER_FILE)
    return get_tokenizer(name)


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
