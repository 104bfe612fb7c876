"""Shape of one episode's fast state and its canonical flat layout.

One episode's fast state is one ``FastState`` per memory layer, each with batch 1:

    w1 [1,H,d,h]   b1 [1,H,h]   w2 [1,H,h,d]   b2 [1,H,d]

The canonical flat layout (host buffers, spill files) is field-major: all layers' w1, then all
b1, w2, b2, i.e. four row-major blocks ``[L,H,d,h] [L,H,h] [L,H,h,d] [L,H,d]``;
``numel = L * H * (2 d h + h + d)`` scalars. The device slot pool uses the same blocks with a slot
dim after the layer dim, so moving one episode is four strided copies, not 4 L small ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from t2mem.memory import FastState, state_numel
from t2mem_sessions.errors import InvalidArgument

FIELDS: tuple[str, ...] = FastState._fields  # ("w1", "b1", "w2", "b2")

# Every value of a state the store holds (W0, a restored snapshot, the result of a write) is
# finite and within +-MAX_STATE_ABS. One write from a state of magnitude 3e5 stays finite, from 1e6
# it gives NaN, at the tiny and the reference memory sizes; one from 1e4 reaches 1.9e4
# (``python loadtest/bench_numbers.py``, AMD EPYC family 25 model 1). States served stay near 1.
MAX_STATE_ABS = 1e4


@dataclass(frozen=True)
class StateSpec:
    """Sizes, dtype and device of one episode's fast state, plus the model's config fingerprint.

    ``fingerprint`` is supplied by the caller (the server passes a hash of the model config);
    snapshots carry it and refuse to load into a store with another one.
    """

    layers: int
    heads: int
    head_dim: int
    hidden: int
    dtype: torch.dtype = torch.float32
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    fingerprint: str = ""

    def __post_init__(self) -> None:
        for name in ("layers", "heads", "head_dim", "hidden"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InvalidArgument(name, "an integer >= 1", value)
        if not self.dtype.is_floating_point:
            raise InvalidArgument("dtype", "a floating-point torch dtype", self.dtype)
        object.__setattr__(self, "device", torch.device(self.device))

    @classmethod
    def from_init(cls, init: Sequence[FastState], fingerprint: str = "") -> StateSpec:
        """The spec of W0 (one ``FastState`` per layer, fields ``[1,H,...]``)."""
        if not init:
            raise InvalidArgument("init", "one FastState per memory layer", "an empty sequence")
        first = init[0]
        _, heads, head_dim, hidden = first.w1.shape
        return cls(
            layers=len(init),
            heads=heads,
            head_dim=head_dim,
            hidden=hidden,
            dtype=first.w1.dtype,
            device=first.w1.device,
            fingerprint=fingerprint,
        )

    # -- sizes ---------------------------------------------------------------------------------

    def field_shapes(self) -> FastState:
        """Per-episode shape of each field, without the batch dim: (H,d,h), (H,h), (H,h,d), (H,d)."""
        h, d, k = self.heads, self.head_dim, self.hidden
        return FastState(w1=(h, d, k), b1=(h, k), w2=(h, k, d), b2=(h, d))

    def field_numels(self) -> FastState:
        """Scalars in each field of one layer for one episode."""
        return FastState(*(math.prod(shape) for shape in self.field_shapes()))

    @property
    def layer_numel(self) -> int:
        """Scalars in one layer of one episode: H (2 d h + h + d)."""
        return state_numel(self.heads, self.head_dim, self.hidden)

    @property
    def numel(self) -> int:
        """Scalars in one episode's state over all layers."""
        return self.layers * self.layer_numel

    @property
    def itemsize(self) -> int:
        return torch.empty((), dtype=self.dtype).element_size()

    @property
    def nbytes(self) -> int:
        """Bytes of one episode's state (reference size: 38,117,376 B = 36.35 MiB)."""
        return self.numel * self.itemsize

    # -- layout --------------------------------------------------------------------------------

    def flat_blocks(self, flat: torch.Tensor) -> FastState:
        """Field blocks ``[L,H,d,h] [L,H,h] [L,H,h,d] [L,H,d]`` of a flat ``[numel]`` buffer (no copy)."""
        if flat.shape != (self.numel,) or flat.dtype != self.dtype:
            raise InvalidArgument("flat", f"a [{self.numel}] {self.dtype} tensor", _describe(flat))
        blocks, offset = [], 0
        for shape, numel in zip(self.field_shapes(), self.field_numels()):
            size = self.layers * numel
            blocks.append(flat[offset : offset + size].view(self.layers, *shape))
            offset += size
        return FastState(*blocks)

    def flat_views(self, flat: torch.Tensor) -> list[FastState]:
        """Batch-1 views ``[1,H,...]`` per layer of a flat ``[numel]`` buffer (no copy)."""
        blocks = self.flat_blocks(flat)
        return [blocks.map(lambda t, layer=layer: t[layer : layer + 1]) for layer in range(self.layers)]

    def check_states(self, states: Sequence[FastState], batch: int, name: str = "states") -> None:
        """Raise ``InvalidArgument`` unless ``states`` is L layers of fields ``[batch,...]`` of this dtype."""
        if len(states) != self.layers:
            raise InvalidArgument(name, f"{self.layers} layers", f"{len(states)}")
        for layer, state in enumerate(states):
            for fname, tensor, shape in zip(FIELDS, state, self.field_shapes()):
                expected = (batch, *shape)
                if tuple(tensor.shape) != expected or tensor.dtype != self.dtype:
                    raise InvalidArgument(
                        f"{name}[{layer}].{fname}", f"shape {list(expected)} {self.dtype}", _describe(tensor)
                    )


def largest_magnitude(chunks: Sequence[torch.Tensor]) -> torch.Tensor:
    """max |x| over ``chunks`` (each contiguous, e.g. one layer's field of one episode), NaN when
    any value is NaN: a 0-dim tensor on the chunks' device. Cost: one ``aminmax`` pass per chunk
    (no temporary; about a sum's cost, a sixth of an element-wise ``isfinite``)."""
    ends = torch.stack([torch.stack(torch.aminmax(c)) for c in chunks])  # [n, 2]: (min, max)
    return torch.maximum(-ends[:, 0], ends[:, 1]).amax()


def in_range(magnitude: float) -> bool:
    """Whether a state whose largest magnitude is ``magnitude`` is one the store holds (NaN: no)."""
    return magnitude <= MAX_STATE_ABS


def _describe(tensor: object) -> str:
    if isinstance(tensor, torch.Tensor):
        return f"shape {list(tensor.shape)} {tensor.dtype}"
    return type(tensor).__name__
