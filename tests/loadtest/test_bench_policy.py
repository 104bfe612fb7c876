"""The benchmark script runs and prints every stage (no timing assertions)."""

from __future__ import annotations

from t2mem.testing import torch_threads
from t2mem_loadtest import bench_policy


def test_bench_prints_stages_and_skips_reference_without_memory(capsys, monkeypatch):
    monkeypatch.setattr(bench_policy, "available_bytes", lambda device: 0)
    monkeypatch.setattr(bench_policy.torch, "set_num_threads", lambda n: None)  # leave the suite's setting
    with torch_threads(1):
        assert bench_policy.main(["--configs", "tiny,reference", "--warmup", "0", "--iters", "1"]) == 0
    out = capsys.readouterr().out
    assert "== tiny:" in out and "32 image tokens" in out
    for word in ("prefix", "interface", "denoise", "write", "memory share"):
        assert word in out
    assert "== reference: skipped:" in out and "GiB available" in out
