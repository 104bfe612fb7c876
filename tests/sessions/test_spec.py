"""StateSpec sizes, the canonical flat layout and shape validation."""

from __future__ import annotations

import pytest
import torch

from t2mem.memory import state_nbytes
from t2mem_sessions import InvalidArgument, StateSpec


def test_reference_size_matches_the_memory_module():
    spec = StateSpec(layers=18, heads=16, head_dim=64, hidden=256)
    assert spec.numel == 9_529_344
    assert spec.nbytes == state_nbytes(16, 64, 256, 18) == 38_117_376


def test_small_spec_sizes(spec):
    # H (2 d h + h + d) per layer = 2 * (64 + 8 + 4) = 152 scalars; 2 layers; 4 bytes each.
    assert spec.layer_numel == 152
    assert spec.nbytes == 2 * 152 * 4


def test_from_init_reads_the_shapes(init):
    spec = StateSpec.from_init(init, fingerprint="x")
    assert (spec.layers, spec.heads, spec.head_dim, spec.hidden) == (2, 2, 4, 8)
    assert spec.fingerprint == "x" and spec.dtype == torch.float32


def test_flat_layout_is_field_major_without_copies(spec):
    flat = torch.arange(spec.numel, dtype=torch.float32)
    blocks = spec.flat_blocks(flat)
    assert [tuple(t.shape) for t in blocks] == [(2, 2, 4, 8), (2, 2, 8), (2, 2, 8, 4), (2, 2, 4)]
    views = spec.flat_views(flat)
    assert [tuple(t.shape) for t in views[0]] == [(1, 2, 4, 8), (1, 2, 8), (1, 2, 8, 4), (1, 2, 4)]
    # w1 of layer 0 (64 scalars), w1 of layer 1, then b1 of layer 0 at 2 * 64.
    assert (
        views[0].w1.flatten()[0] == 0 and views[1].w1.flatten()[0] == 64 and views[0].b1.flatten()[0] == 128
    )
    views[1].b2.fill_(-1.0)
    assert flat[-1] == -1.0 and flat[-9] != -1.0  # b2 of the last layer is the last 8 scalars
    assert blocks.b2[1].data_ptr() == views[1].b2.data_ptr()


def test_check_states_names_the_field(spec, init):
    spec.check_states(init, batch=1)
    bad = list(init)
    bad[1] = bad[1]._replace(b1=torch.zeros(1, 2, 7))
    with pytest.raises(InvalidArgument, match=r"states\[1\]\.b1: expected shape \[1, 2, 8\]"):
        spec.check_states(bad, batch=1)
    with pytest.raises(InvalidArgument, match="2 layers"):
        spec.check_states(init[:1], batch=1)


@pytest.mark.parametrize("field", ["layers", "heads", "head_dim", "hidden"])
def test_sizes_must_be_positive(field):
    sizes = {"layers": 1, "heads": 1, "head_dim": 1, "hidden": 1, field: 0}
    with pytest.raises(InvalidArgument, match=field):
        StateSpec(**sizes)
