"""Observation batches: sub-batches and concatenation, including the lone-row shortcuts."""

from __future__ import annotations

import torch

from t2mem.observation import Observation


def _batch(b: int, start: int = 0) -> Observation:
    rows = torch.arange(start, start + b)  # [B]: each row says which it is
    return Observation(
        images=rows.view(b, 1, 1, 1, 1).expand(b, 2, 4, 4, 3).to(torch.uint8),  # [B,C,S,S,3]
        image_mask=torch.ones(b, 2, dtype=torch.bool),  # [B,C]
        tokens=rows.view(b, 1).expand(b, 5).clone(),  # [B,T]
        token_mask=torch.ones(b, 5, dtype=torch.bool),  # [B,T]
        state=rows.view(b, 1).expand(b, 8).float(),  # [B,state_pad_dim]
    )


def test_cat_joins_batches_in_order_and_one_batch_is_itself():
    one = _batch(1)
    assert Observation.cat([one]) is one
    joined = Observation.cat([_batch(2), _batch(1, start=2)])
    assert joined.batch == 3
    assert joined.tokens[:, 0].tolist() == [0, 1, 2] and joined.state[:, 0].tolist() == [0.0, 1.0, 2.0]


def test_rows_of_every_row_is_the_batch_and_others_are_sub_batches():
    obs = _batch(3)
    assert obs.rows(slice(0, 3)) is obs and obs.rows(slice(None)) is obs
    assert obs.rows(slice(1, None)).tokens[:, 0].tolist() == [1, 2]
    assert obs.rows([2, 0]).images[:, 0, 0, 0, 0].tolist() == [2, 0]
    assert obs.rows(slice(0, 3, 2)).batch == 2  # a step is not every row
