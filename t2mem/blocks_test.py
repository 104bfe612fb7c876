"""Blocks, masks, flow and input helpers against independent textbook forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from t2mem import flow, masks
from t2mem.blocks import (
    AdaRMSNorm,
    fold_mask,
    kv_buffer,
    mq_attention,
    rms_norm,
    rope_angles,
    rope_half,
    rope_half_tables,
    rope_interleaved,
    with_stream,
)
from t2mem.config import get_config
from t2mem.normalize import FieldStats, NormStats, NormStatsError
from t2mem.observation import ObservationError, prepare, resize_with_pad
from t2mem.tokenizer import ByteTokenizer, encode_batch


def _rotate(x, i, j, angle):
    """Rotate coordinates (i, j) of the last dim of x by angle (a per-pair reference)."""
    out = x.clone()
    c, s = math.cos(angle), math.sin(angle)
    out[..., i] = x[..., i] * c - x[..., j] * s
    out[..., j] = x[..., j] * c + x[..., i] * s
    return out


def test_rope_half_and_interleaved_match_pairwise_rotations():
    d, base, pos = 8, 100.0, 3
    x = torch.randn(d, dtype=torch.float64)
    half, inter = x.clone(), x.clone()
    for i in range(d // 2):
        angle = pos * base ** (-2 * i / d)
        half = _rotate(half, i, i + d // 2, angle)
        inter = _rotate(inter, 2 * i, 2 * i + 1, angle)
    cos, sin = rope_half_tables(torch.tensor([[pos]]), d, base)
    got = rope_half(x.view(1, 1, 1, d), cos.double(), sin.double()).view(d)
    torch.testing.assert_close(got, half)
    c2, s2 = rope_angles(torch.tensor([pos]), d, base)
    torch.testing.assert_close(rope_interleaved(x.view(1, d), c2.double(), s2.double()).view(d), inter)


def test_rope_scores_depend_on_relative_position_only():
    d = 16
    q, k = torch.randn(1, 1, 1, d), torch.randn(1, 1, 1, d)

    def score(pq, pk):
        cq, sq = rope_half_tables(torch.tensor([[pq]]), d, 1e4)
        ck, sk = rope_half_tables(torch.tensor([[pk]]), d, 1e4)
        return (rope_half(q, cq, sq) * rope_half(k, ck, sk)).sum()

    torch.testing.assert_close(score(5, 2), score(13, 10), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(score(5, 2), score(5, 4))


def test_mq_attention_equals_per_head_softmax_attention():
    b, s, t, h, kv, d = 2, 3, 5, 4, 2, 8
    q = torch.randn(b, s, h, d, dtype=torch.float64)
    k = torch.randn(b, kv, t, d, dtype=torch.float64)
    v = torch.randn(b, kv, t, d, dtype=torch.float64)
    mask = torch.rand(b, s, t) > 0.4
    mask[..., 0] = True
    out = mq_attention(q, k, v, fold_mask(mask, h // kv, torch.float64))  # [B,S,H*D]
    ref = torch.empty(b, s, h, d, dtype=torch.float64)
    for head in range(h):
        g = head // (h // kv)
        scores = torch.einsum("bsd,btd->bst", q[:, :, head], k[:, g]) / math.sqrt(d)
        scores = scores.masked_fill(~mask, float("-inf"))
        ref[:, :, head] = torch.einsum("bst,btd->bsd", scores.softmax(-1), v[:, g])
    torch.testing.assert_close(out, ref.reshape(b, s, h * d))


def test_kv_buffer_holds_the_cache_then_zeroed_stream_slots():
    a, b = torch.randn(2, 1, 5, 4), torch.randn(2, 1, 3, 4)
    buf = kv_buffer([a, b], 2)  # [2,1,10,4]
    assert buf.shape == (2, 1, 10, 4) and buf.is_contiguous()
    assert torch.equal(buf[:, :, :5], a) and torch.equal(buf[:, :, 5:8], b) and not buf[:, :, 8:].any()


def test_with_stream_writes_a_buffer_in_place_without_grad():
    cache = torch.randn(2, 1, 6, 4)  # 6 cached positions
    buf = kv_buffer([cache], 3)  # [2,1,9,4]
    for _ in range(2):  # a second call overwrites the first call's stream
        stream = torch.randn(2, 3, 1, 4).transpose(1, 2)  # [2,1,3,4], a strided view as qkv gives
        with torch.no_grad():
            got = with_stream(buf, stream, 9)
        assert got is buf
        assert torch.equal(got, torch.cat([cache, stream], dim=2)) and torch.equal(buf[:, :, :6], cache)
    # the cached part alone: a concatenation, the input untouched
    got = with_stream(cache, stream, 9)
    assert got.shape == (2, 1, 9, 4) and torch.equal(got, buf) and got.data_ptr() != cache.data_ptr()
    with pytest.raises(ValueError, match="kv cache: expected 6 cached positions or a 9-position buffer"):
        with_stream(torch.randn(2, 1, 7, 4), stream, 9)


def test_with_stream_under_autograd_concatenates_and_keeps_the_buffer():
    """Grad on: a new tensor (the buffer unchanged, so two calls' backward both work) through
    which gradients reach the cached keys and the stream; equal to the in-place result."""
    cache = torch.randn(1, 2, 4, 3, requires_grad=True)
    buf = kv_buffer([cache], 2)  # [1,2,6,3], part of the graph
    s1, s2 = torch.randn(1, 2, 2, 3, requires_grad=True), torch.randn(1, 2, 2, 3, requires_grad=True)
    o1, o2 = with_stream(buf, s1, 6), with_stream(buf, s2, 6)
    assert o1 is not buf and not buf[:, :, 4:].any()
    (o1.square().sum() + o2.sum()).backward()
    torch.testing.assert_close(cache.grad, 2 * cache.detach() + 1)
    torch.testing.assert_close(s1.grad, 2 * s1.detach())
    torch.testing.assert_close(s2.grad, torch.ones_like(s2))
    with torch.no_grad():
        assert torch.equal(with_stream(buf, s1, 6), o1)


def test_with_stream_on_an_inference_buffer_outside_inference_mode_concatenates():
    with torch.inference_mode():
        buf = kv_buffer([torch.randn(1, 1, 4, 2)], 2)
    stream = torch.randn(1, 1, 2, 2)
    with torch.no_grad():
        got = with_stream(buf, stream, 6)  # an in-place write would raise here
    assert got is not buf and torch.equal(got[:, :, 4:], stream) and not buf[:, :, 4:].any()
    with torch.inference_mode():
        assert with_stream(buf, stream, 6) is buf and torch.equal(buf[:, :, 4:], stream)


def test_attention_rule_table():
    P, I, R, A = masks.PREFIX, masks.INTERFACE, masks.PROPRIO, masks.ACTION
    kinds = torch.tensor([P, I, R, A])
    expected = torch.tensor(
        [  # keys: P  I  R  A
            [1, 0, 0, 0],  # prefix queries
            [1, 0, 0, 0],  # interface queries: valid VLM keys only
            [1, 1, 1, 1],  # proprio queries
            [1, 1, 1, 1],  # action queries
        ],
        dtype=torch.bool,
    )
    assert torch.equal(masks.allowed(kinds, kinds), expected)
    valid = torch.tensor([[False, True, True, True]])
    assert not masks.block_mask(kinds, kinds, valid)[0, :, 0].any()


def test_norms():
    x = torch.randn(2, 3, 16) * 5
    y = rms_norm(x)
    torch.testing.assert_close(y.pow(2).mean(-1), torch.ones(2, 3), atol=1e-4, rtol=1e-4)
    ada = AdaRMSNorm(16, 4)
    ada.init_weights(torch.Generator())
    out, gate = ada(x, torch.randn(2, 4))
    torch.testing.assert_close(out, y)  # zero-initialized modulation: plain norm, gate 0
    assert torch.equal(gate, torch.zeros(2, 1, 16))
    out, gate = ada(x, None)
    assert gate is None and torch.equal(out, y)


def test_flow_time_distribution_and_range():
    tau = flow.sample_time(200_000, 1.5, generator=torch.Generator().manual_seed(0))
    assert tau.min() >= 0.001 and tau.max() <= 1.0
    # Beta(1.5, 1) has mean 0.6: E[tau] = 0.6 * 0.999 + 0.001
    assert abs(tau.mean().item() - (0.6 * 0.999 + 0.001)) < 3e-3
    # CDF at x: ((x - 0.001) / 0.999) ** 1.5
    x = 0.5
    assert abs((tau < x).float().mean().item() - ((x - 0.001) / 0.999) ** 1.5) < 3e-3


def test_flow_conventions():
    a, eps = torch.randn(2, 4, 3), torch.randn(2, 4, 3)
    tau = torch.tensor([1.0, 0.0])
    x = flow.noisy_actions(a, eps, tau)
    assert torch.equal(x[0], eps[0]) and torch.equal(x[1], a[1])
    # The exact velocity eps - A integrates from noise back to the data in any number of steps.
    for steps in (1, 10):
        out = flow.euler_sample(lambda xt, t: flow.velocity_target(a, eps), eps, steps)
        torch.testing.assert_close(out, a)
    taus = []
    flow.euler_sample(lambda xt, t: taus.append(t[0].item()) or torch.zeros_like(xt), eps, 10)
    assert taus == pytest.approx([1.0 - k / 10 for k in range(10)])
    mask = torch.zeros(2, 4, 3, dtype=torch.bool)
    mask[0, :2, :2] = True
    pred = torch.zeros(2, 4, 3)
    target = torch.arange(24.0).view(2, 4, 3)
    loss = flow.masked_chunk_mse(pred, target, mask)
    torch.testing.assert_close(loss, torch.tensor([(0 + 1 + 9 + 16) / 4, 0.0]))
    emb = flow.time_embedding(torch.tensor([0.0, 0.5]), 8, 4e-3, 4.0)
    assert emb.shape == (2, 8) and torch.equal(emb[0], torch.tensor([0.0] * 4 + [1.0] * 4))


def test_tokenizer_round_trip_and_padding():
    tok = ByteTokenizer()
    ids = tok.encode(" open_the drawer ")
    assert ids[0] == tok.bos_id and tok.decode(ids) == "open the drawer\n"
    batch, mask = encode_batch(tok, ["ab", "x" * 100], 8)
    assert batch.shape == (2, 8) and mask.sum(-1).tolist() == [4, 8]
    assert batch[0, 4:].eq(tok.pad_id).all()


def test_norm_stats_modes():
    x = torch.tensor([[0.0, 1.0], [2.0, -1.0]])
    ms = NormStats(
        state=FieldStats(mean=(1.0, 0.0), std=(2.0, 1.0)), actions=FieldStats(mean=(1.0, 0.0), std=(2.0, 1.0))
    )
    torch.testing.assert_close(
        ms.normalize_state(x), torch.tensor([[-0.5, 1.0], [0.5, -1.0]]), atol=1e-5, rtol=0
    )
    q = NormStats(
        state=FieldStats(q01=(0.0, -1.0), q99=(2.0, 1.0)),
        actions=FieldStats(q01=(0.0, -1.0), q99=(2.0, 1.0)),
        mode="quantile",
    )
    torch.testing.assert_close(
        q.normalize_state(x), torch.tensor([[-1.0, 1.0], [1.0, -1.0]]), atol=1e-5, rtol=0
    )
    for stats in (ms, q):
        torch.testing.assert_close(stats.unnormalize_actions(stats.normalize_actions(x)), x)
        assert NormStats.from_dict(stats.to_dict(), 2, 2) == stats
    with pytest.raises(NormStatsError, match="mode: expected one of"):
        NormStats.from_dict({"mode": "minmax"}, 2, 2)


def test_prepare_validates_and_resizes():
    cfg = get_config("tiny")
    rng = np.random.default_rng(0)
    norm = NormStats.identity(cfg.proprio_dim, cfg.action_dim)
    tok = ByteTokenizer()
    img = rng.integers(0, 256, (48, 96, 3), dtype=np.uint8)
    obs = prepare(
        {"images": {"front": img}, "state": np.zeros(5, np.float32), "prompt": "go"}, cfg, tok, norm
    )
    assert obs.images.shape == (1, 2, 64, 64, 3) and obs.image_mask.tolist() == [[True, False]]
    assert obs.state.shape == (1, cfg.state_pad_dim)
    resized = resize_with_pad(torch.from_numpy(img), 64)
    assert resized[:16].eq(0).all() and resized[-16:].eq(0).all() and resized[16:48].float().mean() > 50
    bad = [
        ({"images": {"top": img}, "state": np.zeros(5), "prompt": ""}, r"unknown camera\(s\) \['top'\]"),
        ({"images": {"front": img}, "state": np.zeros(4), "prompt": ""}, r"state: expected float \[5\]"),
        ({"images": {"front": img.astype(np.float32)}, "state": np.zeros(5), "prompt": ""}, "expected uint8"),
        ({"images": {"front": img}, "state": np.zeros(5), "prompt": 3}, "prompt: expected str"),
    ]
    for o, msg in bad:
        with pytest.raises(ObservationError, match=msg):
            prepare(o, cfg, tok, norm)


def test_discretized_state_bins_and_prompt_follow_openpi():
    """256 equal bins over [-1, 1] (openpi's np.digitize over linspace(-1, 1, 257)[:-1], minus 1):
    -1 below the range, 255 from its last edge up."""
    import numpy as np

    from t2mem.tokenizer import ByteTokenizer, discretize_state, prompt_tokens, state_prompt

    x = np.array([-1.5, -1.0, -1.0 + 1 / 128 - 1e-9, -1.0 + 1 / 128, 0.0, 0.999, 1.0, 7.0])
    assert discretize_state(x) == [-1, 0, 0, 1, 128, 255, 255, 255]
    text = state_prompt("  pick_up\nthe cube ", [3, 250])
    assert text == "Task: pick up the cube, State: 3 250;\nAction: "
    tok = ByteTokenizer()
    assert prompt_tokens(tok, "pick", np.array([0.0])) == tok.encode_text("Task: pick, State: 128;\nAction: ")
    assert prompt_tokens(tok, "pick") == tok.encode("pick")
